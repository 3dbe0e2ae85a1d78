"""Flow ``train-teacher``: train (or resume) the small teacher, then score it on val and the zero-shot splits.

Its parameters are :class:`pipeline.stages.train_teacher.TeacherTrainConfig`'s fields (a test walks them) plus
``evaluate`` (score the result with ``eval-teacher`` on the same device)."""

from __future__ import annotations

from prefect import flow, get_run_logger

from flows.params import config_of
from pipeline.stages.eval_teacher import evaluate_teacher, results_markdown
from pipeline.stages.train_teacher import TeacherTrainConfig, train_teacher

_D = TeacherTrainConfig()


@flow(name="train-teacher")
def train_teacher_flow(
    preset: str = _D.preset,
    init: str | None = _D.init,
    data: list[str] = _D.data,
    steps: int = _D.steps,
    frames_per_step: int = _D.frames_per_step,
    window_lengths: list[int] = _D.window_lengths,
    lr: float = _D.lr,
    min_lr_ratio: float = _D.min_lr_ratio,
    warmup_steps: int = _D.warmup_steps,
    weight_decay: float = _D.weight_decay,
    grad_clip: float = _D.grad_clip,
    bf16: bool = _D.bf16,
    flip: bool = _D.flip,
    brightness_jitter: float = _D.brightness_jitter,
    seed: int = _D.seed,
    log_every: int = _D.log_every,
    checkpoint_every: int = _D.checkpoint_every,
    keep_checkpoints: int = _D.keep_checkpoints,
    threads: int | None = _D.threads,
    device: str = _D.device,
    out: str | None = _D.out,
    prompt_views: int = _D.prompt_views,
    prompt_weight: float = _D.prompt_weight,
    ray_path_only: bool = _D.ray_path_only,
    freeze_encoder: bool = _D.freeze_encoder,
    head_warmup_steps: int = _D.head_warmup_steps,
    val: str | None = _D.val,
    evaluate: bool = True,
) -> dict:
    cfg = config_of(TeacherTrainConfig, locals())
    logger = get_run_logger()
    result = train_teacher(cfg, log=logger.info)
    if evaluate:
        scores = evaluate_teacher(result["weights"], log=logger.info, device=cfg.device)
        logger.info("teacher quality\n%s", results_markdown(scores))
        result["scores"] = scores
    return result
