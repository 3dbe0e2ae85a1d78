"""The frame manifest: one row per camera frame, shared by every dataset.

Schema (pyarrow), version ``MANIFEST_SCHEMA_VERSION``:

=================  ==========================  ===============================================
column             type                        meaning
=================  ==========================  ===============================================
dataset            string                      adapter name (``synthetic``, ``kitti``, ...)
split              string                      ``train``, ``val``, ``zs-wide``, ...
sequence_id        string                      unique within (dataset, split); a plain name
frame_index        int32                       0..n-1 within the sequence, contiguous
timestamp_ns       int64                       strictly increasing within the sequence
image_path         string                      relative to the dataset root (no ``..``)
width, height      int32                       of the stored image, pixels
fx, fy, cx, cy     float64                     pinhole intrinsics of the stored image, pixels
cam_to_world       fixed_size_list<f64, 16>    4x4 row-major, OpenCV camera axes (x right,
                                               y down, z forward); world fixed per sequence
depth_path         string, nullable            relative; null iff depth_kind == "none"
depth_kind         string                      ``dense`` | ``sparse`` | ``none``
motion_mask_path   string, nullable            relative; nonzero = moving
instance_path      string, nullable            relative; uint16 ids, 0 = background
extras             string (JSON object)        dataset-specific fields
=================  ==========================  ===============================================

Pixel convention: the centre of pixel (u, v) is at integer coordinates (u, v), as in OpenCV.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Iterable

import numpy as np
import pyarrow as pa

from cache_schema import constants as C
from cache_schema.errors import ValidationError
from cache_schema.files import check_image_file, join_under

MANIFEST_SCHEMA_VERSION = "1.0"

MANIFEST_SCHEMA = pa.schema(
    [
        pa.field(C.COL_DATASET, pa.string(), nullable=False),
        pa.field(C.COL_SPLIT, pa.string(), nullable=False),
        pa.field(C.COL_SEQUENCE, pa.string(), nullable=False),
        pa.field(C.COL_FRAME, pa.int32(), nullable=False),
        pa.field(C.COL_TIMESTAMP, pa.int64(), nullable=False),
        pa.field(C.COL_IMAGE, pa.string(), nullable=False),
        pa.field(C.COL_WIDTH, pa.int32(), nullable=False),
        pa.field(C.COL_HEIGHT, pa.int32(), nullable=False),
        pa.field(C.COL_FX, pa.float64(), nullable=False),
        pa.field(C.COL_FY, pa.float64(), nullable=False),
        pa.field(C.COL_CX, pa.float64(), nullable=False),
        pa.field(C.COL_CY, pa.float64(), nullable=False),
        pa.field(C.COL_C2W, pa.list_(pa.float64(), 16), nullable=False),
        pa.field(C.COL_DEPTH, pa.string(), nullable=True),
        pa.field(C.COL_DEPTH_KIND, pa.string(), nullable=False),
        pa.field(C.COL_MOTION, pa.string(), nullable=True),
        pa.field(C.COL_INSTANCE, pa.string(), nullable=True),
        pa.field(C.COL_EXTRAS, pa.string(), nullable=False),
    ],
    metadata={C.META_SCHEMA_VERSION: MANIFEST_SCHEMA_VERSION.encode()},
)

# Orthonormality tolerance: float64 poses composed from float32 sources (Waymo ships float32)
# are orthonormal to ~1e-6; 1e-4 leaves headroom without letting a scaled rotation through.
ROTATION_TOL = 1e-4


@dataclass
class FrameRecord:
    """One manifest row. ``cam_to_world`` is a 4x4 array (or 16 numbers, row-major)."""

    dataset: str
    split: str
    sequence_id: str
    frame_index: int
    timestamp_ns: int
    image_path: str
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    cam_to_world: Any
    depth_path: str | None = None
    depth_kind: str = "none"
    motion_mask_path: str | None = None
    instance_path: str | None = None
    extras: dict = field(default_factory=dict)

    def where(self) -> str:
        return f"{self.dataset}/{self.split}/{self.sequence_id}/frame {self.frame_index}"

    def c2w(self) -> np.ndarray:
        return np.asarray(self.cam_to_world, dtype=np.float64).reshape(4, 4)

    def intrinsics(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


def records_to_table(records: Iterable[FrameRecord]) -> pa.Table:
    """Build a manifest table (with schema metadata) from records."""
    cols: dict[str, list] = {f.name: [] for f in fields(FrameRecord)}
    for r in records:
        for f in fields(FrameRecord):
            v = getattr(r, f.name)
            if f.name == C.COL_C2W:
                v = np.asarray(v, dtype=np.float64).reshape(16).tolist()
            elif f.name == C.COL_EXTRAS:
                v = json.dumps(v, sort_keys=True)
            cols[f.name].append(v)
    return pa.Table.from_pydict(cols, schema=MANIFEST_SCHEMA)


def table_to_records(table: pa.Table) -> list[FrameRecord]:
    """The inverse of :func:`records_to_table` (partition columns may come back as dictionaries)."""
    table = table.select([f.name for f in MANIFEST_SCHEMA]).cast(MANIFEST_SCHEMA)
    out = []
    for row in table.to_pylist():
        row[C.COL_C2W] = np.asarray(row[C.COL_C2W], dtype=np.float64).reshape(4, 4)
        row[C.COL_EXTRAS] = json.loads(row[C.COL_EXTRAS])
        out.append(FrameRecord(**row))
    return out


def check_version_compatibility(found: str | None, where: str) -> None:
    """A different major version is an error; an older minor one is readable."""
    if found is None:
        raise ValidationError(where, "no manifest schema version in the Parquet metadata")
    if found.split(".")[0] != MANIFEST_SCHEMA_VERSION.split(".")[0]:
        raise ValidationError(
            where, f"manifest schema version {found} is incompatible with this code ({MANIFEST_SCHEMA_VERSION})"
        )


def _check_record(r: FrameRecord) -> None:
    w = r.where()
    if r.width <= 0 or r.height <= 0:
        raise ValidationError(w, f"image size must be positive, got {r.width}x{r.height}")
    for name in ("fx", "fy"):
        v = getattr(r, name)
        if not (math.isfinite(v) and v > 0):
            raise ValidationError(w, f"intrinsic {name} must be finite and positive, got {v}")
    for name in ("cx", "cy"):
        if not math.isfinite(getattr(r, name)):
            raise ValidationError(w, f"intrinsic {name} must be finite, got {getattr(r, name)}")
    m = np.asarray(r.cam_to_world, dtype=np.float64)
    if m.size != 16:
        raise ValidationError(w, f"cam_to_world must have 16 numbers, got {m.size}")
    m = m.reshape(4, 4)
    if not np.all(np.isfinite(m)):
        raise ValidationError(w, "cam_to_world has non-finite values (NaN or inf)")
    if not np.allclose(m[3], [0, 0, 0, 1], atol=1e-9):
        raise ValidationError(w, f"cam_to_world last row must be [0 0 0 1], got {m[3].tolist()}")
    rot = m[:3, :3]
    err = np.abs(rot.T @ rot - np.eye(3)).max()
    if err > ROTATION_TOL or np.linalg.det(rot) < 0:
        raise ValidationError(
            w, f"cam_to_world rotation is not orthonormal with det +1 (|R^T R - I| = {err:.2e})"
        )
    if r.depth_kind not in C.DEPTH_KINDS:
        raise ValidationError(w, f"depth_kind must be one of {C.DEPTH_KINDS}, got {r.depth_kind!r}")
    if (r.depth_kind == "none") != (r.depth_path is None):
        raise ValidationError(w, "depth_path must be null exactly when depth_kind is 'none'")
    if not isinstance(r.extras, dict):
        raise ValidationError(w, "extras must be a JSON object")
    # Sequence ids name folders of derived files, token stores and results.
    if not r.sequence_id or "/" in r.sequence_id or r.sequence_id in (".", ".."):
        raise ValidationError(w, f"sequence_id {r.sequence_id!r} must be a plain name (no '/', not '.' or '..')")
    for rel in (r.image_path, r.depth_path, r.motion_mask_path, r.instance_path):
        if rel is not None:
            resolve_path(rel, Path("."), Path("."), where=w)  # lexical: no file is touched


def resolve_path(path: str, dataset_root: Path, derived_root: Path | None = None, where: str | None = None) -> Path:
    """Turn a manifest path into a file path: ``derived://x`` -> derived_root/x, else dataset_root/path.

    A path that would leave its root (absolute, or with ``..``) is a ValidationError naming ``where``
    (default: the path itself), never another dataset's file.
    """
    where = where or path
    if path.startswith(C.DERIVED_PREFIX):
        if derived_root is None:
            raise ValueError(f"{path}: a derived path needs derived_root")
        return join_under(derived_root, path[len(C.DERIVED_PREFIX):], where, "derived root")
    return join_under(dataset_root, path, where)


def validate_records(
    records: list[FrameRecord],
    dataset_root: Path | None = None,
    check_files: bool = True,
    derived_root: Path | None = None,
) -> None:
    """Validate manifest rows; raise :class:`ValidationError` naming the frame and rule broken.

    Rules: positive intrinsics and size, finite poses with orthonormal rotations, valid depth kind,
    plain sequence ids, paths that stay under their root (relative, no ``..``), frame_index 0..n-1
    contiguous without duplicates and timestamps strictly increasing per sequence, and, with ``check_files``, every referenced file present under ``dataset_root``
    (images also checked for truncation; ``derived://`` paths under ``derived_root``).
    """
    by_seq: dict[tuple[str, str, str], list[FrameRecord]] = {}
    for r in records:
        _check_record(r)
        by_seq.setdefault((r.dataset, r.split, r.sequence_id), []).append(r)
    for (ds, sp, seq), rows in by_seq.items():
        rows = sorted(rows, key=lambda r: r.frame_index)
        for i, r in enumerate(rows):
            if i > 0 and r.frame_index == rows[i - 1].frame_index:
                raise ValidationError(r.where(), f"duplicate frame_index {r.frame_index} in {ds}/{sp}/{seq} "
                                                 f"(two rows for one frame)")
            if r.frame_index != i:
                raise ValidationError(
                    r.where(), f"frame_index must run 0..n-1 without gaps in {ds}/{sp}/{seq}, expected {i}"
                )
            if i > 0 and r.timestamp_ns <= rows[i - 1].timestamp_ns:
                raise ValidationError(
                    r.where(),
                    f"timestamps must increase strictly within a sequence "
                    f"({r.timestamp_ns} after {rows[i - 1].timestamp_ns})",
                )
    if check_files:
        if dataset_root is None:
            raise ValueError("check_files needs dataset_root")
        for r in records:
            check_image_file(resolve_path(r.image_path, dataset_root, derived_root),
                             where=f"{r.where()}: {r.image_path}")
            for rel in (r.depth_path, r.motion_mask_path, r.instance_path):
                if rel is None:
                    continue
                path = resolve_path(rel, dataset_root, derived_root, where=f"{r.where()}: {rel}")
                if path.suffix.lower() in (".png", ".jpg", ".jpeg"):
                    check_image_file(path, where=f"{r.where()}: {rel}")
                elif not path.is_file():
                    raise ValidationError(f"{r.where()}: {rel}", "file does not exist")


def validate_manifest(
    table: pa.Table,
    dataset_root: Path | None = None,
    check_files: bool = True,
    derived_root: Path | None = None,
) -> None:
    """Validate a manifest table: schema and version first, then every row (see validate_records)."""
    meta = table.schema.metadata or {}
    v = meta.get(C.META_SCHEMA_VERSION)
    check_version_compatibility(v.decode() if v else None, "manifest")
    missing = [f.name for f in MANIFEST_SCHEMA if f.name not in table.column_names]
    if missing:
        raise ValidationError("manifest", f"missing columns {missing}")
    for f in MANIFEST_SCHEMA:
        col = table.schema.field(f.name)
        t = col.type
        if pa.types.is_dictionary(t):
            t = t.value_type
        if not t.equals(f.type) and not (pa.types.is_string(f.type) and pa.types.is_large_string(t)):
            raise ValidationError("manifest", f"column {f.name} has type {col.type}, expected {f.type}")
        if not f.nullable and table.column(f.name).null_count:
            raise ValidationError("manifest", f"column {f.name} has nulls but is required")
    validate_records(table_to_records(table), dataset_root, check_files, derived_root)


def record_dict(r: FrameRecord) -> dict:
    """A JSON-friendly dict of a record (for logs and summaries)."""
    d = asdict(r)
    d[C.COL_C2W] = np.asarray(r.cam_to_world).reshape(16).tolist()
    return d
