"""``fr3d cache study STORE``: size, speed, token error, decoded depth and FR3D forecast AbsRel per codec.

The flags are :class:`pipeline.studies.cache_study.CacheStudyConfig`'s fields (``store`` is the positional STORE)."""

from __future__ import annotations

import argparse


def _study(args) -> int:
    from pipeline.studies.cache_study import CacheStudyConfig, run_study
    from pipeline.infra.config_args import config_from_args

    cfg = config_from_args(CacheStudyConfig, args, store=args.store)
    r = run_study(cfg, log=print if not args.quiet else (lambda *_: None), progress=not args.no_progress)
    print(r["table"])
    print(f"study: {r['out']}/study.md, study.json")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    from pipeline.studies import cache_study
    from pipeline.infra.config_args import add_config_arguments
    from pipeline.stages.extract import CODECS

    p = sub.add_parser("cache", help="token cache tools: compare codecs (study)",
                       description="Token cache tools.")
    what = p.add_subparsers(dest="cache_command", required=True, metavar="CACHE_COMMAND")
    s = what.add_parser("study", help="re-encode token stores with each codec and measure what it costs",
                        description=cache_study.__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    s.add_argument("store", help="the float16 token store (.zarr) the codecs are measured on (e.g. the val split)")
    add_config_arguments(s, cache_study.CacheStudyConfig, skip=("store", "student_fields"), choices={"codecs": sorted(CODECS)},
                         metavars={"train": "TRAIN_STORE"})
    s.add_argument("--quiet", action="store_true", help="no log lines")
    s.add_argument("--no-progress", action="store_true", help="no progress bars")
    s.set_defaults(func=_study)
