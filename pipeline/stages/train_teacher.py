"""The ``train-teacher`` stage: train the small CUT3R-architecture teacher on the synthetic world.

Run folder ``<out>/<preset>-<key>`` (``out`` default ``$FR3D_CACHE/teacher``; ``key`` a hash of the config
fields that decide the result, of the init weights' hash and of the training manifests' fingerprints, so a
rerun of the same config resumes and another config never reuses a run)::

    config.json                    the resolved TeacherTrainConfig
    loss.csv                       step, lr, loss parts (one row per logged step)
    loss.png                       the loss curve
    checkpoints/000500/            model.safetensors (+ config), training_state.pt (optimizer, schedule)
    checkpoints/last -> 000500     relative symlink to the newest complete checkpoint
    teacher.safetensors            the final weights with the model config in the metadata

Windows of consecutive frames (lengths drawn from ``window_lengths``, ``frames_per_step`` frames per
step) are drawn from a generator seeded by (seed, step), so a resumed run sees exactly the batches an
uninterrupted one would. The loop (schedule, logging, checkpoints, ctrl-C, RNG states) is
``pipeline.training.training_run``'s; one process at a time writes a run folder (``pipeline.infra.locks``).

Besides ``fr3d train-teacher``: ``python -m pipeline.stages.train_teacher --config run.json`` (a JSON
TeacherTrainConfig, as in a run's config.json; what the fault suite kills).
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from fr3d_core import rigid
from fr3d_core.losses.teacher import TeacherLossWeights, teacher_loss
from fr3d_core.teacher.checkpoint import load_teacher, save_teacher
from fr3d_core.teacher.config import get_preset
from fr3d_core.teacher.model import Teacher
from fr3d_core.teacher.raymap import build_raymap
from fr3d_core.teacher.stream import stream
from cache_schema.errors import ValidationError
from pipeline.infra import paths
from pipeline.infra.atomic import write_json
from pipeline.infra.devices import autocast, resolve_device
from pipeline.data.frames import load_sequences, prepare_for_teacher
from pipeline.data.manifests import dataset_root_of, load_manifest, manifest_fingerprint
from pipeline.infra.locks import hold_lock
from pipeline.reporting.teacher_quality import READOUT_S, score_split
from pipeline.training.training_run import MetricsLog, MetricsSpec, TrainingLoop, configure_torch, plot_loss, \
    resume_checkpoint, seed_rngs


@dataclass
class TeacherTrainConfig:
    """Settings of one teacher training run."""

    preset: str = "cut3r-tiny"  # teacher preset (see `fr3d teacher inspect`)
    model_overrides: dict = field(default_factory=dict)  # TeacherConfig fields to change (tests, ablations)
    init: str | None = None  # fine-tune these teacher weights (our safetensors; their config replaces the preset)
    data: tuple[str, ...] = ("synthetic/teacher-train", "synthetic/train")  # ingested dataset/split manifests
    steps: int = 1000  # optimisation steps (the cosine schedule spans them)
    # frames per step (windows x window length); the shipped teacher was trained at 16
    frames_per_step: int = 16
    window_lengths: tuple[int, ...] = (4, 8, 16)  # window lengths drawn per step (state carried through)
    lr: float = 1e-3  # peak AdamW learning rate
    min_lr_ratio: float = 0.02  # the cosine ends at this fraction of lr
    warmup_steps: int = 100  # linear warm-up steps before the cosine decay
    weight_decay: float = 0.05  # AdamW weight decay
    grad_clip: float = 1.0  # clip the gradient norm to this
    # Reduced precision: bf16 autocast of the forward on CUDA. CPU always trains in fp32: bf16 autocast gave
    # no real gain on this CPU class (1.7 vs 1.8 s per step quiet; far slower under load).
    bf16: bool = False
    flip: bool = True  # mirror half the windows left-right (images, cameras and poses alike)
    brightness_jitter: float = 0.2  # images scaled by a gain in [1 - j, 1 + j] per window
    seed: int = 0  # seed of initialisation and batch sampling
    log_every: int = 10  # steps per row of loss.csv
    checkpoint_every: int = 100  # steps between resumable checkpoints
    keep_checkpoints: int = 2  # newest checkpoints kept
    threads: int | None = None  # torch threads (None: torch's default)
    device: str = "cpu"  # where to train: cpu, cuda or cuda:N
    out: str | None = None  # where run folders <preset>-<key> go (None: $FR3D_CACHE/teacher)
    loss: TeacherLossWeights = field(default_factory=TeacherLossWeights)
    # CUT3R-Prompt's path (the ray-map encoder, `Teacher.query`): per step, the state after a drawn frame s of
    # the windows is read out with the GT ray maps of up to this many later frames (no write-back, as at
    # evaluation) and the readouts are scored like image views; 0: the ray-map path is not trained
    prompt_views: int = 0
    prompt_weight: float = 1.0  # weight of the readouts' loss beside the image views'
    # train the ray-map encoder alone, every other weight frozen (needs `init` and `prompt_views`): the image
    # path, so every token a store holds, stays bit for bit the init's; the image views are then not scored
    ray_path_only: bool = False
    # keep the image encoder's weights (as CUT3R trains, freeze='encoder'): the motion curriculum's earlier stages
    # trained on its cached tokens, and the stores' encoder channels stay the init's
    freeze_encoder: bool = False
    # the first steps train only the heads (pointmaps, pose, RGB) and the ray-map path, the decoders, state and pose
    # memory held: from weights whose decoders were trained without these heads (the motion curriculum's stage 2) the
    # heads' first, large errors would otherwise flow into the decoders and undo what they learnt (linear probing
    # before fine-tuning)
    head_warmup_steps: int = 0
    # dataset/split scored at the start and at every checkpoint (val.csv, progress.png beside loss.csv): depth
    # AbsRel and delta1 (scale & shift), step-length correlation, motion ratio before / from frame 16, ATE;
    # None: not scored. It decides nothing of the weights, so it is not in the run's key.
    val: str | None = None

    def __post_init__(self):
        if self.ray_path_only and not (self.init and self.prompt_views > 0):
            raise ValidationError("train-teacher --ray-path-only",
                                  "trains the ray-map encoder of given weights: it needs --init and --prompt-views > 0")
        if self.prompt_views < 0:
            raise ValidationError("train-teacher --prompt-views", f"must be >= 0, not {self.prompt_views}")

    def run_dir(self) -> Path:
        """This config's run folder: ``<out>/<preset>-<key>`` (:func:`run_key`)."""
        root = Path(self.out) if self.out else paths.artefact("teacher-runs")
        return root / f"{self.preset}-{run_key(self)}"


# Where a run goes, how it is logged and where it runs: not what it computes, so not part of the key.
UNKEYED = ("out", "log_every", "checkpoint_every", "keep_checkpoints", "threads", "device", "val")


def run_key(cfg: TeacherTrainConfig) -> str:
    """Hash of what decides the trained weights: the config but ``UNKEYED``, the init weights by their hash
    (not their path) and each training manifest by its input fingerprint."""
    from pipeline.data.stores import teacher_identity

    d = dataclasses.asdict(cfg)
    for k in UNKEYED:
        d.pop(k)
    if not cfg.prompt_views:  # fields at a neutral value stay out, so runs keyed without them keep their folders
        for k in ("prompt_views", "prompt_weight", "ray_path_only"):
            d.pop(k)
    for k in ("freeze_encoder", "head_warmup_steps"):  # the same for these
        if not d[k]:
            d.pop(k)
    d["init"] = teacher_identity(cfg.init).sha256 if cfg.init else None
    if not cfg.init:  # from scratch the preset is the structure: a preset changed since is another run
        d["preset_config"] = get_preset(cfg.preset).to_dict()
    d["data"] = [[spec, manifest_fingerprint(*spec.split("/", 1))] for spec in cfg.data]
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:12]


def load_training_sequences(specs: tuple[str, ...], long_side: int, log=print) -> list[dict]:
    """Every sequence of the given dataset/split manifests, preprocessed to the teacher's input size.

    Returns dicts of numpy arrays: rgb (T, 3, H, W) uint8, depth (T, H, W), K (T, 3, 3), c2w (T, 4, 4).
    """
    out = []
    for spec in specs:
        dataset, split = spec.split("/", 1)
        table = load_manifest(dataset, split)
        t0 = time.perf_counter()
        seqs = load_sequences(table, dataset_root_of(table))
        for s in seqs:
            out.append(prepare_for_teacher(s, long_side))
        log(f"loaded {spec}: {len(seqs)} sequences, {sum(len(s) for s in seqs)} frames "
            f"({time.perf_counter() - t0:.1f} s)")
    return out


_FLIP = np.diag([-1.0, 1.0, 1.0, 1.0])


def make_batch(seqs: list[dict], cfg: TeacherTrainConfig, step: int) -> dict[str, torch.Tensor]:
    """The batch of ``step``: B windows of length L, deterministic in (seed, step).

    Sequences of several cameras have several input sizes; a batch holds one: its first window is drawn from
    all sequences, the others from those of the same size (so each size comes up as often as its share of
    the sequences)."""
    rng = np.random.default_rng([cfg.seed, step])
    L = int(rng.choice(cfg.window_lengths))
    B = max(1, cfg.frames_per_step // L)
    first = seqs[rng.integers(len(seqs))]
    same = [s for s in seqs if s["rgb"].shape[-2:] == first["rgb"].shape[-2:]]
    imgs, depths, Ks, rels = [], [], [], []
    for i in range(B):
        s = first if i == 0 else same[rng.integers(len(same))]
        T = len(s["rgb"])
        L_ = min(L, T)
        t0 = int(rng.integers(T - L_ + 1))
        sl = slice(t0, t0 + L_)
        img, dep, K = s["rgb"][sl], s["depth"][sl], s["K"][sl].copy()
        rel = rigid.invert(s["c2w"][t0])[None] @ s["c2w"][sl]
        if cfg.flip and rng.random() < 0.5:
            # Mirror x in image, camera and world frames alike, so geometry stays consistent.
            img, dep = img[..., ::-1], dep[..., ::-1]
            K[:, 0, 2] = img.shape[-1] - 1 - K[:, 0, 2]
            rel = _FLIP @ rel @ _FLIP
        gain = rng.uniform(1 - cfg.brightness_jitter, 1 + cfg.brightness_jitter)
        imgs.append(np.clip(img.astype(np.float32) * gain, 0, 255))
        depths.append(dep)
        Ks.append(K)
        rels.append(rel)
    images = torch.from_numpy(np.stack(imgs)) / 127.5 - 1.0  # (B, L, 3, H, W) in [-1, 1]
    batch = {
        "images": images,
        "depth": torch.from_numpy(np.ascontiguousarray(np.stack(depths))).float(),
        "K": torch.from_numpy(np.stack(Ks)).float(),
        "rel_c2w": torch.from_numpy(np.stack(rels)).float(),
        "rgb": images.permute(0, 1, 3, 4, 2),
    }
    if cfg.prompt_views:  # drawn last: a config with prompts draws the same windows as one without
        n = images.shape[1]
        s_obs = int(rng.integers(n - 1)) if n > 1 else 0
        later = np.arange(s_obs + 1, n)
        batch["prompt_from"] = torch.tensor(s_obs)
        batch["prompt_frames"] = torch.from_numpy(np.sort(rng.choice(later, min(cfg.prompt_views, len(later)),
                                                                     replace=False)))
    return batch


def build_teacher(cfg: TeacherTrainConfig, log=print) -> Teacher:
    """The teacher to train: the preset (with ``model_overrides``) initialised from ``cfg.seed``, or the
    ``init`` weights, unfrozen."""
    seed_rngs(cfg.seed)
    if not cfg.init:
        return Teacher(dataclasses.replace(get_preset(cfg.preset), **cfg.model_overrides))
    model = load_teacher(cfg.init, frozen=False)
    log(f"fine-tuning {cfg.init} ({model.config.name})")
    return model


def prompt_readouts(model: Teacher, batch: dict[str, torch.Tensor], grad_through_images: bool,
                    state_memory: tuple | None = None) -> dict:
    """What CUT3R-Prompt decodes in the batch's windows: the teacher steps through frames 0..s of each window
    (``prompt_from``), then its state and memory are read out with the GT ray map of each ``prompt_frames``
    camera (relative to the window's first frame, as the state's world is), nothing written back. Returns the
    decode dicts stacked on a time axis (B, Q, ...); the image steps run without gradients unless asked.
    ``state_memory``: the state and memory after frame s where the caller has them (the image views' own
    forward, ``Teacher.forward(state_after=s)``), so the frames are not stepped through again."""
    images, s_obs, frames = batch["images"], int(batch["prompt_from"]), batch["prompt_frames"].tolist()
    B, _, _, H, W = images.shape
    if state_memory is not None:
        state, memory = state_memory
    else:
        with contextlib.nullcontext() if grad_through_images else torch.no_grad():
            for s in stream(model, (model.encode(images[:, t]) for t in range(s_obs + 1)), B):
                state, memory = s.state, s.memory
    outs = [model.query(state, memory, build_raymap(batch["rel_c2w"][:, q], batch["K"][:, q], H, W),
                        with_intrinsics=False) for q in frames]
    return {k: torch.stack([o[k] for o in outs], 1) for k in outs[0]}


def batch_loss(model: Teacher, batch: dict[str, torch.Tensor], cfg: TeacherTrainConfig,
               device: torch.device) -> tuple[torch.Tensor, dict[str, float]]:
    """The loss of one :func:`make_batch` batch on ``device``: the forward in reduced precision where
    ``cfg.bf16`` asks for it (CUDA only), the loss in fp32. With ``prompt_views`` the ray-map readouts' loss
    (``prompt`` in the log) is added with ``prompt_weight``; with ``ray_path_only`` it is the whole loss and
    the other parts logged are the readouts'."""
    batch = {k: v.to(device) for k, v in batch.items()}
    loss, parts, kept = batch["images"].new_zeros(()), {}, None
    if not cfg.ray_path_only:
        s_obs = int(batch["prompt_from"]) if cfg.prompt_views else None
        with autocast(device, cfg.bf16):
            out = model(batch["images"], state_after=s_obs)
        if s_obs is not None:
            kept = (out.pop("state"), out.pop("memory"))
        loss, parts = teacher_loss({k: v.float() for k, v in out.items()}, batch, cfg.loss)
    if cfg.prompt_views:
        with autocast(device, cfg.bf16):
            out = prompt_readouts(model, batch, grad_through_images=not cfg.ray_path_only, state_memory=kept)
        q = batch["prompt_frames"]
        gt = {k: batch[k][:, q] for k in ("depth", "K", "rel_c2w", "rgb")}
        p_loss, p_parts = teacher_loss({k: v.float() for k, v in out.items()}, gt, cfg.loss)
        loss = loss + cfg.prompt_weight * p_loss
        parts = {**(p_parts if cfg.ray_path_only else parts), "loss": float(loss.detach()), "prompt": p_parts["loss"]}
    return loss, parts


METRICS = MetricsSpec(
    desc="train-teacher", title="teacher training", digits=5,
    columns=("loss", "conf_self", "conf_world", "err_self", "err_world", "log_depth", "pose_t", "pose_q",
             "rgb", "rel_t", "rel_r", "prompt"),
    plot=("loss", "err_self", "err_world", "log_depth", "pose_t", "pose_q", "rel_t"),
    bar=(("loss", "loss"), ("depth", "log_depth")),
)


def train_teacher(cfg: TeacherTrainConfig, progress: bool = True, log=print) -> dict:
    """Train (or resume) the teacher; returns the run folder, final weights and last losses.

    Raises:
        Interrupted: on ctrl-C / SIGTERM, with a checkpoint of the last completed step kept.
        LockedError: another process is training the same run.
    """
    device = resolve_device(cfg.device)
    run = cfg.run_dir()
    run.mkdir(parents=True, exist_ok=True)
    configure_torch(cfg.threads)
    with hold_lock(run, "teacher training run"):
        write_json(run / "config.json", asdict(cfg))
        model = build_teacher(cfg, log).to(device)
        if cfg.ray_path_only:
            model.requires_grad_(False)
            for p in model.ray_path_parameters():
                p.requires_grad_(True)
        if cfg.freeze_encoder:
            for p in model.image_encoder_parameters():
                p.requires_grad_(False)
        trained = [p for p in model.parameters() if p.requires_grad]
        opt = torch.optim.AdamW(trained, lr=cfg.lr, betas=(0.9, 0.95), weight_decay=cfg.weight_decay)
        state = resume_checkpoint(run, lambda p: model.load_state_dict(load_teacher(p).state_dict()), opt, log)
        if state.get("step", 0) >= cfg.steps:
            log(f"already trained ({run})")
            seqs = []
        else:
            seqs = load_training_sequences(cfg.data, model.config.long_side, log)
        score = _val_scorer(cfg, run, model, device, int(state.get("step", 0)), log) if cfg.val and seqs else None
        loop = TrainingLoop(cfg, run, model, opt, make_batch=lambda step: [make_batch(seqs, cfg, step)],
                            micro_loss=lambda batch: batch_loss(model, batch, cfg, device),
                            write_model=lambda p: save_teacher(model, p), metrics=METRICS, on_checkpoint=score,
                            before_step=_head_warmup(cfg, model, trained))
        return loop.train(state, run / "teacher.safetensors", progress, log)


def _head_warmup(cfg: TeacherTrainConfig, model, trained: list) -> Callable[[int], None] | None:
    """``TrainingLoop.before_step`` for ``head_warmup_steps``: below it only the heads and the ray-map path take
    gradients (the held weights get none, so AdamW leaves them as they are, weight decay included)."""
    if not cfg.head_warmup_steps:
        return None
    warm = {id(p) for p in [*model.head_parameters(), *model.ray_path_parameters()]}
    held = [p for p in trained if id(p) not in warm]

    def before_step(step: int) -> None:
        for p in held:
            p.requires_grad_(step >= cfg.head_warmup_steps)
    return before_step


VAL_FIELDS = ("step", "abs_rel_ss", "delta1_ss", "step_corr", "ratio_early", "ratio_late", "ate")
# runs that train the ray-map path also score what it is for: CUT3R-Prompt's readout READOUT_S ahead beside Copy Last
READOUT_FIELDS = ("prompt_abs_rel", "copy_last_abs_rel")


def _val_scorer(cfg: TeacherTrainConfig, run: Path, model: Teacher, device: torch.device, start: int, log):
    """``score(step)``: ``cfg.val`` scored as ``fr3d eval-teacher`` scores it, a row of ``val.csv``, and the
    picture of the loss beside it; the start is scored now unless val.csv has it (a resumed run)."""
    dataset, split = cfg.val.split("/", 1)
    readout_s = READOUT_S if cfg.prompt_views else None
    fields = VAL_FIELDS + (READOUT_FIELDS if readout_s else ())
    val_log = MetricsLog(run / "val.csv", fields, start)

    def score(step: int) -> None:
        r, _ = score_split(model, dataset, split, device, readout_s=readout_s)
        ratio = r["motion_ratio"]
        row = {"step": step, "abs_rel_ss": r["depth"]["scale_shift"]["abs_rel"],
               "delta1_ss": r["depth"]["scale_shift"]["delta1"], "step_corr": r["motion_corr"],
               "ratio_early": ratio["early"], "ratio_late": ratio["late"], "ate": r["pose"]["ate"]}
        if readout_s:
            ro = r.get("readout", {})
            row |= {"prompt_abs_rel": ro.get("prompt"), "copy_last_abs_rel": ro.get("copy_last")}
        val_log.append({k: (f"{v:.4f}" if isinstance(v, float) else "" if v is None else v) for k, v in row.items()})
        log(f"val at step {step}: " + ", ".join(f"{k} {v:.3f}" for k, v in row.items()
                                                if k != "step" and v is not None))
        plot_loss(run / "loss.csv", run / "progress.png", METRICS.plot, METRICS.title, val_csv=run / "val.csv",
                  val_keys=[k for k in fields[1:] if k != "ate"])  # metres, not on the others' scale

    if not any(int(r["step"]) == start for r in MetricsLog.read(run / "val.csv")):
        score(start)
    return score


def config_from_json(path: str | Path) -> TeacherTrainConfig:
    """The TeacherTrainConfig of a JSON file of its fields (a run's config.json is one)."""
    d = json.loads(Path(path).read_text())
    for k in ("data", "window_lengths"):
        if k in d:
            d[k] = tuple(d[k])
    d["loss"] = TeacherLossWeights(**d.get("loss", {}))
    return TeacherTrainConfig(**d)


def main(argv: list[str] | None = None) -> int:
    """``python -m pipeline.stages.train_teacher --config run.json``: train one teacher from a JSON config."""
    import argparse

    p = argparse.ArgumentParser(description="train the teacher from a JSON TeacherTrainConfig")
    p.add_argument("--config", required=True, help="JSON file with TeacherTrainConfig fields")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = p.parse_args(argv)
    r = train_teacher(config_from_json(args.config), progress=not args.no_progress)
    print(json.dumps({k: v for k, v in r.items() if k != "last"}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
