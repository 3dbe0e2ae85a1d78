"""The ``train-student`` stage: distil the teacher's token dynamics into the FR3D forecaster.

Run folder ``<out>/<variant>/<preset>-<key>`` (``out`` default ``$FR3D_CACHE/students``; ``key`` a hash of the
training config and of the token stores' identities, so another config or another teacher never reuses a
run, and the variants of one ``--out`` get a folder each)::

    config.json         the resolved StudentTrainConfig, the stores and their identities
    loss.csv, loss.png  step, lr, horizon, loss parts (training_run layout)
    checkpoints/        resumable: model.safetensors + training_state.pt (optimiser, step, RNGs, running means)
    student.safetensors the final weights (config, variant and teacher hash in the metadata)

Every step draws its global batch of windows from a generator seeded by (seed, step) and its horizon
from (seed, step, 1); data-parallel ranks take interleaved shares of that batch, so a resumed run, a
single process and N ranks with 1/N of the batch each all follow the same trajectory.

Autoregressive variants (A4, A6) train on windows of context + k frames, k drawn per window from
1..k_max with k_max growing from 1 to ``max_horizon`` over the first ``horizon_ramp`` of training: the
student first rolls k - 1 steps from the teacher's context without gradients, so the context of the
graded step holds k - 1 of its own predictions, as at test time.

The loop (schedule, accumulation, logging, checkpoints, RNG states, ctrl-C / SIGTERM) is
``pipeline.training.training_run``'s; one process at a time writes a run folder (``pipeline.infra.locks``, rank 0);
``device`` ("cpu", "cuda", "cuda:N") is not part of the key. Multi-process: ``torchrun --nproc_per_node N -m
pipeline.stages.train_student --config run.json`` (gloo on CPU; nccl on CUDA, one GPU per rank).
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import sys
from dataclasses import asdict
from functools import partial
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.nn.parallel import DistributedDataParallel

from fr3d_core.losses.distill import DistillLossWeights, channel_weights, depth_term, distill_loss
from fr3d_core.student.checkpoint import load_student, save_student
from fr3d_core.student.config import for_tokens, get_preset, get_variant
from fr3d_core.student.model import Forecaster
from pipeline.infra import paths
from pipeline.infra.atomic import write_json
from pipeline.infra.devices import resolve_device
from pipeline.infra.interrupts import Interrupted, sigterm_as_interrupt
from pipeline.infra.locks import hold_lock
from pipeline.infra.machine import usable_cores
from pipeline.training.concurrent_training import config_file, train_at_once
from pipeline.training.student_runs import (
    StudentTrainConfig,
    config_from_json,
    expand_variants,
    finished_run,
    planned_run,
    run_dir,
    run_key,
    schedule_config,
)
from pipeline.data.stores import resolve_stores
from pipeline.data.token_windows import TokenWindows, batch_indices, token_statistics
from pipeline.training.training_run import (
    seed_rngs,
    MetricsLog,
    MetricsSpec,
    TrainingLoop,
    configure_torch,
    resume_checkpoint,
)


def horizons_at(step: int, cfg: StudentTrainConfig, n: int | None = None) -> np.ndarray:
    """Rollout horizon k of each of ``step``'s global batch of windows (all 1 unless the variant trains
    autoregressively). Drawn per window, so every batch mixes short and long rollouts."""
    n = cfg.batch if n is None else n
    if not get_variant(cfg.variant).autoregressive or cfg.max_horizon <= 1:
        return np.ones(n, dtype=np.int64)
    if cfg.horizon_per not in ("window", "batch"):
        raise ValueError(f"horizon_per must be 'window' or 'batch', got {cfg.horizon_per!r}")
    ramp = max(1.0, cfg.horizon_ramp * cfg.steps)
    k_max = 1 + int((cfg.max_horizon - 1) * min(1.0, step / ramp))
    rng = np.random.default_rng([cfg.seed, step, 1])
    if cfg.horizon_per == "batch":
        return np.full(n, rng.integers(1, k_max + 1), dtype=np.int64)
    return rng.integers(1, k_max + 1, size=n)


# --------------------------------------------------------------------------------------------- steps


ROLLOUT_LOSSES = ("last", "all")


def _horizons(k, B: int, device) -> torch.Tensor:
    return torch.as_tensor(np.broadcast_to(np.asarray(k, dtype=np.int64), (B,)).copy(), device=device)


class GradedRollout(nn.Module):
    """The forecaster rolled out with gradients through its own predictions (``rollout_loss="all"``).

    One module call runs the whole rollout, so a DDP wrapper of it sees one forward per backward.
    """

    def __init__(self, model: Forecaster):
        super().__init__()
        self.model = model

    def forward(self, ctx_z: torch.Tensor, ctx_s: torch.Tensor, ks: torch.Tensor) -> list[tuple]:
        """Step j = 1..max(ks) of the windows with k >= j: (their rows, pose (b, C_z), spatial (b, h, w, C_s))."""
        rows = torch.arange(ctx_s.shape[0], device=ctx_s.device)
        out = []
        for j in range(1, int(ks.max()) + 1):
            keep = (ks[rows] >= j).nonzero().squeeze(1)
            rows, ctx_z, ctx_s = rows[keep], ctx_z[keep], ctx_s[keep]
            z, s = self.model.step(ctx_z, ctx_s)
            out.append((rows, z, s))
            ctx_z, ctx_s = torch.cat([ctx_z[:, 1:], z[:, None]], 1), torch.cat([ctx_s[:, 1:], s[:, None]], 1)
        return out


def window_loss(model: Forecaster, pose: torch.Tensor, spatial: torch.Tensor, k,
                weights: DistillLossWeights, forward=None, depth_of=None,
                rollout_loss: str = "last", mean_k: float | None = None,
                channels: torch.Tensor | None = None) -> tuple[torch.Tensor, dict]:
    """Loss of one batch of windows of horizon k (one int for the batch, or one per window (B,)).

    ``rollout_loss="last"``: roll k - 1 steps without gradients, then grade the prediction of frame N + k - 1.
    ``"all"``: grade every step of the k-step rollout, gradients through the fed-back predictions; the loss
    is the mean over all graded (window, step) pairs of the global batch: ``mean_k``, the mean horizon of
    the whole batch this one is a share of (a rank's, a micro-batch's), sets the denominator so that the
    shares' averaged gradients are the whole batch's (default: this batch's own mean).

    Args:
        model: the forecaster (its ``step`` runs the ungraded rollout).
        pose, spatial: (B, L, ...) teacher-space windows, L >= N + max(k).
        forward: the graded call, ``model`` or a DDP wrapper of it ("last"), :class:`GradedRollout` of
            ``model`` or a DDP wrapper of that ("all"); default: built here.
        depth_of: the frozen teacher's depth from teacher-space spatial tokens, for ``weights.depth_weight``.
        channels: weights of the spatial channels (``channel_weights``, for ``weights.encoder_weight``).
    """
    if rollout_loss not in ROLLOUT_LOSSES:
        raise ValueError(f"rollout_loss must be one of {ROLLOUT_LOSSES}, got {rollout_loss!r}")
    N = model.config.context
    ks = _horizons(k, spatial.shape[0], spatial.device)
    zp, sp = model.normalise(pose, spatial)
    if rollout_loss == "all":
        steps = (forward or GradedRollout(model))(zp[:, :N], sp[:, :N], ks)
        graded = [(pz, ps, zp[rows, N + j], sp[rows, N + j]) for j, (rows, pz, ps) in enumerate(steps)]
    else:
        graded = [_last_step(model, zp, sp, ks, forward or model)]
    n = spatial.shape[0] * (float(ks.float().mean()) if mean_k is None else mean_k) if rollout_loss == "all" \
        else spatial.shape[0]
    loss, parts = 0.0, {}
    for pz, ps, tz, ts_ in graded:
        part_loss, part = distill_loss(pz if model.config.pose_stream else None, ps, tz, ts_, weights, channels)
        if weights.depth_weight:
            # the heads read teacher-space tokens: undo the model's per-channel standardisation first
            d = depth_term(depth_of, *(s * model.spatial_std + model.spatial_mean for s in (ps, ts_)))
            part_loss = part_loss + weights.depth_weight * d
            part = {**part, "loss": float(part_loss.detach()), "depth": float(d.detach())}
        share = ps.shape[0] / n
        loss = loss + share * part_loss
        for key, v in part.items():
            parts[key] = parts.get(key, 0.0) + share * v
    return loss, parts


def _last_step(model: Forecaster, zp: torch.Tensor, sp: torch.Tensor, ks: torch.Tensor, forward) -> tuple:
    """(pose, spatial predictions, their targets) of step k after k - 1 ungraded steps."""
    N = model.config.context
    ctx_z, ctx_s = zp[:, :N], sp[:, :N]
    if int(ks.max()) > 1:
        ctx_z, ctx_s = ctx_z.clone(), ctx_s.clone()
        with torch.no_grad():
            for j in range(1, int(ks.max())):
                act = (ks > j).nonzero().squeeze(1)  # windows that still roll
                z, s = model.step(ctx_z[act], ctx_s[act])
                ctx_z[act] = torch.cat([ctx_z[act, 1:], z[:, None]], 1)
                ctx_s[act] = torch.cat([ctx_s[act, 1:], s[:, None]], 1)
    rows = torch.arange(zp.shape[0], device=zp.device)
    tgt_z, tgt_s = zp[rows, N + ks - 1], sp[rows, N + ks - 1]
    pred_z, pred_s = forward(torch.cat([ctx_z, tgt_z[:, None]], 1), torch.cat([ctx_s, tgt_s[:, None]], 1))
    return pred_z, pred_s, tgt_z, tgt_s


def _setup_distributed(device_name: str) -> tuple[int, int, torch.device]:
    """(rank, world size, device) of this process. Data-parallel ranks (torchrun sets WORLD_SIZE > 1) on
    CUDA each take GPU LOCAL_RANK and talk over nccl; on CPU over gloo."""
    device = resolve_device(device_name)
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and device.type == "cuda":
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
        torch.cuda.set_device(device)
    if world > 1 and not dist.is_initialized():
        backend = "nccl" if device.type == "cuda" else "gloo"
        if os.environ.get("TORCHELASTIC_USE_AGENT_STORE") == "True":
            dist.init_process_group(backend=backend, store=_attempt_store(world), rank=int(os.environ["RANK"]),
                                    world_size=world)
        else:
            dist.init_process_group(backend=backend)
    return (dist.get_rank() if dist.is_initialized() else 0), world, device


def _attempt_store(world: int) -> dist.Store:
    """torchrun's store, its keys prefixed with the restart count. Under ``--max-restarts`` with the plain
    store, restarted gloo ranks tried a peer address that no longer listened ("Gloo connectFullMesh failed
    ... Connection refused", or a hang) in 4 of 9 runs of tests/pipeline/stages/test_train_student_torchrun.py here, as
    if reading the killed attempt's keys; with the keys kept apart per attempt, 0 of 5."""
    from torch.distributed.constants import default_pg_timeout  # what torchrun's own rendezvous waits

    store = dist.TCPStore(os.environ["MASTER_ADDR"], int(os.environ["MASTER_PORT"]), world, is_master=False,
                          timeout=default_pg_timeout)
    return dist.PrefixStore(f"fr3d-attempt-{os.environ.get('TORCHELASTIC_RESTART_COUNT', '0')}", store)


def build_model(cfg: StudentTrainConfig, windows: TokenWindows, log=print) -> Forecaster:
    """The forecaster sized to the stores, initialised (seeded) or from ``cfg.init``, with token statistics."""
    variant = get_variant(cfg.variant)
    seed_rngs(cfg.seed)
    mcfg = for_tokens(cfg.preset, windows.token_attrs, variant, **cfg.model_overrides)
    model = Forecaster(mcfg)
    if cfg.init:
        init, _ = load_student(cfg.init)
        sd = init.state_dict()
        if sd["spatial_pos"].shape != model.spatial_pos.shape:  # another resolution: resize the 2D table
            h, w = mcfg.grid
            sd["spatial_pos"] = init._spatial_positions(h, w).reshape(h, w, -1).detach()
        missing, unexpected = model.load_state_dict(sd, strict=False)
        log(f"initialised from {cfg.init} (new: {missing}, dropped: {unexpected})")
    elif cfg.standardise:
        model.set_token_stats(**{k: torch.from_numpy(v) for k, v in token_statistics(windows).items()})
    return model


def _context(cfg: StudentTrainConfig) -> int:
    """Context frames N of the configured student."""
    return cfg.model_overrides.get("context", get_preset(cfg.preset).context)


def _micro_batches(windows: TokenWindows, cfg: StudentTrainConfig, rank: int, world: int, step: int) -> list:
    """This rank's share of ``step``'s global batch as ``accum`` micro-batches of (k (b,), pose (b, L, C_z),
    spatial (b, L, h, w, C_s)) numpy arrays, L = context + the micro-batch's longest horizon, and the global
    batch's mean horizon."""
    N = _context(cfg)
    idx = batch_indices(len(windows), cfg.batch, cfg.seed, step)[rank::world]
    ks_all = horizons_at(step, cfg)
    ks = ks_all[rank::world]
    return [(kp, *windows.read(part, N + int(kp.max())), float(ks_all.mean()))
            for part, kp in zip(np.array_split(idx, cfg.accum), np.array_split(ks, cfg.accum))]


def _mean_horizon(micro: list) -> dict[str, float]:
    return {"horizon": float(np.mean(np.concatenate([m[0] for m in micro])))}


def _metrics(cfg: StudentTrainConfig) -> MetricsSpec:
    v = get_variant(cfg.variant)
    return MetricsSpec(desc=f"train-student {v.name}", title=f"student {v.name} ({v.label})",
                       columns=("horizon", "loss", "spatial", "pose", *(("depth",) if cfg.loss.depth_weight else ()),
                                "grad_norm"),
                       plot=("loss", "spatial", "pose"), bar=(("loss", "loss"), ("k", "horizon")),
                       rate=("windows_per_s", cfg.batch))


def _write_config(run: Path, cfg: StudentTrainConfig, windows: TokenWindows, model: Forecaster) -> None:
    run.mkdir(parents=True, exist_ok=True)
    write_json(run / "config.json", {"config": asdict(cfg), "stores": [str(s) for s in windows.stores],
                                     "variant": asdict(get_variant(cfg.variant)),
                                     "model": model.config.to_dict(), "key": run_key(cfg, windows.attrs)})


def _weights_info(cfg: StudentTrainConfig, windows: TokenWindows) -> dict:
    """The metadata the weights files carry."""
    variant = get_variant(cfg.variant)
    return {"variant": variant.name, "label": variant.label,
            "teacher_weights_sha256": windows.token_attrs["weights_sha256"],
            "train": [str(s) for s in windows.stores], "steps": cfg.steps, "frame_stride": cfg.frame_stride,
            "step_s": cfg.frame_stride * windows.frame_interval_s(),
            **({"extra_strides": list(cfg.extra_strides)} if cfg.extra_strides else {})}


def _teacher_depth(windows: TokenWindows, teacher_weights: str | None, device: torch.device):
    """The frozen teacher's self-view depth of (B, h, w, C_s) teacher-space tokens, differentiable in them."""
    from pipeline.data.stores import frozen_teacher, store_teacher

    head = frozen_teacher(store_teacher(windows.token_attrs, teacher_weights), device).downstream_head
    return lambda spatial: head.self_pointmap(spatial)[0][..., 2]


def train_student(cfg: StudentTrainConfig, progress: bool = True, log=print) -> dict:
    """Train (or resume) one student; returns the run folder, final weights and the last logged losses.

    Raises:
        Interrupted: on ctrl-C / SIGTERM, with a checkpoint of the last completed step kept.
        LockedError: another process is training the same run.
    """
    rank, world, device = _setup_distributed(cfg.device)
    if cfg.batch % (world * cfg.accum):
        raise ValueError(f"batch {cfg.batch} must be divisible by ranks x accum = {world} x {cfg.accum}")
    configure_torch(cfg.threads)
    # One window set for every variant (long enough for the longest rollout), so ablations see the same data.
    stores = resolve_stores(cfg.train, cfg.teacher_weights)
    windows = TokenWindows(stores, max_length=_context(cfg) + cfg.max_horizon,
                           stride=(cfg.frame_stride, *cfg.extra_strides))
    run = run_dir(cfg, windows.attrs)
    # Rank 0 writes the run folder for all ranks (the others only read the checkpoint it resumes from).
    with hold_lock(run, "student training run") if rank == 0 else contextlib.nullcontext():
        return _train_in(run, cfg, windows, rank, world, device, progress, log)


def _train_in(run: Path, cfg: StudentTrainConfig, windows: TokenWindows, rank: int, world: int,
              device: torch.device, progress: bool, log) -> dict:
    """Build, resume and run the loop of one student in its run folder."""
    model = build_model(cfg, windows, log).to(device)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, betas=tuple(cfg.betas), weight_decay=cfg.weight_decay)
    state = resume_checkpoint(run, lambda p: model.load_state_dict(load_student(p)[0].state_dict()), opt, log)
    if rank == 0:
        _write_config(run, cfg, windows, model)
    info = _weights_info(cfg, windows)
    if cfg.rollout_loss not in ROLLOUT_LOSSES:
        raise ValueError(f"rollout_loss must be one of {ROLLOUT_LOSSES}, got {cfg.rollout_loss!r}")
    forward = GradedRollout(model) if cfg.rollout_loss == "all" else model
    if world > 1:
        forward = DistributedDataParallel(forward, device_ids=[device.index] if device.type == "cuda" else None)

    depth_of = _teacher_depth(windows, cfg.teacher_weights, device) if cfg.loss.depth_weight else None
    channels = None if cfg.loss.encoder_weight == 1.0 else channel_weights(
        model.config.spatial_dim, windows.attrs[0]["teacher_config"]["enc_dim"], cfg.loss.encoder_weight)

    def micro_loss(micro) -> tuple[torch.Tensor, dict]:
        k, pose, spatial, mean_k = micro
        return window_loss(model, torch.from_numpy(pose).to(device), torch.from_numpy(spatial).to(device), k,
                           cfg.loss, forward, depth_of, cfg.rollout_loss, mean_k, channels)

    loop = TrainingLoop(cfg, run, model, opt, partial(_micro_batches, windows, cfg, rank, world), micro_loss,
                        lambda p: save_student(model, p, info), _metrics(cfg), batch_stats=_mean_horizon,
                        prefetch=cfg.prefetch, ddp=forward if world > 1 else None, rank=rank)
    r = loop.train(state, run / "student.safetensors", progress, log)
    return {**r, "variant": get_variant(cfg.variant).name, "rank": rank, "world": world}


def launch_torchrun(cfg: StudentTrainConfig, nproc: int, log=print) -> dict:
    """Run ``train_student(cfg)`` on ``nproc`` data-parallel processes with torchrun; returns rank 0's summary."""
    import subprocess

    resolve_device(cfg.device)  # an absent GPU is one line here, not a traceback from every rank
    config = config_file(cfg)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={nproc}",
           "-m", "pipeline.stages.train_student", "--config", config]
    log("launching: " + " ".join(cmd))
    # The ranks' stderr (rank 0's progress bar, torchrun's messages, tracebacks) goes straight to ours as it is
    # written; stdout is kept for the summary line rank 0 prints last.
    proc = subprocess.run(cmd, check=False, stdout=subprocess.PIPE, text=True,
                          cwd=paths.REPO_ROOT)
    os.unlink(config)
    if proc.returncode:
        raise RuntimeError(f"torchrun failed ({proc.returncode}); its ranks' messages are above")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def train_variants(variants=("A6",), schedule: str = "demo", overrides: dict | None = None, nproc: int = 1,
                   progress: bool = True, log=print, at_once: int = 1, **fields) -> list[dict]:
    """Train each variant with one schedule (skipping finished runs); returns one summary per variant.

    ``at_once`` > 1 trains that many variants at the same time, one process each, the cores shared out as torch
    threads (``pipeline.training.concurrent_training``); ``nproc`` > 1 trains each variant on that many data-parallel
    ranks instead. The runs, their folders and their weights are the same either way."""
    cfgs = [schedule_config(v, schedule, **fields, **(overrides or {})) for v in expand_variants(variants)]
    return train_configs(cfgs, nproc=nproc, at_once=at_once, progress=progress, log=log)


def train_configs(cfgs: list[StudentTrainConfig], nproc: int = 1, at_once: int = 1, progress: bool = True,
                  log=print) -> list[dict]:
    """Train the runs of ``cfgs`` (skipping finished ones), up to ``at_once`` side by side or each on ``nproc``
    ranks; one summary per config, in order."""
    if at_once > 1 and nproc > 1:
        raise ValueError(f"train several variants at once (at_once={at_once}) or each on several ranks "
                         f"(nproc={nproc}), not both")
    out, pending = {}, []
    for i, cfg in enumerate(cfgs):
        done = finished_run(cfg)
        if done is not None:
            log(f"{cfg.variant}: already trained ({done})")
            out[i] = {"variant": cfg.variant, "weights": str(done), "run": str(done.parent), "steps": cfg.steps,
                      "skipped": True, "last": _last_logged(done.parent)}
        else:
            pending.append(i)
    if at_once > 1 and len(pending) > 1:
        trained = train_at_once([(cfgs[i], planned_run(cfgs[i])) for i in pending], at_once, progress=progress,
                                log=log)
    else:
        trained = [launch_torchrun(cfgs[i], nproc, log) if nproc > 1 else
                   train_student(cfgs[i], progress=progress, log=log) for i in pending]
    for i, r in zip(pending, trained):
        r.setdefault("last", _last_logged(Path(r["run"])))
        out[i] = r
    return [out[i] for i in range(len(cfgs))]


def _last_logged(run: Path) -> dict:
    rows = MetricsLog.read(run / "loss.csv")
    return {k: float(v) for k, v in rows[-1].items() if v not in ("", None)} if rows else {}


def _take_every_core() -> None:
    # usable_cores is imported with the module, not here: a handler that imports can land while the main
    # thread is half-way through importing pipeline.infra.machine ("partially initialized module")
    cores = usable_cores()
    if torch.get_num_threads() < cores:
        torch.set_num_threads(cores)
        # straight to the file descriptor: a print would raise "reentrant call" when the signal lands while
        # the main thread is writing to the buffered sys.stderr (a log line)
        os.write(sys.stderr.fileno(), f"now on {cores} torch threads\n".encode())  # concurrent_training.GREW


@contextlib.contextmanager
def _growing_on_usr1():
    """Within the block, SIGUSR1 (from a launcher of several runs, pipeline.training.concurrent_training: the others have
    finished) makes this run take every core; after it the signal is ignored. The launcher resends it until the
    run confirms, and at shutdown Python gives SIGUSR1 its default action back (death), so a late one would kill
    a finished run (tests/pipeline/training/test_concurrent_training.py)."""
    if not hasattr(signal, "SIGUSR1"):
        yield
        return
    signal.signal(signal.SIGUSR1, lambda *_: _take_every_core())
    try:
        yield
    finally:
        signal.signal(signal.SIGUSR1, signal.SIG_IGN)


def main(argv: list[str] | None = None) -> int:
    """``python -m pipeline.stages.train_student --config run.json`` (what torchrun launches on every rank)."""
    import argparse

    p = argparse.ArgumentParser(description="train one student from a JSON StudentTrainConfig (torchrun-ready)")
    p.add_argument("--config", required=True, help="JSON file with StudentTrainConfig fields")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (the launcher shows one)")
    args = p.parse_args(argv)
    rank0 = os.environ.get("RANK", "0") == "0"
    # Messages to stderr, which the launcher passes through as they come; stdout holds only the summary line.
    try:
        # SIGTERM (from a launcher) stops after the current step, as ctrl-C does
        with _growing_on_usr1(), sigterm_as_interrupt():
            r = train_student(config_from_json(args.config), progress=rank0 and not args.no_progress,
                              log=(lambda *a: print(*a, file=sys.stderr, flush=True)) if rank0 else (lambda *_: None))
    except Interrupted as e:  # a stop on purpose: one line, as `fr3d` gives it, not a traceback
        print(f"interrupted: {e}", file=sys.stderr, flush=True)
        return 2
    if dist.is_initialized():
        dist.destroy_process_group()
    if r["rank"] == 0:
        print(json.dumps({k: v for k, v in r.items() if k != "last"}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
