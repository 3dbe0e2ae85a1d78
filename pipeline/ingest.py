"""The ``ingest-frames`` stage: dataset adapter -> validated Parquet manifest, written atomically.

Output: ``$FR3D_CACHE/manifests/dataset=<name>/split=<split>/part-0.parquet`` (hive partitions, so
``pyarrow.dataset.dataset(manifests_dir, partitioning="hive")`` reads them all) and, written last,
``dataset=<name>/_ingest.json`` with each split's input fingerprint and summary.

A split whose input fingerprint (adapter version + options + every input file's path, size and
mtime) matches the recorded one is not rebuilt. Any bad input raises ``ValidationError`` naming the
file and rule before anything is written, so the previous manifest stays intact.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from cache_schema import constants as C
from cache_schema.errors import ValidationError
from cache_schema.manifest import MANIFEST_SCHEMA_VERSION, records_to_table, validate_manifest, validate_records
from pipeline import paths
from pipeline.adapters.base import get_adapter
from pipeline.atomic import atomic_path, read_json, write_json

PART_FILE = "part-0.parquet"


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


def manifest_path(dataset: str, split: str, cache: Path | None = None) -> Path:
    return paths.manifest_split_dir(dataset, split, cache) / PART_FILE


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


def ingest_frames(
    dataset: str,
    root: Path | None = None,
    splits: list[str] | None = None,
    cache: Path | None = None,
    options: dict | None = None,
    force: bool = False,
    log=print,
) -> IngestSummary:
    """Build (or confirm up to date) the manifests of ``dataset`` under ``root``.

    Args:
        dataset: adapter name (``synthetic``, ``kitti``, ...).
        root: dataset root; default ``$FR3D_DATA/<dataset>``.
        splits: splits to ingest; default all the adapter finds.
        cache: cache root; default ``$FR3D_CACHE``.
        options: adapter options (enter the fingerprint).
        force: rebuild even if the fingerprint matches.
    """
    root = Path(root) if root is not None else paths.data_root() / dataset
    if not root.is_dir():
        raise ValidationError(str(root), f"dataset root for {dataset!r} does not exist")
    cache_dir = Path(cache) if cache is not None else paths.cache_root()
    derived = cache_dir / C.DERIVED_DIR / dataset
    adapter = get_adapter(dataset, root, derived_root=derived, **(options or {}))
    splits = list(splits) if splits else adapter.splits()
    if not splits:
        raise ValidationError(str(root), f"no splits found for dataset {dataset!r}")
    record_path = paths.manifest_dataset_dir(dataset, cache_dir) / C.INGEST_RECORD
    record = read_json(record_path) if record_path.is_file() else {"dataset": dataset, "splits": {}}
    summary = IngestSummary(dataset=dataset, root=str(root))
    for split in splits:
        t0 = time.perf_counter()
        fp = input_fingerprint(adapter, split)
        out = manifest_path(dataset, split, cache_dir)
        prev = record["splits"].get(split)
        if not force and prev and prev.get("fingerprint") == fp and out.is_file():
            s = SplitIngest(**{**prev, "status": "up to date"})
            log(f"ingest {dataset}/{split}: up to date, no work ({s.frames} frames)")
            summary.splits.append(s)
            continue
        result = adapter.scan(split)
        validate_records(result.records, root, check_files=True, derived_root=derived)
        table = records_to_table(result.records)
        meta = dict(table.schema.metadata or {})
        meta[C.META_DATASET_ROOT] = str(root).encode()
        meta[C.META_FINGERPRINT] = fp.encode()
        table = table.replace_schema_metadata(meta)
        with atomic_path(out) as tmp:
            pq.write_table(table, tmp, compression="zstd")
        n_seq, duration, fps = _split_stats(table)
        s = SplitIngest(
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
        record["splits"][split] = asdict(s)
        # Record each finished split at once, so a crash later does not redo it.
        write_json(record_path, record)
        log(f"ingest {dataset}/{split}: {s.frames} frames in {s.sequences} sequences "
            f"({time.perf_counter() - t0:.1f} s)")
        summary.splits.append(s)
    return summary


def load_manifest(dataset: str, split: str, cache: Path | None = None, check_files: bool = False) -> pa.Table:
    """Read and validate one split's manifest (schema version, rows; files too with ``check_files``)."""
    path = manifest_path(dataset, split, cache)
    if not path.is_file():
        raise ValidationError(str(path), f"no manifest for {dataset}/{split}; run `fr3d ingest --dataset {dataset}`")
    table = pq.read_table(path)
    root = (table.schema.metadata or {}).get(C.META_DATASET_ROOT, b"").decode()
    cache_dir = Path(cache) if cache is not None else paths.cache_root()
    try:
        validate_manifest(table, Path(root), check_files=check_files,
                          derived_root=cache_dir / C.DERIVED_DIR / dataset)
    except ValidationError as e:
        raise ValidationError(f"{path}: {e.where}", e.rule) from None
    return table


def dataset_root_of(table: pa.Table) -> Path:
    """The dataset root a manifest's relative paths refer to."""
    return Path((table.schema.metadata or {})[C.META_DATASET_ROOT].decode())
