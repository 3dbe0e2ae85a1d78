"""Flow ``train-teacher``: train (or resume) the small teacher, then score it on val and the zero-shot splits."""

from __future__ import annotations

from dataclasses import fields

from prefect import flow, get_run_logger

from pipeline.eval_teacher import evaluate_teacher, results_markdown
from pipeline.train_teacher import TeacherTrainConfig, train_teacher


@flow(name="train-teacher")
def train_teacher_flow(
    preset: str = "cut3r-tiny",
    data: list[str] | None = None,
    steps: int = 1000,
    frames_per_step: int = 16,
    seed: int = 0,
    out: str | None = None,
    evaluate: bool = True,
    device: str = TeacherTrainConfig.device,
) -> dict:
    logger = get_run_logger()
    kw = {"preset": preset, "steps": steps, "frames_per_step": frames_per_step, "seed": seed, "out": out,
          "device": device}
    if data:
        kw["data"] = tuple(data)
    cfg = TeacherTrainConfig(**{k: v for k, v in kw.items() if k in {f.name for f in fields(TeacherTrainConfig)}})
    result = train_teacher(cfg, log=logger.info)
    if evaluate:
        scores = evaluate_teacher(result["weights"], log=logger.info)
        logger.info("teacher quality\n%s", results_markdown(scores))
        result["scores"] = scores
    return result
