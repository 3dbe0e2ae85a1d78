"""Flow ``train-student``: train FR3D forecasters (one task per ablation variant) on teacher token stores."""

from __future__ import annotations

from prefect import flow, get_run_logger, task

from pipeline.train_student import StudentTrainConfig, expand_variants, train_variants


@task(name="train-variant")
def train_variant_task(variant: str, schedule: str, fields: dict, nproc: int) -> dict:
    logger = get_run_logger()
    r = train_variants([variant], schedule, overrides=fields, nproc=nproc, log=logger.info)[0]
    last = r.get("last") or {}
    logger.info("%s: %s (loss %.4f)", variant, r["weights"], last.get("loss", float("nan")))
    return {k: v for k, v in r.items() if k in ("variant", "weights", "run", "steps", "last", "seconds", "skipped")}


@flow(name="train-student")
def train_student_flow(
    variants: list[str] | None = None,
    schedule: str = "demo",
    train: list[str] | None = None,
    preset: str = "fr3d-tiny",
    steps: int | None = None,
    batch: int | None = None,
    lr: float | None = None,
    seed: int = 0,
    teacher_weights: str | None = None,
    nproc: int = 1,
    frame_stride: int | None = None,
    device: str = StudentTrainConfig.device,
) -> list[dict]:
    fields = {"preset": preset, "seed": seed, "teacher_weights": teacher_weights, "device": device,
              **{k: v for k, v in (("steps", steps), ("batch", batch), ("lr", lr),
                                                ("frame_stride", frame_stride)) if v is not None}}
    if train:
        fields["train"] = tuple(train)
    return [train_variant_task(v, schedule, fields, nproc) for v in expand_variants(variants or ["A6"])]
