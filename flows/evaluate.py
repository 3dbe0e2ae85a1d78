"""Flow ``evaluate-rollouts``: forecast, decode and score every method on some splits; write the report."""

from __future__ import annotations

from prefect import flow, get_run_logger

from pipeline.evaluate import EvalConfig, evaluate_rollouts
from pipeline.report import headline
from pipeline.train_student import trained_students


@flow(name="evaluate-rollouts")
def evaluate_rollouts_flow(
    dataset: str = "synthetic",
    splits: list[str] | None = None,
    students: dict[str, str] | None = None,
    schedule: str = "demo",
    tag: str = "val",
    stride: int = 4,
    max_windows: int | None = None,
    teacher_weights: str | None = None,
    runtime: bool = True,
    horizons: list[float] | None = None,
) -> dict:
    """``students``: report name -> weights; default: every variant trained with ``schedule``."""
    logger = get_run_logger()
    students = students if students is not None else trained_students(schedule, teacher_weights=teacher_weights)
    logger.info("students: %s", ", ".join(students) or "none trained yet (baselines only)")
    cfg = EvalConfig(dataset=dataset, splits=tuple(splits or ["val"]), students=students, tag=tag, stride=stride,
                     max_windows=max_windows, teacher_weights=teacher_weights,
                     horizons=tuple(horizons) if horizons else None)
    r = evaluate_rollouts(cfg, log=logger.info, runtime=runtime)
    for split in cfg.splits:
        logger.info("%s AbsRel (scale & shift) by horizon: %s", split, headline(r["table"], split))
    return {k: v for k, v in r.items() if k != "table"}
