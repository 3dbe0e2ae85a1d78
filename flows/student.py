"""Flow ``train-student``: train FR3D forecasters (one task per ablation variant) on teacher token stores.

Its parameters are :class:`pipeline.train_student.StudentTrainConfig`'s fields (a test walks them) plus the
variants to loop over, the named schedule and the torchrun process count. The fields the schedule sets
(steps, batch, lr, warmup, final lr ratio) default to None: the schedule's value."""

from __future__ import annotations

from prefect import flow, get_run_logger, task

from pipeline.schedules import SCHEDULED_FIELDS
from pipeline.train_student import StudentTrainConfig, expand_variants, train_variants


@task(name="train-variant")
def train_variant_task(variant: str, schedule: str, fields: dict, nproc: int) -> dict:
    logger = get_run_logger()
    r = train_variants([variant], schedule, overrides=fields, nproc=nproc, log=logger.info)[0]
    last = r.get("last") or {}
    logger.info("%s: %s (loss %.4f)", variant, r["weights"], last.get("loss", float("nan")))
    return {k: v for k, v in r.items() if k in ("variant", "weights", "run", "steps", "last", "seconds", "skipped")}


_D = StudentTrainConfig()


@flow(name="train-student")
def train_student_flow(
    variants: list[str] = ("A6",),
    schedule: str = "demo",
    nproc: int = 1,
    preset: str = _D.preset,
    train: list[str] = _D.train,
    teacher_weights: str | None = _D.teacher_weights,
    steps: int | None = None,
    batch: int | None = None,
    accum: int = _D.accum,
    lr: float | None = None,
    min_lr_ratio: float | None = None,
    warmup_steps: int | None = None,
    weight_decay: float = _D.weight_decay,
    betas: list[float] = _D.betas,
    grad_clip: float = _D.grad_clip,
    frame_stride: int = _D.frame_stride,
    extra_strides: list[int] = _D.extra_strides,
    max_horizon: int = _D.max_horizon,
    horizon_ramp: float = _D.horizon_ramp,
    horizon_per: str = _D.horizon_per,
    rollout_loss: str = _D.rollout_loss,
    standardise: bool = _D.standardise,
    init: str | None = _D.init,
    seed: int = _D.seed,
    log_every: int = _D.log_every,
    checkpoint_every: int = _D.checkpoint_every,
    keep_checkpoints: int = _D.keep_checkpoints,
    prefetch: int = _D.prefetch,
    threads: int | None = _D.threads,
    device: str = _D.device,
    out: str | None = _D.out,
) -> list[dict]:
    params = dict(locals())
    fields = {k: tuple(v) if isinstance(v, list) else v for k, v in params.items()
              if k not in ("variants", "schedule", "nproc") and not (k in SCHEDULED_FIELDS and v is None)}
    return [train_variant_task(v, schedule, fields, nproc) for v in expand_variants(list(variants))]
