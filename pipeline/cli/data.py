"""``fr3d render`` and ``fr3d ingest``: the data stages.

Their flags are the fields of :class:`pipeline.stages.render.RenderConfig` and
:class:`pipeline.stages.ingest.IngestConfig` (``pipeline.infra.config_args``), so they cannot drift from the flows'
parameters; ``--no-progress`` is a display option of the command, not a stage setting.
"""

from __future__ import annotations

import argparse
import json

from pipeline.adapters.registry import known_datasets


def _json_object(text: str) -> dict:
    """``--options``: adapter options as one JSON object (values keep their JSON types)."""
    try:
        value = json.loads(text)
    except json.JSONDecodeError as e:
        raise argparse.ArgumentTypeError(f"not JSON ({e.msg}): {text!r}") from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"expected a JSON object, e.g. '{{\"camera\": \"FRONT\"}}', "
                                         f"got {text!r}")
    return value


def _render(args) -> int:
    from pipeline.infra.config_args import config_from_args
    from pipeline.stages.render import RenderConfig, render_world

    s = render_world(config_from_args(RenderConfig, args), progress=not args.no_progress)
    print(f"rendered {s.frames_rendered} frames into {s.out}")
    return 0


def _ingest(args) -> int:
    from pipeline.infra.config_args import config_from_args
    from pipeline.stages.ingest import IngestConfig, ingest_frames

    s = ingest_frames(config_from_args(IngestConfig, args))
    print("\n".join(s.lines()))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    from pipeline.infra.config_args import add_config_arguments, field_help
    from pipeline.stages.ingest import IngestConfig
    from pipeline.stages.render import WORLDS, RenderConfig

    fmt = argparse.ArgumentDefaultsHelpFormatter
    p = sub.add_parser(
        "render",
        help="render the embedded synthetic driving world into $FR3D_DATA/synthetic",
        description="Render the procedural driving world (RGB, metric depth, motion masks, instance ids, "
        "poses, agent boxes). Complete, up-to-date sequences are kept; only missing or stale ones are drawn.",
        formatter_class=fmt,
    )
    # --world by hand only for argparse's check of the preset names; its default and help are the field's.
    p.add_argument("--world", dest="world", default=RenderConfig.world, choices=sorted(WORLDS),
                   help=field_help(RenderConfig)["world"])
    add_config_arguments(p, RenderConfig, skip=("world",))
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_render)

    p = sub.add_parser(
        "ingest",
        help="build the Parquet frame manifest of a dataset under $FR3D_CACHE/manifests",
        description="Run a dataset adapter, validate every frame (poses, intrinsics, timestamps, files) and "
        "write the manifest atomically. Unchanged inputs are not re-ingested.",
        formatter_class=fmt,
    )
    helps = field_help(IngestConfig)
    # By hand, for argparse's check of the adapter names and for JSON options (values keep their types, which
    # NAME=VALUE pairs would not); defaults and help are the fields'.
    p.add_argument("--dataset", dest="dataset", default=IngestConfig.dataset, choices=known_datasets(),
                   help=helps["dataset"])
    p.add_argument("--options", dest="options", type=_json_object, default=IngestConfig.options,
                   metavar="JSON", help=helps["options"])
    add_config_arguments(p, IngestConfig, skip=("dataset", "options"))
    p.set_defaults(func=_ingest)
