"""Flow ``evaluate-rollouts``: forecast, decode and score every method on some splits; write the report.

Its parameters are :class:`pipeline.stages.evaluate.EvalConfig`'s fields with the same defaults (a test walks them)."""

from __future__ import annotations

from prefect import flow, get_run_logger

from flows.params import config_of
from fr3d_core.rollout.methods import BASELINE_IDS
from pipeline.stages.evaluate import EvalConfig, run_evaluation
from pipeline.reporting.report import headline


@flow(name="evaluate-rollouts")
def evaluate_rollouts_flow(
    dataset: str = "synthetic",
    splits: list[str] = ("val",),
    students: dict[str, str] | None = None,
    schedule: str = "demo",
    shipped: bool = True,
    fr3d: str | None = None,
    foresight: str | None = None,
    baselines: list[str] = BASELINE_IDS,
    teacher_weights: str | None = None,
    horizons: list[float] | str | None = None,
    stride: int = 4,
    anchor: str | None = None,
    depth_crop: str | None = None,
    frame_stride: int | None = None,
    max_windows: int | None = None,
    shape_instances: bool = True,
    min_instance_pixels: int = 30,
    pictures: bool = True,
    viewer: bool = True,
    runtime: bool = True,
    device: str = "cpu",
    reuse: bool = True,
    tag: str = "val",
    out: str | None = None,
    zeroshot: bool = False,
) -> dict:
    """``students``: method id -> weights; default: every variant trained with ``schedule``. ``zeroshot``:
    every zero-shot dataset present, each by its protocol, and their combined table."""
    cfg = config_of(EvalConfig, locals())
    logger = get_run_logger()
    r = run_evaluation(cfg, log=logger.info)
    for s in r.get("skipped", []):
        logger.info(s.line())
    for line in r["warnings"]:
        logger.warning(line)
    for run in r["runs"].values() if cfg.zeroshot else [r]:
        for split in run["table"]["split"].unique():
            logger.info("%s AbsRel (scale & shift) by horizon: %s", split, headline(run["table"], split))
    if cfg.zeroshot:
        return {"out": r["out"], "report": r["report"], "zeroshot": r["zeroshot"], "paired": r["paired"],
                "skipped": [s.line() for s in r["skipped"]], "warnings": r["warnings"]}
    return {k: v for k, v in r.items() if k != "table"}
