"""Flows ``render-world`` and ``ingest-frames``: thin wrappers over ``pipeline.stages.render`` / ``pipeline.stages.ingest``.

Their parameters are the fields of :class:`pipeline.stages.render.RenderConfig` and
:class:`pipeline.stages.ingest.IngestConfig` with the same defaults (tests/test_stage_settings.py walks them);
tuples arrive as JSON lists."""

from __future__ import annotations

from dataclasses import asdict
from typing import Any

from prefect import flow, get_run_logger

from flows.params import config_of
from pipeline.stages.ingest import IngestConfig, ingest_frames
from pipeline.stages.render import RenderConfig, render_world


@flow(name="render-world")
def render_world_flow(
    world: str = RenderConfig.world,
    scale: float = RenderConfig.scale,
    seed: int | None = RenderConfig.seed,
    splits: list[str] | None = RenderConfig.splits,
    workers: int = RenderConfig.workers,
    out: str | None = RenderConfig.out,
) -> dict:
    """Render the embedded synthetic world (skips complete, up-to-date sequences)."""
    cfg = config_of(RenderConfig, locals())
    return asdict(render_world(cfg, log=get_run_logger().info))


@flow(name="ingest-frames")
def ingest_frames_flow(
    dataset: str = IngestConfig.dataset,
    root: str | None = IngestConfig.root,
    splits: list[str] | None = IngestConfig.splits,
    options: dict[str, Any] | None = IngestConfig.options,
    force: bool = IngestConfig.force,
) -> dict:
    """Dataset adapter -> validated Parquet manifest under $FR3D_CACHE/manifests (no work if unchanged)."""
    cfg = config_of(IngestConfig, locals())
    logger = get_run_logger()
    summary = ingest_frames(cfg, log=logger.info)
    for line in summary.lines():
        logger.info(line)
    return asdict(summary)
