"""Flow ``fr3d-demo``: the main job on the embedded default, stage after stage.

Now: render the default synthetic world -> ingest it -> print a summary of the manifests.
"""

from __future__ import annotations

from prefect import flow, get_run_logger

from flows.data import ingest_frames_flow, render_world_flow


@flow(name="fr3d-demo")
def demo_flow(scale: float = 1.0, workers: int = 2) -> dict:
    logger = get_run_logger()
    render = render_world_flow(world="default", scale=scale, workers=workers)
    ingest = ingest_frames_flow(dataset="synthetic", root=render["out"])
    logger.info("demo done: %d splits ingested", len(ingest["splits"]))
    return {"render": render, "ingest": ingest}
