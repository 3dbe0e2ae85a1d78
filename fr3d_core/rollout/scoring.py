"""Scoring one method's forecast of one window against ground truth: depth per horizon and region, poses,
scale drift, fixed-camera disentanglement, and the per-instance clouds that shape stability compares."""

from __future__ import annotations

import numpy as np

from fr3d_core import metrics as M
from fr3d_core import rigid
from fr3d_core.geometry import unproject
from fr3d_core.rollout.methods import Forecast

REGIONS = ("all", "static", "dynamic")
ALIGNS = {"ss": "scale_shift", "med": "median"}


def _region_masks(motion: np.ndarray | None) -> dict[str, np.ndarray | None]:
    if motion is None:
        return {"all": None}
    return {"all": None, "static": ~motion, "dynamic": motion}


def score_window(f: Forecast, gt: dict, e: int, horizons, c2w_context_last: np.ndarray | None,
                 oracle: Forecast | None, static_camera: bool, stride: int = 1) -> list[dict]:
    """Metric records (horizon, region, metric, value) of one method's forecast of one window whose last
    context frame is ``e``; forecast step k is frame e + k * stride."""
    recs = []
    has_depth = gt.get("depth") is not None  # RE10K-style data: poses only
    for hz in horizons:
        k, t = hz.steps, e + hz.steps * stride
        if k in f.depth and has_depth:
            regions = _region_masks(gt["motion"][t] if "motion" in gt else None)
            for region, mask in regions.items():
                for short, align in ALIGNS.items():
                    # regions are scored under the whole frame's alignment: a few car pixels fitted on their
                    # own would absorb exactly the error that makes dynamic regions hard
                    r = M.depth_errors(f.depth[k], gt["depth"][t], align=align, mask=mask,
                                       align_mask=None if mask is None else np.ones_like(mask))
                    if r["n"]:
                        recs += [(hz, region, f"abs_rel_{short}", r["abs_rel"]),
                                 (hz, region, f"delta1_{short}", r["delta1"])]
        if oracle is not None and k in oracle.depth and k in f.depth:
            recs.append((hz, "all", "scale_vs_oracle", M.depth_scale_ratio(f.depth[k], oracle.depth[k])))
        if f.c2w is not None and c2w_context_last is not None and k >= 2:
            pred = np.concatenate([c2w_context_last[None], f.c2w[:k]])
            p = M.pose_errors(pred, gt["c2w"][e : t + 1 : stride])
            recs += [(hz, "all", "ate", p["ate"]), (hz, "all", "rpe_t", p["rpe_t"]), (hz, "all", "rpe_r", p["rpe_r"])]
    if static_camera and len(horizons) > 1 and "motion" in gt and has_depth:
        first = horizons[0]
        for hz in horizons[1:]:
            if hz.steps not in f.depth or first.steps not in f.depth:
                continue
            a, b = f.depth[first.steps], f.depth[hz.steps]
            t0, t1 = e + first.steps * stride, e + hz.steps * stride
            motion = gt["motion"][t1] | gt["motion"][t0]
            valid = gt["depth"][t1] > 0
            for region, mask in (("static", ~motion & valid), ("dynamic", motion & valid)):
                if mask.sum() == 0:
                    continue
                recs.append((hz, region, "logdepth_change_pct", M.log_depth_change(a, b, mask=mask)))
                recs.append((hz, region, "logdepth_change_pct_aligned",
                             M.log_depth_change(a, b, mask=mask, align_scale=True, scale_mask=~motion & valid)))
    return [{"horizon": hz.label, "seconds": hz.seconds, "steps": hz.steps, "region": region, "metric": m,
             "value": float(v)} for hz, region, m, v in recs if v is not None and np.isfinite(v)]


def instance_clouds(f: Forecast, gt: dict, e: int, horizons, min_pixels: int,
                    stride: int = 1) -> dict[int, list[np.ndarray]]:
    """Per dynamic instance, its forecast points at each horizon in world coordinates of the forecast
    trajectory, with the global scale fixed on the static background (GT median ratio)."""
    if f.c2w is None or "instance" not in gt or "motion" not in gt or gt.get("depth") is None:
        return {}
    clouds: dict[int, list[np.ndarray]] = {}
    for hz in horizons:
        k, t = hz.steps, e + hz.steps * stride
        if k not in f.depth:
            continue
        d, gd = f.depth[k], gt["depth"][t]
        static = ~gt["motion"][t] & (gd > 0) & (gd <= 80)
        s = M.depth_scale_ratio(gd, d, mask=static)
        if not np.isfinite(s):
            continue
        pts_cam = unproject(d * s, gt["K"][t])
        T = f.c2w[k - 1].copy()
        T[:3, 3] *= s
        inst = gt["instance"][t]
        for i in np.unique(inst[gt["motion"][t]]):
            if i == 0:
                continue
            m = (inst == i) & gt["motion"][t] & (gd > 0)
            if m.sum() < min_pixels:
                continue
            clouds.setdefault(int(i), []).append(rigid.apply(T, pts_cam[m]))
    return clouds
