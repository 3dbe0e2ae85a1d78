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


def forward_warp_depth(depth: np.ndarray, K: np.ndarray, src_to_dst: np.ndarray,
                       K_dst: np.ndarray | None = None) -> np.ndarray:
    """The z-depth map seen from another camera: every pixel of ``depth`` (H, W; <= 0 or non-finite =
    no value) is moved into the destination camera by the rigid ``src_to_dst`` (4, 4; source camera
    coordinates -> destination camera coordinates) and splatted, with a z-buffer, onto the (up to) 2 x 2 pixel
    centres around where it lands. Pixels nothing lands on (disocclusions, the image border the camera moves
    towards) take the value of the nearest pixel something landed on, so the map is dense wherever any
    point lands in view; with none in view it is all zeros.

    The 2 x 2 footprint closes the one-pixel cracks a magnifying motion (driving forward) opens in a
    surface; the nearest-value fill is a plain stand-in for what a forecaster would have to inpaint.
    """
    from scipy.ndimage import distance_transform_edt

    H, W = depth.shape
    K_dst = K if K_dst is None else K_dst
    valid = np.isfinite(depth) & (depth > 0)
    pts = unproject(np.where(valid, depth, 0.0), K)[valid]  # (N, 3)
    moved = rigid.apply(src_to_dst, pts)
    uv, z = project(moved, K_dst)
    ok = np.isfinite(z) & (z > 1e-6) & np.isfinite(uv).all(-1)
    uv, z = uv[ok], z[ok]
    uv = np.where(np.abs(uv - np.round(uv)) < 1e-6, np.round(uv), uv)  # round-off must not spread a pixel
    # the pixel centres around each landing point: floor and ceil per axis (one pixel where it lands on a centre)
    idx, zs = [], []
    for u in (np.floor(uv[:, 0]), np.ceil(uv[:, 0])):
        for v in (np.floor(uv[:, 1]), np.ceil(uv[:, 1])):
            inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)
            idx.append(v[inside].astype(np.int64) * W + u[inside].astype(np.int64))
            zs.append(z[inside])
    idx, zs = np.concatenate(idx), np.concatenate(zs)
    order = np.lexsort((zs, idx))  # by pixel, nearest first: the z-buffer is each pixel's first entry
    first = np.unique(idx[order], return_index=True)[1]
    zbuf = np.full(H * W, np.inf)
    zbuf[idx[order][first]] = zs[order][first]
    zbuf = zbuf.reshape(H, W)
    hit = np.isfinite(zbuf)
    if not hit.any():
        return np.zeros((H, W))
    nearest = distance_transform_edt(~hit, return_distances=False, return_indices=True)
    return zbuf[nearest[0], nearest[1]]
