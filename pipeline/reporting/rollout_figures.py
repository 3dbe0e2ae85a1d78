"""Pictures of rollouts, each made to answer one question. PNG files, written atomically, no display needed.

- depth rows: *where* is each method's forecast depth wrong? GT depth, then per method its forecast depth and
  a per-pixel error map against GT (AbsRel after the scoring's scale & shift, one colour scale for all);
  the "last context" column holds the RGB (GT row) and the teacher's depth of that frame (method rows).
- point cloud: does the forecast scene and ego-motion look right? The near scene (``max_depth``, 40 m) of
  the forecast at the longest horizon, coloured by the last context RGB with moving pixels marked, the
  oracle and forecast camera paths over it, and the paths alone, zoomed to their extent.
- error curves: how does error grow with the horizon, and how sure is it? AbsRel and ATE per method with
  95 % cluster-bootstrap intervals over sequences (:func:`fr3d_core.stats.paired_difference`).

Coordinates of the 3D views (and of ``fr3d export``): the last context frame's camera, OpenCV axes (x right,
y down, z forward), in the teacher's metres. Figures are drawn from a :class:`pipeline.stages.evaluate.PictureSample`;
``*_figure`` functions return the matplotlib figure (for notebooks), the others write it.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from fr3d_core import metrics as M
from fr3d_core import rigid
from fr3d_core.rollout.methods import COPY_LAST, FR3D, ORACLE
from pipeline.infra.atomic import atomic_path
from pipeline.data.images import colourise_depth
from pipeline.reporting.report import labels_of, method_order, role_id

ERROR_MAX = 0.5  # per-pixel AbsRel at the top of the error colour scale, the same for every method
NEAR_M = 40.0  # the near scene the 3D views are framed on
MOVING_RGB = (255, 0, 255)  # moving pixels in the 3D views and exports


def _plt():
    import matplotlib

    if "matplotlib.pyplot" not in sys.modules:  # headless by default; a notebook keeps its inline backend
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=90, format="png")
    _plt().close(fig)
    return path


# ------------------------------------------------------------------------------- geometry of a sample


def error_map(pred: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, float]:
    """Per-pixel |aligned pred - GT| / GT (NaN where GT is not scored) and its mean, which is the window's
    ``abs_rel_ss``: the scale & shift and the pixels are :func:`fr3d_core.metrics.depth_errors`'."""
    r = M.depth_errors(pred, gt, align="scale_shift")
    usable = np.isfinite(gt) & (gt > 1e-3) & (gt <= 80.0) & np.isfinite(pred)
    p = np.clip(pred * r["scale"] + r["shift"], 1e-3, 80.0)
    return np.where(usable, np.abs(p - gt) / np.where(usable, gt, 1.0), np.nan), r["abs_rel"]


def to_last_context(sample) -> np.ndarray:
    """(4, 4) from the teacher's world (the sequence's first camera) to the last context camera."""
    return rigid.invert(sample.ctx_c2w)


def trajectory(sample, method: str) -> np.ndarray | None:
    """(S + 1, 3) camera centres of a method's forecast, the last context camera first (at the origin)."""
    c2w = sample.forecasts[method].c2w
    if c2w is None:
        return None
    T = to_last_context(sample)
    return np.stack([np.zeros(3)] + [(T @ c)[:3, 3] for c in c2w])


def cloud(sample, method: str, step: int, max_depth: float = NEAR_M,
          motion: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """A method's forecast points at ``step`` in the last context camera, up to ``max_depth`` from their
    camera: points (n, 3) float64, colours (n, 3) uint8 (the last context RGB of the pixel), moving (n,)
    bool (the pixel moves in the last context frame; False without masks). None without pose or points."""
    f = sample.forecasts[method]
    if f.c2w is None or step not in f.points:
        return None
    xyz, keep = camera_cloud(f.points[step], to_last_context(sample) @ f.c2w[step - 1], max_depth)
    moving = np.zeros(len(keep), bool) if motion is None else np.asarray(motion, bool).reshape(-1)
    return xyz, sample.rgb_last.reshape(-1, 3)[keep], moving[keep]


def camera_cloud(points: np.ndarray, to_frame: np.ndarray, max_depth: float = NEAR_M) -> tuple[np.ndarray, np.ndarray]:
    """A camera's pointmap (H, W, 3), in its own frame, as points (n, 3) of another frame (``to_frame``: (4, 4),
    this camera's to that one): the finite ones in front of it up to ``max_depth``, and which pixels they are
    ((H * W,) bool)."""
    pts = np.asarray(points).reshape(-1, 3)
    keep = np.isfinite(pts).all(1) & (pts[:, 2] > 0) & (pts[:, 2] < max_depth)
    return rigid.apply(to_frame, pts[keep]), keep


# ---------------------------------------------------------------------------------------- depth rows


def _depth_rows_spec(sample) -> list[tuple[str, dict, object]]:
    """(row name, step -> image, last-context image) rows: GT, then per method its depth and its errors."""
    hs = [h.steps for h in sample.horizons]
    copy = sample.forecasts.get(COPY_LAST)
    # Copy Last decodes the last context frame's own tokens: its depth is the teacher's depth of that frame.
    last_depth = colourise_depth(next(iter(copy.depth.values()))) if copy is not None and copy.depth else None
    rows = [("GT", {k: colourise_depth(sample.gt_depth[k]) for k in hs}, sample.rgb_last)]
    for m in method_order(sample.forecasts):
        depth = sample.forecasts[m].depth
        if not depth:
            continue
        errors = {k: error_map(depth[k], sample.gt_depth[k]) for k in hs if k in depth}
        rows.append((sample.labels[m], {k: colourise_depth(depth[k]) for k in hs if k in depth}, last_depth))
        rows.append(("error", errors, "colourbar"))
    return rows


def depth_rows_figure(sample):
    """GT depth, then per method its forecast depth and per-pixel error; columns: last context, horizons."""
    plt = _plt()
    hs = sample.horizons
    rows = _depth_rows_spec(sample)
    H, W = sample.rgb_last.shape[:2]
    fig, axes = plt.subplots(len(rows), len(hs) + 1, figsize=(1.7 * (len(hs) + 1) * W / H, 1.25 * len(rows)),
                             squeeze=False)
    for ax in axes.flat:
        ax.set_xticks([])
        ax.set_yticks([])
    err_im = None
    for r, (name, cells, first) in enumerate(rows):
        axes[r, 0].set_ylabel(name, fontsize=7, rotation=0, ha="right", va="center")
        if isinstance(first, np.ndarray):
            axes[r, 0].imshow(first)
        for c, h in enumerate(hs, start=1):
            ax = axes[r, c]
            if r == 0:
                ax.set_title(f"t+{h.label}", fontsize=8)
            if h.steps not in cells:
                continue
            if name == "error":
                emap, absrel = cells[h.steps]
                cmap = _plt().get_cmap("magma").with_extremes(bad="0.6")  # grey: no GT (sky), not scored
                err_im = ax.imshow(emap, cmap=cmap, vmin=0.0, vmax=ERROR_MAX)
                ax.text(2, H - 4, f"AbsRel {absrel:.3f}", color="white", fontsize=6, va="bottom",
                        bbox={"facecolor": "black", "alpha": 0.6, "pad": 1, "lw": 0})
            else:
                ax.imshow(cells[h.steps])
        if isinstance(first, str):  # the colour bar's cell
            axes[r, 0].set_frame_on(False)
    axes[0, 0].set_title("last context", fontsize=8)
    if err_im is not None:
        for r, (_, _, first) in enumerate(rows):
            if isinstance(first, str):
                cax = axes[r, 0].inset_axes([0.1, 0.35, 0.8, 0.2])
                fig.colorbar(err_im, cax=cax, orientation="horizontal")
                cax.tick_params(labelsize=5)
                cax.set_title("|error| / GT", fontsize=6)
    fig.suptitle(f"{sample.sequence}: forecast depth after frame {sample.end} (depth: near red, far blue; "
                 f"method rows' first column: the teacher's depth of the last context frame)", fontsize=8)
    fig.tight_layout()
    return fig


def depth_rows(sample, path: Path) -> Path:
    """Write :func:`depth_rows_figure`. ``sample``: a :class:`pipeline.stages.evaluate.PictureSample`."""
    return _save(depth_rows_figure(sample), path)


# --------------------------------------------------------------------------------------- point cloud


def _draw_paths(ax, paths: dict[str, np.ndarray], proj, three_d: bool = False, ms: float = 4) -> None:
    for (name, traj), colour in zip(paths.items(), ("limegreen", "royalblue")):
        xs = proj(traj)
        ax.plot(*xs, "-o", color=colour, lw=2.5, ms=ms, label=name, mec="black", mew=0.4, zorder=5)
    if not three_d:
        ax.plot(0, 0, marker="^", color="black", ms=8, zorder=6, label="last context camera")


def point_cloud_figure(sample, method: str | None = None, motion: np.ndarray | None = None,
                       max_depth: float = NEAR_M):
    """Forecast near-scene point cloud of ``method`` (default: the FR3D under test) at the longest horizon
    with the oracle and forecast camera paths: top-down, perspective and the paths zoomed. None when the
    method has no pose or points, or there is no oracle."""
    plt = _plt()
    method = method or sample.roles.get(FR3D)
    fc, orc = sample.forecasts.get(method), sample.forecasts.get(ORACLE)
    if fc is None or orc is None or fc.c2w is None or orc.c2w is None or not fc.points:
        return None
    k = max(fc.points)
    pts, col, moving = cloud(sample, method, k, max_depth, motion)
    col = np.where(moving[:, None], np.array(MOVING_RGB), col) / 255.0
    paths = {"oracle path": trajectory(sample, ORACLE), f"{sample.labels[method]} forecast": trajectory(sample, method)}
    label = next((h.label for h in sample.horizons if h.steps == k), f"{k} steps")
    fig = plt.figure(figsize=(15, 5.2))
    ax = fig.add_subplot(1, 3, 1)
    ax.scatter(pts[:, 0], pts[:, 2], c=col, s=1.5, lw=0)
    _draw_paths(ax, paths, lambda t: (t[:, 0], t[:, 2]))
    ax.set_xlim(-max_depth / 2, max_depth / 2)
    ax.set_ylim(-2, max_depth)
    ax.set_aspect("equal")
    ax.set_xlabel("x, right (m)")
    ax.set_ylabel("z, forward (m)")
    ax.set_title(f"top-down, forecast at t+{label}; magenta: moving pixels", fontsize=9)
    ax.legend(fontsize=7, loc="upper left")
    ax3 = fig.add_subplot(1, 3, 2, projection="3d")
    ax3.scatter(pts[:, 0], pts[:, 2], -pts[:, 1], c=col, s=1, lw=0)
    _draw_paths(ax3, paths, lambda t: (t[:, 0], t[:, 2], -t[:, 1]), three_d=True)
    ax3.set_xlim(-max_depth / 2, max_depth / 2)
    ax3.set_ylim(0, max_depth)
    ax3.set_xlabel("x (m)", fontsize=7)
    ax3.set_ylabel("z (m)", fontsize=7)
    ax3.set_zlabel("up (m)", fontsize=7)
    ax3.view_init(elev=25, azim=-100)
    ax3.set_title("perspective", fontsize=9)
    _zoomed_paths(fig.add_subplot(1, 3, 3), sample, paths, k)
    fig.suptitle(f"{sample.sequence} from frame {sample.end}: {sample.labels[method]} forecast, near scene "
                 f"(< {max_depth:g} m), in the last context camera", fontsize=10)
    fig.tight_layout()
    return fig


def _zoomed_paths(ax, sample, paths: dict[str, np.ndarray], k: int) -> None:
    """The camera paths alone, top-down, at a scale where their steps can be told apart."""
    _draw_paths(ax, paths, lambda t: (t[:, 0], t[:, 2]), ms=5)
    both = np.concatenate(list(paths.values()))
    lo, hi = both[:, [0, 2]].min(0), both[:, [0, 2]].max(0)
    half = max(0.5, 0.6 * float((hi - lo).max()))
    mid = (lo + hi) / 2
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    ax.set_aspect("equal")
    for h in sample.horizons:
        for (traj, dx, ha) in zip(paths.values(), (6, -6), ("left", "right")):  # oracle right, forecast left
            if h.steps < len(traj):
                ax.annotate(f"t+{h.label}", traj[h.steps, [0, 2]], fontsize=6, xytext=(dx, -2), ha=ha,
                            textcoords="offset points")
    ax.grid(alpha=0.3)
    ax.set_xlabel("x, right (m)")
    ax.set_ylabel("z, forward (m)")
    ax.set_title(f"camera paths, {len(next(iter(paths.values()))) - 1} steps (zoomed)", fontsize=9)
    ax.legend(fontsize=7, loc="best")


def point_cloud(sample, path: Path, method: str | None = None, motion: np.ndarray | None = None,
                max_depth: float = NEAR_M) -> Path | None:
    """Write :func:`point_cloud_figure` (None when there is nothing to draw)."""
    fig = point_cloud_figure(sample, method, motion, max_depth)
    return None if fig is None else _save(fig, path)


# ------------------------------------------------------------------------------------- error curves


def _interval(windows, split: str, method: str, metric: str) -> dict[int, tuple[float, float]]:
    """Steps -> (lo, hi) of the 95 % interval of the method's mean over sequences (none with one sequence)."""
    from fr3d_core.stats import paired_difference

    if windows is None or windows.empty:
        return {}
    w = windows[(windows["split"] == split) & (windows["region"] == "all") & (windows["method"] == method)
                & (windows["metric"] == metric)]
    out = {}
    for steps, g in w.groupby("steps"):
        r = paired_difference(g["value"].to_numpy(), np.zeros(len(g)), g["sequence"].to_numpy())
        if np.isfinite(r["lo"]):
            out[int(steps)] = (r["lo"], r["hi"])
    return out


def error_curves(df, split: str, path: Path, windows=None) -> Path | None:
    """AbsRel (scale & shift) and ATE vs horizon, one line per method, with 95 % intervals over sequences
    from the per-window values (``windows``; none drawn without them), and the FR3D under test minus each
    method on the same windows (paired intervals: tighter, since sequences are shared)."""
    plt = _plt()
    d = df[(df["split"] == split) & (df["region"] == "all")]
    if d.empty:
        return None
    paired = _paired(windows, split)
    fig, axes = plt.subplots(1, 3 if paired is not None else 2, figsize=(16 if paired is not None else 11, 4))
    methods = method_order(d["method"].unique())
    labels, fr3d = labels_of(d), role_id(d, FR3D)
    colour = {m: f"C{i}" for i, m in enumerate(methods)}  # one colour per method in every panel
    for ax, metric, title in ((axes[0], "abs_rel_ss", "depth AbsRel (scale & shift)"), (axes[1], "ate", "ATE")):
        for m in methods:
            r = d[(d["method"] == m) & (d["metric"] == metric)].sort_values("steps")
            if not len(r):
                continue
            ax.plot(r["steps"], r["value"], "-o", ms=3, label=labels[m], color=colour[m], lw=2 if m == fr3d else 1)
            _band(ax, _interval(windows, split, m, metric), colour[m])
        ax.set_xlabel("forecast steps")
        ax.set_title(f"{split}: {title}" + (", 95 % intervals over sequences" if windows is not None else ""),
                     fontsize=9)
        if ax.lines:
            ax.legend(fontsize=7)
    if paired is not None:
        steps = dict(zip(d["horizon"], d["steps"]))
        ax = axes[2]
        for base, g in paired.groupby("baseline", sort=False):
            g = g.assign(steps=g["horizon"].map(steps)).sort_values("steps")
            ax.plot(g["steps"], g["mean"], "-o", ms=3, color=colour.get(base, "grey"), label=labels.get(base, base))
            _band(ax, {s: (lo, hi) for s, lo, hi in zip(g["steps"], g["lo"], g["hi"]) if np.isfinite(lo)},
                  colour.get(base, "grey"))
        ax.axhline(0.0, color="black", lw=0.8)
        ax.set_xlabel("forecast steps")
        ax.set_title(f"{labels.get(fr3d, fr3d)} minus each method, AbsRel (< 0: FR3D better), paired 95 %",
                     fontsize=9)
        ax.legend(fontsize=7)
    fig.tight_layout()
    return _save(fig, path)


def _band(ax, band: dict, colour) -> None:
    if band:
        s = sorted(band)
        ax.fill_between(s, [band[x][0] for x in s], [band[x][1] for x in s], color=colour, alpha=0.15, lw=0)


def _paired(windows, split: str):
    """The FR3D-minus-method AbsRel rows of ``split`` (:func:`pipeline.reporting.report.paired_differences`), or None."""
    from pipeline.reporting.report import paired_differences

    if windows is None or windows.empty or role_id(windows, FR3D) is None:
        return None
    p = paired_differences(windows[windows["split"] == split])
    return p if len(p) else None


def write_figures(df, samples: dict, out: Path, windows=None) -> list[Path]:
    """The pictures of every split. ``windows``: the per-window values for the intervals (default: the
    ``windows.parquet`` the evaluation wrote beside them, when there is one)."""
    if windows is None and (out / "windows.parquet").is_file():
        import pandas as pd

        windows = pd.read_parquet(out / "windows.parquet")
    files = []
    for split, sample in samples.items():
        files.append(depth_rows(sample, out / f"{split}_depth_rows.png"))
        motion = getattr(sample, "motion_last", None)  # moving pixels of the last context frame, where known
        for p in (point_cloud(sample, out / f"{split}_pointcloud.png", motion=motion),
                  error_curves(df, split, out / f"{split}_errors.png", windows)):
            if p is not None:
                files.append(p)
    return files
