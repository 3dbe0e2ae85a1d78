"""Flow ``evaluate-rollouts``: forecast, decode and score every method on some splits; write the report.

Its parameters are :class:`pipeline.evaluate.EvalConfig`'s fields with the same defaults (a test walks them)."""

from __future__ import annotations

from prefect import flow, get_run_logger

from flows.params import config_of
from pipeline.evaluate import EvalConfig, evaluate_rollouts
from pipeline.report import headline


@flow(name="evaluate-rollouts")
def evaluate_rollouts_flow(
    dataset: str = "synthetic",
    splits: list[str] = ("val",),
    students: dict[str, str] | None = None,
    schedule: str = "demo",
    fr3d: str | None = None,
    foresight: str | None = None,
    baselines: list[str] = ("oracle", "copy-last", "cut3r-prompt", "const-velocity"),
    teacher_weights: str | None = None,
    horizons: list[float] | str | None = None,
    stride: int = 4,
    frame_stride: int | None = None,
    max_windows: int | None = None,
    shape_instances: bool = True,
    min_instance_pixels: int = 30,
    pictures: bool = True,
    runtime: bool = True,
    device: str = "cpu",
    tag: str = "val",
    out: str | None = None,
) -> dict:
    """``students``: method id -> weights; default: every variant trained with ``schedule``."""
    cfg = config_of(EvalConfig, locals())
    logger = get_run_logger()
    r = evaluate_rollouts(cfg, log=logger.info)
    for split in cfg.splits:
        logger.info("%s AbsRel (scale & shift) by horizon: %s", split, headline(r["table"], split))
    return {k: v for k, v in r.items() if k != "table"}
