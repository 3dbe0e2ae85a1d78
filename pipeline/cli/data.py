"""``fr3d render`` and ``fr3d ingest``: the data stages."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from pipeline.adapters.base import known_datasets


def _render(args) -> int:
    from pipeline.render import RenderConfig, render_world

    cfg = RenderConfig(
        world=args.world,
        scale=args.scale,
        seed=args.seed,
        splits=tuple(args.splits) if args.splits else None,
        workers=args.workers,
        out=args.out,
    )
    s = render_world(cfg, progress=not args.no_progress)
    print(f"rendered {s.frames_rendered} frames into {s.out}")
    return 0


def _ingest(args) -> int:
    from pipeline.ingest import ingest_frames

    options = json.loads(args.options) if args.options else None
    s = ingest_frames(args.dataset, root=args.root, splits=args.splits, options=options, force=args.force)
    print("\n".join(s.lines()))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    fmt = argparse.ArgumentDefaultsHelpFormatter
    p = sub.add_parser(
        "render",
        help="render the embedded synthetic driving world into $FR3D_DATA/synthetic",
        description="Render the procedural driving world (RGB, metric depth, motion masks, instance ids, "
        "poses, agent boxes). Complete, up-to-date sequences are kept; only missing or stale ones are drawn.",
        formatter_class=fmt,
    )
    p.add_argument("--world", default="default", choices=["default", "teacher", "teacher-mixed", "tiny"],
                   help="preset: 'default' = train/val/zs-wide/zs-12hz, 'teacher' = many short sequences "
                   "for training the small teacher, 'teacher-mixed' = other cameras, palettes and 12 Hz for "
                   "fine-tuning it, 'tiny' = seconds-long smoke world")
    p.add_argument("--scale", type=float, default=1.0, help="multiplies the number of sequences per split")
    p.add_argument("--seed", type=int, default=None, help="world seed (default: the preset's)")
    p.add_argument("--splits", nargs="*", default=None, help="only these splits (default: all of the preset)")
    p.add_argument("--workers", type=int, default=2, help="parallel render processes")
    p.add_argument("--out", type=Path, default=None, help="output folder (default: $FR3D_DATA/synthetic)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_render)

    p = sub.add_parser(
        "ingest",
        help="build the Parquet frame manifest of a dataset under $FR3D_CACHE/manifests",
        description="Run a dataset adapter, validate every frame (poses, intrinsics, timestamps, files) and "
        "write the manifest atomically. Unchanged inputs are not re-ingested.",
        formatter_class=fmt,
    )
    p.add_argument("--dataset", required=True, choices=known_datasets(), help="dataset adapter")
    p.add_argument("--root", type=Path, default=None, help="dataset root (default: $FR3D_DATA/<dataset>)")
    p.add_argument("--splits", nargs="*", default=None, help="only these splits (default: all found)")
    p.add_argument("--options", default=None, help="adapter options as a JSON object, e.g. '{\"camera\": \"FRONT\"}'")
    p.add_argument("--force", action="store_true", help="rebuild even when the inputs are unchanged")
    p.set_defaults(func=_ingest)
