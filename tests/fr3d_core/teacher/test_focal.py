"""Focal estimation from a camera-frame pointmap."""

from __future__ import annotations

import torch

from fr3d_core.teacher.focal import estimate_focal, intrinsics_from_focal


def _unproject(depth: torch.Tensor, f: float) -> torch.Tensor:
    """(B, H, W) depth -> (B, H, W, 3) points, principal point (W // 2, H // 2), integer pixels."""
    _, H, W = depth.shape
    v, u = torch.meshgrid(
        torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij"
    )
    x = (u - W // 2) / f * depth
    y = (v - H // 2) / f * depth
    return torch.stack([x, y, depth], dim=-1)


def test_recovers_a_known_focal():
    torch.manual_seed(0)
    depth = torch.rand(2, 48, 64) * 8 + 2
    f = estimate_focal(_unproject(depth, 300.0))
    torch.testing.assert_close(f, torch.full((2,), 300.0), rtol=1e-4, atol=0)


def test_robust_to_outliers_and_zero_depth():
    torch.manual_seed(1)
    depth = torch.rand(1, 48, 64) * 8 + 2
    pts = _unproject(depth, 300.0)
    bad = torch.rand(1, 48, 64) < 0.05
    pts[bad] = pts[bad] * torch.tensor([3.0, -2.0, 1.0])  # 5% wrong rays
    pts[0, 0, 0] = 0.0  # Z = 0: inf ray, must not poison the estimate
    f = estimate_focal(pts)
    assert torch.isfinite(f).all()
    assert abs(float(f) - 300.0) < 3.0  # the reweighting discounts the outliers


def test_intrinsics_layout():
    K = intrinsics_from_focal(torch.tensor([250.0]), 144, 225)
    torch.testing.assert_close(K[0], torch.tensor([[250.0, 0, 112], [0, 250.0, 72], [0, 0, 1]]))


def test_rays_pointing_away_from_their_pixels_give_zero_not_a_negative_focal():
    """Upstream clips at 0 (``min_focal`` 0): a mirrored pointmap would otherwise give f = -300."""
    torch.manual_seed(2)
    pts = _unproject(torch.rand(1, 48, 64) * 8 + 2, 300.0)
    pts[..., :2] *= -1
    assert float(estimate_focal(pts)) == 0.0
