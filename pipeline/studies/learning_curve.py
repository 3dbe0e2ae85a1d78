"""Learning curves of a student run: every kept checkpoint scored on held-out windows.

``fr3d diagnose curve --run RUN``: each checkpoint of the run (``checkpoints/<step>/model.safetensors``, and
the final weights) rolls out the windows of ``split`` (the evaluation's windows: same stride, same horizons)
and is scored twice, in the space it is trained in and in the space it is judged in:

    token     SmoothL1 (the training loss's beta) of the forecast spatial tokens against the true ones, per
              horizon step; ``token_encoder`` the same on the encoder channels only (what the depth head
              reads most, docs/lab/2026-12-15-diagnosis.md)
    depth     AbsRel of the decoded depth against GT, scale & shift (``abs_rel_ss``) and GT-median
              (``abs_rel_med``) alignment, as the evaluation scores it

Copy Last is scored on the same windows (step 0 of every curve: an untrained student is exactly Copy Last),
and so is the Oracle (the true future tokens decoded: the floor of the depth curves).
With ``train_windows`` > 0 the one-step token loss on that many fixed windows of the training stores is
added (``train_token``), the fall the training log shows but on a fixed set, so points compare.

To keep the points, train with ``--checkpoint-every 50 --keep-checkpoints 0`` (0 keeps them all).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from cache_schema.errors import ValidationError
from fr3d_core import metrics as M
from fr3d_core.rollout.methods import token_forecasts
from fr3d_core.rollout.scoring import ALIGNS
from fr3d_core.student.checkpoint import load_student, read_student_header
from pipeline.infra.atomic import atomic_path
from pipeline.studies.diagnose import DiagnoseConfig, split_cases
from pipeline.training.training_run import WEIGHTS_FILE, checkpoints


def run_points(run: Path) -> list[tuple[int, Path]]:
    """(step, weights) of every kept checkpoint of a student run, in step order."""
    points = [(step, folder / WEIGHTS_FILE) for step, folder in checkpoints(run)]
    if not points:
        raise ValidationError(str(run), "no checkpoint with weights: not a student run folder, or nothing kept "
                                        "(train with --checkpoint-every 50 --keep-checkpoints 0)")
    return points


def _token_loss(pred: torch.Tensor, true: torch.Tensor, beta: float) -> np.ndarray:
    """Per-window SmoothL1 of (B, h, w, C) token maps."""
    return F.smooth_l1_loss(pred.float(), true.float(), beta=beta, reduction="none").flatten(1).mean(1).numpy()


def score_windows(case, teacher, spatial: torch.Tensor, pose: torch.Tensor | None, encoder: tuple[int, int],
                  beta: float) -> list[dict]:
    """Token and depth rows of one sequence's windows forecast as ``spatial`` (B, S, h, w, C) (and ``pose``)."""
    w, gt = case.windows, case.gt
    a, b = encoder
    forecasts = token_forecasts(teacher, pose, spatial, w.steps, w.ctx_pose[:, -1])
    rows = []
    for h in case.horizons:
        k = h.steps
        true = w.future_spatial[:, k - 1]
        tok = _token_loss(spatial[:, k - 1], true, beta)
        enc = _token_loss(spatial[:, k - 1, ..., a:b], true[..., a:b], beta)
        for j, (start, end) in enumerate(zip(w.starts, w.ends)):
            base = {"sequence": w.sequence, "start": start, "steps": k,
                    "horizon_s": np.nan if h.seconds is None else h.seconds}
            rows += [{**base, "metric": "token", "value": float(tok[j])},
                     {**base, "metric": "token_encoder", "value": float(enc[j])}]
            if gt["depth"] is None:
                continue
            for short, align in ALIGNS.items():
                r = M.depth_errors(forecasts[j].depth[k], gt["depth"][end + k * w.stride], align=align)
                rows.append({**base, "metric": f"abs_rel_{short}", "value": r["abs_rel"] if r["n"] else np.nan})
    return rows


def _train_windows(meta: dict, n: int, context: int):
    """``n`` fixed windows (context + 1 frames) of the training stores of a run (its ``config.json``), or None."""
    from pipeline.data.token_windows import TokenWindows

    if n <= 0:
        return None
    windows = TokenWindows([Path(s) for s in meta["stores"]], max_length=context + 1,
                           stride=int(meta["config"]["frame_stride"]))
    idx = np.sort(np.random.default_rng(0).choice(len(windows), size=min(n, len(windows)), replace=False))
    pose, spatial = windows.read(idx, context + 1)
    return torch.from_numpy(pose), torch.from_numpy(spatial)


def _train_rows(values: np.ndarray) -> list[dict]:
    return [{"metric": "train_token", "value": float(v), "horizon_s": np.nan} for v in values]


def learning_curve(cfg: DiagnoseConfig, log=print):
    """One row per (checkpoint step, window, horizon, metric); step 0 is Copy Last."""
    import pandas as pd

    if not cfg.run:
        raise ValidationError("diagnose curve", "--run RUN_FOLDER (a student run) is required")
    run = Path(cfg.run)
    points = run_points(run)
    meta = json.loads((run / "config.json").read_text())
    beta = float(meta["config"].get("loss", {}).get("beta", 0.1))
    student_cfg, info = read_student_header(points[0][1])
    context = student_cfg.context
    src, cases = split_cases(cfg, context, info.get("step_s"))
    encoder = tuple(src.attrs["channel_groups"]["encoder"])
    train = _train_windows(meta, cfg.train_windows, context)
    rows = []

    def add(step: int, method: str, new: list[dict]):
        rows.extend({"step": step, "method": method, **r} for r in new)

    for case in cases:  # Copy Last (the last context frame at every step) and the Oracle (the true tokens)
        w = case.windows
        last = w.ctx_spatial[:, -1:].expand(-1, w.max_steps, *w.ctx_spatial.shape[2:])
        add(0, "copy-last", score_windows(case, src.teacher, last, None, encoder, beta))
        add(0, "oracle", score_windows(case, src.teacher, w.future_spatial, w.future_pose, encoder, beta))
    if train is not None:
        _, tr_s = train
        add(0, "copy-last", _train_rows(_token_loss(tr_s[:, context - 1], tr_s[:, context], beta)))
    for step, weights in points:
        model, _ = load_student(weights)
        model = model.to(src.device).eval()
        with torch.no_grad():
            for case in cases:
                w = case.windows
                pose, spatial = model.forecast(w.ctx_pose, w.ctx_spatial, steps=w.max_steps)
                add(step, "student", score_windows(case, src.teacher, spatial.cpu(),
                                                   pose if model.config.pose_stream else None, encoder, beta))
            if train is not None:
                tr_z, tr_s = train
                _, pred = model.forecast(tr_z[:, :context], tr_s[:, :context], steps=1)
                add(step, "student", _train_rows(_token_loss(pred[:, 0].cpu(), tr_s[:, context], beta)))
        log(f"curve {run.name}: step {step} scored")
    return pd.DataFrame(rows)


def curve_table(rows):
    """Mean per (method, step, metric, horizon): the curve itself."""
    return (rows.groupby(["method", "step", "metric", "horizon_s"], dropna=False)["value"].mean()
            .reset_index().sort_values(["metric", "horizon_s", "step"]))


def curve_summary(rows) -> str:
    """The curve as a text table: a row per step, a column per (metric, horizon)."""
    t = curve_table(rows)
    t["column"] = [m if np.isnan(h) else f"{m}@{h:g}s" for m, h in zip(t["metric"], t["horizon_s"])]
    wide = t.pivot_table(index="step", columns="column", values="value", aggfunc="mean")
    return wide.to_string(float_format=lambda v: f"{v:.4f}")


def plot_curve(rows, png: Path, title: str) -> None:
    """Token loss (left) and AbsRel (right) against step, one line per horizon; Copy Last dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = curve_table(rows)
    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    for ax, metrics in zip(axes, (("token", "train_token"), ("abs_rel_ss",), ("abs_rel_med",))):
        for metric in metrics:
            sub = t[t.metric == metric]
            for h, g in sub.groupby("horizon_s", dropna=False):
                name = metric if np.isnan(h) else f"{metric} {h:g} s"
                st = g[g.method == "student"]
                line, = ax.plot(st.step, st.value, marker="o", ms=3, label=name)
                for method, ls in (("copy-last", "--"), ("oracle", ":")):
                    ref = g[g.method == method]
                    if len(ref) and not (method == "oracle" and metric == "token"):  # the Oracle's token loss is 0
                        ax.axhline(float(ref.value.iloc[0]), color=line.get_color(), ls=ls, lw=0.8)
        ax.set_xlabel("step")
        ax.set_title(metrics[0] + (" (dashed: Copy Last)" if metrics[0] == "token" else
                                   " (dashed: Copy Last, dotted: Oracle)"))
        ax.legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    with atomic_path(png) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)
