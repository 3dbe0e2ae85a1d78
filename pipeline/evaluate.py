"""The ``evaluate-rollouts`` stage: forecast from N context frames, decode with the teacher's heads, score.

For every evaluation window of a split (every ``stride``-th start whose context and longest horizon fit
in its sequence), each method forecasts the frames after the last context frame:

- ``Oracle``: the teacher run on the real future frames (the store's tokens of those frames).
- ``Copy Last``: the last context frame's tokens for every future step (no pose forecast).
- students (``A2``...``A6``, ``FR3D``): autoregressive rollouts of the forecaster from the context tokens.
- ``CUT3R-Prompt``: the teacher's state after the context queried with the ground-truth future cameras
  through the ray-map path (depth only; its pose would be the prompt).
- ``Const. velocity``: the teacher's context poses extrapolated at constant velocity (pose only).

Context tokens are the token store's: the teacher stepped causally through the sequence up to the last
context frame, so nothing after it is read (tests/pipeline/test_evaluate.py corrupts future images to
prove it). Depth is scored at the teacher's input resolution against GT up to 80 m, per frame, after
least-squares scale-and-shift and after GT-median scaling, on all / static / dynamic pixels (motion
masks; the alignment is the whole frame's, so a region gets no fit of its own); poses after Sim(3) alignment of [last context frame, forecasts up to the horizon] to GT.

Outputs under ``<out>`` (default ``$FR3D_CACHE/results/rollouts/<tag>``): ``results.parquet`` and
``results.csv`` (dataset, split, method, horizon, seconds, steps, region, metric, value, n),
``windows.parquet`` (per-window values), ``paired.csv`` (FR3D minus every other method on the same windows,
with a 95 % interval over sequences: :func:`pipeline.report.paired_differences`), ``claims.csv`` (the paper's
claims about FR3D checked with the same intervals: :func:`pipeline.report.claim_checks`), ``report.md`` and PNG
pictures.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import zarr

import cache_schema.token_store as TS
from cache_schema.errors import ValidationError
from fr3d_core import metrics as M
from fr3d_core import rigid
from fr3d_core.horizons import choose_stride, default_horizons, eval_window_starts, horizon_steps
from fr3d_core.geometry import unproject
from fr3d_core.student.checkpoint import load_student
from fr3d_core.student.model import Forecaster
from fr3d_core.teacher.raymap import build_raymap
from fr3d_core.teacher.tokens import FrameTokens
from pipeline import paths
from pipeline.frames import load_sequences, prepare_for_teacher, store_crop, teacher_images
from pipeline.ingest import dataset_root_of, load_manifest
from pipeline.stores import frozen_teacher, resolve_stores

ORACLE, COPY_LAST, PROMPT, CONST_VEL = "Oracle", "Copy Last", "CUT3R-Prompt", "Const. velocity"
BASELINES = (ORACLE, COPY_LAST, PROMPT, CONST_VEL)
REGIONS = ("all", "static", "dynamic")
ALIGNS = {"ss": "scale_shift", "med": "median"}


@dataclass
class EvalConfig:
    dataset: str = "synthetic"
    splits: tuple[str, ...] = ("val",)
    students: dict[str, str] = field(default_factory=dict)  # method name -> student weights
    baselines: tuple[str, ...] = BASELINES
    teacher_weights: str | None = None  # which teacher's stores (default: the shipped one)
    horizons: tuple[float, ...] | str | None = None  # None: the paper's, by each sequence's frame rate
    stride: int = 4  # frames between evaluation windows
    frame_stride: int | None = None  # frames per forecast step (None: matched to the students' trained step)
    max_windows: int | None = None  # per split (None: all)
    shape_instances: bool = True  # shape stability of dynamic instances (Oracle and students with poses)
    min_instance_pixels: int = 30
    pictures: bool = True
    tag: str = "eval"
    out: str | None = None

    def out_dir(self) -> Path:
        return Path(self.out) if self.out else paths.results_dir() / "rollouts" / self.tag


# ------------------------------------------------------------------------------------------ forecasts


@dataclass
class Forecast:
    """One method's forecast of one window: per horizon step, what can be scored."""

    depth: dict[int, np.ndarray] = field(default_factory=dict)  # step -> (H, W)
    points: dict[int, np.ndarray] = field(default_factory=dict)  # step -> (H, W, 3) self-view pointmap
    c2w: np.ndarray | None = None  # (max_steps, 4, 4) forecast camera-to-world (teacher frame) or None


def _decode(teacher, pose: torch.Tensor, spatial: torch.Tensor) -> dict:
    with torch.no_grad():
        return teacher.decode_geometry(FrameTokens(pose, spatial), with_intrinsics=False)


def token_forecast(teacher, pose_future: torch.Tensor | None, spatial_future: torch.Tensor, steps: list[int],
                   pose_for_heads: torch.Tensor) -> list[Forecast]:
    """Decode forecast tokens of B windows at the horizon steps.

    Args:
        pose_future: (B, S, C_z) forecast pose tokens, or None (the method forecasts no pose).
        spatial_future: (B, S, h, w, C_s).
        steps: 1-based horizon steps to decode depth at.
        pose_for_heads: (B, C_z) pose token handed to the heads when ``pose_future`` is None.
    """
    B = spatial_future.shape[0]
    out = [Forecast() for _ in range(B)]
    for k in steps:
        pose_k = pose_future[:, k - 1] if pose_future is not None else pose_for_heads
        dec = _decode(teacher, pose_k, spatial_future[:, k - 1])
        for b in range(B):
            out[b].depth[k] = dec["depth"][b].numpy()
            out[b].points[k] = dec["pts3d_self"][b].numpy()
    if pose_future is not None:
        with torch.no_grad():
            c2w = teacher.decode_pose(pose_future.flatten(0, 1))["camera_pose"].unflatten(0, pose_future.shape[:2])
        for b in range(B):
            out[b].c2w = c2w[b].double().numpy()
    return out


def prompt_forecasts(teacher, images: torch.Tensor, K: np.ndarray, c2w_gt: np.ndarray, ends: list[int],
                     steps: list[int], stride: int = 1) -> dict[int, Forecast]:
    """CUT3R-Prompt: step the teacher through the frames up to each window's last context frame ``e`` and
    query its state with the GT cameras of frames e + k * stride (relative to the sequence's first frame)."""
    H, W = images.shape[-2:]
    out: dict[int, Forecast] = {}
    wanted = set(ends)
    with torch.no_grad():
        state, memory = teacher.init_state(1)
        for t in range(max(ends) + 1):
            enc = teacher.encode(images[t : t + 1])
            _, state, memory = teacher.step(state, memory, enc)
            if t not in wanted:
                continue
            rel = np.stack([rigid.invert(c2w_gt[0]) @ c2w_gt[t + k * stride] for k in steps])
            ray = build_raymap(torch.from_numpy(rel).float(),
                               torch.from_numpy(K[[t + k * stride for k in steps]]).float(), H, W)
            f = Forecast()
            for i, k in enumerate(steps):
                q = teacher.query(state, memory, ray[i : i + 1])
                f.depth[k] = q["pts3d_self"][0, ..., 2].numpy()
                f.points[k] = q["pts3d_self"][0].numpy()
            out[t] = f
    return out


# ------------------------------------------------------------------------------------------- scoring


def _region_masks(motion: np.ndarray | None) -> dict[str, np.ndarray | None]:
    if motion is None:
        return {"all": None}
    return {"all": None, "static": ~motion, "dynamic": motion}


def score_window(f: Forecast, gt: dict, e: int, horizons, c2w_context_last: np.ndarray | None,
                 oracle: Forecast | None, static_camera: bool, stride: int = 1) -> list[dict]:
    """Metric records (horizon, region, metric, value) of one method's forecast of one window whose last
    context frame is ``e``; forecast step k is frame e + k * stride."""
    recs = []
    for hz in horizons:
        k, t = hz.steps, e + hz.steps * stride
        if k in f.depth:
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
    if static_camera and len(horizons) > 1 and "motion" in gt:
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
    if f.c2w is None or "instance" not in gt or "motion" not in gt:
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


# -------------------------------------------------------------------------------------------- driver


def load_students(students: dict[str, str]) -> dict[str, tuple[Forecaster, dict]]:
    return {name: load_student(path) for name, path in students.items()}


def evaluate_split(cfg: EvalConfig, split: str, teacher=None, students=None, log=print) -> tuple[list[dict], dict]:
    """Per-window metric records of every method on one split, and a sample window for the pictures."""
    store = resolve_stores((f"{cfg.dataset}/{split}",), cfg.teacher_weights)[0]
    attrs = TS.validate_token_store(store)
    g = zarr.open_group(str(store), mode="r")
    teacher = teacher or frozen_teacher(attrs["weights_path"])
    students = students if students is not None else load_students(cfg.students)
    for name, (_, info) in students.items():
        if info.get("teacher_weights_sha256") not in (None, attrs["weights_sha256"]):
            raise ValidationError(str(cfg.students.get(name, name)), f"student {name} was trained on tokens of "
                                  f"another teacher than {store}; retrain it or pick the matching stores")
    N = next(iter(students.values()))[0].config.context if students else 4
    steps_s = {round(float(info["step_s"]), 6) for _, info in students.values() if info.get("step_s")}
    if len(steps_s) > 1:
        raise ValidationError(split, f"students were trained with different steps {sorted(steps_s)} s; "
                                     "evaluate them separately or set frame_stride")
    step_s = steps_s.pop() if steps_s else None
    table = load_manifest(cfg.dataset, split)
    root = dataset_root_of(table)
    crop = store_crop(attrs)
    records: list[dict] = []
    sample: dict = {}
    strides: set[int] = set()
    n_windows = 0
    seq_ids = [str(s) for s in g[TS.SEQ_ID][:]]
    offsets, lengths = g[TS.SEQ_OFFSET][:], g[TS.SEQ_LENGTH][:]
    for si, sid in enumerate(seq_ids):
        if cfg.max_windows is not None and n_windows >= cfg.max_windows:
            break
        o, L = int(offsets[si]), int(lengths[si])
        rows = g[TS.MANIFEST_ROW][o : o + L]
        seq = load_sequences(table.take(rows), root, sequences=[sid], depth=True, motion=True, instance=True)[0]
        stride = cfg.frame_stride or choose_stride(step_s, seq.timestamps_ns, cfg.horizons)
        horizons = horizon_steps(cfg.horizons or default_horizons(seq.timestamps_ns), seq.timestamps_ns, stride)
        steps = sorted({h.steps for h in horizons})
        S = max(steps)
        starts = eval_window_starts(L, N, S, cfg.stride, stride)
        strides.add(stride)
        if cfg.max_windows is not None:
            starts = starts[: cfg.max_windows - n_windows]
        if not starts:
            continue
        n_windows += len(starts)
        gt = prepare_for_teacher(seq, 0, crop)
        gt["c2w"] = np.asarray(gt["c2w"], dtype=np.float64)
        static_camera = bool(seq.extras and seq.extras[0].get("static_camera"))
        pose_all = torch.from_numpy(g[TS.POSE][o : o + L].astype(np.float32))
        spatial_all = torch.from_numpy(g[TS.SPATIAL][o : o + L].astype(np.float32))
        ctx = torch.stack([s + stride * torch.arange(N) for s in starts])  # (B, N) frame indices
        ends = ctx[:, -1].tolist()
        fut = torch.stack([e + stride * torch.arange(1, S + 1) for e in ends])  # (B, S)
        ctx_pose, ctx_sp = pose_all[ctx], spatial_all[ctx]
        with torch.no_grad():
            ctx_c2w = teacher.decode_pose(ctx_pose[:, -1])["camera_pose"].double().numpy()  # (B, 4, 4)
            prev_c2w = teacher.decode_pose(ctx_pose[:, -2])["camera_pose"].double().numpy()
        methods: dict[str, list[Forecast]] = {}
        oracle = token_forecast(teacher, pose_all[fut], spatial_all[fut], steps, ctx_pose[:, -1])
        if ORACLE in cfg.baselines:
            methods[ORACLE] = oracle
        if COPY_LAST in cfg.baselines:
            methods[COPY_LAST] = token_forecast(teacher, None, ctx_sp[:, -1:].expand(-1, S, -1, -1, -1), steps,
                                                ctx_pose[:, -1])
        for name, (model, _) in students.items():
            fp, fs = model.forecast(ctx_pose, ctx_sp, steps=S)
            methods[name] = token_forecast(teacher, fp if model.config.pose_stream else None, fs, steps,
                                           ctx_pose[:, -1])
        if CONST_VEL in cfg.baselines:
            methods[CONST_VEL] = [Forecast(c2w=rigid.constant_velocity(np.stack([prev_c2w[b], ctx_c2w[b]]), S))
                                  for b in range(len(starts))]
        if PROMPT in cfg.baselines:
            images = teacher_images(seq.rgb[: max(ends) + 1], crop)
            pf = prompt_forecasts(teacher, images, gt["K"], gt["c2w"], ends, steps, stride)
            methods[PROMPT] = [pf[e] for e in ends]
        for name, fs in methods.items():
            for b, (s, e) in enumerate(zip(starts, ends)):
                base = {"dataset": cfg.dataset, "split": split, "sequence": sid, "start": s, "method": name}
                recs = score_window(fs[b], gt, e, horizons, ctx_c2w[b], oracle[b], static_camera, stride)
                records += [{**base, **r} for r in recs]
                if cfg.shape_instances and fs[b].c2w is not None and fs[b].depth:
                    for inst, clouds in instance_clouds(fs[b], gt, e, horizons, cfg.min_instance_pixels,
                                                        stride).items():
                        v = M.shape_stability(clouds)
                        if np.isfinite(v):
                            records.append({**base, "horizon": "all", "seconds": None, "steps": 0, "region": "dynamic",
                                            "metric": "shape_chamfer", "value": float(v)})
        if not sample or (static_camera is False and sample.get("static_camera")):
            b = len(starts) // 2
            sample = {"sequence": sid, "start": starts[b], "end": ends[b], "horizons": horizons, "static_camera": static_camera,
                      "rgb_last": gt["rgb"][ends[b]].transpose(1, 2, 0), "K": gt["K"][ends[b]],
                      "gt_depth": {h.steps: gt["depth"][ends[b] + h.steps * stride] for h in horizons},
                      "gt_c2w": gt["c2w"][ends[b] : ends[b] + S * stride + 1 : stride], "ctx_c2w": ctx_c2w[b],
                      "stride": stride,
                      "forecasts": {n: fs[b] for n, fs in methods.items()}}
        log(f"evaluate {cfg.dataset}/{split}/{sid}: {len(starts)} windows at stride {stride}, {len(methods)} methods")
    sample["meta"] = {"windows": n_windows, "frame_strides": sorted(strides), "step_s": step_s}
    return records, sample


def aggregate(records: list[dict]):
    """Mean of each (dataset, split, method, horizon, region, metric) over windows, with n."""
    import pandas as pd

    df = pd.DataFrame.from_records(records)
    if df.empty:
        return df
    keys = ["dataset", "split", "method", "horizon", "seconds", "steps", "region", "metric"]
    df["seconds"] = df["seconds"].astype(float)
    agg = df.groupby(keys, dropna=False, sort=False)["value"].agg(["mean", "count"]).reset_index()
    return agg.rename(columns={"mean": "value", "count": "n"})


def evaluate_rollouts(cfg: EvalConfig, log=print, runtime: bool = False, command: str | None = None) -> dict:
    """Evaluate every split; write the tables, report and pictures. Returns paths and the aggregated table."""
    from pipeline.atomic import atomic_path
    from pipeline.report import claim_checks, paired_differences, render_report
    from pipeline.rollout_figures import write_figures

    import pandas as pd

    t0 = time.perf_counter()
    out = cfg.out_dir()
    out.mkdir(parents=True, exist_ok=True)
    students = load_students(cfg.students)
    records, samples = [], {}
    for split in cfg.splits:
        recs, sample = evaluate_split(cfg, split, None, students, log)
        records += recs
        samples[split] = sample
    profile = {}
    if runtime and students:
        from pipeline.runtime import runtime_profile

        attrs = TS.validate_token_store(resolve_stores((f"{cfg.dataset}/{cfg.splits[0]}",), cfg.teacher_weights)[0])
        name, (model, _) = next(((n, s) for n, s in students.items() if "A6" in n), next(iter(students.items())))
        H, W = attrs["input_size"]
        profile[f"{attrs['teacher_preset']} + {model.config.name} ({name})"] = runtime_profile(
            frozen_teacher(attrs["weights_path"]), model, H, W, repeats=3)
    raw = pd.DataFrame.from_records(records)
    table = aggregate(records)
    paired, claims = paired_differences(raw), claim_checks(raw)
    for name, df in (("windows.parquet", raw), ("results.parquet", table)):
        with atomic_path(out / name) as tmp:
            df.to_parquet(tmp, index=False)
    for name, df in (("results.csv", table), ("paired.csv", paired), ("claims.csv", claims)):
        with atomic_path(out / name) as tmp:
            df.to_csv(tmp, index=False)
    figures = write_figures(table, samples, out) if cfg.pictures else []
    report = render_report(table, cfg, figures=[f.relative_to(out) for f in figures], runtime=profile, command=command,
                           meta={k: v.get("meta", {}) for k, v in samples.items()}, paired=paired, claims=claims)
    with atomic_path(out / "report.md") as tmp:
        tmp.write_text(report)
    log(f"evaluate-rollouts: {len(raw)} window values, {len(table)} table rows in {time.perf_counter() - t0:.1f} s -> {out}")
    return {"out": str(out), "report": str(out / "report.md"), "results": str(out / "results.parquet"),
            "paired": str(out / "paired.csv"), "claims": str(out / "claims.csv"),
            "figures": [str(f) for f in figures], "table": table, "runtime": profile, "seconds": time.perf_counter() - t0}
