"""Reading and writing the image files of the pipeline, with errors that name the file.

Depth PNGs use the KITTI depth-benchmark convention (uint16, metres = value / 256, 0 = invalid), so one
reader serves the synthetic world and KITTI ground truth.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from cache_schema import constants as C
from cache_schema.errors import ValidationError
from cache_schema.files import check_image_file

# Fixed PNG compression so identical pixels give identical bytes across runs.
_PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 3]


def _write_png(path: Path, img: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    ok, buf = cv2.imencode(".png", img, _PNG_PARAMS)
    if not ok:
        raise OSError(f"{path}: PNG encoding failed")
    path.write_bytes(buf.tobytes())


def _read(path: Path, flags: int) -> np.ndarray:
    # OpenCV decodes a truncated JPEG without an error (the missing rows come back grey), so the
    # container is checked first; it costs two small reads.
    check_image_file(path)
    img = cv2.imread(str(path), flags)
    if img is None:
        raise ValidationError(str(path), "cannot decode image (corrupt or truncated)")
    return img


def write_rgb(path: Path, rgb: np.ndarray) -> None:
    """Write an (H, W, 3) uint8 RGB image."""
    _write_png(Path(path), np.ascontiguousarray(rgb[..., ::-1]))


def read_rgb(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB."""
    return np.ascontiguousarray(_read(Path(path), cv2.IMREAD_COLOR)[..., ::-1])


def encode_depth(depth_m: np.ndarray) -> np.ndarray:
    """Metres (0 or non-finite = invalid) to uint16 PNG values; depths beyond the range become invalid."""
    d = np.where(np.isfinite(depth_m) & (depth_m > 0) & (depth_m < C.DEPTH_PNG_MAX_M), depth_m, 0.0)
    return np.round(d * C.DEPTH_PNG_SCALE).astype(np.uint16)


def write_depth(path: Path, depth_m: np.ndarray) -> None:
    _write_png(Path(path), encode_depth(depth_m))


def read_depth(path: Path) -> np.ndarray:
    """(H, W) float32 metres, 0 = invalid."""
    img = _read(Path(path), cv2.IMREAD_UNCHANGED)
    if img.dtype != np.uint16 or img.ndim != 2:
        raise ValidationError(str(path), f"depth PNG must be single-channel uint16, got {img.dtype} {img.shape}")
    return img.astype(np.float32) / C.DEPTH_PNG_SCALE


def write_mask(path: Path, mask: np.ndarray) -> None:
    _write_png(Path(path), (np.asarray(mask) > 0).astype(np.uint8) * 255)


def read_mask(path: Path) -> np.ndarray:
    """(H, W) bool, nonzero = set."""
    return _read(Path(path), cv2.IMREAD_UNCHANGED) > 0


def write_instances(path: Path, ids: np.ndarray) -> None:
    _write_png(Path(path), ids.astype(np.uint16))


def read_instances(path: Path) -> np.ndarray:
    img = _read(Path(path), cv2.IMREAD_UNCHANGED)
    if img.dtype != np.uint16:
        raise ValidationError(str(path), f"instance PNG must be uint16, got {img.dtype}")
    return img


def colourise_depth(depth_m: np.ndarray, max_depth: float = 80.0) -> np.ndarray:
    """(H, W) metres -> (H, W, 3) uint8 RGB (turbo on inverse depth, 2 m = red, max_depth = blue; invalid = black)."""
    valid = np.isfinite(depth_m) & (depth_m > 0)
    near = 2.0
    inv = 1.0 / np.clip(np.where(valid, depth_m, max_depth), near, max_depth)
    scaled = (inv - 1.0 / max_depth) / (1.0 / near - 1.0 / max_depth)  # 0 at max_depth, 1 at 2 m
    u8 = np.clip(np.sqrt(scaled) * 255.0, 0, 255).astype(np.uint8)  # sqrt spreads the far range
    rgb = cv2.applyColorMap(u8, cv2.COLORMAP_TURBO)[..., ::-1].copy()
    rgb[~valid] = 0
    return rgb


def write_panel(path: Path, rows: list[list[np.ndarray]]) -> None:
    """Write rows of equally sized (H, W, 3) uint8 tiles as one PNG (a quick-look figure)."""
    img = np.concatenate([np.concatenate(r, axis=1) for r in rows], axis=0)
    write_rgb(Path(path), img)
