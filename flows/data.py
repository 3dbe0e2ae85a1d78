"""Flows ``render-world`` and ``ingest-frames``: thin wrappers over ``pipeline.render`` / ``pipeline.ingest``."""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

from prefect import flow, get_run_logger

from pipeline.ingest import ingest_frames
from pipeline.render import RenderConfig, render_world


@flow(name="render-world")
def render_world_flow(
    world: str = "default",
    scale: float = 1.0,
    seed: int | None = None,
    splits: list[str] | None = None,
    workers: int = 2,
    out: str | None = None,
) -> dict:
    """Render the embedded synthetic world (skips complete, up-to-date sequences)."""
    cfg = RenderConfig(world=world, scale=scale, seed=seed, splits=tuple(splits) if splits else None,
                       workers=workers, out=Path(out) if out else None)
    return asdict(render_world(cfg, log=get_run_logger().info))


@flow(name="ingest-frames")
def ingest_frames_flow(
    dataset: str = "synthetic",
    root: str | None = None,
    splits: list[str] | None = None,
    options: dict | None = None,
    force: bool = False,
) -> dict:
    """Dataset adapter -> validated Parquet manifest under $FR3D_CACHE/manifests (no work if unchanged)."""
    logger = get_run_logger()
    summary = ingest_frames(dataset, root=Path(root) if root else None, splits=splits, options=options,
                            force=force, log=logger.info)
    for line in summary.lines():
        logger.info(line)
    return asdict(summary)
