"""``fr3d forecast INPUT``: forecast a clip of your own (a folder of frames, a video, or dataset/split:sequence)
into depth maps, point clouds, camera poses, a GLB scene and a self-contained 3D viewer (``forecast.html``).

The flags are :class:`pipeline.tools.forecast.ForecastConfig`'s fields (``pipeline.infra.config_args``)."""

from __future__ import annotations

import argparse


def _forecast(args) -> int:
    from pipeline.infra.config_args import config_from_args
    from pipeline.cli.evaluate import parse_horizons
    from pipeline.tools.forecast import ForecastConfig, forecast_clip

    cfg = config_from_args(ForecastConfig, args, horizons=parse_horizons(args.horizons))
    r = forecast_clip(cfg, progress=not args.no_progress, log=print)
    for h in r["horizons"]:
        print(f"  t+{h['seconds']:g} s ({h['steps']} steps): {h['files']['depth_png']}, {h['files']['ply']}")
    print(f"viewer: {r['out']}/forecast.html")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    from pipeline.tools import forecast
    from pipeline.infra.config_args import add_config_arguments
    from pipeline.cli.evaluate import add_horizons_argument

    p = sub.add_parser(
        "forecast",
        help="forecast your own clip (folder of frames, video, or dataset/split:sequence): depth, clouds, poses, "
             "a GLB scene and forecast.html, a 3D viewer that works offline",
        description=forecast.__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("input", metavar="INPUT", help="a folder of frames (png/jpg, sorted by name), a video file, or "
                                                  "dataset/split:sequence of the manifests")
    add_config_arguments(p, forecast.ForecastConfig, skip=("input", "horizons"),
                         metavars={"intrinsics": "PX", "start": "FRAME|SECONDSs"})
    add_horizons_argument(p)
    p.add_argument("--no-progress", action="store_true", help="no progress bar over the frames the teacher reads")
    p.set_defaults(func=_forecast)
