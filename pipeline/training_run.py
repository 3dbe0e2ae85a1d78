"""The on-disk layout every training stage shares: resumable checkpoints, a CSV metrics log, a loss plot.

    <run>/checkpoints/000500/{model.safetensors, training_state.pt}
    <run>/checkpoints/last -> 000500      relative symlink, switched atomically once a checkpoint is whole
    <run>/loss.csv, <run>/loss.png

``training_state.pt`` holds only tensors and plain containers and is read with
``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import csv
import os
import shutil
from collections.abc import Callable, Sequence
from pathlib import Path

import torch

from pipeline.atomic import atomic_path


def save_checkpoint(run: Path, step: int, write_model: Callable[[Path], None], state: dict, keep: int) -> Path:
    """Write ``checkpoints/<step>`` (model via ``write_model(path)``, ``state`` via torch.save), point
    ``last`` at it, and keep only the newest ``keep`` checkpoints."""
    ck_root = run / "checkpoints"
    target = ck_root / f"{step:06d}"
    with atomic_path(target) as tmp:
        tmp.mkdir()
        write_model(tmp / "model.safetensors")
        torch.save({**state, "step": step}, tmp / "training_state.pt")
    link = ck_root / "last"
    tmp_link = ck_root / ".last.tmp"
    if tmp_link.is_symlink():
        tmp_link.unlink()
    os.symlink(target.name, tmp_link)
    os.replace(tmp_link, link)
    for old in sorted(p for p in ck_root.iterdir() if p.name.isdigit())[:-keep]:
        shutil.rmtree(old)
    return target


def last_checkpoint(run: Path) -> tuple[Path, dict] | None:
    """(folder, training state) of the newest complete checkpoint, or None."""
    last = run / "checkpoints" / "last"
    if not last.exists():
        return None
    return last.resolve(), torch.load(last / "training_state.pt", weights_only=True)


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


class MetricsLog:
    """Append-only CSV of logged steps; on resume, rows after the checkpoint's step are dropped."""

    def __init__(self, path: Path, fields: Sequence[str], resume_step: int):
        self.path, self.fields = path, list(fields)
        rows = []
        if resume_step and path.exists():
            rows = [r for r in csv.DictReader(open(path)) if int(r["step"]) <= resume_step]
        with open(path, "w", newline="") as f:
            wr = csv.DictWriter(f, self.fields)
            wr.writeheader()
            wr.writerows(rows)

    def append(self, row: dict) -> None:
        with open(self.path, "a", newline="") as f:
            csv.DictWriter(f, self.fields).writerow({k: row.get(k, "") for k in self.fields})

    @staticmethod
    def read(path: Path) -> list[dict]:
        """The rows of a metrics CSV ([] if there is none)."""
        return list(csv.DictReader(open(path))) if Path(path).exists() else []


def plot_loss(csv_path: Path, png_path: Path, keys: Sequence[str], title: str, log_y: bool = True) -> None:
    """Loss curves of the given CSV columns against step, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = list(csv.DictReader(open(csv_path)))
    if not rows:
        return
    steps = [int(r["step"]) for r in rows]
    fig, ax = plt.subplots(figsize=(7, 4))
    for key in keys:
        vals = [float(r[key]) if r.get(key) not in (None, "", "nan") else float("nan") for r in rows]
        ax.plot(steps, vals, label=key, lw=1)
    if log_y:
        ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_title(title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    with atomic_path(png_path) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)
