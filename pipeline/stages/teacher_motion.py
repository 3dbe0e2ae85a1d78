"""The teacher's motion curriculum, stage 1: pose supervision in volume on cached encoder tokens.

The shipped small teacher's encoder sees the camera move (a conv probe on its full-grid tokens of two frames
predicts the step length on unseen towns with R^2 0.87), but its decoders, trained through the recurrent path
on 27k frames, never learned to match two views. Ego-motion takes hundreds of thousands of pose targets to
learn from these tokens, and the full model with its three DPT heads costs about 0.14 s of CPU per frame.
This stage spends the CPU on what the motion needs:

- The encoder is frozen (as in CUT3R's training) and its tokens are computed once per frame, for the image and
  its mirror, and cached (:func:`encoder_bank`).
- Pairs (t, t + k) are drawn in volume: k from 0 (a repeated frame: zero motion) to ``max_offset``, a share
  played backwards, half mirrored, so neither the frame index nor the direction of travel predicts the step.
- Each pair is read DUSt3R-style (:func:`fr3d_core.teacher.pair.pair_pose_token`) and scored on its metric
  relative pose; only the decoders, the pose retriever and the pose head train.

Run folder ``<out>/pair-<key>`` (``out`` default ``$FR3D_CACHE/teacher-motion``; ``key`` a hash of the config
fields that decide the result, the init weights' hash and the manifests' fingerprints)::

    config.json, loss.csv, loss.png, checkpoints/, teacher.safetensors   as train-teacher's
    val.csv            step, the val pairs' step-length correlation at k = 1 and 3, their step error (m)
    progress.png       loss.csv beside val.csv's correlations, redrawn at every checkpoint

The batches are drawn from a generator seeded by (seed, step), so a resumed run sees what an uninterrupted one
would; the loop is ``pipeline.training.training_run``'s.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from cache_schema.errors import ValidationError
from fr3d_core import rigid
from fr3d_core.losses.teacher import pair_pose_loss, relative_motion_errors
from fr3d_core.metrics import length_ratio, step_correlation, step_lengths
from fr3d_core.teacher.checkpoint import load_teacher, save_teacher, weights_sha256
from fr3d_core.teacher.config import CUT3R_TINY
from fr3d_core.teacher.encoder import grid_positions
from fr3d_core.teacher.heads import pose_to_matrix
from fr3d_core.teacher.model import IMAGE_ENCODER, Teacher
from fr3d_core.teacher.pair import PAIR_PATH, pair_pose_token
from fr3d_core.teacher.stream import stream
from fr3d_core.teacher.tokens import EncodedFrame
from pipeline.infra import paths
from pipeline.infra.atomic import atomic_path, write_json
from pipeline.infra.devices import resolve_device
from pipeline.data.frames import load_sequences, prepare_for_teacher
from pipeline.data.manifests import dataset_root_of, load_manifest, manifest_fingerprint
from pipeline.data.stores import teacher_identity
from pipeline.infra.locks import hold_lock
from pipeline.training.training_run import (MetricsLog, MetricsSpec, TrainingLoop, configure_torch, plot_loss,
                                          resume_checkpoint, seed_rngs)

# Bumped when the bank's layout or the way its tokens are computed changes (it is part of the bank's key).
BANK_VERSION = "1"
# The teacher-motion world's splits (fr3d render --world teacher-motion): what the curriculum trains on.
MOTION_DATA = ("synthetic/motion-train", "synthetic/motion-wide", "synthetic/motion-12hz")
_FLIP = np.diag([-1.0, 1.0, 1.0, 1.0])


@dataclass
class PairStageConfig:
    """Settings of the pair stage."""

    init: str = str(paths.default_teacher_weights())  # teacher whose encoder is frozen and whose decoders start
    data: tuple[str, ...] = MOTION_DATA  # ingested dataset/split manifests
    val: str = "synthetic/val"  # dataset/split scored every checkpoint on fresh pairs at k = 1 and 3
    steps: int = 8000  # optimisation steps
    pairs_per_step: int = 64  # pairs per step, all of one input size
    max_offset: int = 6  # k (frames between the two) drawn uniformly from 1..max_offset
    still_share: float = 0.05  # share of pairs of a frame with itself (zero motion)
    backward_share: float = 0.25  # share of pairs played backwards
    flip: bool = True  # mirror half the pairs (their cached mirrored tokens, poses mirrored alike)
    rotation_weight: float = 10.0  # quaternion L1 beside translation L1 in metres (a 1 degree error is ~0.017)
    lr: float = 5e-4  # peak AdamW learning rate
    min_lr_ratio: float = 0.05  # the cosine ends at this fraction of lr
    warmup_steps: int = 200  # linear warm-up steps
    weight_decay: float = 0.05  # AdamW weight decay
    grad_clip: float = 1.0  # clip the gradient norm to this
    seed: int = 0  # seed of the pair sampling
    log_every: int = 20  # steps per row of loss.csv
    checkpoint_every: int = 250  # steps between resumable checkpoints (each also scores the val pairs)
    keep_checkpoints: int = 2  # newest checkpoints kept
    threads: int | None = None  # torch threads (None: torch's default)
    device: str = "cpu"  # cpu, cuda or cuda:N
    out: str | None = None  # where run folders go (None: $FR3D_CACHE/teacher-motion)

    def __post_init__(self):
        if self.max_offset < 1:
            raise ValidationError("pair stage --max-offset", f"must be >= 1, not {self.max_offset}")
        for name in ("still_share", "backward_share"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValidationError(f"pair stage --{name.replace('_', '-')}", "must be in [0, 1]")

    def run_dir(self) -> Path:
        return motion_runs(self.out) / f"pair-{run_key(self)}"


def motion_runs(out: str | None) -> Path:
    """The folder the curriculum's run folders go in: ``out``, or ``$FR3D_CACHE/teacher-motion``."""
    return Path(out) if out else paths.artefact("teacher-motion-runs")


UNKEYED = ("out", "log_every", "checkpoint_every", "keep_checkpoints", "threads", "device", "val")


def run_key(cfg: PairStageConfig) -> str:
    """Hash of what decides the trained weights (the config but ``UNKEYED``, the init by its weights' hash, each
    manifest by its fingerprint)."""
    d = asdict(cfg)
    for k in UNKEYED:
        d.pop(k)
    d["init"] = teacher_identity(cfg.init).sha256
    d["data"] = [[spec, manifest_fingerprint(*spec.split("/", 1))] for spec in cfg.data]
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:12]


# ------------------------------------------------------------------------------------------ token bank


@dataclass
class TokenGroup:
    """The cached encoder tokens of every frame of one input size.

    tokens (F, 2, N, C_enc) float16, [image, mirrored image]; c2w (F, 4, 4) float64; starts (S + 1,) the first
    frame of each sequence (and F); grid (h, w).
    """

    tokens: np.ndarray
    c2w: np.ndarray
    starts: np.ndarray
    grid: tuple[int, int]

    @property
    def lengths(self) -> np.ndarray:
        return np.diff(self.starts)


def encoder_hash(model: Teacher) -> str:
    """Hash of the image encoder's weights alone: what the bank's tokens depend on."""
    return weights_sha256({k: v for k, v in model.state_dict().items() if k.startswith(IMAGE_ENCODER)})


def _bank_dir(model: Teacher, specs: tuple[str, ...]) -> Path:
    d = {"version": BANK_VERSION, "encoder": encoder_hash(model), "long_side": model.config.long_side,
         "data": [[s, manifest_fingerprint(*s.split("/", 1))] for s in specs]}
    key = hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]
    return paths.artefact("teacher-motion-runs") / "encoder-tokens" / key


@torch.no_grad()
def _encode(model: Teacher, rgb: np.ndarray, batch: int = 32) -> np.ndarray:
    """(T, 3, H, W) uint8 -> (T, 2, N, C_enc) float16 tokens of the frames and their mirrors."""
    out = []
    for i in range(0, len(rgb), batch):
        x = torch.from_numpy(np.ascontiguousarray(rgb[i : i + batch])).float() / 127.5 - 1.0
        both = model.encode(torch.cat([x, x.flip(-1)])).tokens.half()
        n = len(x)
        out.append(torch.stack([both[:n], both[n:]], dim=1).numpy())
    return np.concatenate(out)


def encoder_bank(model: Teacher, specs: tuple[str, ...], log=print) -> dict[tuple[int, int], TokenGroup]:
    """The encoder tokens of every frame of the ``dataset/split`` manifests, grouped by input size; computed once
    and kept under ``$FR3D_CACHE/teacher-motion/encoder-tokens/<key>`` (key: the encoder's weights, the input
    size, the manifests' fingerprints), written whole or not at all."""
    root = _bank_dir(model, specs)
    if not (root / "bank.json").is_file():
        groups: dict[tuple[int, int], dict[str, list]] = {}
        t0 = time.perf_counter()
        for spec in specs:
            dataset, split = spec.split("/", 1)
            table = load_manifest(dataset, split)
            seqs = load_sequences(table, dataset_root_of(table), depth=False)
            for i, s in enumerate(seqs):
                if i % 50 == 0:
                    log(f"encoding {spec}: sequence {i + 1} of {len(seqs)} ({time.perf_counter() - t0:.0f} s so far)")
                p = prepare_for_teacher(s, model.config.long_side)
                h, w = (d // model.config.patch_size for d in p["rgb"].shape[-2:])
                g = groups.setdefault((h, w), {"tokens": [], "c2w": []})
                g["tokens"].append(_encode(model, p["rgb"]))
                g["c2w"].append(np.asarray(p["c2w"], dtype=np.float64))
            log(f"encoded {spec} ({time.perf_counter() - t0:.0f} s so far)")
        with atomic_path(root) as tmp:
            tmp.mkdir()
            index = []
            for (h, w), g in groups.items():
                name = f"{h}x{w}"
                starts = np.concatenate([[0], np.cumsum([len(c) for c in g["c2w"]])]).astype(np.int64)
                np.save(tmp / f"{name}-tokens.npy", np.concatenate(g["tokens"]))
                np.save(tmp / f"{name}-c2w.npy", np.concatenate(g["c2w"]))
                np.save(tmp / f"{name}-starts.npy", starts)
                index.append([h, w])
            write_json(tmp / "bank.json", {"groups": index, "specs": list(specs)})
    index = json.loads((root / "bank.json").read_text())["groups"]
    return {(h, w): TokenGroup(np.load(root / f"{h}x{w}-tokens.npy", mmap_mode="r"),
                               np.load(root / f"{h}x{w}-c2w.npy"), np.load(root / f"{h}x{w}-starts.npy"), (h, w))
            for h, w in index}


# ------------------------------------------------------------------------------------------------ pairs


def _draw_sequences(bank: dict[tuple[int, int], TokenGroup], rng: np.random.Generator,
                    n: int) -> tuple[TokenGroup, np.ndarray]:
    """One input size's group (drawn by its share of frames) and ``n`` of its sequences (drawn by length)."""
    keys = sorted(bank)
    frames = np.array([bank[k].starts[-1] for k in keys], dtype=np.float64)
    g = bank[keys[rng.choice(len(keys), p=frames / frames.sum())]]
    return g, rng.choice(len(g.lengths), size=n, p=g.lengths / g.lengths.sum())


def make_pairs(bank: dict[tuple[int, int], TokenGroup], cfg: PairStageConfig, step: int) -> dict:
    """The pairs of ``step``, deterministic in (seed, step): one input size (drawn by its share of frames),
    sequences by their length, k, direction and mirroring as the config says."""
    rng = np.random.default_rng([cfg.seed, step])
    B = cfg.pairs_per_step
    g, seq = _draw_sequences(bank, rng, B)
    lengths = g.lengths
    k = rng.integers(1, cfg.max_offset + 1, size=B)
    k = np.where(rng.random(B) < cfg.still_share, 0, np.minimum(k, lengths[seq] - 1))
    t = g.starts[seq] + (rng.random(B) * (lengths[seq] - k)).astype(np.int64)
    a, b = t, t + k
    back = rng.random(B) < cfg.backward_share
    a, b = np.where(back, b, a), np.where(back, a, b)
    mirror = (rng.random(B) < 0.5) if cfg.flip else np.zeros(B, bool)
    rel = rigid.invert(g.c2w[a]) @ g.c2w[b]
    rel = np.where(mirror[:, None, None], _FLIP @ rel @ _FLIP, rel)
    side = mirror.astype(np.int64)
    return {"ref": torch.from_numpy(np.asarray(g.tokens[a, side], dtype=np.float32)),
            "view": torch.from_numpy(np.asarray(g.tokens[b, side], dtype=np.float32)),
            "rel_c2w": torch.from_numpy(rel).float(), "pos": grid_positions(*g.grid)}


def val_pairs(group: TokenGroup, k: int) -> dict:
    """Every pair (t, t + k) within the sequences of ``group``, unmirrored, forward."""
    a = np.concatenate([np.arange(s, e - k) for s, e in zip(group.starts[:-1], group.starts[1:])])
    b = a + k
    return {"ref": torch.from_numpy(np.asarray(group.tokens[a, 0], dtype=np.float32)),
            "view": torch.from_numpy(np.asarray(group.tokens[b, 0], dtype=np.float32)),
            "rel_c2w": torch.from_numpy(rigid.invert(group.c2w[a]) @ group.c2w[b]).float(),
            "pos": grid_positions(*group.grid)}


def pair_forward(model: Teacher, batch: dict, device: torch.device) -> torch.Tensor:
    """Decoded relative pose (B, 7) of each pair's view in its reference's camera frame."""
    z = pair_pose_token(model, batch["ref"].to(device), batch["view"].to(device), batch["pos"].to(device))
    return model.decode_pose(z)["pose_enc"]


@torch.no_grad()
def score_pairs(model: Teacher, pairs: dict, device: torch.device, chunk: int = 256) -> dict[str, float]:
    """Correlation of decoded and true step length over the pairs, and the mean |decoded - true| step (m)."""
    was = model.training
    model.eval()
    pred = []
    for i in range(0, len(pairs["ref"]), chunk):
        part = {k: (v[i : i + chunk] if k != "pos" else v) for k, v in pairs.items()}
        pred.append(pair_forward(model, part, device)[:, :3].norm(dim=-1).cpu())
    model.train(was)
    pred = torch.cat(pred).double().numpy()
    true = pairs["rel_c2w"][:, :3, 3].norm(dim=-1).double().numpy()
    corr = step_correlation(pred, true)
    return {"corr": corr, "step_err": float(np.abs(pred - true).mean())}


@torch.no_grad()
def fresh_pair_steps(model: Teacher, group: TokenGroup, k: int, chunk: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """Decoded and true step lengths of every two-frame window [t, t + k] of the group's sequences, each window
    stepped from the initial state and memory (on the bank's encoder tokens, float16-rounded, unmirrored)."""
    pairs = val_pairs(group, k)
    pos = grid_positions(*group.grid)
    pred = []
    for i in range(0, len(pairs["ref"]), chunk):
        a, b = pairs["ref"][i : i + chunk], pairs["view"][i : i + chunk]
        *_, last = stream(model, (EncodedFrame(tokens=frame, pos=pos, grid=group.grid) for frame in (a, b)), len(a))
        pred.append(model.decode_pose(last.tokens.pose)["pose_enc"][:, :3].norm(dim=-1))
    return torch.cat(pred).double().numpy(), pairs["rel_c2w"][:, :3, 3].norm(dim=-1).double().numpy()


METRICS = MetricsSpec(desc="teacher-pairs", title="teacher pair stage", digits=5,
                      columns=("loss", "pose_t", "pose_q", "step_err", "grad_norm"),
                      plot=("loss", "pose_t", "step_err"), bar=(("loss", "loss"), ("step", "step_err")),
                      rate=("pairs_per_s", 64))
VAL_FIELDS = ("step", "corr_k1", "corr_k3", "step_err_k1", "step_err_k3")


def _finished(run: Path, steps: int, state: dict, log) -> dict | None:
    """The result of a run that has trained all its steps and written its weights (None: not finished)."""
    final = run / "teacher.safetensors"
    if int(state.get("step", 0)) < steps or not final.is_file():
        return None
    log(f"already trained ({run})")
    rows = MetricsLog.read(run / "val.csv")
    return {"run": str(run), "weights": str(final), "steps": steps, "val": rows[-1] if rows else {}}


def _pair_scores(model: Teacher, val_group: TokenGroup, device: torch.device) -> dict[str, float]:
    out = {}
    for k in (1, 3):
        s = score_pairs(model, val_pairs(val_group, k), device)
        out.update({f"corr_k{k}": s["corr"], f"step_err_k{k}": s["step_err"]})
    return out


def train_pair_stage(cfg: PairStageConfig, progress: bool = True, log=print) -> dict:
    """Train (or resume) the pair stage; returns the run folder, the weights and the last val scores."""

    def build() -> Teacher:
        seed_rngs(cfg.seed)
        return load_teacher(cfg.init, frozen=False)

    return _train_on_tokens(
        cfg, "teacher pair stage", build, PAIR_PATH,
        make_batch=lambda bank, step: make_pairs(bank, cfg, step),
        loss=lambda model, b, device: pair_pose_loss(pair_forward(model, b, device), b["rel_c2w"].to(device),
                                                     cfg.rotation_weight),
        metrics=dataclasses.replace(METRICS, rate=("pairs_per_s", cfg.pairs_per_step)), val_fields=VAL_FIELDS,
        scores=_pair_scores, progress=progress, log=log)


def _train_on_tokens(cfg, label: str, build, prefixes: tuple[str, ...], make_batch, loss, metrics: MetricsSpec,
                     val_fields: tuple[str, ...], scores, progress: bool, log) -> dict:
    """What both stages share: the run folder and its lock, the teacher (``build()``) with only the parameters
    under ``prefixes`` trained, resume, the banks, the val split scored at the start and at every checkpoint
    (``scores(model, val_group, device)`` -> floats, a row of ``val.csv``), and the loop."""
    device = resolve_device(cfg.device)
    run = cfg.run_dir()
    run.mkdir(parents=True, exist_ok=True)
    configure_torch(cfg.threads)
    with hold_lock(run, label):
        write_json(run / "config.json", asdict(cfg))
        model = build().to(device)
        model.requires_grad_(False)
        trainable = model.parameters_under(prefixes)
        for p in trainable:
            p.requires_grad_(True)
        opt = torch.optim.AdamW(trainable, lr=cfg.lr, betas=(0.9, 0.95), weight_decay=cfg.weight_decay)
        state = resume_checkpoint(run, lambda p: model.load_state_dict(load_teacher(p).state_dict()), opt, log)
        if (done := _finished(run, cfg.steps, state, log)) is not None:
            return done
        bank = encoder_bank(model, cfg.data, log)
        (val_group,) = encoder_bank(model, (cfg.val,), log).values()
        val_log = MetricsLog(run / "val.csv", val_fields, int(state.get("step", 0)))
        last: dict = {}

        def score(step: int) -> None:
            was = model.training
            model.eval()
            last.update(step=step, **scores(model, val_group, device))
            model.train(was)
            val_log.append({k: (f"{v:.4f}" if isinstance(v, float) else v) for k, v in last.items()})
            log(f"val at step {step}: " + ", ".join(f"{k} {v:.3f}" for k, v in last.items() if k != "step"))
            plot_loss(run / "loss.csv", run / "progress.png", metrics.plot, metrics.title, val_csv=run / "val.csv",
                      val_keys=[k for k in val_fields[1:] if not k.startswith("step_err")])  # the unitless ones

        start = int(state.get("step", 0))
        if not any(int(r["step"]) == start for r in MetricsLog.read(run / "val.csv")):
            score(start)  # the init's scores, or a checkpoint killed before its score was written
        loop = TrainingLoop(cfg, run, model, opt, make_batch=lambda step: [make_batch(bank, step)],
                            micro_loss=lambda b: loss(model, b, device), write_model=lambda p: save_teacher(model, p),
                            metrics=metrics, prefetch=1, on_checkpoint=score)
        r = loop.train(state, run / "teacher.safetensors", progress, log)
        return {**r, "val": last}


# ----------------------------------------------------------------------------------- stage 2: recurrent


@dataclass
class RecurrentStageConfig:
    """Settings of the recurrent stage: the pair-trained decoders learn to read the motion through the state.

    The state decoder must now write the reference frame into the state, where the pair stage put it by hand. A
    state of ``state_size`` tokens on a grid as wide as the image's (196 = 14 x 14: the first 126 tokens sit at
    the 9 x 14 patch positions) gives it one token per patch at the positions the image decoder learnt to read,
    as the official model's 768 state tokens outnumber its 672 patches."""

    init: str  # pair-stage teacher weights
    data: tuple[str, ...] = MOTION_DATA  # ingested dataset/split manifests
    val: str = "synthetic/val"  # scored every checkpoint: fresh pairs and whole sequences, pose only
    state_size: int | None = CUT3R_TINY.state_size  # state tokens (None: the init's; a new size starts afresh)
    steps: int = 8000
    frames_per_step: int = 160  # windows x window length
    # the curriculum: from step window_steps[i] on, windows of window_lengths[i] frames, growing to the
    # evaluation's sequence length so the pose memory never extrapolates past what it trained on
    window_steps: tuple[int, ...] = (0, 1000, 2000, 3500, 5000)
    window_lengths: tuple[int, ...] = (2, 4, 8, 16, 40)
    chunk: int = 8  # frames between truncations of backpropagation (state and memory carried, gradient cut)
    max_stride: int = 4  # frames between window frames drawn from 1..max_stride per window (speed varies 4x)
    backward_share: float = 0.25  # windows played backwards
    still_share: float = 0.2  # windows with a run of repeated frames (stop-and-go: zero motion)
    flip: bool = True  # mirror half the windows
    step_weight: float = 1.0  # frame-to-frame translation (m) and rotation-matrix L1
    absolute_weight: float = 0.2  # pose relative to the window's first frame, as the pose head reports it
    rotation_weight: float = 10.0  # quaternion L1 beside translation L1 in metres, in the absolute term
    lr: float = 3e-4
    min_lr_ratio: float = 0.05
    warmup_steps: int = 200
    weight_decay: float = 0.05
    grad_clip: float = 1.0
    seed: int = 0
    log_every: int = 20
    checkpoint_every: int = 250
    keep_checkpoints: int = 2
    threads: int | None = None
    device: str = "cpu"
    out: str | None = None

    def __post_init__(self):
        if len(self.window_steps) != len(self.window_lengths) or not self.window_steps or self.window_steps[0] != 0:
            raise ValidationError("recurrent stage --window-steps/--window-lengths",
                                  "need one length per first step, the first step 0")
        if min(self.window_lengths) < 2:
            raise ValidationError("recurrent stage --window-lengths", "windows need at least 2 frames")

    def run_dir(self) -> Path:
        return motion_runs(self.out) / f"recurrent-{run_key(self)}"

    def window_length(self, step: int) -> int:
        return [n for first, n in zip(self.window_steps, self.window_lengths) if first <= step][-1]


def make_windows(bank: dict[tuple[int, int], TokenGroup], cfg: RecurrentStageConfig, step: int) -> dict:
    """The windows of ``step``, deterministic in (seed, step): one input size, ``frames_per_step // L`` windows of
    the curriculum's length L, each with its own stride, direction, mirroring and maybe a stop."""
    rng = np.random.default_rng([cfg.seed, step])
    L = cfg.window_length(step)
    B = max(1, cfg.frames_per_step // L)
    g, seq = _draw_sequences(bank, rng, B)
    lengths = g.lengths
    idx, mirror = [], (rng.random(B) < 0.5) if cfg.flip else np.zeros(B, bool)
    for i in range(B):
        n = int(lengths[seq[i]])
        stride = int(min(rng.integers(1, cfg.max_stride + 1), max(1, (n - 1) // (L - 1))))
        moves = np.ones(L - 1, dtype=np.int64)
        if rng.random() < cfg.still_share:
            j = int(rng.integers(0, L - 1))
            moves[j : j + int(rng.integers(1, L - j))] = 0  # the car waits, then goes on from where it stood
        offsets = stride * np.concatenate([[0], np.cumsum(moves)])
        start = int(rng.integers(0, max(1, n - offsets[-1])))
        f = g.starts[seq[i]] + np.minimum(start + offsets, n - 1)
        if rng.random() < cfg.backward_share:
            f = f[::-1]
        idx.append(f)
    idx = np.stack(idx)
    rel = rigid.invert(g.c2w[idx[:, :1]]) @ g.c2w[idx]
    rel = np.where(mirror[:, None, None, None], _FLIP @ rel @ _FLIP, rel)
    side = np.broadcast_to(mirror.astype(np.int64)[:, None], idx.shape)
    return {"tokens": torch.from_numpy(np.asarray(g.tokens[idx, side], dtype=np.float32)),
            "rel_c2w": torch.from_numpy(rel).float(), "pos": grid_positions(*g.grid), "grid": g.grid}


def recurrent_poses(model: Teacher, tokens: torch.Tensor, pos: torch.Tensor, grid: tuple[int, int],
                    chunk: int | None = None) -> torch.Tensor:
    """Pose tokens (B, L, D_dec) of windows of cached encoder tokens (B, L, N, C_enc) stepped through the teacher
    from its initial state; the gradient is cut every ``chunk`` frames (None: never)."""
    frames = (EncodedFrame(tokens=tokens[:, t], pos=pos, grid=grid) for t in range(tokens.shape[1]))
    return torch.stack([s.tokens.pose for s in stream(model, frames, tokens.shape[0], cut_every=chunk)], dim=1)


def window_loss(model: Teacher, batch: dict, cfg: RecurrentStageConfig, device: torch.device):
    """Step (frame to frame) and absolute (to the window's first frame) pose losses of one batch of windows."""

    z = recurrent_poses(model, batch["tokens"].to(device), batch["pos"].to(device), batch["grid"], cfg.chunk)
    pose = model.decode_pose(z.flatten(0, 1))["pose_enc"]
    gt = batch["rel_c2w"].to(device)
    absolute, parts = pair_pose_loss(pose, gt.flatten(0, 1), cfg.rotation_weight)
    rel_t, rel_r = relative_motion_errors(pose_to_matrix(pose).unflatten(0, z.shape[:2]), gt)
    total = cfg.step_weight * (rel_t + rel_r) + cfg.absolute_weight * absolute
    return total, {**parts, "loss": float(total.detach()), "abs": parts["loss"], "rel_t": float(rel_t.detach()),
                   "rel_r": float(rel_r.detach())}


@torch.no_grad()
def score_sequences(model: Teacher, group: TokenGroup, device: torch.device, late_from: int = 16) -> dict:
    """Whole sequences of cached tokens through the recurrent path: the correlation of decoded and true step
    lengths over the split, and the median motion ratio of the steps before and from frame ``late_from``."""

    was = model.training
    model.eval()
    pred, true, early, late = [], [], [], []
    pos = grid_positions(*group.grid)
    for s, e in zip(group.starts[:-1], group.starts[1:]):
        tokens = torch.from_numpy(np.asarray(group.tokens[s:e, 0], dtype=np.float32))[None].to(device)
        c2w = model.decode_pose(recurrent_poses(model, tokens, pos.to(device), group.grid)[0])["camera_pose"]
        p, t = step_lengths(c2w.double().cpu().numpy()), step_lengths(group.c2w[s:e])
        ratio = length_ratio(p, t)
        pred.append(p), true.append(t), early.append(ratio[: late_from - 1]), late.append(ratio[late_from - 1 :])
    model.train(was)
    pred, true = np.concatenate(pred), np.concatenate(true)

    def median(v):
        v = np.concatenate(v)
        return float(np.nanmedian(v)) if np.isfinite(v).any() else float("nan")

    corr = step_correlation(pred, true)
    return {"corr": corr, "ratio_early": median(early), "ratio_late": median(late)}


RECURRENT_METRICS = MetricsSpec(desc="teacher-recurrent", title="teacher recurrent stage", digits=5,
                                columns=("loss", "rel_t", "rel_r", "abs", "pose_t", "pose_q", "step_err", "grad_norm"),
                                plot=("loss", "rel_t", "pose_t"), bar=(("loss", "loss"), ("rel_t", "rel_t")))
RECURRENT_VAL = ("step", "fresh_k1", "fresh_k3", "seq_corr", "ratio_early", "ratio_late")


# The recurrent stage also trains the state's register tokens (the pair stage had no state of its own).
PAIR_PATH_RECURRENT = (*PAIR_PATH, "register_tokens")


def recurrent_teacher(cfg: RecurrentStageConfig) -> Teacher:
    """The init's teacher, with a fresh state of ``cfg.state_size`` tokens where that differs from the init's."""
    seed_rngs(cfg.seed)
    model = load_teacher(cfg.init, frozen=False)
    if cfg.state_size is None or cfg.state_size == model.config.state_size:
        return model
    fresh = Teacher(dataclasses.replace(model.config, state_size=cfg.state_size))
    kept = {k: v for k, v in model.state_dict().items() if not k.startswith("register_tokens")}
    fresh.load_state_dict(kept, strict=False)
    return fresh


def _recurrent_scores(model: Teacher, val_group: TokenGroup, device: torch.device) -> dict[str, float]:
    fresh = {k: step_correlation(*fresh_pair_steps(model, val_group, k)) for k in (1, 3)}
    seq = score_sequences(model, val_group, device)
    return {"fresh_k1": fresh[1], "fresh_k3": fresh[3], "seq_corr": seq["corr"], "ratio_early": seq["ratio_early"],
            "ratio_late": seq["ratio_late"]}


def train_recurrent_stage(cfg: RecurrentStageConfig, progress: bool = True, log=print) -> dict:
    """Train (or resume) the recurrent stage; returns the run folder, the weights and the last val scores."""
    return _train_on_tokens(
        cfg, "teacher recurrent stage", lambda: recurrent_teacher(cfg), PAIR_PATH_RECURRENT,
        make_batch=lambda bank, step: make_windows(bank, cfg, step),
        loss=lambda model, b, device: window_loss(model, b, cfg, device), metrics=RECURRENT_METRICS,
        val_fields=RECURRENT_VAL, scores=_recurrent_scores, progress=progress, log=log)

