"""Helpers shared by the real-dataset adapters: derived files, manifest rows, image headers, parsed
numbers, gaps.

Derived files (projected LiDAR depth, rasterised motion masks, extracted JPEGs) are written atomically
under the adapter's ``derived_root`` and referred to as ``derived://<relative path>``.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from cache_schema import constants as C
from cache_schema.errors import ValidationError
from cache_schema.files import join_under
from cache_schema.manifest import FrameRecord
from pipeline.adapters.base import SkipRecord
from pipeline.infra.atomic import atomic_path

# Default speed above which an annotated object counts as moving (m/s), recorded in extras. Below
# ~0.5 m/s the annotation jitter of parked cars (nuScenes, KITTI tracklets) starts to read as motion.
DEFAULT_SPEED_THRESHOLD_MPS = 0.5


# --- derived files ------------------------------------------------------------------------------


def derived_uri(rel: str | Path) -> str:
    """The manifest path of a file under the derived root."""
    return C.DERIVED_PREFIX + Path(rel).as_posix()


def require_derived_root(adapter) -> Path:
    """The adapter's derived root, or a clear error when the caller gave none."""
    if adapter.derived_root is None:
        raise ValueError(
            f"the {adapter.name} adapter writes derived files (depth, masks); pass derived_root "
            f"($FR3D_CACHE/{C.DERIVED_DIR}/{adapter.name})"
        )
    return adapter.derived_root


def write_bytes(path: Path, data: bytes) -> None:
    with atomic_path(Path(path)) as tmp:
        tmp.write_bytes(data)


def encode_depth_png(depth_m: np.ndarray) -> bytes:
    """uint16 PNG in the KITTI depth-benchmark convention: value = round(m * 256), 0 = invalid.

    Depths beyond the encodable range (~256 m) are set invalid rather than clipped, so no pixel ever
    claims a wrong depth.
    """
    d = np.asarray(depth_m, dtype=np.float64)
    ok = np.isfinite(d) & (d > 0) & (d <= C.DEPTH_PNG_MAX_M)
    v = np.zeros(d.shape, dtype=np.uint16)
    v[ok] = np.clip(np.round(d[ok] * C.DEPTH_PNG_SCALE), 1, 65535).astype(np.uint16)
    okay, buf = cv2.imencode(".png", v)
    if not okay:  # pragma: no cover - cv2 only fails on unsupported arrays
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def write_depth_png(path: Path, depth_m: np.ndarray) -> None:
    """Write a depth image (metres, 0 = invalid) atomically as a 16-bit PNG."""
    write_bytes(path, encode_depth_png(depth_m))


def read_depth_png(path: Path) -> np.ndarray:
    """Depth in metres (float32, 0 = invalid) of a 16-bit depth PNG."""
    v = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if v is None or v.dtype != np.uint16 or v.ndim != 2:
        raise ValidationError(str(path), "not a single-channel 16-bit depth PNG")
    return v.astype(np.float32) / C.DEPTH_PNG_SCALE


def write_mask_png(path: Path, mask: np.ndarray) -> None:
    """Write a boolean mask atomically as an 8-bit PNG (255 = moving, 0 = static)."""
    okay, buf = cv2.imencode(".png", np.where(np.asarray(mask, dtype=bool), 255, 0).astype(np.uint8))
    if not okay:  # pragma: no cover
        raise RuntimeError("PNG encoding failed")
    write_bytes(path, buf.tobytes())


def derived_file(adapter, rel: str) -> Path:
    """Where a derived file goes. ``rel`` is built from names in the source data (scene names, camera
    channels), so one holding ``..`` or a leading ``/`` is refused before anything is written."""
    return join_under(require_derived_root(adapter), rel, f"{adapter.name}: derived file {rel!r}", "derived root")


def write_derived_depth(adapter, rel: str, depth_m: np.ndarray) -> str:
    """Write a depth image under the adapter's derived root; return its manifest path."""
    write_depth_png(derived_file(adapter, rel), depth_m)
    return derived_uri(rel)


def write_derived_mask(adapter, rel: str, mask: np.ndarray) -> str:
    """Write a motion mask under the adapter's derived root; return its manifest path."""
    write_mask_png(derived_file(adapter, rel), mask)
    return derived_uri(rel)


# --- manifest rows --------------------------------------------------------------------------------


def frame_record(
    adapter,
    split: str,
    sequence_id: str,
    frame_index: int,
    *,
    timestamp_ns: int,
    image_path: str,
    size: tuple[int, int],
    intrinsics,
    cam_to_world: np.ndarray,
    extras: dict,
    depth_path: str | None = None,
    motion_mask_path: str | None = None,
) -> FrameRecord:
    """One camera frame's manifest row, filled as every real-dataset adapter fills it.

    ``size`` is (width, height) and ``intrinsics`` (fx, fy, cx, cy) in pixels; ``depth_kind`` is
    ``sparse`` where there is a depth path (LiDAR or annotated maps), else ``none``.
    """
    width, height = size
    fx, fy, cx, cy = intrinsics
    return FrameRecord(
        dataset=adapter.name,
        split=split,
        sequence_id=sequence_id,
        frame_index=frame_index,
        timestamp_ns=timestamp_ns,
        image_path=image_path,
        width=width,
        height=height,
        fx=float(fx),
        fy=float(fy),
        cx=float(cx),
        cy=float(cy),
        cam_to_world=cam_to_world,
        depth_path=depth_path,
        depth_kind="sparse" if depth_path else "none",
        motion_mask_path=motion_mask_path,
        extras=extras,
    )


# --- image headers --------------------------------------------------------------------------------

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# JPEG start-of-frame markers (baseline, progressive, ...); C4, C8 and CC are other segments.
_JPEG_SOF = frozenset({0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF})


def jpeg_size(data: bytes, where: str) -> tuple[int, int]:
    """(width, height) from a JPEG's start-of-frame segment, without decoding the image."""
    if not data.startswith(b"\xff\xd8"):
        raise ValidationError(where, "not a JPEG (no SOI marker)")
    i = 2
    n = len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:
            raise ValidationError(where, f"corrupt JPEG (no marker at byte {i})")
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            i += 2
            continue
        seg_len = struct.unpack(">H", data[i + 2 : i + 4])[0]
        if marker in _JPEG_SOF:
            if i + 9 > n:
                break
            h, w = struct.unpack(">HH", data[i + 5 : i + 9])
            return int(w), int(h)
        i += 2 + seg_len
    raise ValidationError(where, "truncated JPEG (no start-of-frame segment)")


def image_size(path: Path, where: str | None = None) -> tuple[int, int]:
    """(width, height) of a PNG or JPEG file from its header."""
    where = where or str(path)
    try:
        with open(path, "rb") as f:
            head = f.read(32)  # a PNG's size sits in its first 24 bytes
            if head.startswith(b"\xff\xd8"):
                head += f.read(64 * 1024)  # a JPEG's frame header follows its EXIF/JFIF segments
    except FileNotFoundError:
        raise ValidationError(where, "file does not exist") from None
    if head.startswith(_PNG_SIGNATURE):
        if len(head) < 24 or head[12:16] != b"IHDR":
            raise ValidationError(where, "truncated PNG header")
        w, h = struct.unpack(">II", head[16:24])
        return int(w), int(h)
    if head.startswith(b"\xff\xd8"):
        try:
            return jpeg_size(head, where)
        except ValidationError:
            return jpeg_size(Path(path).read_bytes(), where)  # huge EXIF block before the frame header
    raise ValidationError(where, "not a PNG or JPEG file")


def check_jpeg_bytes(data: bytes, where: str) -> None:
    """Same cheap integrity check as :func:`cache_schema.files.check_image_file`, on bytes in memory."""
    if not data:
        raise ValidationError(where, "empty JPEG")
    if not data.startswith(b"\xff\xd8"):
        raise ValidationError(where, "not a JPEG (no SOI marker)")
    if b"\xff\xd9" not in data[-16:]:
        raise ValidationError(where, "truncated JPEG (no EOI marker at the end)")


# --- parsed numbers -------------------------------------------------------------------------------


def as_matrix(values, shape: tuple[int, ...], where: str, field: str) -> np.ndarray:
    """Numbers as a float64 array of ``shape``, or a ValidationError naming the field."""
    try:
        a = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValidationError(where, f"{field}: not numeric") from None
    if a.size != int(np.prod(shape)):
        raise ValidationError(where, f"{field}: expected {int(np.prod(shape))} numbers, got {a.size}")
    a = a.reshape(shape)
    if not np.all(np.isfinite(a)):
        raise ValidationError(where, f"{field}: non-finite values")
    return a


def check_rigid(T: np.ndarray, where: str, field: str, tol: float = 1e-4) -> np.ndarray:
    """A parsed 4x4 (or 3x4 padded) transform, checked to be rigid."""
    if T.shape == (3, 4):
        T = np.vstack([T, [0.0, 0.0, 0.0, 1.0]])
    R = T[:3, :3]
    err = np.abs(R.T @ R - np.eye(3)).max()
    if err > tol or np.linalg.det(R) < 0 or not np.allclose(T[3], [0, 0, 0, 1], atol=1e-6):
        raise ValidationError(where, f"{field}: not a rigid transform (|R^T R - I| = {err:.1e})")
    return T


def orthonormalize(T: np.ndarray) -> np.ndarray:
    """Nearest rigid transform (SVD of the rotation): float32 sources compose to ~1e-6 off orthonormal."""
    T = np.array(T, dtype=np.float64)
    U, _, Vt = np.linalg.svd(T[:3, :3])
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] *= -1
        R = U @ Vt
    T[:3, :3] = R
    return T


def load_json(path: Path, where: str | None = None):
    where = where or str(path)
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise ValidationError(where, "file does not exist") from None
    except json.JSONDecodeError as e:
        raise ValidationError(where, f"invalid JSON (line {e.lineno}: {e.msg})") from None


# --- sequences ------------------------------------------------------------------------------------


def clock_gaps(timestamps_ns, nominal_period_s: float, where: str, factor: float = 1.5) -> list[SkipRecord]:
    """SkipRecords for the gaps in a sorted timestamp series longer than ``factor`` x the nominal period.

    The frames are kept (a gap is missing source data, not a bad frame); the record tells a user that
    a fixed frame stride does not mean a fixed time stride across the gap.
    """
    ts = np.asarray(timestamps_ns, dtype=np.int64)
    out = []
    if ts.size < 2:
        return out
    dt = np.diff(ts) / 1e9
    for i in np.flatnonzero(dt > factor * nominal_period_s):
        missing = int(np.round(dt[i] / nominal_period_s)) - 1
        out.append(
            SkipRecord(
                where=f"{where}: after frame {i}",
                reason=f"clock gap of {dt[i]:.3f} s (about {missing} frame(s) missing at "
                f"{1 / nominal_period_s:g} Hz); frames kept, indices stay contiguous",
            )
        )
    return out


def split_folders(root: Path, is_split: Callable[[Path], bool]) -> list[str]:
    """Sorted names of the entries of ``root`` that ``is_split`` accepts; none where root is missing."""
    if not Path(root).is_dir():
        return []
    return sorted(p.name for p in Path(root).iterdir() if is_split(p))


def relpath(path: Path, root: Path) -> str:
    """Path relative to the dataset root, POSIX style (manifest paths are portable).

    Not resolved: datasets are often symlinked into the data root, and the manifest must keep the
    path under the root rather than the link's target.
    """
    return Path(path).relative_to(Path(root)).as_posix()
