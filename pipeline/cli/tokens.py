"""``fr3d extract``: teacher tokens of a manifest split into a Zarr store."""

from __future__ import annotations

import argparse
from pathlib import Path


def _extract(args) -> int:
    from pipeline.extract import ExtractConfig, extract_tokens

    for split in args.splits:
        cfg = ExtractConfig(dataset=args.dataset, split=split, weights=str(args.weights) if args.weights else None,
                            long_side=args.long_side, codec=args.codec, overwrite=args.overwrite, threads=args.threads)
        s = extract_tokens(cfg, workers=args.workers, scheduler=args.scheduler, progress=not args.no_progress,
                           log=(lambda *_: None) if not args.verbose else print)
        print(s.line())
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    from pipeline.extract import CODECS, DEFAULT_CODEC

    p = sub.add_parser(
        "extract",
        help="run the frozen teacher over ingested frames into chunked Zarr token stores",
        description="Teacher tokens (pose + spatial) per frame into $FR3D_CACHE/tokens/<dataset>/<split>/"
        "<teacher>-<sha>/<H>x<W>.zarr. Complete sequences are skipped, a killed run resumes, and a store "
        "made with another teacher, weights, resolution, manifest or codec is refused unless --overwrite.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--dataset", default="synthetic", help="dataset of the ingested manifest")
    p.add_argument("--splits", nargs="+", default=["train", "val", "zs-wide", "zs-12hz"], help="splits to extract")
    p.add_argument("--weights", type=Path, default=None,
                   help="teacher checkpoint: ours (.safetensors) or the official CUT3R .pth "
                   "(default: the shipped small teacher)")
    p.add_argument("--long-side", type=int, default=None, help="input long side (default: the teacher's own)")
    p.add_argument("--codec", default=DEFAULT_CODEC, choices=sorted(CODECS), help="compression of the arrays")
    p.add_argument("--workers", type=int, default=1, help="parallel worker processes (local Dask cluster) if > 1")
    p.add_argument("--scheduler", default=None, help="address of an existing Dask scheduler, e.g. tcp://host:8786")
    p.add_argument("--threads", type=int, default=None, help="torch threads per worker")
    p.add_argument("--overwrite", action="store_true", help="rebuild a store made with other settings")
    p.add_argument("--verbose", action="store_true", help="a line per sequence")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_extract)
