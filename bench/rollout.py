"""Rollout runtime: teacher context step, student forecast step, head decode, total for 4 context + 10
forecast frames, and peak memory (CUDA max allocated on a GPU, max RSS on CPU), for both presets.

Run: ``.venv/bin/python bench/rollout.py [--preset tiny|paper|both] [--device cpu|cuda] [--steps 10]``.
``tiny`` is the shipped teacher with an fr3d-tiny student at 224x144 (the trained demo FR3D if one exists);
``paper`` is cut3r-512-dpt + fr3d-paper at 512x336 with random weights (timing does not depend on the
weights). Each preset runs in its own process so peak memory is its own. Prints a table per preset
(bench/report.py; the rows are appended to ``$FR3D_CACHE/bench/bench.csv``).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.report import Report  # noqa: E402


def _profile(preset: str, device: str, steps: int, repeats: int) -> dict:
    from fr3d_core.student.config import FR3D_PAPER, FR3D_TINY, get_variant
    from fr3d_core.student.model import Forecaster
    from fr3d_core.teacher.checkpoint import load_teacher
    from fr3d_core.teacher.config import CUT3R_512_DPT
    from fr3d_core.teacher.model import Teacher
    from pipeline.infra import paths
    from pipeline.reporting.runtime import runtime_profile, step_flops

    torch.set_flush_denormal(True)
    if preset == "tiny":
        teacher = load_teacher(paths.default_teacher_weights())
        student = Forecaster(FR3D_TINY.with_variant(get_variant("A6")))
        H, W = 144, 224
    else:
        teacher = Teacher(CUT3R_512_DPT).freeze()
        student = Forecaster(FR3D_PAPER.with_variant(get_variant("A6")))
        H, W = 336, 512
    r = runtime_profile(teacher, student, H, W, steps=steps, device=device, repeats=repeats)
    r.update(step_flops(teacher, student, H, W))  # after the timing: counting runs the models once more
    r.update(preset=preset, size=f"{W}x{H}", teacher_params_m=teacher.num_parameters() / 1e6,
             student_params_m=student.num_parameters() / 1e6)
    return r


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--preset", default="both", choices=["tiny", "paper", "both"])
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=None, help="default: 3 (tiny), 1 (paper)")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(_profile(args.preset, args.device, args.steps, args.repeats or 1)))
        return
    for preset in (["tiny", "paper"] if args.preset == "both" else [args.preset]):
        reps = args.repeats or (3 if preset == "tiny" else 1)
        out = subprocess.run([sys.executable, __file__, "--child", "--preset", preset, "--device", args.device,
                              "--steps", str(args.steps), "--repeats", str(reps)], capture_output=True, text=True)
        if out.returncode:
            print(f"{preset}: failed\n{out.stderr[-2000:]}")
            continue
        r = json.loads(out.stdout.strip().splitlines()[-1])
        rep = Report(f"rollout-{preset}", f"rollout {preset} ({r['size']}, teacher {r['teacher_params_m']:.1f} M + "
                                          f"student {r['student_params_m']:.1f} M parameters) on {r['device']}")
        ctx = r["context_step_ms"]
        rep.row("teacher context step", ctx, "ms/frame")
        rep.row("student forecast step", r["forecast_step_ms"], "ms/frame", vs=("context step", ctx))
        rep.row("head decode", r["decode_ms"], "ms/frame", vs=("context step", ctx))
        # the work behind the times: a time ratio near the FLOP ratio means both steps are compute bound
        rep.row("teacher context step FLOPs", r["context_step_gflop"], "GFLOP")
        rep.row("student forecast step FLOPs", r["forecast_step_gflop"], "GFLOP",
                vs=("context step FLOPs", r["context_step_gflop"]))
        for part, gf in r["forecast_parts_gflop"].items():
            rep.row(f"  forecast step: {part}", gf, "GFLOP")
        rep.row("context step achieved", r["context_step_gflop"] / ctx * 1e3, "GFLOP/s")
        rep.row("forecast step achieved", r["forecast_step_gflop"] / r["forecast_step_ms"] * 1e3, "GFLOP/s")
        rep.row(f"total, 4 context + {args.steps} forecast frames", r["total_s"], "s")
        what = "max RSS" if r["device"] == "cpu" else "CUDA max allocated"
        rep.row(f"peak memory ({what})", r["peak_mb"], "MB")
        rep.finish()


if __name__ == "__main__":
    main()
