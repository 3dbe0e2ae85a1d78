"""Forward warping of a depth map by a rigid camera motion, and the privileged ego-warp rows built on it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fr3d_core import rigid
from fr3d_core.geometry import forward_warp_depth, intrinsics_matrix
from fr3d_core.rollout.methods import EgoWarpCV, EgoWarpGT, Windows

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


class _FlatTeacher:
    """The teacher's depth of every frame: a wall at 2 units (GT says 10 m: median scale 5)."""

    def decode_geometry(self, tokens, with_intrinsics=False):
        return {"depth": torch.full((tokens.spatial.shape[0], H, W), 2.0)}


def _windows(c2w_gt: np.ndarray) -> Windows:
    T = len(c2w_gt)
    z = torch.zeros
    return Windows("s", [0], [3], [1, 2, 3], 1, z(1, 4, 8), z(1, 4, 2, 2, 8), z(1, 3, 8), z(1, 3, 2, 2, 8),
                   np.eye(4)[None], np.eye(4)[None], np.repeat(K[None], T, 0), c2w_gt, images=None,
                   depth_gt=np.full((T, H, W), 10.0))


def test_ego_warp_moves_the_scaled_last_depth_with_the_gt_cameras():
    speed = np.array([_translate(z=0.5 * t) for t in range(7)])  # 0.5 m forward per frame, constant
    gt, cv = EgoWarpGT().forecast(_FlatTeacher(), _windows(speed))[0], EgoWarpCV().forecast(_FlatTeacher(), _windows(speed))[0]
    for k in (1, 2, 3):
        assert np.allclose(gt.depth[k], 10.0 - 0.5 * k)  # last depth 2 x 5 = 10 m, then closer by the distance
        assert np.allclose(cv.depth[k], gt.depth[k])  # constant speed: the past motion repeated is the future
    braking = speed.copy()
    braking[4:, 2, 3] = 1.5 + 0.1 * np.arange(1, 4)  # after frame 3 the camera slows to 0.1 m per frame
    gt2, cv2 = (m.forecast(_FlatTeacher(), _windows(braking))[0] for m in (EgoWarpGT(), EgoWarpCV()))
    assert np.allclose(gt2.depth[3], 10.0 - 0.3) and np.allclose(cv2.depth[3], 10.0 - 1.5)


def test_ego_warp_forecasts_nothing_without_gt_depth():
    w = _windows(np.array([np.eye(4)] * 7))
    w.depth_gt = None
    assert EgoWarpGT().forecast(_FlatTeacher(), w)[0].depth == {}


@pytest.mark.parametrize("cls", [EgoWarpGT, EgoWarpCV])
def test_ego_warp_rows_are_privileged_and_forecast_no_pose(cls):
    from fr3d_core.rollout.methods import PRIVILEGED

    assert cls.id in PRIVILEGED
    assert cls().forecast(_FlatTeacher(), _windows(np.array([np.eye(4)] * 7)))[0].c2w is None
