"""What every training stage shares: the training loop, resumable checkpoints, a CSV metrics log, a loss plot.

    <run>/checkpoints/000500/{model.safetensors, training_state.pt}
    <run>/checkpoints/last -> 000500      relative symlink, switched atomically once a checkpoint is whole
    <run>/loss.csv, <run>/loss.png

``training_state.pt`` holds only tensors and plain containers (optimiser, step, the running means of the
metrics since the last logged row, every RNG state: torch CPU, CUDA, numpy, python; and what the trainer
adds) and is read with ``torch.load(weights_only=True)``. A run resumes from its newest complete checkpoint
by step number; ``last`` is a pointer for people, so a copy of a run without symlinks resumes as well.

A trainer builds its data, model and optimiser, then, holding the run folder's lock
(:func:`pipeline.infra.locks.hold_lock`), hands the loop callables::

    state = resume_checkpoint(run, load_model, optimizer)          # {} for a fresh run
    TrainingLoop(cfg, run, model, optimizer, make_batch, micro_loss, write_model, metrics).train(state, final)

The loop sets the learning rate (:class:`pipeline.training.schedules.LRSchedule`), accumulates gradients over the
step's micro-batches, clips, steps AdamW, logs, checkpoints, and on ctrl-C / SIGTERM keeps a checkpoint of
the last completed step and raises :class:`pipeline.infra.interrupts.Interrupted`. Its fault-suite kill points
(``pipeline.infra.faults``) are ``<stage>:after-step``, ``<stage>:checkpoint-before-rename``,
``<stage>:checkpoint-renamed``, ``<stage>:checkpoint-linked``, ``<stage>:loss-log-before-rename`` and
``<stage>:final-before-rename``, ``<stage>`` being ``train-teacher`` or ``train-student``.
"""

from __future__ import annotations

import contextlib
import csv
import math
import os
import random
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
import torch.distributed as dist
from tqdm import tqdm

from pipeline.infra.atomic import atomic_path, sweep_temporaries
from pipeline.infra.faults import fault_point
from pipeline.infra.interrupts import Interrupted, signals_held
from pipeline.training.schedules import LRSchedule
from pipeline.infra.read_ahead import ReadAhead

CHECKPOINTS = "checkpoints"
LAST = "last"
WEIGHTS_FILE = "model.safetensors"
STATE_FILE = "training_state.pt"


def save_checkpoint(run: Path, step: int, write_model: Callable[[Path], None], state: dict, keep: int,
                    stage: str = "train") -> Path:
    """Write ``checkpoints/<step>`` (model via ``write_model(path)``, ``state`` via torch.save), point
    ``last`` at it, and keep only the newest ``keep`` checkpoints (by step number). ``stage`` names the
    kill points."""
    ck_root = run / CHECKPOINTS
    target = ck_root / f"{step:06d}"
    with atomic_path(target, fault=f"{stage}:checkpoint") as tmp:
        tmp.mkdir()
        write_model(tmp / WEIGHTS_FILE)
        torch.save({**state, "step": step}, tmp / STATE_FILE)
    fault_point(f"{stage}:checkpoint-renamed")
    point_last(run)
    fault_point(f"{stage}:checkpoint-linked")
    prune_checkpoints(run, keep)
    return target


def point_last(run: Path) -> None:
    """Switch ``checkpoints/last`` atomically to the newest complete checkpoint (if there is one)."""
    found = checkpoints(run)
    if not found:
        return
    ck_root, name = run / CHECKPOINTS, found[-1][1].name
    link = ck_root / LAST
    if link.is_symlink() and os.readlink(link) == name:
        return
    if link.is_dir() and not link.is_symlink():
        shutil.rmtree(link)  # a copy without symlinks turned the pointer into a folder
    tmp_link = ck_root / ".last.tmp"
    if tmp_link.is_symlink():
        tmp_link.unlink()
    os.symlink(name, tmp_link)
    os.replace(tmp_link, link)


def checkpoints(run: Path) -> list[tuple[int, Path]]:
    """(step, folder) of the complete checkpoints of ``run``, oldest first. A checkpoint folder appears by
    rename once whole, so every numbered folder holding both files is complete."""
    ck_root = run / CHECKPOINTS
    if not ck_root.is_dir():
        return []
    found = [(int(p.name), p) for p in ck_root.iterdir()
             if p.name.isdigit() and (p / WEIGHTS_FILE).is_file() and (p / STATE_FILE).is_file()]
    return sorted(found)


def prune_checkpoints(run: Path, keep: int) -> None:
    """Keep the ``keep`` newest checkpoints by step number (a name sort would misorder steps past 999999);
    ``keep`` 0 keeps them all (the points of a learning curve, ``pipeline.studies.learning_curve``)."""
    if keep <= 0:
        return
    for _, old in checkpoints(run)[:-keep]:
        shutil.rmtree(old)


def last_checkpoint(run: Path) -> tuple[Path, dict] | None:
    """(folder, training state) of the newest complete checkpoint, or None."""
    found = checkpoints(run)
    if not found:
        return None
    folder = found[-1][1]
    return folder, torch.load(folder / STATE_FILE, weights_only=True)


def seed_rngs(seed: int) -> None:
    """Seed every RNG a run may draw from (torch on CPU and CUDA, numpy, python), so its checkpoints hold the
    same states whichever process writes them."""
    torch.manual_seed(seed)
    np.random.seed(seed)
    random.seed(seed)


def rng_state(device: torch.device) -> dict:
    """Every RNG state a training step may draw from (dropout on CPU or GPU, numpy, python), for a
    checkpoint; plain tensors and containers, so ``torch.load(weights_only=True)`` reads them."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    state = {"torch_rng": torch.get_rng_state(), "python_rng": random.getstate(),
             "numpy_rng": {"kind": kind, "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                           "has_gauss": int(has_gauss), "cached": float(cached)}}
    if device.type == "cuda":
        state["cuda_rng"] = torch.cuda.get_rng_state(device)
    return state


def restore_rng(state: dict, device: torch.device) -> None:
    """Set the RNG states :func:`rng_state` took (those a checkpoint lacks are left as they are)."""
    if "torch_rng" in state:
        torch.set_rng_state(state["torch_rng"])
    if "python_rng" in state:
        version, internal, gauss = state["python_rng"]
        random.setstate((version, tuple(internal), gauss))
    if "numpy_rng" in state:
        n = state["numpy_rng"]
        np.random.set_state((n["kind"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"],
                             n["cached"]))
    if device.type == "cuda" and "cuda_rng" in state:
        torch.cuda.set_rng_state(state["cuda_rng"], device)


class RunningMeans:
    """Means of logged values since the last :meth:`pop` (one row of the metrics log)."""

    def __init__(self):
        self._sum: dict[str, float] = {}
        self._n = 0

    def add(self, values: dict[str, float]) -> None:
        for k, v in values.items():
            self._sum[k] = self._sum.get(k, 0.0) + v
        self._n += 1

    def pop(self) -> dict[str, float]:
        out = {k: v / max(self._n, 1) for k, v in self._sum.items()}
        self._sum, self._n = {}, 0
        return out

    def state(self) -> dict:
        """The sums so far, for a checkpoint (a resumed run then logs the rows an uninterrupted one would)."""
        return {"sum": dict(self._sum), "n": self._n}

    @classmethod
    def from_state(cls, state: dict | None) -> RunningMeans:
        means = cls()
        if state:
            means._sum, means._n = dict(state["sum"]), int(state["n"])
        return means


class MetricsLog:
    """Append-only CSV of logged steps; on resume, rows after the checkpoint's step are dropped."""

    def __init__(self, path: Path, fields: Sequence[str], resume_step: int, fault: str | None = None):
        self.path, self.fields = path, list(fields)
        rows = []
        if resume_step and path.exists():
            # A row cut short by a crash has empty trailing fields: it is dropped with the later ones.
            rows = [r for r in MetricsLog.read(path)
                    if None not in r.values() and r["step"].isdigit() and int(r["step"]) <= resume_step]
        with atomic_path(path, fault) as tmp, open(tmp, "w", newline="") as f:  # never a truncated log
            wr = csv.DictWriter(f, self.fields)
            wr.writeheader()
            wr.writerows(rows)

    def append(self, row: dict) -> None:
        with open(self.path, "a", newline="") as f:
            csv.DictWriter(f, self.fields).writerow({k: row.get(k, "") for k in self.fields})

    @staticmethod
    def read(path: Path) -> list[dict]:
        """The rows of a metrics CSV ([] if there is none)."""
        if not Path(path).exists():
            return []
        with open(path, newline="") as f:
            return list(csv.DictReader(f))

    @staticmethod
    def wall_seconds(rows: Sequence[dict]) -> float:
        """Training time over every session of a run: each resume restarts the ``seconds`` clock, so the
        sessions' last rows are summed (the steps between a session's last row and its stop are not counted)."""
        total, last = 0.0, 0.0
        for r in rows:
            t = float(r["seconds"])
            if t < last:
                total += last
            last = t
        return total + last if rows else float("nan")


def _column(rows: Sequence[dict], key: str) -> list[float]:
    return [float(r[key]) if r.get(key) not in (None, "", "nan") else float("nan") for r in rows]


def plot_loss(csv_path: Path, png_path: Path, keys: Sequence[str], title: str, log_y: bool = True,
              val_csv: Path | None = None, val_keys: Sequence[str] = ()) -> None:
    """Loss curves of the given CSV columns against step, as a PNG; with ``val_csv``, a second panel of its
    ``val_keys`` (held-out scores) against the same steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = MetricsLog.read(csv_path)
    if not rows:
        return
    val = MetricsLog.read(val_csv) if val_csv is not None else []
    fig, axes = plt.subplots(1, 2 if val else 1, figsize=(12 if val else 7, 4), squeeze=False)
    ax = axes[0, 0]
    for key in keys:
        ax.plot([int(r["step"]) for r in rows], _column(rows, key), label=key, lw=1)
    if log_y:
        ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_title(title)
    ax.legend(fontsize=8)
    if val:
        right = axes[0, 1]
        for key in val_keys:
            right.plot([int(r["step"]) for r in val], _column(val, key), marker="o", ms=3, label=key)
        right.set_xlim(ax.get_xlim())
        right.set_xlabel("step")
        right.set_title(f"held out ({val_csv.name})")
        right.grid(alpha=0.3)
        right.legend(fontsize=8)
    fig.tight_layout()
    with atomic_path(png_path) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)


# --------------------------------------------------------------------------------------------- the loop


class LoopConfig(Protocol):
    """The fields of a training config the loop reads (both trainers' configs have them)."""

    steps: int
    lr: float
    warmup_steps: int
    min_lr_ratio: float
    grad_clip: float
    log_every: int
    checkpoint_every: int
    keep_checkpoints: int


@dataclass(frozen=True)
class MetricsSpec:
    """What a run shows and logs.

    ``columns`` are the ``loss.csv`` columns after step, lr and seconds (loss parts, ``grad_norm``, or what
    the trainer's ``batch_stats`` adds), written with ``digits`` decimals; ``rate`` (name, items per step)
    adds a throughput column; ``bar`` pairs progress-bar labels with metrics; ``plot`` lists loss.png's
    curves.
    """

    desc: str  # progress bar and messages, e.g. "train-teacher" or "train-student A6"
    title: str  # of the loss plot
    columns: tuple[str, ...]
    plot: tuple[str, ...]
    bar: tuple[tuple[str, str], ...] = (("loss", "loss"),)
    digits: int = 6
    rate: tuple[str, int] | None = None

    def fields(self) -> list[str]:
        return ["step", "lr", "seconds", *self.columns, *([self.rate[0]] if self.rate else [])]

    @property
    def stage(self) -> str:
        """The stage name (``desc``'s first word): the prefix of the loop's kill points."""
        return self.desc.split(" ", 1)[0]


def configure_torch(threads: int | None) -> None:
    """Process-wide torch settings of a training run."""
    if threads:
        torch.set_num_threads(threads)
    # Denormal floats (tiny activations and gradients late in training) are very slow on x86 CPUs.
    torch.set_flush_denormal(True)


def resume_checkpoint(run: Path, load_model: Callable[[Path], None], optimizer: torch.optim.Optimizer,
                      log=print) -> dict:
    """Load the newest complete checkpoint of ``run`` into the model (``load_model(weights_path)``) and the
    optimiser; returns its training state, {} when there is none. The loop restores the RNG states."""
    ck = last_checkpoint(run)
    if ck is None:
        return {}
    folder, state = ck
    load_model(folder / WEIGHTS_FILE)
    optimizer.load_state_dict(state["optimizer"])
    log(f"resuming from step {int(state['step'])}")
    return state


@dataclass
class _Progress:
    """Where a run stands: its last completed and last saved step, and what a checkpoint of it holds."""

    start: int
    means: RunningMeans
    csv: MetricsLog | None
    bar: tqdm
    done: int = 0
    saved: int = 0
    extra: dict = field(default_factory=dict)  # the trainer's extra state at the end of step ``done``
    last: dict = field(default_factory=dict)  # the last logged means
    t0: float = field(default_factory=time.perf_counter)


@dataclass
class TrainingLoop:
    """The optimisation loop both trainers run; the trainer supplies data, model and loss as callables.

    Step s: lr from the config's :class:`LRSchedule`; forward + backward of each of ``make_batch(s)``'s
    micro-batches (loss scaled by 1 / their number, so the gradient is that of their mean); grad-norm clip;
    optimiser step. Then the means of the loss parts go to the bar and, every ``log_every`` steps, to
    ``loss.csv``; every ``checkpoint_every`` steps and at the end a checkpoint is written.

    Args:
        make_batch: step -> this rank's micro-batches of the step, deterministic in the step (so a resumed run
            sees the batches an uninterrupted one would).
        micro_loss: micro-batch -> (loss tensor, float parts with "loss"); the loop calls backward.
        write_model: writes the weights to a path (checkpoints and the final file).
        extra_state: more checkpoint state, taken at the end of each step (the loop itself saves and restores
            every RNG state, :func:`rng_state`).
        batch_stats: the step's micro-batches -> more metrics (e.g. the mean rollout horizon).
        prefetch: batches made ahead on a background thread (0: made in the loop).
        ddp: the DistributedDataParallel wrapper of ``model`` when data-parallel (gradients all-reduced with
            the last micro-batch only); only ``rank`` 0 writes.
        on_checkpoint: called with the step after each checkpoint is written (rank 0), e.g. to score it.
        before_step: called with the step before its forward, e.g. to hold some weights for the first steps
            (deterministic in the step, so a resumed run trains what an uninterrupted one would).
    """

    cfg: LoopConfig
    run: Path
    model: torch.nn.Module
    optimizer: torch.optim.Optimizer
    make_batch: Callable[[int], Sequence[Any]]
    micro_loss: Callable[[Any], tuple[torch.Tensor, dict[str, float]]]
    write_model: Callable[[Path], None]
    metrics: MetricsSpec
    extra_state: Callable[[], dict] = dict
    batch_stats: Callable[[Sequence[Any]], dict[str, float]] | None = None
    prefetch: int = 0
    ddp: torch.nn.Module | None = None
    rank: int = 0
    on_checkpoint: Callable[[int], None] | None = None
    before_step: Callable[[int], None] | None = None

    def __post_init__(self):
        self.schedule = LRSchedule.of(self.cfg)

    def train(self, state: dict, final: Path, progress: bool = True, log=print) -> dict:
        """Run from the checkpoint ``state`` ({}: from step 0) to the last step, then write ``final`` and the
        loss plot. Returns run, weights, steps, last (the last logged means) and seconds.

        Raises:
            Interrupted: on ctrl-C / SIGTERM, after keeping a checkpoint of the last completed step.
        """
        start = int(state.get("step", 0))
        stage = self.metrics.stage
        if self.rank == 0:
            self._tidy()
        if state:
            restore_rng(state, self._device())
        csv_log = (MetricsLog(self.run / "loss.csv", self.metrics.fields(), start, fault=f"{stage}:loss-log")
                   if self.rank == 0 else None)
        p = _Progress(start, RunningMeans.from_state(state.get("running")), csv_log,
                      tqdm(total=self.cfg.steps, initial=start, desc=self.metrics.desc, unit="step",
                           disable=not progress or self.rank != 0), done=start, saved=start)
        self.model.train()
        batches = self._batches(start)
        try:
            for step, micro in batches:
                self._step(step, micro, p, log)
        except KeyboardInterrupt:
            raise self._stopped(p) from None
        finally:
            batches.close()
            p.bar.close()
        if self.rank == 0:
            with atomic_path(final, fault=f"{stage}:final") as tmp:
                self.write_model(tmp)
            plot_loss(self.run / "loss.csv", self.run / "loss.png", self.metrics.plot, self.metrics.title)
        return {"run": str(self.run), "weights": str(final), "steps": self.cfg.steps, "last": p.last,
                "seconds": time.perf_counter() - p.t0}

    def _tidy(self) -> None:
        """Finish what a killed run may have left half done: remove temporaries, point ``last`` at the newest
        checkpoint (a kill before the switch), remove checkpoints beyond ``keep`` (a kill before the
        pruning). The caller holds the run folder's lock."""
        sweep_temporaries(self.run)
        sweep_temporaries(self.run / CHECKPOINTS)
        point_last(self.run)
        prune_checkpoints(self.run, self.cfg.keep_checkpoints)

    def _device(self) -> torch.device:
        return next(self.model.parameters()).device

    def _batches(self, start: int):
        steps = range(start, self.cfg.steps)
        if self.prefetch:
            return ReadAhead(lambda: ((s, self.make_batch(s)) for s in steps), depth=self.prefetch,
                             name="fr3d-batches")
        return ((s, self.make_batch(s)) for s in steps)

    def _step(self, step: int, micro: Sequence[Any], p: _Progress, log) -> None:
        for g in self.optimizer.param_groups:
            g["lr"] = self.schedule.at(step)
        self.optimizer.zero_grad(set_to_none=True)
        if self.before_step is not None:
            self.before_step(step)
        parts = self._accumulate(micro)
        if not math.isfinite(parts["loss"]):
            raise FloatingPointError(f"{self.metrics.desc}: non-finite loss at step {step}: {parts}")
        gn = float(torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.cfg.grad_clip))
        with signals_held():
            self.optimizer.step()
            p.means.add({**parts, "grad_norm": gn, **(self.batch_stats(micro) if self.batch_stats else {})})
            p.done, p.extra = step + 1, {**rng_state(self._device()), **self.extra_state()}
            self._log(p, log)
        fault_point(f"{self.metrics.stage}:after-step")
        if p.done % self.cfg.checkpoint_every == 0 or p.done == self.cfg.steps:
            self._checkpoint(p)
            if dist.is_available() and dist.is_initialized():
                dist.barrier()

    def _accumulate(self, micro: Sequence[Any]) -> dict[str, float]:
        """Forward and backward of every micro-batch; the mean of their loss parts. Under DDP the gradients
        are all-reduced once, with the last micro-batch."""
        n, parts_sum = len(micro), {}
        for j, batch in enumerate(micro):
            hold = self.ddp is not None and j < n - 1
            with self.ddp.no_sync() if hold else contextlib.nullcontext():
                loss, parts = self.micro_loss(batch)
                (loss / n).backward()
            for k, v in parts.items():
                parts_sum[k] = parts_sum.get(k, 0.0) + v / n
        return parts_sum

    def _log(self, p: _Progress, log) -> None:
        """Advance the bar; every ``log_every`` steps a row of means (and every 10 rows a log line)."""
        p.bar.update(1)
        if p.done % self.cfg.log_every and p.done != self.cfg.steps:
            return
        spec, p.last = self.metrics, p.means.pop()
        elapsed = time.perf_counter() - p.t0
        p.bar.set_postfix({label: f"{p.last[key]:.4f}" for label, key in spec.bar})
        if p.csv is not None:
            row = {"step": p.done, "lr": f"{self.schedule.at(p.done - 1):.3e}", "seconds": f"{elapsed:.1f}",
                   **{k: f"{v:.{spec.digits}f}" for k, v in p.last.items()}}
            if spec.rate:
                row[spec.rate[0]] = f"{(p.done - p.start) * spec.rate[1] / elapsed:.1f}"
            p.csv.append(row)
        if p.done % (self.cfg.log_every * 10) == 0 and self.rank == 0:
            log(f"step {p.done}/{self.cfg.steps}: " + ", ".join(f"{k} {v:.4f}" for k, v in p.last.items()))

    def _checkpoint(self, p: _Progress) -> None:
        with signals_held():
            if self.rank == 0:
                state = {"optimizer": self.optimizer.state_dict(), "running": p.means.state(), **p.extra}
                save_checkpoint(self.run, p.done, self.write_model, state, self.cfg.keep_checkpoints,
                                self.metrics.stage)
            p.saved = p.done
        if self.on_checkpoint is not None and self.rank == 0:
            self.on_checkpoint(p.done)

    def _stopped(self, p: _Progress) -> Interrupted:
        """Keep the last completed step (unless a checkpoint has it already) and say how to go on."""
        if p.done > p.saved:
            self._checkpoint(p)
        kept = self.run / CHECKPOINTS / f"{p.saved:06d}"
        where = (f"checkpoint kept at {kept}; resume with the same command" if p.saved
                 else "no step completed, nothing kept; rerun the same command")
        return Interrupted(f"{self.metrics.desc} stopped after step {p.done} of {self.cfg.steps}; {where}")
