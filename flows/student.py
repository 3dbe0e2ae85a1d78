"""Flow ``train-student``: train FR3D forecasters (one task per ablation variant, or one task for all of them
when they train side by side) on teacher token stores.

Its parameters are :class:`pipeline.training.student_runs.StudentTrainConfig`'s fields (a test walks them) plus the
variants to loop over, the named schedule, the torchrun process count and how many variants train at once.
The fields the schedule sets (steps, batch, lr, warmup, final lr ratio) default to None: the schedule's value."""

from __future__ import annotations

from prefect import flow, get_run_logger, task

from pipeline.training.schedules import SCHEDULED_FIELDS
from pipeline.stages.train_student import train_variants
from pipeline.training.student_runs import StudentTrainConfig, expand_variants


@task(name="train-variants")
def train_variants_task(variants: list[str], schedule: str, fields: dict, nproc: int, at_once: int = 1) -> list[dict]:
    logger = get_run_logger()
    out = []
    for r in train_variants(variants, schedule, overrides=fields, nproc=nproc, at_once=at_once, log=logger.info):
        last = r.get("last") or {}
        logger.info("%s: %s (loss %.4f)", r["variant"], r["weights"], last.get("loss", float("nan")))
        out.append({k: v for k, v in r.items()
                    if k in ("variant", "weights", "run", "steps", "last", "seconds", "skipped")})
    return out


_D = StudentTrainConfig()


@flow(name="train-student")
def train_student_flow(
    variants: list[str] = ("A6",),
    schedule: str = "demo",
    nproc: int = 1,
    at_once: int = 1,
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
              if k not in ("variants", "schedule", "nproc", "at_once") and not (k in SCHEDULED_FIELDS and v is None)}
    names = expand_variants(list(variants))
    if at_once > 1:  # one task: its variants train side by side (pipeline.training.concurrent_training)
        return train_variants_task(names, schedule, fields, nproc, at_once)
    return [r for v in names for r in train_variants_task([v], schedule, fields, nproc)]
