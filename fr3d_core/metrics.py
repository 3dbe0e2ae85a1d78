"""Depth and pose metrics on numpy arrays, public and documented for notebooks and other code.

Depth: AbsRel, SqRel, RMSE, log-RMSE, delta<1.25^k on valid ground-truth pixels up to ``max_depth``,
after per-frame least-squares scale-and-shift alignment, GT median scaling, or none.
Pose: ATE, RPE_t, RPE_R (degrees) as root-mean-square errors after a Sim(3) (Umeyama) alignment of the
predicted camera centres to the ground truth, as the ``evo`` package computes APE / RPE with
``--align --correct_scale`` (RPE with delta = 1 frame).
"""

from __future__ import annotations

import numpy as np

ALIGNMENTS = ("scale_shift", "median", "none")


def align_depth(pred: np.ndarray, gt: np.ndarray, align: str) -> tuple[np.ndarray, float, float]:
    """Aligned prediction and its (scale, shift), fitted on the given (already masked) pixels."""
    if align == "none":
        return pred, 1.0, 0.0
    if align == "median":
        s = float(np.median(gt) / max(np.median(pred), 1e-12))
        return pred * s, s, 0.0
    if align == "scale_shift":
        A = np.stack([pred, np.ones_like(pred)], axis=1)
        (s, b), *_ = np.linalg.lstsq(A, gt, rcond=None)
        return pred * s + b, float(s), float(b)
    raise ValueError(f"align must be one of {ALIGNMENTS}, got {align!r}")


def depth_errors(
    pred: np.ndarray,
    gt: np.ndarray,
    align: str = "scale_shift",
    max_depth: float = 80.0,
    mask: np.ndarray | None = None,
    min_depth: float = 1e-3,
) -> dict:
    """Errors of one depth map against ground truth.

    Args:
        pred: (H, W) predicted depth, metres (any positive scale when aligned).
        gt: (H, W) ground-truth depth; 0, negative or non-finite = invalid.
        align: ``scale_shift`` (least squares in depth, per frame), ``median`` (GT median / pred median),
            or ``none``.
        max_depth: pixels with GT beyond this are ignored; aligned predictions are clipped to
            [min_depth, max_depth].
        mask: optional (H, W) bool, restricts the evaluated pixels (e.g. dynamic regions).

    Returns:
        dict with abs_rel, sq_rel, rmse, rmse_log, delta1, delta2, delta3, n (pixels), scale, shift.
        With no valid pixel every error is NaN and n = 0.
    """
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    if pred.shape != gt.shape:
        raise ValueError(f"pred {pred.shape} and gt {gt.shape} differ in shape")
    valid = np.isfinite(gt) & (gt > min_depth) & (gt <= max_depth) & np.isfinite(pred)
    if mask is not None:
        valid &= np.asarray(mask, dtype=bool)
    n = int(valid.sum())
    keys = ("abs_rel", "sq_rel", "rmse", "rmse_log", "delta1", "delta2", "delta3")
    if n == 0:
        return {**{k: float("nan") for k in keys}, "n": 0, "scale": float("nan"), "shift": float("nan")}
    p, g = pred[valid], gt[valid]
    p, s, b = align_depth(p, g, align)
    p = np.clip(p, min_depth, max_depth)
    ratio = np.maximum(p / g, g / p)
    return {
        "abs_rel": float(np.mean(np.abs(p - g) / g)),
        "sq_rel": float(np.mean((p - g) ** 2 / g)),
        "rmse": float(np.sqrt(np.mean((p - g) ** 2))),
        "rmse_log": float(np.sqrt(np.mean((np.log(p) - np.log(g)) ** 2))),
        "delta1": float(np.mean(ratio < 1.25)),
        "delta2": float(np.mean(ratio < 1.25**2)),
        "delta3": float(np.mean(ratio < 1.25**3)),
        "n": n,
        "scale": s,
        "shift": b,
    }


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity (s, R, t) minimising sum ||dst - (s R src + t)||^2 for points (N, 3) (Umeyama 1991)."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    var_s = (xs**2).sum() / len(src)
    s = float(np.trace(np.diag(D) @ S) / var_s) if with_scale and var_s > 1e-12 else 1.0
    t = mu_d - s * R @ mu_s
    return s, R, t


def _rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    cos = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    return np.degrees(np.arccos(cos))


def align_trajectory(pred_c2w: np.ndarray, gt_c2w: np.ndarray, with_scale: bool = True) -> np.ndarray:
    """Predicted poses (N, 4, 4) mapped by the Sim(3) that best aligns their centres to the ground truth.

    With fewer than 3 poses or a degenerate (static) ground truth the rotation is not determined by the
    centres; then only the first pose is matched (translation and rotation, scale 1).
    """
    pc, gc = pred_c2w[:, :3, 3], gt_c2w[:, :3, 3]
    spread = np.linalg.norm(gc - gc.mean(0), axis=1).max()
    if len(pred_c2w) >= 3 and spread > 1e-6 and np.linalg.matrix_rank(gc - gc.mean(0), tol=1e-6) >= 1:
        s, R, t = umeyama(pc, gc, with_scale)
    else:
        R = gt_c2w[0, :3, :3] @ pred_c2w[0, :3, :3].T
        s, t = 1.0, gc[0] - R @ pc[0]
    out = pred_c2w.copy()
    out[:, :3, :3] = R @ pred_c2w[:, :3, :3]
    out[:, :3, 3] = s * pc @ R.T + t
    return out


def pose_errors(pred_c2w: np.ndarray, gt_c2w: np.ndarray, align: bool = True) -> dict:
    """ATE, RPE_t (m) and RPE_R (deg), root-mean-square, after Sim(3) alignment.

    Args:
        pred_c2w, gt_c2w: (N, 4, 4) camera-to-world trajectories, N >= 2, same frames.
        align: Sim(3)-align the prediction to the ground truth first (Umeyama with scale).
    """
    pred_c2w = np.asarray(pred_c2w, dtype=np.float64)
    gt_c2w = np.asarray(gt_c2w, dtype=np.float64)
    if pred_c2w.shape != gt_c2w.shape or pred_c2w.ndim != 3 or pred_c2w.shape[0] < 2:
        raise ValueError(f"need two (N>=2, 4, 4) trajectories, got {pred_c2w.shape} and {gt_c2w.shape}")
    P = align_trajectory(pred_c2w, gt_c2w) if align else pred_c2w
    ate = float(np.sqrt(np.mean(np.sum((P[:, :3, 3] - gt_c2w[:, :3, 3]) ** 2, axis=1))))
    rel_p = np.linalg.inv(P[:-1]) @ P[1:]
    rel_g = np.linalg.inv(gt_c2w[:-1]) @ gt_c2w[1:]
    err = np.linalg.inv(rel_g) @ rel_p
    rpe_t = float(np.sqrt(np.mean(np.sum(err[:, :3, 3] ** 2, axis=1))))
    rpe_r = float(np.sqrt(np.mean(_rotation_angle_deg(err[:, :3, :3]) ** 2)))
    return {"ate": ate, "rpe_t": rpe_t, "rpe_r": rpe_r, "n": int(len(P))}
