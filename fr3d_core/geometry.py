"""Camera geometry in OpenCV conventions (x right, y down, z forward; pixel centres at integers).

All functions are numpy and batch over leading axes. Rigid transforms live in ``fr3d_core.rigid``.
"""

from __future__ import annotations

import numpy as np

from fr3d_core import rigid


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def pixel_grid(height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Integer pixel coordinates (u, v), each (H, W)."""
    v, u = np.mgrid[0:height, 0:width]
    return u.astype(np.float64), v.astype(np.float64)


def unproject(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera-frame points (H, W, 3) from a z-depth map (H, W) and intrinsics K (3, 3)."""
    u, v = pixel_grid(*depth.shape)
    x = (u - K[0, 2]) / K[0, 0] * depth
    y = (v - K[1, 2]) / K[1, 1] * depth
    return np.stack([x, y, depth], axis=-1)


def project(points: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (..., 2) and z (...) of camera-frame points (..., 3)."""
    z = points[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * points[..., 0] / z + K[0, 2]
        v = K[1, 1] * points[..., 1] / z + K[1, 2]
    return np.stack([u, v], axis=-1), z


def relative_to_first(c2w: np.ndarray) -> np.ndarray:
    """Express poses (N, 4, 4) in the first pose's frame (so pose 0 becomes the identity)."""
    return rigid.relative_to(c2w[0], c2w)
