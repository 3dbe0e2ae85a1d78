"""Forecast-consistency metrics (scale drift, depth change, ICP, Chamfer, shape stability) and the evo
cross-check of pose_errors, against hand-made cases."""

from __future__ import annotations

import numpy as np
import pytest

from fr3d_core import metrics
from fr3d_core.metrics import (
    chamfer_distance,
    depth_scale_ratio,
    icp,
    log_depth_change,
    pose_errors,
    shape_stability,
)


def _rot_z(deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_x(deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _cloud(n: int = 300, seed: int = 0) -> np.ndarray:
    """Random anisotropic (non-symmetric) cloud, extents about 1 x 2 x 3 m."""
    return np.random.default_rng(seed).uniform(-0.5, 0.5, (n, 3)) * [1.0, 2.0, 3.0]


# ---------------------------------------------------------------------------------------------------------
# depth_scale_ratio


def test_depth_scale_ratio_exact_and_masked():
    ref = np.random.default_rng(1).uniform(1.0, 50.0, (6, 8))
    pred = 2.0 * ref
    assert depth_scale_ratio(pred, ref) == pytest.approx(2.0, abs=1e-12)
    mask = np.zeros_like(ref, dtype=bool)
    mask[:2, :3] = True
    pred[mask] = 3.0 * ref[mask]
    assert depth_scale_ratio(pred, ref, mask=mask) == pytest.approx(3.0, abs=1e-12)
    # unmasked: 6 of 48 pixels at 3, the median stays 2
    assert depth_scale_ratio(pred, ref) == pytest.approx(2.0, abs=1e-12)


def test_depth_scale_ratio_invalid_pixels_and_empty():
    ref = np.array([[10.0, 20.0, 90.0], [0.0, np.nan, 4.0]])
    pred = np.array([[10.0, 60.0, 9.0], [7.0, 5.0, np.inf]])
    # valid: (0,0) ratio 1 and (0,1) ratio 3; 90 m > max_depth, ref 0 / NaN and pred inf are dropped
    assert depth_scale_ratio(pred, ref) == pytest.approx(2.0)
    assert depth_scale_ratio(pred, ref, max_depth=100.0) == pytest.approx(1.0)  # median of 1, 3, 0.1
    assert np.isnan(depth_scale_ratio(pred, np.zeros_like(ref)))
    assert np.isnan(depth_scale_ratio(pred, ref, mask=np.zeros_like(ref, dtype=bool)))


# ---------------------------------------------------------------------------------------------------------
# log_depth_change


def test_log_depth_change_uniform_change_and_alignment():
    a = np.random.default_rng(2).uniform(1.0, 40.0, (5, 7))
    b = a * 1.1
    assert log_depth_change(a, b) == pytest.approx(100.0 * np.log(1.1), rel=1e-12)
    assert log_depth_change(b, a) == pytest.approx(100.0 * np.log(1.1), rel=1e-12)  # absolute value
    assert log_depth_change(a, b, align_scale=True) == pytest.approx(0.0, abs=1e-12)
    assert log_depth_change(a, a) == 0.0


def test_log_depth_change_hand_values_masks_and_scale_mask():
    a = np.array([[1.0, 2.0], [4.0, 0.0]])
    b = np.array([[1.0, 2.0 * np.e**0.5], [4.0 * np.e, 5.0]])  # changes 0, 0.5, 1 in log; last invalid
    assert log_depth_change(a, b) == pytest.approx(100.0 * (0 + 0.5 + 1.0) / 3)
    dyn = np.array([[False, True], [True, True]])
    assert log_depth_change(a, b, mask=dyn) == pytest.approx(100.0 * 0.75)
    # align_scale with the default scale pixels: median of a/b over valid = e^-0.5 -> changes 0.5, 0, 0.5
    assert log_depth_change(a, b, align_scale=True) == pytest.approx(100.0 / 3)
    # fit the scale on the static pixel (0,0) only (ratio 1: nothing changes), evaluate on the dynamic ones
    static = np.array([[True, False], [False, False]])
    assert log_depth_change(a, b, mask=dyn, align_scale=True, scale_mask=static) == pytest.approx(75.0)
    # fit on (1,0) only: b scaled by 1/e -> evaluated changes |0.5-1| and |1-1|
    s10 = np.array([[False, False], [True, False]])
    assert log_depth_change(a, b, mask=dyn, align_scale=True, scale_mask=s10) == pytest.approx(25.0)
    assert np.isnan(log_depth_change(a, b, mask=np.zeros((2, 2), dtype=bool)))
    assert np.isnan(log_depth_change(a, b, align_scale=True, scale_mask=np.array([[0, 0], [0, 1]], bool)))


# ---------------------------------------------------------------------------------------------------------
# icp, chamfer_distance, nearest neighbours


@pytest.mark.parametrize("brute_force", [False, True])
def test_icp_recovers_known_rigid_motion(monkeypatch, brute_force):
    if brute_force:
        monkeypatch.setattr(metrics, "_KDTree", None)
    src = _cloud()
    R_true = _rot_z(10.0)
    t_true = np.array([0.3, -0.2, 0.15])
    dst = src @ R_true.T + t_true
    R, t, rms = icp(src, dst)
    np.testing.assert_allclose(R, R_true, atol=1e-6)
    np.testing.assert_allclose(t, t_true, atol=1e-6)
    assert rms < 1e-6
    assert abs(np.linalg.det(R) - 1.0) < 1e-9


def test_icp_rms_is_for_returned_transform_and_stops_early():
    src = _cloud(200, seed=3)
    dst = src @ _rot_x(5.0).T + [0.0, 0.1, 0.0]
    R, t, rms = icp(src, dst, iters=1)  # one refit only: not yet converged, rms consistent with (R, t)
    d = np.linalg.norm((src @ R.T + t)[:, None] - dst[None], axis=2).min(1)
    assert rms == pytest.approx(np.sqrt(np.mean(d**2)), rel=1e-9)
    # partial overlap / noise: still a proper rotation and a finite, positive residual
    noisy = dst[:150] + np.random.default_rng(4).normal(0, 0.01, (150, 3))
    R2, _, rms2 = icp(src, noisy)
    assert abs(np.linalg.det(R2) - 1.0) < 1e-9 and np.allclose(R2.T @ R2, np.eye(3), atol=1e-9)
    assert 0.0 < rms2 < 0.2
    with pytest.raises(ValueError):
        icp(np.zeros((0, 3)), dst)


@pytest.mark.parametrize("brute_force", [False, True])
def test_chamfer_hand_values(monkeypatch, brute_force):
    if brute_force:
        monkeypatch.setattr(metrics, "_KDTree", None)
    p = np.array([[1.0, 2.0, 3.0]])
    assert chamfer_distance(p, p + [0.5, 0.0, 0.0]) == pytest.approx(0.5)
    c = _cloud(50)
    assert chamfer_distance(c, c) == 0.0
    # a = {0, 1} on x, b = {0}: a->b distances 0, 1 (mean 0.5); b->a 0 -> (0.5 + 0) / 2 = 0.25
    a = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    b = np.array([[0.0, 0, 0]])
    assert chamfer_distance(a, b) == pytest.approx(0.25)
    assert chamfer_distance(b, a) == pytest.approx(0.25)  # symmetric
    # Euclidean, not squared: offset (3, 4, 0) gives 5
    assert chamfer_distance(b, b + [3.0, 4.0, 0.0]) == pytest.approx(5.0)
    assert np.isnan(chamfer_distance(np.zeros((0, 3)), b))
    assert np.isnan(chamfer_distance(a, np.zeros((0, 3))))


def test_brute_force_nearest_matches_kdtree():
    if metrics._KDTree is None:
        pytest.skip("scipy not installed: only the brute-force search exists")
    rng = np.random.default_rng(5)
    q, r = rng.normal(size=(500, 3)), rng.normal(size=(300, 3))
    d_tree, i_tree = metrics._nearest(q, r)
    tree = metrics._KDTree
    try:
        metrics._KDTree = None
        d_bf, i_bf = metrics._nearest(q, r, chunk=64)  # several chunks
    finally:
        metrics._KDTree = tree
    np.testing.assert_array_equal(i_bf, i_tree)
    np.testing.assert_allclose(d_bf, d_tree, atol=1e-12)


# ---------------------------------------------------------------------------------------------------------
# shape_stability


def test_shape_stability_rigid_motion_is_free_scaling_is_not():
    c0 = _cloud(250, seed=6)
    clouds = [c0]
    for k in range(1, 4):  # the instance drives and turns a little between horizons
        clouds.append(c0 @ _rot_z(4.0 * k).T + [0.4 * k, 0.05 * k, 0.0])
    assert shape_stability(clouds) < 1e-6
    grown = [c0, 1.2 * c0]
    v = shape_stability(grown)
    assert v > 0.02  # extents grow by 0.1-0.3 m: clearly above the rigid case
    # hand bound: Chamfer of the unaligned scaled pair is an upper bound on what ICP leaves
    assert v <= chamfer_distance(1.2 * c0, c0) + 1e-9
    # rigid ICP must not absorb the scale change: the value does not depend on where the instance is
    far = np.array([20.0, -5.0, 3.0])
    assert shape_stability([c0 + far, 1.2 * c0 + far]) == pytest.approx(v, rel=1e-6)


def test_shape_stability_skips_small_clouds():
    c0 = _cloud(100, seed=7)
    small = c0[:10]
    assert np.isnan(shape_stability([c0, small]))
    assert np.isnan(shape_stability([c0]))
    assert np.isnan(shape_stability([]))
    # pairs (c0, small) and (small, 1.2 c0) skipped: only (1.2 c0, 1.2 c0 moved) counts -> 0
    seq = [c0, small, 1.2 * c0, 1.2 * c0 + [1.0, 0.0, 0.0]]
    assert shape_stability(seq) < 1e-6
    assert shape_stability([c0, small], min_points=10) >= 0.0  # kept when allowed


# ---------------------------------------------------------------------------------------------------------
# evo cross-check


def _smooth_traj(n: int = 30, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    T = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        yaw = 0.05 * i + 0.01 * rng.normal()
        pitch = 0.02 * np.sin(0.3 * i)
        c, s = np.cos(yaw), np.sin(yaw)
        Ry = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
        T[i, :3, :3] = Ry @ _rot_x(np.degrees(pitch))
        T[i, :3, 3] = [0.8 * i, 0.1 * np.sin(0.2 * i), 0.02 * i * i]
    return T


def _noisy_sim3_prediction(gt: np.ndarray, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    pred = gt.copy()
    for i in range(len(gt)):
        pred[i, :3, :3] = _rot_z(rng.normal(0, 0.5)) @ _rot_x(rng.normal(0, 0.5)) @ gt[i, :3, :3]
        pred[i, :3, 3] = gt[i, :3, 3] + rng.normal(0, 0.05, 3)
    s, R, t = 0.37, _rot_z(40.0) @ _rot_x(-25.0), np.array([5.0, -2.0, 1.0])
    out = pred.copy()
    out[:, :3, :3] = R @ pred[:, :3, :3]
    out[:, :3, 3] = s * pred[:, :3, 3] @ R.T + t
    return out


# ---------------------------------------------------------------------------------------------------------
# Cross-check with the evo package (the test extra installs it).


def evo_pose_errors(pred_c2w: np.ndarray, gt_c2w: np.ndarray) -> dict:
    """``pose_errors`` computed by the ``evo`` package itself (the reference these tests hold ours to).

    The prediction is Sim(3)-aligned once (``PoseTrajectory3D.align(gt, correct_scale=True)``, Umeyama on
    the camera centres), then on that aligned copy: APE (translation part, RMSE) and RPE with delta = 1
    frame over all pairs (translation part RMSE; rotation angle RMSE in degrees). Unlike ``pose_errors``
    there is no fallback for degenerate centres: evo raises ``evo.core.geometry.GeometryException`` when
    their covariance has rank < 2 (N = 2, a static or an exactly straight-line ground truth), where
    ``pose_errors`` still returns values.

    Args:
        pred_c2w, gt_c2w: (N, 4, 4) camera-to-world SE(3) trajectories, N >= 2, same frames.

    Returns:
        dict with ate, rpe_t, rpe_r (floats).
    """
    from evo.core import metrics as evo_metrics
    from evo.core.trajectory import PoseTrajectory3D

    pred_c2w = np.asarray(pred_c2w, dtype=np.float64)
    gt_c2w = np.asarray(gt_c2w, dtype=np.float64)
    if pred_c2w.shape != gt_c2w.shape or pred_c2w.ndim != 3 or pred_c2w.shape[0] < 2:
        raise ValueError(f"need two (N>=2, 4, 4) trajectories, got {pred_c2w.shape} and {gt_c2w.shape}")
    stamps = np.arange(len(gt_c2w), dtype=np.float64)
    ref = PoseTrajectory3D(poses_se3=list(gt_c2w), timestamps=stamps)
    est = PoseTrajectory3D(poses_se3=list(pred_c2w), timestamps=stamps)  # a fresh copy, aligned in place
    est.align(ref, correct_scale=True)
    rmse = evo_metrics.StatisticsType.rmse
    ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    out = {"ate": float(ape.get_statistic(rmse))}
    for key, relation in (
        ("rpe_t", evo_metrics.PoseRelation.translation_part),
        ("rpe_r", evo_metrics.PoseRelation.rotation_angle_deg),
    ):
        rpe = evo_metrics.RPE(relation, delta=1, delta_unit=evo_metrics.Unit.frames, all_pairs=True)
        rpe.process_data((ref, est))
        out[key] = float(rpe.get_statistic(rmse))
    return out


def test_evo_pose_errors_match_pose_errors():
    pytest.importorskip("evo")
    gt = _smooth_traj()
    pred = _noisy_sim3_prediction(gt)
    ours = pose_errors(pred, gt)
    theirs = evo_pose_errors(pred, gt)
    assert theirs is not None and set(theirs) == {"ate", "rpe_t", "rpe_r"}
    assert ours["ate"] > 0.01 and ours["rpe_t"] > 0.01 and ours["rpe_r"] > 0.1  # non-trivial errors
    for k in ("ate", "rpe_t", "rpe_r"):
        assert theirs[k] == pytest.approx(ours[k], rel=1e-6), k
