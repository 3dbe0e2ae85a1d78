"""Depth and pose metrics against hand-made cases."""

from __future__ import annotations

import numpy as np
import pytest

from fr3d_core.metrics import depth_errors, pose_errors, step_correlation, step_lengths, step_motion_ratio, umeyama


def test_depth_known_scale_and_shift_is_removed():
    rng = np.random.default_rng(0)
    gt = rng.uniform(2, 60, (20, 30))
    pred = (gt - 1.5) / 2.0  # gt = 2 * pred + 1.5
    e = depth_errors(pred, gt, align="scale_shift")
    assert e["scale"] == pytest.approx(2.0) and e["shift"] == pytest.approx(1.5)
    assert e["abs_rel"] == pytest.approx(0.0, abs=1e-9) and e["delta1"] == 1.0
    med = depth_errors(gt * 3.0, gt, align="median")
    assert med["scale"] == pytest.approx(1 / 3) and med["abs_rel"] == pytest.approx(0.0, abs=1e-12)


def test_depth_hand_computed_values_and_masking():
    gt = np.array([[10.0, 20.0], [0.0, 100.0]])  # one invalid, one beyond 80 m
    pred = np.array([[12.0, 20.0], [5.0, 50.0]])
    e = depth_errors(pred, gt, align="none")
    assert e["n"] == 2
    assert e["abs_rel"] == pytest.approx((0.2 + 0.0) / 2)
    assert e["sq_rel"] == pytest.approx((4.0 / 10) / 2)
    assert e["rmse"] == pytest.approx(np.sqrt(4.0 / 2))
    assert e["delta1"] == 1.0  # 12/10 = 1.2 < 1.25
    e2 = depth_errors(np.array([[13.0, 20.0], [5.0, 50.0]]), gt, align="none")
    assert e2["delta1"] == 0.5
    only = depth_errors(pred, gt, align="none", mask=np.array([[False, True], [True, True]]))
    assert only["n"] == 1 and only["abs_rel"] == 0.0
    empty = depth_errors(pred, np.zeros_like(gt))
    assert empty["n"] == 0 and np.isnan(empty["abs_rel"])


def test_depth_region_scored_under_the_frames_alignment():
    # static background exact up to gt = 2 * pred + 1; one "car" pixel block off by 50 %
    gt = np.full((10, 10), 20.0)
    gt[:, 5:] = 40.0
    car = np.zeros((10, 10), bool)
    car[0, :2] = True
    pred = (gt - 1.0) / 2.0
    pred[car] *= 1.5
    own = depth_errors(pred, gt, align="scale_shift", mask=car)  # the region fits its own scale/shift
    assert own["abs_rel"] == pytest.approx(0.0, abs=1e-9)
    frame = depth_errors(pred, gt, align="scale_shift", mask=car, align_mask=~car)
    assert frame["scale"] == pytest.approx(2.0) and frame["shift"] == pytest.approx(1.0)
    # car pred = 1.5 * 9.5 = 14.25 -> 2 * 14.25 + 1 = 29.5 against 20
    assert frame["n"] == 2 and frame["abs_rel"] == pytest.approx(9.5 / 20)
    static = depth_errors(pred, gt, align="scale_shift", mask=~car, align_mask=~car)
    assert static["abs_rel"] == pytest.approx(0.0, abs=1e-9)
    with pytest.raises(ValueError, match="align_mask"):
        depth_errors(pred, gt, mask=car, align_mask=np.zeros_like(car))


def _traj(n=8, seed=0):
    rng = np.random.default_rng(seed)
    out = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        a = 0.1 * i
        out[i, :3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
        out[i, :3, 3] = [i * 1.0, 0.1 * rng.normal(), i * 0.5 + 0.2 * i * i]
    return out


def _sim3(s, yaw, t):
    T = np.eye(4)
    T[:3, :3] = s * np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    T[:3, 3] = t
    return T


def test_pose_known_sim3_is_aligned_away():
    gt = _traj()
    S = _sim3(2.5, 0.7, [3.0, -1.0, 4.0])
    pred = gt.copy()
    pred[:, :3, 3] = gt[:, :3, 3] @ S[:3, :3].T + S[:3, 3]
    pred[:, :3, :3] = (S[:3, :3] / 2.5) @ gt[:, :3, :3]
    e = pose_errors(pred, gt)
    assert e["ate"] == pytest.approx(0.0, abs=1e-9)
    assert e["rpe_t"] == pytest.approx(0.0, abs=1e-9) and e["rpe_r"] == pytest.approx(0.0, abs=1e-6)
    s, R, t = umeyama(pred[:, :3, 3], gt[:, :3, 3])
    assert s == pytest.approx(1 / 2.5)


def test_pose_hand_computed_errors():
    gt = np.tile(np.eye(4), (3, 1, 1))
    gt[:, 0, 3] = [0.0, 1.0, 2.0]
    pred = gt.copy()
    pred[1, 1, 3] = 0.3  # one centre off by 0.3 m sideways
    e = pose_errors(pred, gt, align=False)
    assert e["ate"] == pytest.approx(np.sqrt(0.09 / 3))
    # relative motions: 0->1 off by +0.3 in y, 1->2 off by -0.3
    assert e["rpe_t"] == pytest.approx(0.3)
    rot = gt.copy()
    c, s = np.cos(np.radians(10)), np.sin(np.radians(10))
    rot[2, :3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    e = pose_errors(rot, gt, align=False)
    assert e["rpe_r"] == pytest.approx(np.sqrt((0 + 100) / 2))
    with pytest.raises(ValueError):
        pose_errors(gt[:1], gt[:1])


def test_step_motion_ratio_sees_a_trajectory_that_stalls():
    gt = np.tile(np.eye(4), (6, 1, 1))
    gt[:, 2, 3] = np.arange(6) * 2.0  # 2 m a frame forward
    pred = gt.copy()
    pred[:, 2, 3] = [0, 1, 2, 3, 3, 3]  # half the speed, then standing still from frame 3 on
    r = step_motion_ratio(pred, gt)
    assert r.shape == (5,) and np.allclose(r, [0.5, 0.5, 0.5, 0, 0])
    assert np.allclose(step_lengths(gt), 2.0)
    still = np.tile(np.eye(4), (3, 1, 1))
    assert np.isnan(step_motion_ratio(still, still)).all()  # no true motion: no ratio
    with pytest.raises(ValueError):
        step_motion_ratio(pred[:3], gt)


def test_step_correlation_tells_an_average_path_from_one_that_follows_the_camera():
    true = np.array([0.2, 1.0, 0.5, 1.5, 0.0])
    assert step_correlation(0.5 * true + 0.1, true) == pytest.approx(1.0)  # right up to scale: 1
    assert np.isnan(step_correlation(np.full(5, 0.8), true))  # one length for every step: no correlation to speak of
    assert step_correlation(2.0 - true, true) == pytest.approx(-1.0)  # fast where the camera is slow
    assert np.isnan(step_correlation(np.array([1.0]), np.array([2.0])))  # one step
