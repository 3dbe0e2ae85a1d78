"""Focal length from a camera-frame pointmap (the checkpoint has no intrinsics head).

Principal point fixed at (W // 2, H // 2), fx = fy = f. Minimises sum_i |p_i - f a_i| over pixels, with
p_i the centred integer pixel coordinates and a_i = (X/Z, Y/Z), by Weiszfeld-style iteratively
reweighted least squares. A negative solution (rays pointing away from their pixels) is clipped to 0, as the
official post-processing does (``min_focal`` 0).
"""

from __future__ import annotations

import torch
from torch import Tensor


def estimate_focal(pts3d: Tensor, iters: int = 10) -> Tensor:
    """Per-image focal length in pixels.

    Args:
        pts3d: (B, H, W, 3) points in the camera frame (OpenCV axes).
        iters: reweighting iterations after the least-squares start.

    Returns:
        (B,) float32 focal lengths, >= 0.
    """
    B, H, W, _ = pts3d.shape
    pts3d = pts3d.float().reshape(B, H * W, 3)
    v, u = torch.meshgrid(
        torch.arange(H, device=pts3d.device, dtype=torch.float32),
        torch.arange(W, device=pts3d.device, dtype=torch.float32),
        indexing="ij",
    )
    px, py = (u - W // 2).reshape(1, -1), (v - H // 2).reshape(1, -1)  # (1, HW) centred pixels
    # x and y are kept apart: reductions over a trailing axis of size 2 are slow on CPU.
    # Points at Z = 0 give inf/nan rays; zero them so they pull towards neither side.
    ax, ay = (pts3d[..., :2] / pts3d[..., 2:]).nan_to_num(nan=0.0, posinf=0.0, neginf=0.0).unbind(-1)
    a_p = ax * px + ay * py  # (B, HW)
    a_a = ax * ax + ay * ay
    focal = a_p.mean(1) / a_a.mean(1)
    for _ in range(iters):
        f = focal[:, None]
        weight = torch.hypot(px - f * ax, py - f * ay).clamp(min=1e-8).reciprocal()
        focal = (weight * a_p).mean(1) / (weight * a_a).mean(1)
    return focal.clamp(min=0)


def intrinsics_from_focal(focal: Tensor, height: int, width: int) -> Tensor:
    """(B,) focal -> (B, 3, 3) K = [[f, 0, W // 2], [0, f, H // 2], [0, 0, 1]]."""
    K = torch.zeros(*focal.shape, 3, 3, dtype=focal.dtype, device=focal.device)
    K[..., 0, 0] = focal
    K[..., 1, 1] = focal
    K[..., 0, 2] = width // 2
    K[..., 1, 2] = height // 2
    K[..., 2, 2] = 1
    return K
