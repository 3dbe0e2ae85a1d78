"""Depth and pose metrics on numpy arrays, public and documented for notebooks and other code.

Depth: AbsRel, SqRel, RMSE, log-RMSE, delta<1.25^k on valid ground-truth pixels up to ``max_depth``,
after per-frame least-squares scale-and-shift alignment, GT median scaling, or none.
Pose: ATE, RPE_t, RPE_R (degrees) as root-mean-square errors after a Sim(3) (Umeyama) alignment of the
predicted camera centres to the ground truth, as the ``evo`` package computes APE / RPE with
``--align --correct_scale`` (RPE with delta = 1 frame); ``evo_pose_errors`` computes the same with evo
itself when that package is installed (a cross-check).
Forecast consistency (FR3D): ``depth_scale_ratio`` (scale drift of a forecast against the oracle's depth),
``log_depth_change`` (mean |log| depth change between horizons, in percent, optionally after frame-wise
scale alignment; fixed-camera disentanglement of static vs dynamic regions), and for point clouds
``icp`` (rigid point-to-point ICP), ``chamfer_distance`` (symmetric, Euclidean) and ``shape_stability``
(Chamfer between consecutive ICP-aligned clouds of one dynamic instance across horizons).
Nearest neighbours use ``scipy.spatial.cKDTree`` when scipy is installed, else a chunked brute-force
numpy search (same results).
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
    align_mask: np.ndarray | None = None,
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
        align_mask: optional (H, W) bool, the pixels the alignment is fitted on (valid ones among them);
            default: the evaluated pixels. ``np.ones`` scores a region under the whole frame's alignment, so
            a small region (a moving car) gets no scale and shift of its own.

    Returns:
        dict with abs_rel, sq_rel, rmse, rmse_log, delta1, delta2, delta3, n (pixels), scale, shift.
        With no valid pixel every error is NaN and n = 0.
    """
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    if pred.shape != gt.shape:
        raise ValueError(f"pred {pred.shape} and gt {gt.shape} differ in shape")
    usable = np.isfinite(gt) & (gt > min_depth) & (gt <= max_depth) & np.isfinite(pred)
    valid = usable if mask is None else usable & np.asarray(mask, dtype=bool)
    n = int(valid.sum())
    keys = ("abs_rel", "sq_rel", "rmse", "rmse_log", "delta1", "delta2", "delta3")
    if n == 0:
        return {**{k: float("nan") for k in keys}, "n": 0, "scale": float("nan"), "shift": float("nan")}
    if align_mask is None:
        p, s, b = align_depth(pred[valid], gt[valid], align)
    else:
        fit = usable & np.asarray(align_mask, dtype=bool)
        if not fit.any():
            raise ValueError("align_mask selects no valid pixel")
        _, s, b = align_depth(pred[fit], gt[fit], align)
        p = pred[valid] * s + b
    g = gt[valid]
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


def step_lengths(c2w: np.ndarray) -> np.ndarray:
    """(N - 1,) length of the camera's translation from each frame to the next, in its own frame (N, 4, 4)."""
    c2w = np.asarray(c2w, dtype=np.float64)
    return np.linalg.norm((np.linalg.inv(c2w[:-1]) @ c2w[1:])[:, :3, 3], axis=1)


def step_motion_ratio(pred_c2w: np.ndarray, gt_c2w: np.ndarray, min_step: float = 1e-3) -> np.ndarray:
    """Per frame step, the length of the predicted camera translation over the true one, unaligned.

    A trajectory that stalls (a pose memory asked to extrapolate past its training windows) shows as ratios
    falling to 0 where Sim(3)-aligned ATE mixes it with every other error. Steps where the true camera moves
    less than ``min_step`` are NaN.

    Args:
        pred_c2w, gt_c2w: (N, 4, 4) camera-to-world trajectories, same frames, N >= 2.

    Returns:
        (N - 1,) ratios, entry i for the step from frame i to frame i + 1.
    """
    if np.shape(pred_c2w) != np.shape(gt_c2w) or len(gt_c2w) < 2:
        raise ValueError(f"need two (N>=2, 4, 4) trajectories, got {np.shape(pred_c2w)} and {np.shape(gt_c2w)}")
    return length_ratio(step_lengths(pred_c2w), step_lengths(gt_c2w), min_step)


def length_ratio(pred: np.ndarray, gt: np.ndarray, min_step: float = 1e-3) -> np.ndarray:
    """:func:`step_motion_ratio` from step lengths already computed (:func:`step_lengths`)."""
    return np.where(gt >= min_step, pred / np.maximum(gt, min_step), np.nan)


def step_correlation(pred: np.ndarray, true: np.ndarray) -> float:
    """Pearson correlation of predicted and true step lengths: whether a model tells fast from slow (one
    average path for every sequence scores about 0 whatever its length). NaN where either side is constant
    or there are fewer than two steps."""
    pred, true = np.asarray(pred, dtype=np.float64), np.asarray(true, dtype=np.float64)
    if len(pred) < 2 or pred.std() == 0 or true.std() == 0:
        return float("nan")
    return float(np.corrcoef(pred, true)[0, 1])


# ---------------------------------------------------------------------------------------------------------
# Forecast consistency: depth scale drift and depth change between horizons.


def _positive(x: np.ndarray, min_depth: float = 1e-3) -> np.ndarray:
    return np.isfinite(x) & (x > min_depth)


def depth_scale_ratio(
    pred: np.ndarray, ref: np.ndarray, mask: np.ndarray | None = None, max_depth: float = 80.0
) -> float:
    """Relative depth scale of ``pred`` against ``ref``: the median of pred / ref ("scale drift").

    Args:
        pred: (H, W) depth, e.g. a forecast.
        ref: (H, W) reference depth, e.g. the oracle's (same frame).
        mask: optional (H, W) bool restricting the pixels.
        max_depth: pixels with ref beyond this are ignored.

    Returns:
        median of pred / ref over pixels where both are finite and > 1e-3, ref <= max_depth and mask;
        NaN if there is no such pixel.
    """
    pred = np.asarray(pred, dtype=np.float64)
    ref = np.asarray(ref, dtype=np.float64)
    if pred.shape != ref.shape:
        raise ValueError(f"pred {pred.shape} and ref {ref.shape} differ in shape")
    valid = _positive(pred) & _positive(ref) & (ref <= max_depth)
    if mask is not None:
        valid &= np.asarray(mask, dtype=bool)
    if not valid.any():
        return float("nan")
    return float(np.median(pred[valid] / ref[valid]))


def log_depth_change(
    a: np.ndarray,
    b: np.ndarray,
    mask: np.ndarray | None = None,
    align_scale: bool = False,
    scale_mask: np.ndarray | None = None,
) -> float:
    """Mean absolute log depth change |log(b / a)| between two depth maps, in percent (x100).

    Args:
        a: (H, W) depth, e.g. the t+0.2 s forecast of a fixed camera.
        b: (H, W) depth, e.g. a later horizon's forecast of the same camera.
        mask: optional (H, W) bool, the evaluated pixels (e.g. static or dynamic regions).
        align_scale: frame-wise scale alignment: multiply b first by the median of a / b over the pixels
            of ``scale_mask``, so that a global scale change does not count.
        scale_mask: optional (H, W) bool, the pixels the scale is fitted on (where both depths are also
            finite and > 1e-3); default: the evaluated pixels.

    Returns:
        100 * mean |log(b / a)| over pixels where both are finite and > 1e-3 and in ``mask``; NaN if there
        is no such pixel (or, when aligning, no pixel to fit the scale on).
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.shape != b.shape:
        raise ValueError(f"a {a.shape} and b {b.shape} differ in shape")
    both = _positive(a) & _positive(b)
    valid = both if mask is None else both & np.asarray(mask, dtype=bool)
    if not valid.any():
        return float("nan")
    if align_scale:
        fit = valid if scale_mask is None else both & np.asarray(scale_mask, dtype=bool)
        if not fit.any():
            return float("nan")
        b = b * float(np.median(a[fit] / b[fit]))
    return float(100.0 * np.mean(np.abs(np.log(b[valid] / a[valid]))))


# ---------------------------------------------------------------------------------------------------------
# Point clouds: nearest neighbours, ICP, Chamfer, shape stability.

try:  # optional: scipy's KD-tree is much faster than the brute-force fallback
    from scipy.spatial import cKDTree as _KDTree
except ImportError:  # pragma: no cover - depends on the environment
    _KDTree = None


def _nearest(query: np.ndarray, ref: np.ndarray, chunk: int = 2048, tree=None) -> tuple[np.ndarray, np.ndarray]:
    """Euclidean distance (Q,) and index (Q,) of each query point's nearest neighbour among ref (M, 3).
    ``tree``: ``_KDTree(ref)`` built once by a caller that queries the same ref many times (ICP)."""
    if _KDTree is not None:
        d, i = (tree if tree is not None else _KDTree(ref)).query(query, k=1)
        return np.asarray(d, dtype=np.float64), np.asarray(i, dtype=np.int64)
    dist = np.empty(len(query))
    idx = np.empty(len(query), dtype=np.int64)
    ref_sq = (ref**2).sum(1)
    for lo in range(0, len(query), chunk):
        q = query[lo : lo + chunk]
        d2 = (q**2).sum(1)[:, None] - 2.0 * q @ ref.T + ref_sq[None, :]
        j = np.argmin(d2, axis=1)
        idx[lo : lo + chunk] = j
        # exact distance of the chosen neighbour (the expanded form above loses precision near 0)
        dist[lo : lo + chunk] = np.linalg.norm(q - ref[j], axis=1)
    return dist, idx


def _points(x: np.ndarray, name: str) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.size == 0:
        x = x.reshape(0, 3)
    if x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"{name} must be (N, 3) points, got {x.shape}")
    return x


def icp(
    src: np.ndarray, dst: np.ndarray, iters: int = 30, tol: float = 1e-7
) -> tuple[np.ndarray, np.ndarray, float]:
    """Rigid point-to-point ICP (no scale) of ``src`` onto ``dst``.

    Starts from the translation that matches the centroids; each iteration pairs every transformed source
    point with its nearest destination point and refits (R, t) in closed form (Kabsch, ``umeyama`` without
    scale). Stops after ``iters`` refits or when the RMS nearest-neighbour distance changes by < ``tol``.

    Args:
        src: (N, 3) points to move, N >= 1.
        dst: (M, 3) target points, M >= 1.

    Returns:
        R (3, 3), t (3,) with ``src @ R.T + t`` aligned to dst, and the RMS nearest-neighbour distance of
        the aligned source points to dst (for that R, t).
    """
    src, dst = _points(src, "src"), _points(dst, "dst")
    if len(src) == 0 or len(dst) == 0:
        raise ValueError("icp needs non-empty point sets")
    R, t = np.eye(3), dst.mean(0) - src.mean(0)
    tree = _KDTree(dst) if _KDTree is not None else None  # dst never moves: one tree for every iteration
    d, idx = _nearest(src @ R.T + t, dst, tree=tree)
    rms = float(np.sqrt(np.mean(d**2)))
    for _ in range(iters):
        _, R, t = umeyama(src, dst[idx], with_scale=False)
        d, idx = _nearest(src @ R.T + t, dst, tree=tree)
        new = float(np.sqrt(np.mean(d**2)))
        done = abs(rms - new) < tol
        rms = new
        if done:
            break
    return R, t, rms


def chamfer_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Symmetric Chamfer distance between point sets a (N, 3) and b (M, 3).

    Convention: (mean over a of the Euclidean distance to its nearest point in b + mean over b of the
    distance to its nearest point in a) / 2 -- distances, not squared, so the result is in metres.
    NaN if either set is empty.
    """
    a, b = _points(a, "a"), _points(b, "b")
    if len(a) == 0 or len(b) == 0:
        return float("nan")
    return float((_nearest(a, b)[0].mean() + _nearest(b, a)[0].mean()) / 2.0)


def shape_stability(clouds: list[np.ndarray], min_points: int = 20) -> float:
    """Shape change of one dynamic instance across consecutive forecast horizons (lower = more stable).

    Each cloud is rigidly ICP-aligned onto the previous one (``icp``), and the symmetric Chamfer distance
    (``chamfer_distance``) of the aligned pair is averaged over the consecutive pairs. Rigid motion of the
    instance therefore costs nothing; deformation or a scale change does.

    Args:
        clouds: list of (N_k, 3) point clouds of the instance at consecutive horizons, already ego-motion
            compensated and globally scaled by the caller.
        min_points: pairs where either cloud has fewer points are skipped.

    Returns:
        mean Chamfer distance over the kept pairs; NaN if no pair is kept.
    """
    pts = [_points(c, f"clouds[{k}]") for k, c in enumerate(clouds)]
    dists = []
    for prev, cur in zip(pts[:-1], pts[1:]):
        if len(prev) < min_points or len(cur) < min_points:
            continue
        R, t, _ = icp(cur, prev)
        dists.append(chamfer_distance(cur @ R.T + t, prev))
    return float(np.mean(dists)) if dists else float("nan")
