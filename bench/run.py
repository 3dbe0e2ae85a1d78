"""All benchmarks in one go: this machine's dense fp32 matmul GFLOP/s first, then each benchmark's table.

Run: ``make bench`` (the quick set: render, extract, train, rollout tiny; under ~10 minutes on a 2-core
machine) or ``make bench-full`` / ``.venv/bin/python bench/run.py --full`` (adds the paper-size rollout
latency profile: context step, forecast step, head decode, 4 + 10 frames, peak memory, CUDA max allocated
on a GPU). ``--only train rollout`` runs some of them. Each benchmark runs in its own process (its peak
memory is its own) and gets the matmul figure and a run id in its environment, so every row it appends to
``$FR3D_CACHE/bench/bench.csv`` carries the same matmul GFLOP/s and run. A failing benchmark is reported and
the others still run; the exit status is 1 if any failed.
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.report import MATMUL_ENV, RUN_ENV, Report, csv_path  # noqa: E402
from pipeline.infra.machine import machine_description, matmul_gflops  # noqa: E402

HERE = Path(__file__).resolve().parent
QUICK = {
    "render": ["render.py"],
    "extract": ["extract.py"],
    "train": ["train.py"],
    "rollout": ["rollout.py", "--preset", "tiny"],
}
FULL = {"rollout-paper": ["rollout.py", "--preset", "paper"]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--full", action="store_true", help="add the paper-size rollout latency profile")
    ap.add_argument("--only", nargs="+", choices=[*QUICK, *FULL], help="run only these")
    args = ap.parse_args()
    todo = {**QUICK, **(FULL if args.full else {})}
    if args.only:
        todo = {k: v for k, v in {**QUICK, **FULL}.items() if k in args.only}

    import torch

    m = machine_description()
    t0 = time.perf_counter()
    mm = matmul_gflops()
    dev = f"; GPU {m['gpu']}: {matmul_gflops(device='cuda'):.0f} GFLOP/s" if torch.cuda.is_available() else ""
    print(f"machine: {m['summary']}")
    print(f"dense fp32 matmul 2048^2: {mm:.1f} GFLOP/s (CPU, {m['torch_threads']} threads){dev}", flush=True)
    run_id = dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")
    env = {**os.environ, MATMUL_ENV: f"{mm:.2f}", RUN_ENV: run_id}
    summary = Report("run", f"benchmark run {run_id}")
    summary.row("dense fp32 matmul 2048^2", mm, "GFLOP/s")
    failed = []
    for name, cmd in todo.items():
        print(f"\n--- {name}: bench/{' '.join(cmd)}", flush=True)
        t = time.perf_counter()
        rc = subprocess.run([sys.executable, str(HERE / cmd[0]), *cmd[1:]], env=env,
                            cwd=HERE.parent).returncode
        dt_s = time.perf_counter() - t
        print(f"--- {name}: {'ok' if rc == 0 else f'FAILED (exit {rc})'} in {dt_s:.0f} s", flush=True)
        summary.row(f"{name} wall time", dt_s, "s", note="" if rc == 0 else f"failed, exit {rc}")
        if rc:
            failed.append(name)
    summary.row("total wall time", time.perf_counter() - t0, "s")
    print()
    summary.finish()
    print(f"history: {csv_path()}")
    if failed:
        print(f"failed: {', '.join(failed)}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
