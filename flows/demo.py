"""Flow ``fr3d-demo``: the main job on the embedded default, stage after stage.

render the default synthetic world -> ingest it -> extract teacher tokens of every split with the shipped
small teacher (every split on one local Dask cluster: its workers start once, not once per split) -> train
the demo students (CUT3R-Foresight A2 and FR3D A6, side by side) -> evaluate rollouts on val (``make eval``) and on the
zero-shot splits (``make eval-zeroshot``) -> one combined report.

While the students train, everything the evaluations score besides them (the baselines, the shipped students of
``weights/``) is computed in the background at the lowest priority (:mod:`pipeline.training.background_eval`), on the core
that the first student to finish leaves idle; the evaluations then find those records in the cache.
"""

from __future__ import annotations

from prefect import flow, get_run_logger

from flows.data import ingest_frames_flow, render_world_flow
from flows.evaluate import evaluate_rollouts_flow
from flows.student import train_student_flow
from flows.tokens import extract_tokens_flow, local_cluster
from pipeline.training.background_eval import background_evaluations
from pipeline.training.concurrent_training import threads_each
from pipeline.stages.evaluate import EvalConfig, shipped_for
from pipeline.reporting.report import combine_reports

DEMO_SPLITS = ("train", "val", "zs-wide", "zs-12hz")
DEMO_VARIANTS = ("A2", "A6")  # `make train` adds A3-A5; the evaluation picks up whatever is trained
ZERO_SHOT = ("zs-wide", "zs-12hz")
DEMO_AT_ONCE = 2  # students trained at the same time


@flow(name="fr3d-demo")
def demo_flow(scale: float = 1.0, workers: int = 2, variants: list[str] | None = None) -> dict:
    logger = get_run_logger()
    render = render_world_flow(world="default", scale=scale, workers=workers)
    ingest = ingest_frames_flow(dataset="synthetic", root=render["out"], splits=list(DEMO_SPLITS))
    # overwrite: the demo owns its cache, so a store an older version left (another codec or teacher) is
    # rebuilt rather than refused; a store of the current settings is still reused or resumed.
    with local_cluster(workers) as scheduler:  # one cluster for every split, closed before training
        stores = [extract_tokens_flow(dataset="synthetic", split=s, workers=workers, scheduler=scheduler,
                                      overwrite=True) for s in DEMO_SPLITS]
    # side by side, one process and one share of the cores each: the tiny students barely use a second thread
    # on a few cores, so the two take about the time of the longer one (docs/performance.md). Their threads are
    # named (placement only: the runs are the same), so the last one keeps its share instead of taking every core,
    # and the first one's share goes to the background evaluations.
    shipped = shipped_for(None, log=logger.warning)
    background = [EvalConfig(splits=(s,), students=shipped, tag=f"background-{s}") for s in ("val", *ZERO_SHOT)]
    with background_evaluations(background, log=logger.info):
        students = train_student_flow(variants=list(variants or DEMO_VARIANTS), schedule="demo", at_once=DEMO_AT_ONCE,
                                      threads=threads_each(DEMO_AT_ONCE))
    val = evaluate_rollouts_flow(splits=["val"], tag="val")
    # one 3D viewer in the report, of val's pictured window: the zero-shot pictures come without theirs
    zs = evaluate_rollouts_flow(splits=list(ZERO_SHOT), tag="zeroshot", runtime=False, viewer=False)
    summary = combine_reports([val["report"], zs["report"]])
    logger.info("demo done: %d splits ingested, %d token stores, %d students; report %s", len(ingest["splits"]),
                len(stores), len(students), summary)
    return {"render": render, "ingest": ingest, "tokens": stores, "students": students, "eval": [val, zs],
            "report": summary}
