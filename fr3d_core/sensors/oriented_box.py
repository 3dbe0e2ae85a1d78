"""Oriented 3D boxes of annotated objects (Waymo, nuScenes, KITTI tracklets) and their image footprint.

A box is a pose ``T_ref_box`` (its centre and axes in some reference frame: x along the length, y along
the width, z up) and a size (length, width, height). The image footprint of a box is the set of pixels
whose viewing ray through the pixel centre meets the box in front of the camera. For a pinhole camera
that is exactly the convex hull of the projected corners, and it stays exact for boxes partly behind
the camera and for distorted lenses (the rays are undistorted first). Occlusion is not modelled: a box
hidden behind a wall still marks the wall's pixels.
"""

from __future__ import annotations

import numpy as np

from fr3d_core import rigid

_CORNER_SIGNS = np.array(
    [[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64
)


def box_pose(center, yaw: float) -> np.ndarray:
    """``T_ref_box`` (4, 4) of an upright box: centre (3,) and heading about +z (rad)."""
    return rigid.make(rigid.rot_z(yaw), np.asarray(center, dtype=np.float64))


def corners(T_ref_box: np.ndarray, size) -> np.ndarray:
    """The 8 corners (8, 3) in the reference frame."""
    half = 0.5 * np.asarray(size, dtype=np.float64)
    return rigid.apply(T_ref_box, _CORNER_SIGNS * half)


def points_inside(points: np.ndarray, T_ref_box: np.ndarray, size, margin: float = 0.0) -> np.ndarray:
    """Boolean (N,): which points (N, 3) of the reference frame lie inside the box (grown by ``margin``)."""
    local = rigid.apply(rigid.invert(T_ref_box), points)
    half = 0.5 * np.asarray(size, dtype=np.float64) + margin
    return np.all(np.abs(local) <= half, axis=-1)


def rays_hit(origin: np.ndarray, dirs: np.ndarray, half: np.ndarray, t_min: float) -> np.ndarray:
    """Slab test in the box frame: does ``origin + t * dirs`` (N, 3) meet the box for some t > t_min?"""
    lo_t = np.full(dirs.shape[0], t_min, dtype=np.float64)
    hi_t = np.full(dirs.shape[0], np.inf)
    for k in range(3):
        d = dirs[:, k]
        o = origin[k]
        parallel = d == 0.0
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (-half[k] - o) / d
            t2 = (half[k] - o) / d
        near = np.where(parallel, -np.inf, np.minimum(t1, t2))
        far = np.where(parallel, np.inf, np.maximum(t1, t2))
        if abs(o) > half[k]:  # a ray parallel to this slab from outside it never enters
            far = np.where(parallel, -np.inf, far)
        lo_t = np.maximum(lo_t, near)
        hi_t = np.minimum(hi_t, far)
    return hi_t >= lo_t


def footprint(rays_cam: np.ndarray, T_cam_box: np.ndarray, size, near: float = 0.1) -> np.ndarray:
    """Boolean image (H, W) of the pixels whose ray meets the box at camera depth > ``near``.

    Args:
        rays_cam: (H, W, 3) undistorted ray directions of the pixel centres in the camera frame, with
            z = 1 (so the ray parameter is the camera z).
        T_cam_box: (4, 4) box pose in the camera frame (OpenCV axes).
        size: (length, width, height).
    """
    H, W, _ = rays_cam.shape
    out = np.zeros((H, W), dtype=bool)
    half = 0.5 * np.asarray(size, dtype=np.float64)
    c = corners(T_cam_box, size)
    if np.all(c[:, 2] <= near):
        return out
    flat = rays_cam.reshape(-1, 3)
    if np.all(c[:, 2] > near):
        # Cheap pre-selection: the footprint lies inside the bounding rectangle of the projected
        # corners (in undistorted normalised coordinates the projection of a convex box is their hull).
        xn, yn = c[:, 0] / c[:, 2], c[:, 1] / c[:, 2]
        cand = np.flatnonzero(
            (flat[:, 0] >= xn.min())
            & (flat[:, 0] <= xn.max())
            & (flat[:, 1] >= yn.min())
            & (flat[:, 1] <= yn.max())
        )
    else:
        cand = np.arange(flat.shape[0])
    if cand.size == 0:
        return out
    T_box_cam = rigid.invert(T_cam_box)
    origin = T_box_cam[:3, 3]
    dirs = flat[cand] @ T_box_cam[:3, :3].T
    hit = rays_hit(origin, dirs, half, near)
    out.reshape(-1)[cand[hit]] = True
    return out


def pixel_rays(
    width: int, height: int, fx: float, fy: float, cx: float, cy: float, undistort_fn=None
) -> np.ndarray:
    """(H, W, 3) ray directions (z = 1) through the pixel centres of a camera.

    Args:
        undistort_fn: optional ``(xd, yd) -> (x, y)`` mapping distorted normalised coordinates to
            undistorted ones (see :func:`fr3d_core.sensors.distortion.undistort`).
    """
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    x = (u - cx) / fx
    y = (v - cy) / fy
    if undistort_fn is not None:
        x, y = undistort_fn(x, y)
    return np.stack([x, y, np.ones_like(x)], axis=-1)
