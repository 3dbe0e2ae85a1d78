"""The evaluation's metric records per sequence and method, kept so that a re-run computes only what changed.

An entry is what one method scored on the windows of one sequence. Its key is a hash of everything those
records are computed from: the sequence's windows (context and future tokens, starts, stride, horizons) and
its GT (frames, depth, cameras, masks), the teacher's weights, the method (a student's config and weights; a
baseline's class and the source file it lives in), the scoring settings, the device type, and the source of
the code that turns them into records (``fr3d_core`` and ``pipeline/stages/evaluate.py``). So an entry can only be
found by a run that would compute the same records: a retrained student, a re-extracted store, a re-rendered
frame or an edit of that code each make new keys, and the old entries are simply never read again (no stale
entry is ever used; ``make clean-cache`` or deleting the folder frees them).

Why: an evaluation spends most of its time in the methods' forecasts and scores (docs/performance.md, "Evaluation:
the record cache"), and most re-runs change one student. With the entries, adding a student
to an evaluation costs that student alone, and the demo fills in the baselines and the shipped students while
its own students still train (``flows.demo``).

Files: ``$FR3D_CACHE/results/records/<k[:2]>/<k>.parquet`` (no pickle), written atomically, so two runs that
compute the same entry at once leave one whole file.
"""

from __future__ import annotations

import hashlib
import inspect
import json
from functools import lru_cache
from pathlib import Path

import numpy as np
import torch

from fr3d_core.teacher.checkpoint import weights_sha256
from pipeline.infra import paths
from pipeline.infra.atomic import atomic_path
from pipeline.infra.paths import REPO_ROOT

# columns a run attaches itself: its names for the data and the method, not part of what was computed
RUN_COLUMNS = ("dataset", "split", "method", "label", "role")


def _update(h, x) -> None:
    """Feed ``x`` into the hash with its type and shape, so that different values never feed the same bytes."""
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    if isinstance(x, np.ndarray):
        a = np.ascontiguousarray(x)
        h.update(f"nd{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    elif isinstance(x, dict):
        h.update(f"dict{len(x)}".encode())
        for k in sorted(x, key=str):
            _update(h, str(k))
            _update(h, x[k])
    elif isinstance(x, (list, tuple)):
        h.update(f"seq{len(x)}".encode())
        for v in x:
            _update(h, v)
    else:
        h.update(f"{type(x).__name__}:{x!r};".encode())


def digest(*parts) -> str:
    h = hashlib.sha256()
    for p in parts:
        _update(h, p)
    return h.hexdigest()


def _file_digest(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


@lru_cache(maxsize=1)
def code_digest() -> str:
    """The source of everything between a sequence's inputs and its records."""
    files = sorted((REPO_ROOT / "fr3d_core").rglob("*.py")) + [REPO_ROOT / "pipeline" / "stages" / "evaluate.py", Path(__file__)]
    return digest([(str(f.relative_to(REPO_ROOT)), _file_digest(f)) for f in files])


def method_digest(method) -> str:
    """What a method computes with: a student's config and weights, or a baseline's class and its source file
    (a baseline registered outside ``fr3d_core`` changes its key when its own file changes)."""
    model = getattr(method, "model", None)
    if isinstance(model, torch.nn.Module):
        config = getattr(model, "config", None)
        return digest("student", json.dumps(config.to_dict() if hasattr(config, "to_dict") else repr(config),
                                             sort_keys=True, default=str), weights_sha256(model))
    cls = type(method)
    source = inspect.getsourcefile(cls)
    return digest("baseline", cls.__module__, cls.__qualname__, method.id, _file_digest(source) if source else "")


def case_digest(case, teacher: str, settings: dict) -> str:
    """One sequence's windows and GT, the teacher's weights digest and the scoring settings."""
    w = case.windows
    windows = {k: getattr(w, k) for k in ("sequence", "starts", "ends", "steps", "stride", "ctx_pose", "ctx_spatial",
                                          "future_pose", "future_spatial", "ctx_c2w", "prev_c2w", "K", "c2w_gt",
                                          "depth_gt")}
    horizons = [(h.label, h.seconds, h.steps) for h in case.horizons]
    # the frames as a method reads them (CUT3R-Prompt), before the rounding the GT copy of them has had
    images = w.images(len(case.gt["rgb"]))
    return digest(code_digest(), teacher, settings, windows, images, dict(case.gt), horizons, case.static_camera)


class RecordCache:
    """Entries under one folder (default ``$FR3D_CACHE/results/records``)."""

    def __init__(self, root: Path | None = None):
        self.root = Path(root) if root is not None else paths.artefact("records")

    @staticmethod
    def key(case_key: str, method_key: str) -> str:
        return digest(case_key, method_key)

    def _path(self, key: str) -> Path:
        return self.root / key[:2] / f"{key}.parquet"

    def get(self, key: str, names: dict) -> list[dict] | None:
        """The entry's records with this run's ``names`` (dataset, split, method, label, role), or None."""
        import pyarrow.parquet as pq

        p = self._path(key)
        if not p.exists():
            return None
        # the columns in the order the evaluation makes them (pipeline.stages.evaluate.window_records)
        return [{"dataset": names["dataset"], "split": names["split"], "sequence": r["sequence"], "start": r["start"],
                 "method": names["method"], "label": names["label"], "role": names["role"], **r}
                for r in pq.read_table(p).to_pylist()]

    def put(self, key: str, records: list[dict]) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        if not records:  # an empty table has no schema to read back; such a case is cheap to recompute
            return
        table = pa.Table.from_pylist([{k: v for k, v in r.items() if k not in RUN_COLUMNS} for r in records])
        p = self._path(key)
        p.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(p) as tmp:
            pq.write_table(table, tmp)


class SplitEntries:
    """The entries of one split's evaluation: the keys of its methods under its teacher and settings; a case's
    entries are looked up with :meth:`find` and what was computed is kept with :meth:`keep`."""

    def __init__(self, cache: RecordCache | None, teacher: str, settings: dict, methods: dict[str, str]):
        self.cache, self.teacher, self.settings, self.methods = cache, teacher, settings, methods
        self._case: str | None = None

    @classmethod
    def of(cls, cfg, src, methods) -> SplitEntries:
        """For ``cfg`` (an EvalConfig; ``reuse=False``: nothing is found or kept) on ``src`` (its SplitSource)."""
        if not cfg.reuse:
            return cls(None, "", {}, {})
        settings = {"shape_instances": cfg.shape_instances, "min_instance_pixels": cfg.min_instance_pixels,
                    "device": src.device.type}
        return cls(RecordCache(), weights_sha256(src.teacher), settings, {m.id: method_digest(m) for m in methods})

    def find(self, case, methods, names: dict) -> dict[str, list[dict] | None]:
        """Method id -> its records on ``case`` from the cache (named for this run), or None to compute."""
        if self.cache is None:
            return {m.id: None for m in methods}
        self._case = case_digest(case, self.teacher, self.settings)
        return {m.id: self.cache.get(RecordCache.key(self._case, self.methods[m.id]),
                                     {**names, "method": m.id, "label": m.label, "role": m.role or ""})
                for m in methods}

    def keep(self, method, records: list[dict]) -> None:
        """Store the records just computed for ``method`` on the case of the last :meth:`find`."""
        if self.cache is not None:
            self.cache.put(RecordCache.key(self._case, self.methods[method.id]), records)
