"""A split's frame manifest (what the ingest stage writes): where it lies, its input fingerprint, its rows.

``$FR3D_CACHE/manifests/dataset=<name>/split=<split>/part-0.parquet``; every stage that reads frames starts here.
"""

from __future__ import annotations

from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from cache_schema import constants as C
from cache_schema.errors import ValidationError
from cache_schema.manifest import validate_manifest
from pipeline.infra import paths

PART_FILE = "part-0.parquet"


def manifest_path(dataset: str, split: str, cache: Path | None = None) -> Path:
    return paths.manifest_split_dir(dataset, split, cache) / PART_FILE


def manifest_fingerprint(dataset: str, split: str, cache: Path | None = None) -> str:
    """The input fingerprint a split's manifest was built from (what keys the runs trained on it), read from
    its Parquet metadata without reading the rows."""
    path = manifest_path(dataset, split, cache)
    if not path.is_file():
        raise ValidationError(str(path), f"no manifest for {dataset}/{split}; run `fr3d ingest --dataset {dataset}`")
    fp = (pq.read_schema(path).metadata or {}).get(C.META_FINGERPRINT)
    if fp is None:
        raise ValidationError(str(path), "no input fingerprint in the manifest metadata; rerun `fr3d ingest --force`")
    return fp.decode()


def load_manifest(dataset: str, split: str, cache: Path | None = None, check_files: bool = False) -> pa.Table:
    """Read and validate one split's manifest (schema version, rows; files too with ``check_files``)."""
    path = manifest_path(dataset, split, cache)
    if not path.is_file():
        raise ValidationError(str(path), f"no manifest for {dataset}/{split}; run `fr3d ingest --dataset {dataset}`")
    try:
        table = pq.read_table(path)
    except pa.ArrowInvalid:
        raise ValidationError(str(path), "not a readable Parquet file (truncated or corrupt?); rebuild it with "
                                         f"`fr3d ingest --dataset {dataset} --force`") from None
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
