"""Student training: loader vs trainer throughput, achieved GFLOP/s vs this machine's matmul, loader memory.

Run: ``make bench`` or ``.venv/bin/python bench/train.py`` after ``make demo`` made the token stores.
Prints measured figures only:
- loader windows/s (Dask reads of context + 5 frames, the longest autoregressive window) vs training
  windows/s of the same batch size (forward + backward + AdamW of fr3d-tiny); the ratio must be >= 3 for
  the loader not to be the bottleneck;
- the training step's achieved GFLOP/s (FLOPs counted by torch's FlopCounterMode) vs a dense fp32 matmul;
- peak RSS of a process that opens stores of 10 and of 100 sequences and reads 20 batches.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fr3d_core.losses.distill import DistillLossWeights  # noqa: E402
from pipeline.token_windows import TokenWindows, batch_indices  # noqa: E402
from pipeline.stores import resolve_stores  # noqa: E402
from pipeline.train_student import StudentTrainConfig, build_model, window_loss  # noqa: E402


def matmul_gflops(n: int = 2048, reps: int = 10) -> float:
    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    t = time.perf_counter()
    for _ in range(reps):
        a @ b
    return 2 * n**3 * reps / (time.perf_counter() - t) / 1e9


def loader_rate(windows: TokenWindows, batch: int, length: int, batches: int = 20) -> float:
    t = time.perf_counter()
    for s in range(batches):
        windows.read(batch_indices(len(windows), batch, 0, s), length)
    return batches * batch / (time.perf_counter() - t)


def train_rate(model, windows: TokenWindows, batch: int, steps: int = 8) -> tuple[float, float]:
    """(windows/s, achieved GFLOP/s) of single-step training steps."""
    from torch.utils.flop_counter import FlopCounterMode

    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    data = [windows.read(batch_indices(len(windows), batch, 1, s), 5) for s in range(steps + 1)]
    data = [(torch.from_numpy(p), torch.from_numpy(x)) for p, x in data]
    counter = FlopCounterMode(display=False)
    with counter:
        loss, _ = window_loss(model, *data[0], 1, DistillLossWeights())
        loss.backward()
    flops = counter.get_total_flops()
    t = time.perf_counter()
    for p, x in data[1:]:
        opt.zero_grad()
        loss, _ = window_loss(model, p, x, 1, DistillLossWeights())
        loss.backward()
        opt.step()
    dt = (time.perf_counter() - t) / steps
    return batch / dt, flops / dt / 1e9


def _rss_child(store: str) -> None:
    w = TokenWindows([store], max_length=9)
    for s in range(20):
        w.read(batch_indices(len(w), 16, 0, s), 9)
    # VmHWM, not ru_maxrss: the latter survives exec and would report the parent's peak (it built the store)
    hwm = next(int(line.split()[1]) for line in open("/proc/self/status") if line.startswith("VmHWM"))
    print(json.dumps({"windows": len(w), "peak_rss_mb": hwm / 1024}))


def rss_for(n_seq: int, tmp: Path, grid=(9, 14), channels=416, frames=40) -> dict:
    from tests.factories import fake_token_store

    store = fake_token_store(tmp / f"s{n_seq}.zarr", [frames] * n_seq, pose_dim=96, grid=grid, enc_dim=128,
                             dec_dim=(channels - 128) // 3)
    out = subprocess.run([sys.executable, __file__, "--rss-child", str(store)], capture_output=True, text=True,
                         check=True, cwd=Path(__file__).resolve().parents[1])
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--train", nargs="+", default=["synthetic/train"])
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--rss-child", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.rss_child:
        _rss_child(args.rss_child)
        return
    torch.set_flush_denormal(True)
    windows = TokenWindows(resolve_stores(tuple(args.train)), max_length=9)
    model = build_model(StudentTrainConfig(variant="A6"), windows, log=lambda *_: None).train()
    print(f"store(s): {', '.join(str(s) for s in windows.stores)}; {len(windows)} windows of 9 frames; "
          f"torch threads {torch.get_num_threads()}")
    lw = loader_rate(windows, args.batch, 9)
    tw, gf = train_rate(model, windows, args.batch)
    mm = matmul_gflops()
    print(f"loader: {lw:.1f} windows/s (batch {args.batch}, 9 frames each, Dask threads)")
    print(f"training: {tw:.1f} windows/s = {tw / args.batch:.2f} steps/s (fr3d-tiny A6, batch {args.batch}, "
          f"{model.num_parameters() / 1e6:.2f} M parameters)")
    print(f"loader / training ratio: {lw / tw:.1f} (>= 3 means the loader is not the bottleneck)")
    print(f"training step: {gf:.1f} GFLOP/s achieved vs {mm:.1f} GFLOP/s dense fp32 matmul (2048^2): "
          f"{100 * gf / mm:.0f} %")
    with tempfile.TemporaryDirectory() as tmp:
        for n in (10, 100):
            r = rss_for(n, Path(tmp))
            print(f"peak RSS reading 20 batches from a store of {n} sequences ({r['windows']} windows): "
                  f"{r['peak_rss_mb']:.0f} MB")


if __name__ == "__main__":
    main()
