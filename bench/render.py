"""Renderer throughput at the default resolution: frames/s of render_frame alone and of the full stage.

Run: ``make bench`` or ``.venv/bin/python bench/render.py [--frames N]``. Prints measured figures only.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from fr3d_core.synthetic import default_world, make_scenario, render_frame
from pipeline.render import RenderConfig, render_world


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
    print(f"render_frame {spec.camera.width}x{spec.camera.height}, 1 process: {n / t_render:.1f} frames/s "
          f"({1000 * t_render / n:.1f} ms/frame; scenario setup {1000 * t_scene / i:.1f} ms/sequence)")

    with tempfile.TemporaryDirectory() as tmp:
        for workers in (1, 2):
            out = Path(tmp) / f"w{workers}"
            t0 = time.perf_counter()
            s = render_world(RenderConfig(world="default", scale=args.scale, splits=("train",), workers=workers,
                                          out=out), progress=False, log=lambda *_: None)
            dt = time.perf_counter() - t0
            print(f"render stage (PNG writing included), {workers} worker(s): {s.frames_rendered / dt:.1f} frames/s "
                  f"({s.frames_rendered} frames in {dt:.1f} s)")


if __name__ == "__main__":
    main()
