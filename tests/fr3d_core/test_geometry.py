"""Forward warping of a depth map by a rigid camera motion (the privileged ego-warp rows built on it:
tests/fr3d_core/rollout/test_methods.py)."""

from __future__ import annotations

import numpy as np

from fr3d_core import rigid
from fr3d_core.geometry import forward_warp_depth, intrinsics_matrix

K = intrinsics_matrix(40.0, 40.0, 15.5, 11.5)  # 32 x 24 image
H, W = 24, 32


def _translate(x=0.0, y=0.0, z=0.0) -> np.ndarray:
    return rigid.make(np.eye(3), np.array([x, y, z]))


def test_identity_motion_keeps_every_pixel():
    depth = np.random.default_rng(0).uniform(2.0, 30.0, (H, W))
    assert np.array_equal(forward_warp_depth(depth, K, np.eye(4)), depth)


def test_driving_towards_a_wall_shortens_every_depth_by_the_distance():
    # the destination camera is 3 m ahead: source points are at z - 3 in its coordinates
    out = forward_warp_depth(np.full((H, W), 10.0), K, _translate(z=-3.0))
    assert np.allclose(out, 7.0)


def test_a_near_box_occludes_the_background_after_a_sideways_move():
    depth = np.full((H, W), 20.0)
    depth[9:15, 13:19] = 5.0  # a box 5 m away in the middle
    # the camera moves 0.5 m to the right: points move 0.5 m left in its coordinates, the box by 4 px, the wall 1 px
    out = forward_warp_depth(depth, K, _translate(x=-0.5))
    assert np.all(out[10:14, 10:14] == 5.0)  # the box's new place: the near surface wins the z-buffer
    assert out[2, 2] == 20.0 and out[20, 28] == 20.0
    assert np.all(out[10:14, 18:21] == 20.0)  # where the box was, the wall behind it shows


def test_no_point_in_front_of_the_camera_gives_zeros_and_holes_are_filled():
    assert not forward_warp_depth(np.full((H, W), 5.0), K, _translate(z=-6.0)).any()
    depth = np.full((H, W), 8.0)
    depth[:, :4] = 0.0  # no value there
    out = forward_warp_depth(depth, K, np.eye(4))
    assert np.all(out == 8.0)  # filled from the nearest pixel with a value
