"""Small helpers the adapter tests share: where shared/ is, reading what an adapter wrote."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from cache_schema.manifest import (
    records_to_table,
    resolve_path,
    table_to_records,
    validate_manifest,
    validate_records,
)

# CI keeps the shared reference folder beside the clone (../shared).
SHARED = Path(__file__).resolve().parents[3] / ".." / "shared"
REAL = SHARED / "real-samples"


def real_sample(*parts: str) -> Path:
    """A file or folder of shared/real-samples, or skip the test when shared/ is absent."""
    p = REAL.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"shared real samples not found at {p} (CI keeps shared/ beside the clone)")
    return p


def reference_file(name: str) -> Path:
    p = SHARED / "reference" / name
    if not p.exists():
        pytest.skip(f"shared reference file not found at {p} (CI keeps shared/ beside the clone)")
    return p


def read_depth(record_path: str, root: Path, derived: Path) -> np.ndarray:
    """Depth in metres of a manifest depth path (16-bit PNG, value / 256)."""
    v = cv2.imread(str(resolve_path(record_path, root, derived)), cv2.IMREAD_UNCHANGED)
    assert v is not None and v.dtype == np.uint16, record_path
    return v.astype(np.float64) / 256.0


def read_mask(record_path: str, root: Path, derived: Path) -> np.ndarray:
    v = cv2.imread(str(resolve_path(record_path, root, derived)), cv2.IMREAD_UNCHANGED)
    assert v is not None and v.dtype == np.uint8 and v.ndim == 2, record_path
    return v


def by_sequence(records) -> dict[str, list]:
    out: dict[str, list] = {}
    for r in records:
        out.setdefault(r.sequence_id, []).append(r)
    for rows in out.values():
        rows.sort(key=lambda r: r.frame_index)
    return out


def validate_all(records, root: Path, derived: Path | None = None) -> None:
    """Records validate with their files, and survive the Parquet manifest round trip (extras as JSON)."""
    assert records, "no records"
    validate_records(records, root, check_files=True, derived_root=derived)
    table = records_to_table(records)
    validate_manifest(table, root, check_files=True, derived_root=derived)
    back = table_to_records(table)
    assert [r.extras for r in back] == [r.extras for r in records]
