"""LiDAR points to a sparse z-depth image of one camera.

Pixel convention (the manifest's, OpenCV's): the centre of pixel (col, row) is at (u, v) = (col, row),
so a point lands in pixel ``floor(u + 0.5)``. Where several points land in one pixel the nearest wins
(the others are hidden behind it, or are parallax leaks from the LiDAR seeing around an edge the
camera cannot). Depth is z in the camera frame (not the Euclidean range).
"""

from __future__ import annotations

import numpy as np

from fr3d_core.sensors.distortion import RadialTangential, distort

# Points closer than this are dropped: the nuScenes devkit's default, and below any real camera's
# near range (LiDAR returns from the ego vehicle itself sit there).
DEFAULT_MIN_DEPTH_M = 1.0


def rasterize_nearest(
    cols: np.ndarray, rows: np.ndarray, depth: np.ndarray, width: int, height: int
) -> np.ndarray:
    """Sparse depth image (height, width) float32: the minimum ``depth`` per integer pixel, 0 elsewhere.

    Out-of-image pixels are ignored. ``np.minimum.at`` makes the result independent of point order
    (plain fancy assignment keeps an unspecified one of the duplicates).
    """
    cols = np.asarray(cols, dtype=np.int64)
    rows = np.asarray(rows, dtype=np.int64)
    inside = (cols >= 0) & (cols < width) & (rows >= 0) & (rows < height)
    buf = np.full(height * width, np.inf)
    np.minimum.at(buf, rows[inside] * width + cols[inside], np.asarray(depth, dtype=np.float64)[inside])
    buf[~np.isfinite(buf)] = 0.0
    return buf.reshape(height, width).astype(np.float32)


def project_points(
    points_cam: np.ndarray,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    distortion: RadialTangential | None = None,
    min_depth: float = DEFAULT_MIN_DEPTH_M,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Continuous pixel coordinates of camera-frame points (N, 3) in front of the camera.

    Returns:
        (u, v, z) of the kept points: z > ``min_depth`` and, with distortion, inside the range where
        the lens polynomial is trustworthy.
    """
    p = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
    p = p[p[:, 2] > min_depth]
    xn, yn, z = p[:, 0] / p[:, 2], p[:, 1] / p[:, 2], p[:, 2]
    if distortion is not None and not distortion.is_zero():
        xn, yn, ok = distort(xn, yn, distortion)
        xn, yn, z = xn[ok], yn[ok], z[ok]
    return fx * xn + cx, fy * yn + cy, z


def depth_image(
    points_cam: np.ndarray,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    width: int,
    height: int,
    distortion: RadialTangential | None = None,
    min_depth: float = DEFAULT_MIN_DEPTH_M,
    pixel_offset: int = 0,
) -> np.ndarray:
    """Sparse z-depth image (height, width) float32 of camera-frame points (N, 3), 0 = no point.

    Args:
        pixel_offset: added to the integer pixel index after rounding. 0 follows the manifest's pixel
            convention; -1 reproduces the widely used KITTI Eigen-split GT generator
            (monodepth2 ``generate_depth_map``), which mimics MATLAB's 1-based indexing.
    """
    u, v, z = project_points(points_cam, fx, fy, cx, cy, distortion, min_depth)
    cols = np.floor(u + 0.5).astype(np.int64) + pixel_offset
    rows = np.floor(v + 0.5).astype(np.int64) + pixel_offset
    return rasterize_nearest(cols, rows, z, width, height)
