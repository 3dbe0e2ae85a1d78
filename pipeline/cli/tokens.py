"""``fr3d extract``: teacher tokens of manifest splits into Zarr stores.

Every option but ``--splits`` is a field of ``pipeline.stages.extract.ExtractConfig`` (same name, same default).
"""

from __future__ import annotations

import argparse
import dataclasses


def _extract(args) -> int:
    from pipeline.stages.extract import ExtractConfig, extract_tokens

    settings = {f.name: getattr(args, f.name) for f in dataclasses.fields(ExtractConfig) if f.name != "split"}
    for split in args.splits:
        s = extract_tokens(ExtractConfig(split=split, **settings), progress=not args.no_progress,
                           log=(lambda *_: None) if not args.verbose else print)
        print(s.line())
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    from pipeline.stages.extract import CODECS
    from pipeline.stages.extract import ExtractConfig as D

    p = sub.add_parser(
        "extract",
        help="run the frozen teacher over ingested frames into chunked Zarr token stores",
        description="Teacher tokens (pose + spatial) per frame into $FR3D_CACHE/tokens/<dataset>/<split>/"
        "<teacher>-<sha>/<H>x<W>-<codec>.zarr. Complete sequences are skipped, a killed run resumes, and a store "
        "made with another teacher, weights, resolution, manifest or codec is refused unless --overwrite. "
        "The device is not part of a store's key.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--dataset", default=D.dataset, help="dataset of the ingested manifest")
    p.add_argument("--splits", nargs="+", default=["train", "val", "zs-wide", "zs-12hz"],
                   help="splits to extract")
    p.add_argument("--weights", "--teacher", dest="weights", default=D.weights,
                   help="teacher checkpoint: ours (.safetensors) or an official CUT3R .pth of any size, read "
                   "from its own model string (default: the shipped small teacher)")
    p.add_argument("--long-side", type=int, default=D.long_side,
                   help="input long side (default: the teacher's own)")
    p.add_argument("--codec", default=D.codec, choices=sorted(CODECS), help="compression of the arrays")
    p.add_argument("--device", default=D.device,
                   help="where the teacher runs: cpu, cuda or cuda:N (fp32 on both)")
    p.add_argument("--workers", type=int, default=D.workers,
                   help="parallel worker processes (local Dask cluster) if > 1")
    p.add_argument("--scheduler", default=D.scheduler,
                   help="address of an existing Dask scheduler, e.g. tcp://host:8786 (overrides --workers)")
    p.add_argument("--threads", type=int, default=D.threads, help="torch threads per worker")
    p.add_argument("--lock-wait", type=float, default=D.lock_wait,
                   help="seconds to wait for another run writing the same store (0: fail at once, naming it)")
    p.add_argument("--overwrite", action="store_true", default=D.overwrite,
                   help="rebuild a store made with other settings")
    p.add_argument("--verbose", action="store_true", help="a line per sequence")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_extract)
