"""``fr3d export``: one rollout as PLY point clouds per horizon, camera paths (GLB, PLY line sets), pictures
and, with rerun-sdk installed, a ``.rrd`` recording.

The flags are :class:`pipeline.tools.export.ExportConfig`'s fields (``pipeline.infra.config_args``)."""

from __future__ import annotations

import argparse


def _export(args) -> int:
    from pipeline.infra.config_args import config_from_args
    from pipeline.cli.evaluate import parse_horizons
    from pipeline.tools.export import ExportConfig, export_rollout

    cfg = config_from_args(ExportConfig, args, horizons=parse_horizons(args.horizons))
    r = export_rollout(cfg, log=print)
    for name, path in r["files"].items():
        print(f"  {name}: {path}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    from pipeline.tools import export
    from pipeline.infra.config_args import add_config_arguments
    from pipeline.cli.evaluate import add_horizons_argument

    p = sub.add_parser(
        "export",
        help="one rollout as 3D files (PLY clouds per horizon, GLB/PLY camera paths, .rrd) and its pictures",
        description=export.__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_config_arguments(p, export.ExportConfig, skip=("horizons",))
    add_horizons_argument(p)
    p.set_defaults(func=_export)
