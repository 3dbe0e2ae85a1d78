"""Renderer throughput at the default resolution: frames/s of render_frame alone and of the full stage.

Run: ``make bench`` or ``.venv/bin/python bench/render.py [--frames N]``. Prints a table of measured figures
(bench/report.py; the rows are appended to ``$FR3D_CACHE/bench/bench.csv``).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.report import Report  # noqa: E402
from fr3d_core.synthetic import default_world, make_scenario, render_frame  # noqa: E402
from pipeline.stages.render import RenderConfig, render_world  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=120, help="frames for the single-process measurement")
    ap.add_argument("--scale", type=float, default=0.25, help="world scale for the full-stage measurement")
    args = ap.parse_args()

    world = default_world()
    spec = world.split("train")
    n, t_scene, t_render = 0, 0.0, 0.0
    i = 0
    while n < args.frames:
        t0 = time.perf_counter()
        sc = make_scenario(spec, i, world.seed)
        t_scene += time.perf_counter() - t0
        for f in range(0, sc.n_frames, 4):
            t0 = time.perf_counter()
            render_frame(sc.boxes(f), sc.c2w[f], spec.camera, sc.grid, spec.town_style)
            t_render += time.perf_counter() - t0
            n += 1
        i += 1
    size = f"{spec.camera.width}x{spec.camera.height}"
    rep = Report("render", f"synthetic renderer at {size}")
    alone = n / t_render
    rep.row("render_frame, 1 process", alone, "frames/s",
            note=f"{1000 * t_render / n:.1f} ms/frame; scenario setup {1000 * t_scene / i:.1f} ms/sequence")
    stage = {}

    with tempfile.TemporaryDirectory() as tmp:
        for workers in (1, 2):
            out = Path(tmp) / f"w{workers}"
            t0 = time.perf_counter()
            s = render_world(RenderConfig(world="default", scale=args.scale, splits=("train",), workers=workers,
                                          out=out), progress=False, log=lambda *_: None)
            dt = time.perf_counter() - t0
            stage[workers] = s.frames_rendered / dt
            vs = ("render_frame alone", alone) if workers == 1 else ("1 worker", stage[1])
            rep.row(f"render stage (PNG writing included), {workers} worker(s)", stage[workers], "frames/s",
                    vs=vs, note=f"{s.frames_rendered} frames in {dt:.1f} s")
    rep.finish()


if __name__ == "__main__":
    main()
