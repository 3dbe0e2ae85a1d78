"""Diagnosis of a trained student: which token errors cost depth, and how much ego-motion the tokens carry.

``fr3d diagnose sensitivity``: on the windows of a split, the teacher's heads decode the TRUE future tokens
with one part replaced by the student's forecast of that part (one channel group of the spatial tokens, or
the pose token), and depth AbsRel (scale & shift) is compared with the untouched true tokens (the Oracle)
and with the student's whole forecast. The part whose replacement costs the most is where the token-space
loss should weigh most. Next to it, the student's relative RMS error per part (||forecast - true|| / ||true||)
and Copy Last's, which is what SmoothL1 in token space sees.

``fr3d diagnose probe``: how much of the ego-motion between frames t and t + k a token kind carries. A small
MLP (and ridge regression, for reference) is fitted on the training store from [token_t, token_t+k] to the
GT relative pose (forward and lateral displacement in metres, yaw in degrees) and scored by R^2 on the
evaluation store; the token kinds are the pose token and the spatial tokens pooled over the grid. The
teacher's own pose head is scored the same way (its decoded relative pose, translation scaled by one
factor fitted on the training store).

``fr3d diagnose curve --run RUN``: learning curves of a student run, see :mod:`pipeline.studies.learning_curve`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

import cache_schema.token_store as TS
from cache_schema import constants as C
from cache_schema.errors import ValidationError
from fr3d_core import metrics as M
from fr3d_core import rigid
from fr3d_core.rollout.methods import token_forecasts
from fr3d_core.student.checkpoint import load_student
from pipeline.stages.evaluate import EvalConfig, SplitSource, sequence_case


@dataclass
class DiagnoseConfig:
    """Settings of a diagnosis run."""

    student: str | None = None  # student weights (sensitivity only)
    run: str | None = None  # student run folder whose kept checkpoints are the points (curve only)
    dataset: str = "synthetic"  # dataset of the manifests and token stores
    split: str = "val"  # split the student is diagnosed on, and the probe scored on
    train: str = "train"  # split the probe is fitted on
    teacher_weights: str | None = None  # which teacher's stores (None: the shipped one)
    max_windows: int | None = None  # at most this many windows (None: all)
    horizons: tuple[float, ...] | None = None  # sensitivity, curve: horizons in seconds (None: the paper's by frame rate)
    stride: int = 4  # sensitivity, curve: frames between windows
    offsets: tuple[int, ...] = (2, 10)  # probe: frames between the two tokens (k)
    seed: int = 0  # seed of the probe's initialisation
    train_windows: int = 64  # curve: fixed training windows for the one-step training token loss (0: none)
    device: str = "cpu"  # where the teacher and the student run: cpu, cuda or cuda:N


# ------------------------------------------------------------------------------------- sensitivity


def _parts(attrs: dict) -> dict[str, tuple[int, int]]:
    return {name: (int(a), int(b)) for name, (a, b) in attrs["channel_groups"].items()}


def _rel_rms(pred: torch.Tensor, true: torch.Tensor) -> float:
    return float(torch.linalg.vector_norm(pred - true) / torch.linalg.vector_norm(true).clamp_min(1e-12))


def _abs_rel(forecasts, gt: dict, frames: list[int]) -> list[float]:
    """AbsRel (scale & shift) of each window's decoded depth (step 1 of its forecast) against GT."""
    out = []
    for f, t in zip(forecasts, frames):
        r = M.depth_errors(f.depth[1], gt["depth"][t], align="scale_shift")
        out.append(r["abs_rel"] if r["n"] else float("nan"))
    return out


def replacements(true_z, true_s, pred_z, pred_s, parts: dict) -> dict[str, tuple]:
    """The token sets decoded for one horizon step: the true tokens, the forecast, and the true tokens with
    one part replaced by the forecast's (each (B, 1, C_z), (B, 1, h, w, C_s)); ``pred_z`` None: no pose
    forecast (the true pose token is kept)."""
    out = {"none (Oracle)": (true_z, true_s), "all (student)": (true_z if pred_z is None else pred_z, pred_s)}
    for name, (a, b) in parts.items():
        s = true_s.clone()
        s[..., a:b] = pred_s[..., a:b]
        out[name] = (true_z, s)
    if pred_z is not None:
        out["pose token"] = (pred_z, true_s)
    return out


def part_errors(true_z, true_s, pred_z, pred_s, last_s, parts: dict) -> dict[str, tuple]:
    """(student, Copy Last) relative RMS token error of each part; the pose token has no Copy Last."""
    out = {name: (_rel_rms(pred_s[..., a:b], true_s[..., a:b]), _rel_rms(last_s[..., a:b], true_s[..., a:b]))
           for name, (a, b) in parts.items()}
    out["all (student)"] = (_rel_rms(pred_s, true_s), _rel_rms(last_s, true_s))
    if pred_z is not None:
        out["pose token"] = (_rel_rms(pred_z, true_z), None)
    return out


def sensitivity_rows(case, teacher, model, parts: dict) -> list[dict]:
    """Per horizon step and replaced part: each window's AbsRel, and the part's token errors (per step)."""
    w, gt = case.windows, case.gt
    pose_s, sp_s = model.forecast(w.ctx_pose, w.ctx_spatial, steps=w.max_steps)
    rows = []
    for k in w.steps:
        true_z, true_s = w.future_pose[:, k - 1 : k], w.future_spatial[:, k - 1 : k]
        pred_z = pose_s[:, k - 1 : k] if model.config.pose_stream else None
        pred_s = sp_s[:, k - 1 : k]
        errs = part_errors(true_z, true_s, pred_z, pred_s, w.ctx_spatial[:, -1:], parts)
        frames = [e + k * w.stride for e in w.ends]
        for name, (z, s) in replacements(true_z, true_s, pred_z, pred_s, parts).items():
            student_err, copy_err = errs.get(name, (None, None))
            for st, v in zip(w.starts, _abs_rel(token_forecasts(teacher, z, s, [1], w.ctx_pose[:, -1]), gt, frames)):
                rows.append({"sequence": w.sequence, "start": st, "steps": k, "replaced": name, "abs_rel_ss": v,
                             "student_rel_rms": student_err, "copy_last_rel_rms": copy_err})
    return rows


def split_cases(cfg: DiagnoseConfig, context: int, step_s: float | None):
    """(split source, its evaluation cases): the windows ``fr3d evaluate`` scores on ``cfg.split``, at most
    ``cfg.max_windows``, for a student of ``context`` frames trained at ``step_s`` seconds per step."""
    ecfg = EvalConfig(dataset=cfg.dataset, splits=(cfg.split,), teacher_weights=cfg.teacher_weights,
                      max_windows=cfg.max_windows, horizons=cfg.horizons, stride=cfg.stride, device=cfg.device)
    src = SplitSource.open(ecfg, cfg.split)
    cases, n = [], 0
    for seq in src.sequences():
        budget = None if cfg.max_windows is None else cfg.max_windows - n
        if budget is not None and budget <= 0:
            break
        case = sequence_case(src, ecfg, seq, context, step_s, budget)
        if case is not None:
            cases.append(case)
            n += len(case.windows)
    if not cases:
        raise ValidationError(f"{cfg.dataset}/{cfg.split}", "no evaluation window fits these horizons")
    return src, cases


def token_sensitivity(cfg: DiagnoseConfig, log=print):
    """The sensitivity table (one row per window, step and replaced part) on ``cfg.split``."""
    import pandas as pd

    model, info = load_student(cfg.student)
    src, cases = split_cases(cfg, model.config.context, info.get("step_s"))
    model = model.to(src.device)
    rows = []
    for case in cases:
        rows += sensitivity_rows(case, src.teacher, model, _parts(src.attrs))
        log(f"sensitivity {cfg.split}/{case.windows.sequence}: {len(case.windows)} windows")
    return pd.DataFrame(rows)


# ------------------------------------------------------------------------------------------- probe

TARGETS = ("forward_m", "lateral_m", "yaw_deg")


def relative_motion(c2w: np.ndarray, k: int) -> np.ndarray:
    """(T - k, 3) forward / lateral displacement and yaw (degrees) from frame t to t + k, in camera t's
    OpenCV axes (z forward, x right)."""
    rel = rigid.invert(c2w[:-k]) @ c2w[k:]
    yaw = np.degrees(np.arctan2(rel[:, 0, 2], rel[:, 2, 2]))
    return np.stack([rel[:, 2, 3], rel[:, 0, 3], yaw], axis=1)


@dataclass
class ProbeData:
    """Per pair of frames (t, t + k) of a store: both frames' tokens, the teacher head's and the GT motion."""

    pose: np.ndarray  # (n, 2 C_z) pose tokens of t and t + k
    pooled: np.ndarray  # (n, 2 C_s) spatial tokens of t and t + k, averaged over the grid
    head: np.ndarray  # (n, 3) the teacher's decoded relative motion (translation in its own scale)
    gt: np.ndarray  # (n, 3) GT relative motion
    groups: np.ndarray  # (n,) sequence of each pair


def probe_data(src: SplitSource, k: int) -> ProbeData:
    """The frame pairs k apart of every sequence of a split's store."""
    parts: dict[str, list] = {f: [] for f in ProbeData.__dataclass_fields__}
    c2w_all = np.stack([np.asarray(v).reshape(4, 4) for v in src.table.column(C.COL_C2W).to_pylist()])
    for sid, o, L in src.sequences():
        if L <= k:
            continue
        z = src.group[TS.POSE][o : o + L].astype(np.float32)
        pooled = src.group[TS.SPATIAL][o : o + L].astype(np.float32).mean(axis=(1, 2))
        with torch.no_grad():
            head = src.teacher.decode_pose(torch.from_numpy(z).to(src.device))["camera_pose"].double().cpu().numpy()
        parts["pose"].append(np.concatenate([z[:-k], z[k:]], 1))
        parts["pooled"].append(np.concatenate([pooled[:-k], pooled[k:]], 1))
        parts["head"].append(relative_motion(head, k))
        parts["gt"].append(relative_motion(c2w_all[src.group[TS.MANIFEST_ROW][o : o + L]], k))
        parts["groups"].append(np.full(L - k, sid))
    return ProbeData(**{f: np.concatenate(v) for f, v in parts.items()})


def r2(pred: np.ndarray, true: np.ndarray, min_std: float = 0.0) -> np.ndarray:
    """Coefficient of determination per column (1 - SSE / SST about the column's own mean); NaN for a column
    whose spread is at most ``min_std`` (nothing to explain: e.g. yaw on a split without turns)."""
    sse = ((pred - true) ** 2).sum(0)
    sst = ((true - true.mean(0)) ** 2).sum(0)
    out = 1 - sse / np.maximum(sst, 1e-12)
    return np.where(true.std(0) > min_std, out, np.nan)


def _standardise(train: np.ndarray, *others: np.ndarray):
    mu, sd = train.mean(0), train.std(0) + 1e-6
    return [(x - mu) / sd for x in (train, *others)] + [(mu, sd)]


def ridge_probe(x: np.ndarray, y: np.ndarray, lam: float = 1.0):
    """Ridge regression on standardised features, fitted once; returns ``predict(x_new)``."""
    xs, (xmu, xsd) = _standardise(x)
    ys, (ymu, ysd) = _standardise(y)
    w = np.linalg.solve(xs.T @ xs + lam * len(xs) * np.eye(xs.shape[1]), xs.T @ ys)
    return lambda a: (a - xmu) / xsd @ w * ysd + ymu


def fit_ridge(x: np.ndarray, y: np.ndarray, x_eval: np.ndarray, lam: float = 1.0) -> np.ndarray:
    """:func:`ridge_probe`'s prediction for ``x_eval``."""
    return ridge_probe(x, y, lam)(x_eval)


def mlp_probe(x: np.ndarray, y: np.ndarray, seed: int = 0, hidden: int = 256, steps: int = 2000,
              weight_decay: float = 1e-2):
    """A one-hidden-layer MLP probe (full-batch AdamW, a fixed schedule: nothing is tuned on the evaluation
    pairs), trained once; returns ``predict(x_new)``."""
    xs, (xmu, xsd) = _standardise(x)
    ys, (ymu, ysd) = _standardise(y)
    torch.manual_seed(seed)
    net = torch.nn.Sequential(torch.nn.Linear(x.shape[1], hidden), torch.nn.ReLU(), torch.nn.Linear(hidden, y.shape[1]))
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3, weight_decay=weight_decay)
    xt, yt = torch.from_numpy(xs).float(), torch.from_numpy(ys).float()
    for _ in range(steps):
        opt.zero_grad()
        torch.nn.functional.mse_loss(net(xt), yt).backward()
        opt.step()

    def predict(a: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return net(torch.from_numpy((a - xmu) / xsd).float()).numpy() * ysd + ymu

    return predict


def fit_mlp(x: np.ndarray, y: np.ndarray, x_eval: np.ndarray, seed: int = 0, **kw) -> tuple[np.ndarray, np.ndarray]:
    """:func:`mlp_probe`'s predictions for the training and the evaluation features."""
    predict = mlp_probe(x, y, seed, **kw)
    return predict(x), predict(x_eval)


def subset(d: ProbeData, keep: np.ndarray) -> ProbeData:
    return ProbeData(**{f: getattr(d, f)[keep] for f in ProbeData.__dataclass_fields__})


def held_out_split(d: ProbeData, fraction: float = 0.25) -> tuple[ProbeData, ProbeData]:
    """(fit, held out): every ``1 / fraction``-th sequence held out whole (pairs of one sequence are alike)."""
    seqs = list(dict.fromkeys(d.groups))
    out = {s for i, s in enumerate(seqs) if i % round(1 / fraction) == round(1 / fraction) - 1}
    held = np.isin(d.groups, list(out))
    return subset(d, ~held), subset(d, held)


def probe_rows(train: ProbeData, evals: dict[str, ProbeData], k: int, seed: int = 0) -> list[dict]:
    """R^2 per target of every probe fitted on ``train``, on each evaluation set (and on ``train`` itself)."""
    rows = []
    floor = 0.01 * train.gt.std(0)  # a target that barely varies in an evaluation set is not scored there

    def add(probe: str, fit: np.ndarray, preds: dict[str, np.ndarray]):
        for name, pred in preds.items():
            score, fitted = r2(pred, evals[name].gt, floor), r2(fit, train.gt)
            rmse = np.sqrt(((pred - evals[name].gt) ** 2).mean(0))
            for i, t in enumerate(TARGETS):
                rows.append({"k": k, "probe": probe, "eval_on": name, "target": t, "r2_eval": float(score[i]),
                             "r2_train": float(fitted[i]), "rmse_eval": float(rmse[i]),
                             "std_eval": float(evals[name].gt[:, i].std()), "n_train": len(train.gt),
                             "n_eval": len(evals[name].gt)})

    for kind in ("pose", "pooled"):
        x = getattr(train, kind)
        for name, predict in (("mlp", mlp_probe(x, train.gt, seed)), ("ridge", ridge_probe(x, train.gt))):
            add(f"{name} on {kind} tokens", predict(x), {n: predict(getattr(e, kind)) for n, e in evals.items()})
    # the teacher's head: its translation in the teacher's scale, one factor fitted on the training pairs
    s = float((train.head[:, :2] * train.gt[:, :2]).sum() / max((train.head[:, :2] ** 2).sum(), 1e-12))
    scale = np.array([s, s, 1.0])
    add(f"teacher pose head (translation x {s:.3g})", train.head * scale, {n: e.head * scale for n, e in evals.items()})
    return rows


def ego_motion_probe(cfg: DiagnoseConfig, log=print):
    """The probe table: R^2 of every probe, target and offset k, fitted on three quarters of the sequences of
    ``cfg.train`` and scored on the held-out quarter and on ``cfg.split``."""
    import pandas as pd

    ecfg = EvalConfig(dataset=cfg.dataset, splits=(cfg.split,), teacher_weights=cfg.teacher_weights,
                      device=cfg.device)
    train_src, eval_src = SplitSource.open(ecfg, cfg.train), SplitSource.open(ecfg, cfg.split)
    rows = []
    for k in cfg.offsets:
        fit, held = held_out_split(probe_data(train_src, k))
        evals = {f"{cfg.train} (held-out sequences)": held, cfg.split: probe_data(eval_src, k)}
        rows += probe_rows(fit, evals, k, cfg.seed)
        log(f"probe k={k}: {len(fit.gt)} fitting pairs, " + ", ".join(f"{len(e.gt)} on {n}" for n, e in evals.items()))
    return pd.DataFrame(rows)


# ----------------------------------------------------------------------------------------- summaries


def sensitivity_summary(rows) -> str:
    """Markdown: per step, each replacement's mean AbsRel, its cost over the Oracle, and the token errors."""
    g = rows.groupby(["steps", "replaced"], sort=False).agg(
        abs_rel_ss=("abs_rel_ss", "mean"), student_rel_rms=("student_rel_rms", "mean"),
        copy_last_rel_rms=("copy_last_rel_rms", "mean"), windows=("abs_rel_ss", "size")).reset_index()
    lines = ["| step | true tokens with this part forecast | AbsRel (s&s) | cost over the Oracle | student rel. RMS "
             "| Copy Last rel. RMS | windows |", "|---|---|---|---|---|---|---|"]
    for k, d in g.groupby("steps", sort=True):
        base = float(d.loc[d["replaced"] == "none (Oracle)", "abs_rel_ss"].iloc[0])
        for r in d.itertuples():
            def f(v):
                return "-" if v is None or v != v else f"{v:.3f}"
            lines.append(f"| {k} | {r.replaced} | {r.abs_rel_ss:.4f} | {r.abs_rel_ss - base:+.4f} | "
                         f"{f(r.student_rel_rms)} | {f(r.copy_last_rel_rms)} | {r.windows} |")
    return "\n".join(lines)


def probe_summary(rows) -> str:
    """Markdown: R^2 on each evaluation set (on the fitting pairs in brackets) per offset, probe and target;
    "-" where the target does not vary there."""
    lines = ["| k | probe | scored on | " + " | ".join(TARGETS) + " |", "|---|---|---|" + "---|" * len(TARGETS)]
    for (k, probe, on), d in rows.groupby(["k", "probe", "eval_on"], sort=False):
        cells = []
        for t in TARGETS:
            r = d[d["target"] == t].iloc[0]
            cells.append(("-" if r.r2_eval != r.r2_eval else f"{r.r2_eval:.2f}") + f" ({r.r2_train:.2f})")
        lines.append(f"| {k} | {probe} | {on} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
