"""Flow ``fr3d-demo``: the main job on the embedded default, stage after stage.

Now: render the default synthetic world -> ingest it -> extract teacher tokens of every split with the
shipped small teacher -> print a summary. Later stages (student training, evaluation) join here.
"""

from __future__ import annotations

from prefect import flow, get_run_logger

from flows.data import ingest_frames_flow, render_world_flow
from flows.tokens import extract_tokens_flow

DEMO_SPLITS = ("train", "val", "zs-wide", "zs-12hz")


@flow(name="fr3d-demo")
def demo_flow(scale: float = 1.0, workers: int = 2) -> dict:
    logger = get_run_logger()
    render = render_world_flow(world="default", scale=scale, workers=workers)
    ingest = ingest_frames_flow(dataset="synthetic", root=render["out"], splits=list(DEMO_SPLITS))
    stores = [extract_tokens_flow(dataset="synthetic", split=s, workers=workers) for s in DEMO_SPLITS]
    logger.info("demo done: %d splits ingested, %d token stores", len(ingest["splits"]), len(stores))
    return {"render": render, "ingest": ingest, "tokens": stores}
