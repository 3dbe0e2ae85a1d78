"""The ``ingest-frames`` stage: dataset adapter -> validated Parquet manifest, written atomically.

Output: ``$FR3D_CACHE/manifests/dataset=<name>/split=<split>/part-0.parquet`` (hive partitions, so
``pyarrow.dataset.dataset(manifests_dir, partitioning="hive")`` reads them all) and, written last,
``dataset=<name>/_ingest.json`` with each split's input fingerprint and summary.

A split whose input fingerprint (adapter version + options + every input file's path, size and
mtime) matches the recorded one is not rebuilt. Any bad input raises ``ValidationError`` naming the
file and rule before anything is written, so the previous manifest stays intact. One run at a time
ingests a dataset (the lock ``dataset=<name>/_ingest.json.lock``); a run killed at any point leaves whole
files only, and the next run removes its temporaries and finishes the work. Kill points of the fault suite:
``ingest:scanned``, ``ingest:manifest-before-rename``, ``ingest:manifest-renamed``,
``ingest:record-before-rename``, ``ingest:after-split``.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from cache_schema import constants as C
from cache_schema.errors import ValidationError
from cache_schema.manifest import (
    MANIFEST_SCHEMA_VERSION,
    records_to_table,
    validate_records,
)
from pipeline.infra import paths
from pipeline.adapters.base import DatasetAdapter
from pipeline.adapters.registry import get_adapter
from pipeline.infra.atomic import atomic_path, read_json, sweep_temporaries, write_json
from pipeline.infra.faults import fault_point
from pipeline.infra.locks import hold_lock
from pipeline.data.manifests import manifest_path


@dataclass
class IngestConfig:
    """Settings of the stage; ``fr3d ingest``'s flags and the ``ingest-frames`` flow's parameters are these
    fields (same names, same defaults; tests/test_stage_settings.py walks them). The cache root is not a
    setting: the later stages read manifests from $FR3D_CACHE, so only tests point a run elsewhere
    (``ingest_frames``'s ``cache``)."""

    dataset: str = "synthetic"  # dataset adapter
    root: str | None = None  # dataset root (None: $FR3D_DATA/<dataset>)
    splits: tuple[str, ...] | None = None  # only these splits (None: every split the adapter finds)
    # adapter options, e.g. {"camera": "FRONT"}; they enter the input fingerprint, so changing one rebuilds
    options: dict[str, Any] | None = None
    force: bool = False  # rebuild even when the inputs are unchanged

    def root_dir(self) -> Path:
        # "" (an empty form field) means the default too
        return Path(self.root).absolute() if self.root else paths.data_root() / self.dataset


@dataclass
class SplitIngest:
    split: str
    status: str  # "built" or "up to date"
    sequences: int
    frames: int
    duration_s: float  # summed over sequences
    fps: float  # median frame rate
    skipped: list[dict] = field(default_factory=list)
    fingerprint: str = ""
    path: str = ""


@dataclass
class IngestSummary:
    dataset: str
    root: str
    splits: list[SplitIngest] = field(default_factory=list)

    def lines(self) -> list[str]:
        out = [f"{self.dataset} ({self.root})"]
        for s in self.splits:
            out.append(
                f"  {s.split:<10} {s.status:<11} {s.sequences:>5} sequences {s.frames:>7} frames "
                f"{s.duration_s:>8.1f} s  {s.fps:>5.1f} fps  skipped {len(s.skipped)}"
            )
            for sk in s.skipped[:10]:
                out.append(f"      skipped {sk['where']}: {sk['reason']}")
            if len(s.skipped) > 10:
                out.append(f"      ... and {len(s.skipped) - 10} more skipped")
        return out


def input_fingerprint(adapter, split: str) -> str:
    """Hash of what determines a split's manifest: adapter identity and options, and its input files."""
    h = hashlib.sha256()
    h.update(json.dumps({"adapter": adapter.name, "version": adapter.version, "options": adapter.options,
                         "schema": MANIFEST_SCHEMA_VERSION}, sort_keys=True, default=str).encode())
    for f in adapter.input_files(split):
        try:
            st = f.stat()
        except FileNotFoundError:
            raise ValidationError(str(f), "file does not exist") from None
        h.update(f"{f.relative_to(adapter.root)}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
    return h.hexdigest()


def _split_stats(table: pa.Table) -> tuple[int, float, float]:
    seq = np.asarray(table.column(C.COL_SEQUENCE).to_pylist())
    ts = np.asarray(table.column(C.COL_TIMESTAMP).to_numpy())
    n_seq, duration, dts = 0, 0.0, []
    for s in np.unique(seq):
        t = np.sort(ts[seq == s])
        n_seq += 1
        duration += (t[-1] - t[0]) / 1e9 if len(t) > 1 else 0.0
        dts.append(np.diff(t))
    d = np.concatenate(dts) if dts else np.array([])
    fps = float(1e9 / np.median(d)) if len(d) else 0.0
    return n_seq, duration, fps


@dataclass
class _Target:
    """What a run ingests: the checked root, the adapter over it and where its outputs go."""

    root: Path
    derived: Path  # where the adapter writes what it derives (projected LiDAR depth, motion masks)
    adapter: DatasetAdapter
    splits: list[str]
    record_path: Path  # the dataset's _ingest.json


def _open_target(cfg: IngestConfig, cache_dir: Path) -> _Target:
    """Check the root, make the adapter and settle the splits (all the adapter finds unless named)."""
    root = cfg.root_dir()
    if not root.is_dir():
        raise ValidationError(str(root), f"dataset root for {cfg.dataset!r} does not exist")
    derived = cache_dir / C.DERIVED_DIR / cfg.dataset
    adapter = get_adapter(cfg.dataset, root, derived_root=derived, **(cfg.options or {}))
    splits = list(cfg.splits) if cfg.splits else adapter.splits()
    if not splits:
        raise ValidationError(str(root), f"no splits found for dataset {cfg.dataset!r}")
    record = paths.manifest_dataset_dir(cfg.dataset, cache_dir) / C.INGEST_RECORD
    return _Target(root, derived, adapter, splits, record)


def _build_split(target: _Target, split: str, fp: str, out: Path) -> SplitIngest:
    """Scan and validate one split (raising before anything is written), then write its manifest
    atomically."""
    result = target.adapter.scan(split)
    validate_records(result.records, target.root, check_files=True, derived_root=target.derived)
    table = records_to_table(result.records)
    meta = dict(table.schema.metadata or {})
    meta[C.META_DATASET_ROOT] = str(target.root).encode()
    meta[C.META_FINGERPRINT] = fp.encode()
    table = table.replace_schema_metadata(meta)
    fault_point("ingest:scanned")
    with atomic_path(out, fault="ingest:manifest") as tmp:
        pq.write_table(table, tmp, compression="zstd")
    fault_point("ingest:manifest-renamed")
    n_seq, duration, fps = _split_stats(table)
    return SplitIngest(
        split=split,
        status="built",
        sequences=n_seq,
        frames=table.num_rows,
        duration_s=round(duration, 3),
        fps=round(fps, 3),
        skipped=[asdict(k) for k in result.skipped],
        fingerprint=fp,
        path=str(out),
    )


def ingest_frames(
    cfg: IngestConfig | str = IngestConfig.dataset,
    *,
    cache: Path | None = None,
    log=print,
    **settings,
) -> IngestSummary:
    """Build (or confirm up to date) the manifests of a dataset.

    ``cfg`` is an :class:`IngestConfig`, or the dataset name with the other fields as keywords
    (``ingest_frames("synthetic", splits=["val"])``). ``cache``: cache root, default ``$FR3D_CACHE``.
    """
    if not isinstance(cfg, IngestConfig):
        cfg = IngestConfig(dataset=cfg, **settings)
    elif settings:
        raise TypeError(f"ingest_frames: settings {sorted(settings)} given beside a config")
    cache_dir = Path(cache) if cache is not None else paths.cache_root()
    target = _open_target(cfg, cache_dir)
    with hold_lock(target.record_path, f"ingest of {cfg.dataset}"):
        return _ingest_splits(cfg, target, cache_dir, log)


def _ingest_splits(cfg: IngestConfig, target: _Target, cache_dir: Path, log) -> IngestSummary:
    """Build each split whose inputs changed (the caller holds the dataset's lock)."""
    dataset = cfg.dataset
    sweep_temporaries(target.record_path.parent)
    for split in target.splits:
        sweep_temporaries(manifest_path(dataset, split, cache_dir).parent)
    record = read_json(target.record_path) if target.record_path.is_file() else {"dataset": dataset, "splits": {}}
    summary = IngestSummary(dataset=dataset, root=str(target.root))
    for split in target.splits:
        t0 = time.perf_counter()
        fp = input_fingerprint(target.adapter, split)
        out = manifest_path(dataset, split, cache_dir)
        prev = record["splits"].get(split)
        if not cfg.force and prev and prev.get("fingerprint") == fp and out.is_file():
            s = SplitIngest(**{**prev, "status": "up to date"})
            log(f"ingest {dataset}/{split}: up to date, no work ({s.frames} frames)")
            summary.splits.append(s)
            continue
        log(f"ingest {dataset}/{split}: scanning {target.root} ...")  # a large split takes minutes
        s = _build_split(target, split, fp, out)
        record["splits"][split] = asdict(s)
        # Record each finished split at once, so a crash later does not redo it.
        write_json(target.record_path, record, fault="ingest:record")
        fault_point("ingest:after-split")
        log(f"ingest {dataset}/{split}: {s.frames} frames in {s.sequences} sequences "
            f"({time.perf_counter() - t0:.1f} s)")
        summary.splits.append(s)
    return summary
