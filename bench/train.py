"""Student training: loaders vs the training rate, achieved GFLOP/s vs this machine's matmul (whole step and per
model part), loader memory.

Run: ``make bench`` or ``.venv/bin/python bench/train.py`` after ``make demo`` made the token stores. Prints
tables of measured figures (bench/report.py; the rows are appended to ``$FR3D_CACHE/bench/bench.csv``):

- loader windows/s for batches of 9-frame windows (context + 5, the longest autoregressive window), each vs
  the training windows/s of the same batch size (forward + backward + AdamW of fr3d-tiny A6): in-memory numpy
  (a batch gathered from arrays already in RAM: the ceiling), plain zarr (one call per window), Dask (one
  delayed task per window, the loader before the fast path) and the fast path :meth:`TokenWindows.read`
  (chunk files decoded straight into the batch). The fast path's ratio must be >= 10;
- the training step's achieved GFLOP/s (FlopCounterMode) vs a dense fp32 matmul, and per model part: FLOPs,
  wall time (forward and backward hooks), GFLOP/s and share of the step, and which part bounds it;
- peak RSS of a process that opens stores of 10 and of 100 sequences and reads 20 batches (<= 1.1x).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.report import Report, matmul_gflops_of_run  # noqa: E402
from fr3d_core.losses.distill import DistillLossWeights  # noqa: E402
from pipeline.reporting.runtime import flop_counter  # noqa: E402
from pipeline.data.stores import resolve_stores  # noqa: E402
from pipeline.data.token_windows import TokenWindows, batch_indices  # noqa: E402
from pipeline.stages.train_student import build_model, window_loss  # noqa: E402
from pipeline.training.student_runs import StudentTrainConfig

LENGTH = 9


def _rate(read, windows: TokenWindows, batch: int, batches: int) -> float:
    read(batch_indices(len(windows), batch, 0, 10_000), LENGTH)  # warm: pools, page cache of the first chunks
    t = time.perf_counter()
    for s in range(batches):
        read(batch_indices(len(windows), batch, 0, s), LENGTH)
    return batches * batch / (time.perf_counter() - t)


def loader_rates(windows: TokenWindows, batch: int, batches: int = 20) -> dict[str, float]:
    """windows/s of each loader on the same batches."""

    def plain_zarr(indices, length):
        pose, spatial = [], []
        for si, o in windows.starts[np.asarray(indices)]:
            p, s = windows._zarr[si]
            rows = windows._frames(int(o), length)
            pose.append(p[rows])
            spatial.append(s[rows])
        return np.stack(pose).astype(np.float32), np.stack(spatial).astype(np.float32)

    mem = [(p[:], s[:]) for p, s in windows._zarr]  # every store in RAM, float16 as stored

    def in_memory(indices, length):
        st = windows.starts[np.asarray(indices)]
        rows = st[:, 1, None] + np.arange(length) * windows.stride
        if len(mem) == 1:
            return mem[0][0][rows].astype(np.float32), mem[0][1][rows].astype(np.float32)
        return (np.stack([mem[si][0][r] for si, r in zip(st[:, 0], rows)]).astype(np.float32),
                np.stack([mem[si][1][r] for si, r in zip(st[:, 0], rows)]).astype(np.float32))

    out = {"in-memory numpy": _rate(in_memory, windows, batch, batches)}
    mem.clear()  # free the in-RAM copy before the other loaders run
    out["plain zarr (1 call per window)"] = _rate(plain_zarr, windows, batch, max(4, batches // 4))
    out["Dask (1 task per window)"] = _rate(windows.read_dask, windows, batch, max(4, batches // 2))
    out["fast path (TokenWindows.read)"] = _rate(windows.read, windows, batch, batches)
    return out


def _training_data(windows: TokenWindows, batch: int, steps: int):
    data = [windows.read(batch_indices(len(windows), batch, 1, s), 5) for s in range(steps + 1)]
    return [(torch.from_numpy(p), torch.from_numpy(x)) for p, x in data]


def _step(model, opt, p, x, times: dict | None = None) -> None:
    t0 = time.perf_counter()
    opt.zero_grad()
    loss, _ = window_loss(model, p, x, 1, DistillLossWeights())
    t1 = time.perf_counter()
    loss.backward()
    t2 = time.perf_counter()
    opt.step()
    t3 = time.perf_counter()
    if times is not None:
        times["forward + loss"] += t1 - t0
        times["backward"] += t2 - t1
        times["optimizer"] += t3 - t2


def train_rate(model, windows: TokenWindows, batch: int, steps: int = 8) -> tuple[float, float, float]:
    """(windows/s, seconds per step, FLOPs per step) of single-step training steps (no hooks)."""
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    data = _training_data(windows, batch, steps)
    counter = flop_counter()
    with counter:
        loss, _ = window_loss(model, *data[0], 1, DistillLossWeights())
        loss.backward()
    flops = counter.get_total_flops()
    model.zero_grad()
    _step(model, opt, *data[0])  # warm-up (AdamW state, allocator)
    t = time.perf_counter()
    for p, x in data[1:]:
        _step(model, opt, p, x)
    dt = (time.perf_counter() - t) / steps
    return batch / dt, dt, flops


def model_parts(model) -> dict[str, list[tuple[str, torch.nn.Module]]]:
    """The forecaster's parts: name -> [(qualified module name, module)], no module inside another's."""
    parts: dict[str, list] = defaultdict(list)
    for name, m in model.named_modules():
        if name in ("spatial_in",):
            parts["spatial_in projection"].append((name, m))
        elif name in ("spatial_out", "spatial_norm"):
            parts["spatial_out projection (+ norm)"].append((name, m))
        elif name.startswith("spatial_layers.") and name.count(".") == 2:
            kind = name.rsplit(".", 1)[1]
            label = {"temporal": "spatial layers: temporal attention", "spatial": "spatial layers: spatial attention",
                     "mlp": "spatial layers: MLP"}.get(kind, f"spatial layers: {kind}")
            parts[label].append((name, m))
        elif name in ("pose_in", "pose_out", "pose_norm") or (name.startswith("pose_layers.")
                                                                and name.count(".") == 1):
            parts["pose layers (+ in/out)"].append((name, m))
        elif name.startswith("share.") and name.count(".") == 1:
            parts["share blocks"].append((name, m))
    return dict(parts)


def _isolated(m: torch.nn.Module, args: tuple, kwargs: dict, reps: int) -> tuple[float, float]:
    """(seconds, FLOPs) of one forward + backward of module ``m`` alone on inputs captured in a real step."""
    def once():
        out = m(*args, **kwargs)
        outs = [o for o in (out if isinstance(out, tuple) else (out,)) if torch.is_tensor(o) and o.requires_grad]
        torch.autograd.backward(outs, [torch.ones_like(o) for o in outs])

    once()  # warm-up
    counter = flop_counter()
    with counter:
        once()
    t = time.perf_counter()
    for _ in range(reps):
        once()
    return (time.perf_counter() - t) / reps, counter.get_total_flops()


def part_profile(model, windows: TokenWindows, batch: int, steps: int = 2, reps: int = 2) -> dict:
    """Time and FLOPs per part. Each part's modules run alone (forward + backward, ``reps`` times) on the
    inputs they got in a real step, so the figures carry no hook overhead; the loss is window_loss minus the
    forecaster's forward, the optimizer its own, the glue what is left of the real step (reshapes, positions,
    concatenations, the loss's backward)."""

    def snap(x):
        return x.detach().clone().requires_grad_(x.requires_grad) if torch.is_tensor(x) else x

    parts = model_parts(model)
    data = _training_data(windows, batch, steps)
    captured: dict[str, tuple] = {}
    handles = []
    for mods in parts.values():
        for name, m in mods:
            def grab(mod, args, kwargs, name=name):
                captured.setdefault(name, (tuple(snap(a) for a in args), {k: snap(v) for k, v in kwargs.items()}))
            handles.append(m.register_forward_pre_hook(grab, with_kwargs=True))
    try:
        window_loss(model, *data[0], 1, DistillLossWeights())
    finally:
        for h in handles:
            h.remove()

    times, flops = defaultdict(float), defaultdict(float)
    for label, mods in parts.items():
        for name, m in mods:
            args, kwargs = captured[name]
            t, f = _isolated(m, args, kwargs, reps)
            times[label] += t
            flops[label] += f
    model.zero_grad()

    fwd = [0.0]
    t0 = []
    h1 = model.register_forward_pre_hook(lambda *_: t0.append(time.perf_counter()))
    h2 = model.register_forward_hook(lambda *_: fwd.__setitem__(0, fwd[0] + time.perf_counter() - t0.pop()))
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    phases = defaultdict(float)
    try:
        _step(model, opt, *data[0])  # warm-up
        fwd[0] = 0.0
        for p, x in data[1:]:
            _step(model, opt, p, x, phases)
    finally:
        h1.remove(), h2.remove()
    step = sum(phases.values()) / steps
    times["loss (forward)"] = (phases["forward + loss"] - fwd[0]) / steps
    times["optimizer (AdamW)"] = phases["optimizer"] / steps
    times["glue (rest of the step)"] = max(0.0, step - sum(times.values()))
    return {"flops": dict(flops), "times": dict(times), "step_s": step}


def _rss_child(store: str) -> None:
    w = TokenWindows([store], max_length=LENGTH)
    for s in range(20):
        w.read(batch_indices(len(w), 16, 0, s), LENGTH)
    # VmHWM, not ru_maxrss: the latter survives exec and would report the parent's peak (it built the store)
    hwm = next(int(line.split()[1]) for line in open("/proc/self/status") if line.startswith("VmHWM"))
    print(json.dumps({"windows": len(w), "peak_rss_mb": hwm / 1024, "fast": w.fast}))


def rss_for(n_seq: int, tmp: Path, grid=(9, 14), channels=416, frames=40) -> dict:
    from tests.factories import fake_token_store

    store = fake_token_store(tmp / f"s{n_seq}.zarr", [frames] * n_seq, pose_dim=96, grid=grid, enc_dim=128,
                             dec_dim=(channels - 128) // 3)
    out = subprocess.run([sys.executable, __file__, "--rss-child", str(store)], capture_output=True, text=True,
                         check=True, cwd=Path(__file__).resolve().parents[1])
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--train", nargs="+", default=["synthetic/train"])
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--batches", type=int, default=20, help="batches per loader measurement")
    ap.add_argument("--no-parts", action="store_true", help="skip the per-part profile")
    ap.add_argument("--rss-child", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.rss_child:
        _rss_child(args.rss_child)
        return
    torch.set_flush_denormal(True)
    mm = matmul_gflops_of_run()
    windows = TokenWindows(resolve_stores(tuple(args.train)), max_length=LENGTH)
    model = build_model(StudentTrainConfig(variant="A6"), windows, log=lambda *_: None).train()
    print(f"store(s): {', '.join(str(s) for s in windows.stores)}; {len(windows)} windows of {LENGTH} frames; "
          f"batch {args.batch}; fr3d-tiny A6 {model.num_parameters() / 1e6:.2f} M parameters; torch threads "
          f"{torch.get_num_threads()}; fast path {'on' if windows.fast else 'OFF (zarr fallback)'} with "
          f"{windows.threads} threads; matmul {mm:.1f} GFLOP/s", flush=True)

    tw, step_s, flops = train_rate(model, windows, args.batch)
    rates = loader_rates(windows, args.batch, args.batches)
    rep = Report("train", f"student training loaders vs training (batch {args.batch}, {LENGTH}-frame windows)")
    rep.row("training", tw, "windows/s", note=f"{1 / step_s:.2f} steps/s, forward + backward + AdamW")
    for name, r in rates.items():
        rep.row(f"loader: {name}", r, "windows/s", vs=("training", tw),
                goal=">= 10" if name.startswith("fast path") else "")
    rep.row("training step", flops / step_s / 1e9, "GFLOP/s", vs=("dense fp32 matmul 2048^2", mm),
            note=f"{flops / 1e9:.2f} GFLOP per step (FlopCounterMode + CPU attention, forward + backward)")
    with tempfile.TemporaryDirectory() as tmp:
        r10, r100 = (rss_for(n, Path(tmp)) for n in (10, 100))
    rep.row(f"peak RSS, store of 10 sequences ({r10['windows']} windows)", r10["peak_rss_mb"], "MB")
    rep.row(f"peak RSS, store of 100 sequences ({r100['windows']} windows)", r100["peak_rss_mb"], "MB",
            vs=("10 sequences", r10["peak_rss_mb"]), goal="<= 1.1")
    rep.finish()

    if args.no_parts:
        return
    prof = part_profile(model, windows, args.batch)
    step = prof["step_s"]
    parts = Report("train-parts", f"training step per model part: each part alone, forward + backward, on its "
                                  f"inputs of a real step ({1e3 * step:.0f} ms)")
    for label, t in sorted(prof["times"].items(), key=lambda kv: -kv[1]):
        parts.row(f"{label}: time", 1e3 * t, "ms", vs=("step", 1e3 * step))
        f = prof["flops"].get(label, 0)
        if f:
            parts.row(f"{label}: FLOPs", f / 1e9, "GFLOP", vs=("step FLOPs", flops / 1e9))
            parts.row(f"{label}: achieved", f / t / 1e9 if t > 0 else 0.0, "GFLOP/s", vs=("matmul", mm))
    bound = max(prof["times"].items(), key=lambda kv: kv[1])
    parts.finish()
    print(f"bound by: {bound[0]} ({1e3 * bound[1]:.0f} of {1e3 * step:.0f} ms per step, "
          f"{100 * bound[1] / step:.0f} %)")


if __name__ == "__main__":
    main()
