"""Rigid transforms as 4x4 numpy arrays, ``T_a_b`` maps points from frame b into frame a.

Small helpers the dataset adapters share when they chain sensor calibrations and poses. Everything
batches over leading axes and works in float64 (float32 inputs are promoted, so that chains of
float32 calibrations do not lose the last digits of large world translations).
"""

from __future__ import annotations

import numpy as np

# OpenCV camera axes (x right, y down, z forward) expressed in a "x forward, y left, z up" camera
# frame such as Waymo's: x_cv = -y, y_cv = -z, z_cv = x. Columns are the OpenCV axes.
T_FLU_CV = np.array(
    [
        [0.0, 0.0, 1.0, 0.0],
        [-1.0, 0.0, 0.0, 0.0],
        [0.0, -1.0, 0.0, 0.0],
        [0.0, 0.0, 0.0, 1.0],
    ]
)


def make(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 transforms (..., 4, 4) from rotations (..., 3, 3) and translations (..., 3)."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    shape = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros(shape + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms (..., 4, 4), using R^T rather than a general inverse."""
    T = np.asarray(T, dtype=np.float64)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    return make(Rt, -(Rt @ T[..., :3, 3, None])[..., 0])


def apply(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply one 4x4 transform to points (..., 3)."""
    T = np.asarray(T, dtype=np.float64)
    return np.asarray(points, dtype=np.float64) @ T[:3, :3].T + T[:3, 3]


def rot_x(a) -> np.ndarray:
    """Rotations (..., 3, 3) about +x by angles ``a`` (rad)."""
    a = np.asarray(a, dtype=np.float64)
    c, s, o, z = np.cos(a), np.sin(a), np.ones_like(a), np.zeros_like(a)
    return np.stack([o, z, z, z, c, -s, z, s, c], axis=-1).reshape(a.shape + (3, 3))


def rot_y(a) -> np.ndarray:
    """Rotations (..., 3, 3) about +y by angles ``a`` (rad)."""
    a = np.asarray(a, dtype=np.float64)
    c, s, o, z = np.cos(a), np.sin(a), np.ones_like(a), np.zeros_like(a)
    return np.stack([c, z, s, z, o, z, -s, z, c], axis=-1).reshape(a.shape + (3, 3))


def rot_z(a) -> np.ndarray:
    """Rotations (..., 3, 3) about +z by angles ``a`` (rad)."""
    a = np.asarray(a, dtype=np.float64)
    c, s, o, z = np.cos(a), np.sin(a), np.ones_like(a), np.zeros_like(a)
    return np.stack([c, -s, z, s, c, z, z, z, o], axis=-1).reshape(a.shape + (3, 3))


def euler_zyx(roll, pitch, yaw) -> np.ndarray:
    """``Rz(yaw) @ Ry(pitch) @ Rx(roll)`` (..., 3, 3): the 3-2-1 convention of OXTS and Waymo poses."""
    return rot_z(yaw) @ rot_y(pitch) @ rot_x(roll)


def relative_to(T_ref: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Express poses ``T`` (..., 4, 4) in the frame of ``T_ref`` (4, 4): ``inv(T_ref) @ T``.

    Used to re-centre a sequence: world coordinates of Waymo or nuScenes are thousands of metres
    from the origin, which wastes float32 precision downstream.
    """
    return invert(T_ref) @ np.asarray(T, dtype=np.float64)


def orthonormality_error(T: np.ndarray) -> float:
    """max |R^T R - I| over a batch of transforms (a cheap sanity check of parsed matrices)."""
    R = np.asarray(T, dtype=np.float64)[..., :3, :3]
    return float(np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max())

def constant_velocity(c2w_context: np.ndarray, steps: int) -> np.ndarray:
    """Extrapolate camera-to-world poses (N >= 2, 4, 4) by repeating the last relative motion.

    Returns:
        (steps, 4, 4): pose k = last @ (inv(prev) @ last)^k.
    """
    c2w_context = np.asarray(c2w_context, dtype=np.float64)
    if len(c2w_context) < 2:
        raise ValueError("constant velocity needs two context poses")
    step = invert(c2w_context[-2]) @ c2w_context[-1]
    out, cur = [], c2w_context[-1]
    for _ in range(steps):
        cur = cur @ step
        out.append(cur)
    return np.stack(out)
