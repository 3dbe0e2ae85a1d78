"""The privileged ego-warp rows: the last depth, scaled to GT, forward-warped with the GT or constant-velocity
cameras (the warp itself: tests/fr3d_core/test_geometry.py)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fr3d_core.rollout.methods import EgoWarpCV, EgoWarpGT, Windows
from tests.fr3d_core.test_geometry import H, K, W, _translate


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
