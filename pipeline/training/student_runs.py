"""A student training run's settings and its folder: :class:`StudentTrainConfig`, the named schedules, the
run key, and which runs have finished (what the evaluation looks up). The run itself is the ``train-student``
stage's (:mod:`pipeline.stages.train_student`)."""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from types import MappingProxyType

import cache_schema.token_store as TS
from cache_schema.errors import ValidationError
from fr3d_core.losses.distill import DistillLossWeights
from fr3d_core.student.config import VARIANTS, get_variant
from pipeline.data.stores import resolve_stores
from pipeline.infra import paths
from pipeline.training.schedules import Schedule
from pipeline.training.training_run import last_checkpoint


@dataclass
class StudentTrainConfig:
    """Settings of one student training run (the defaults are the paper's pretraining recipe)."""

    preset: str = "fr3d-tiny"  # student size
    variant: str = "A6"  # ablation variant: A2 (CUT3R-Foresight) ... A6 (FR3D)
    model_overrides: dict = field(default_factory=dict)  # StudentConfig fields to change (tests)
    train: tuple[str, ...] = ("synthetic/train",)  # token stores: "dataset/split" or paths to .zarr
    teacher_weights: str | None = None  # which teacher's stores "dataset/split" means (None: the shipped one)
    steps: int = 1000  # optimiser steps (the cosine schedule spans them)
    batch: int = 32  # windows per optimiser step, over all ranks and accumulation micro-steps
    accum: int = 1  # micro-steps per optimiser step (per rank)
    lr: float = 1e-4  # peak learning rate: 1e-4 pretraining, 5e-5 finetuning (paper)
    min_lr_ratio: float = 0.0  # the cosine ends at this fraction of lr
    warmup_steps: int = 0  # linear warm-up steps before the cosine
    weight_decay: float = 0.05  # AdamW weight decay
    betas: tuple[float, float] = (0.9, 0.99)  # AdamW betas
    grad_clip: float = 1.0  # clip the gradient norm to this
    # Frames per forecast step: 2 at 10 Hz is the paper's 0.2 s step (Waymo stride 2). The evaluation picks
    # each dataset's stride to match the step in seconds (fr3d_core.horizons.choose_stride).
    frame_stride: int = 2
    # further frames per step for training windows, each window drawn at one of them (e.g. (3,) at 10 Hz: 0.2
    # and 0.3 s steps), so the student meets step lengths it is evaluated at elsewhere (a 12 Hz camera's 0.25 s);
    # the weights' step_s stays frame_stride's, which the evaluation matches its stride to
    extra_strides: tuple[int, ...] = ()
    max_horizon: int = 5  # the longest rollout of autoregressive training
    horizon_ramp: float = 0.5  # fraction of the steps over which k_max grows from 1 to max_horizon
    horizon_per: str = "window"  # draw k per "window" (every batch mixes horizons) or one per "batch"
    # Which steps of an autoregressive window are graded: "last" rolls k - 1 steps without gradients and grades
    # step k; "all" backpropagates through the whole k-step rollout (the student's own predictions as context)
    # and grades every step. docs/lab/2026-12-15-learning-curves-8x.md: single-step-trained students stop
    # improving at 1-2 s rollouts.
    rollout_loss: str = "last"
    # Per-channel token standardisation (statistics of the training stores). Off by measurement on the shipped
    # teacher (docs/student.md): A5, 300 steps, val AbsRel at 1.0 / 2.0 s 0.313 / 0.340 with, 0.308 / 0.335 without.
    standardise: bool = False
    loss: DistillLossWeights = field(default_factory=DistillLossWeights)
    init: str | None = None  # finetune from these student weights (another resolution or dataset)
    seed: int = 0  # seed of initialisation and batch sampling
    log_every: int = 10  # steps per row of loss.csv
    checkpoint_every: int = 100  # steps between resumable checkpoints
    keep_checkpoints: int = 2  # newest checkpoints kept
    prefetch: int = 2  # batches read ahead on a background thread
    threads: int | None = None  # torch threads (None: torch's default)
    device: str = "cpu"  # cpu, cuda or cuda:N (under torchrun each rank takes GPU LOCAL_RANK)
    out: str | None = None  # where run folders <variant>/<preset>-<key> go (None: $FR3D_CACHE/students)


# ------------------------------------------------------------------------------------------- planning


def run_key(cfg: StudentTrainConfig, store_attrs: list[dict]) -> str:
    """Hash of everything that decides the result: the config (minus logging/placement) and the stores."""
    d = asdict(cfg)
    # A field at the value that trains as if it were absent stays out of the key, so that runs keyed before the
    # field existed keep their folders.
    if not d["loss"]["depth_weight"]:
        del d["loss"]["depth_weight"]
    if d["loss"]["encoder_weight"] == 1.0:
        del d["loss"]["encoder_weight"]
    if d["rollout_loss"] == "last":
        del d["rollout_loss"]
    if not d["extra_strides"]:
        del d["extra_strides"]
    for k in ("out", "log_every", "checkpoint_every", "keep_checkpoints", "prefetch", "threads", "device",
              "train", "teacher_weights"):
        d.pop(k)
    d["stores"] = [_store_identity(a) for a in store_attrs]
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:12]


# The codec of the stores keyed before the codec was a choice: it stays out of a store's identity, so that
# the runs on such stores keep their folders.
_FIRST_CODEC = "blosc-zstd3-bitshuffle"


def _store_identity(attrs: dict) -> dict:
    """What of a store decides a student trained on it: its data, teacher, resolution and codec."""
    ident = {k: attrs.get(k) for k in ("dataset", "split", "weights_sha256", "input_size", "manifest_fingerprint")}
    if attrs.get("codec", _FIRST_CODEC) != _FIRST_CODEC:
        ident["codec"] = attrs["codec"]
    return ident


def run_dir(cfg: StudentTrainConfig, store_attrs: list[dict]) -> Path:
    """This config's run folder: ``<out>/<variant>/<preset>-<key>`` (:func:`run_key`)."""
    root = Path(cfg.out) if cfg.out else paths.artefact("student-runs")
    return root / get_variant(cfg.variant).name / f"{cfg.preset}-{run_key(cfg, store_attrs)}"


# Named recipes. "demo" is what `make demo` / `make train` run on the synthetic caches; the paper's two
# stages are here so a GPU user gets them by name. The demo's 300 steps keep `make demo` within 20 minutes on
# 2 cores and score on val as 400 do (docs/lab/2026-12-22-demo-300-steps.md).
SCHEDULES: MappingProxyType[str, Schedule] = MappingProxyType({s.name: s for s in (
    Schedule("demo", "minutes per variant on 2 CPU cores (make demo / make train)",
             steps=300, batch=16, lr=1e-3, warmup_steps=20, min_lr_ratio=0.02),
    Schedule("ship", "the shipped students (weights/, make reproduce): 4x the demo's steps at half its lr, "
             "for the full world's 256 training sequences",
             steps=1200, batch=16, lr=5e-4, warmup_steps=50, min_lr_ratio=0.02),
    Schedule("long", "about 10x the demo (make train-long)",
             steps=3000, batch=16, lr=5e-4, warmup_steps=100, min_lr_ratio=0.02),
    Schedule("paper-pretrain", "paper pretraining: lr 1e-4, cosine, effective batch 32",
             steps=100_000, batch=32, lr=1e-4, warmup_steps=1000),
    Schedule("paper-finetune", "paper finetuning at a second resolution: lr 5e-5 (pass --init)",
             steps=20_000, batch=32, lr=5e-5, warmup_steps=500),
)})


def schedule_config(variant: str, schedule: str = "demo", **overrides) -> StudentTrainConfig:
    """The StudentTrainConfig of ``variant`` trained with a named schedule (fields overridable)."""
    if schedule not in SCHEDULES:
        raise ValueError(f"unknown schedule {schedule!r}; known: {', '.join(SCHEDULES)}")
    fields = {**SCHEDULES[schedule].fields(), **overrides}
    return StudentTrainConfig(variant=get_variant(variant).name, **fields)


def expand_variants(names) -> list[str]:
    if isinstance(names, str):
        names = [names]
    if any(n.lower() == "all" for n in names):
        return list(VARIANTS)
    return [get_variant(n).name for n in names]


def planned_run(cfg: StudentTrainConfig) -> Path:
    """The run folder ``cfg`` trains in (from its config and its stores' identities)."""
    stores = resolve_stores(cfg.train, cfg.teacher_weights)
    return run_dir(cfg, [TS.validate_token_store(s) for s in stores])


def finished_run(cfg: StudentTrainConfig) -> Path | None:
    """The final weights of ``cfg``'s run if it already trained to the end, else None."""
    final = planned_run(cfg) / "student.safetensors"
    ck = last_checkpoint(final.parent)
    return final if final.exists() and ck is not None and int(ck[1]["step"]) >= cfg.steps else None


def config_from_json(path: str | Path) -> StudentTrainConfig:
    d = json.loads(Path(path).read_text())
    d = d.get("config", d)
    d["train"] = tuple(d["train"])
    d["betas"] = tuple(d["betas"])
    d["extra_strides"] = tuple(d.get("extra_strides", ()))
    d["loss"] = DistillLossWeights(**d.get("loss", {}))
    return StudentTrainConfig(**d)


def trained_students(schedule: str = "demo", variants=("all",), **fields) -> dict[str, str]:
    """Variant name (the evaluation's method id) -> weights of the variants already trained with
    ``schedule`` (others are left out)."""
    configs = [schedule_config(v, schedule, **fields) for v in expand_variants(variants)]
    try:  # the variants share their training stores
        resolve_stores(configs[0].train, configs[0].teacher_weights)
    except ValidationError:  # no training stores in this cache (one that holds only a val split): none trained
        return {}
    out = {}
    for cfg in configs:
        done = finished_run(cfg)
        if done is not None:
            out[cfg.variant] = str(done)
    return out
