"""Pictures of rollouts: forecast depth over horizons per method, 3D point clouds with trajectories, and
error-vs-horizon curves. PNG files, written atomically."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fr3d_core import rigid
from pipeline.atomic import atomic_path
from pipeline.images import colourise_depth
from fr3d_core.rollout.methods import FR3D, ORACLE
from pipeline.report import labels_of, method_order, role_id


def depth_rows(sample, path: Path) -> Path:
    """Rows: GT, then each method with depth; columns: the last context RGB, then the horizons.

    ``sample``: a :class:`pipeline.evaluate.PictureSample`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    hs = sample.horizons
    rows = [("GT", {h.steps: sample.gt_depth[h.steps] for h in hs})]
    rows += [(sample.labels[m], sample.forecasts[m].depth) for m in method_order(sample.forecasts)
             if sample.forecasts[m].depth]
    H, W = sample.rgb_last.shape[:2]
    fig, axes = plt.subplots(len(rows), len(hs) + 1, figsize=(2.2 * (len(hs) + 1) * W / H * 0.7, 1.6 * len(rows)),
                             squeeze=False)
    for r, (name, depth) in enumerate(rows):
        axes[r, 0].imshow(sample.rgb_last if r == 0 else np.zeros_like(sample.rgb_last))
        axes[r, 0].set_ylabel(name, fontsize=7, rotation=0, ha="right", va="center")
        for c, h in enumerate(hs, start=1):
            if h.steps in depth:
                axes[r, c].imshow(colourise_depth(depth[h.steps]))
            if r == 0:
                axes[r, c].set_title(f"t+{h.label}", fontsize=8)
        if r == 0:
            axes[r, 0].set_title("last context", fontsize=8)
    for ax in axes.flat:
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(f"{sample.sequence}: forecast depth after frame {sample.end}", fontsize=9)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=90, format="png")
    plt.close(fig)
    return path


def point_cloud(sample, path: Path, method: str | None = None) -> Path | None:
    """Forecast point cloud of ``method`` (default: the FR3D under test) at the longest horizon coloured by the
    last context RGB, forecast trajectory in blue and oracle trajectory in green; top-down and perspective
    views."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    method = method or sample.roles.get(FR3D)
    fc = sample.forecasts.get(method)
    orc = sample.forecasts.get(ORACLE)
    if fc is None or orc is None or fc.c2w is None or not fc.points:
        return None
    k = max(fc.points)
    pts = fc.points[k].reshape(-1, 3)
    col = sample.rgb_last.reshape(-1, 3) / 255.0
    keep = np.isfinite(pts).all(1) & (pts[:, 2] > 0) & (pts[:, 2] < 60)
    pts_w = rigid.apply(fc.c2w[k - 1], pts[keep])
    col = col[keep]
    start = sample.ctx_c2w[None]
    traj_f = np.concatenate([start, fc.c2w])[:, :3, 3]
    traj_o = np.concatenate([start, orc.c2w])[:, :3, 3]
    fig = plt.figure(figsize=(11, 5))
    ax = fig.add_subplot(1, 2, 1)
    ax.scatter(pts_w[:, 0], pts_w[:, 2], c=col, s=1)
    ax.plot(traj_o[:, 0], traj_o[:, 2], "g-o", ms=3, label="oracle trajectory")
    ax.plot(traj_f[:, 0], traj_f[:, 2], "b-o", ms=3, label=f"{sample.labels[method]} forecast")
    ax.set_aspect("equal")
    ax.set_xlabel("x (teacher frame)")
    ax.set_ylabel("z (forward)")
    ax.set_title(f"top-down, t+{k} frames")
    ax.legend(fontsize=7)
    ax3 = fig.add_subplot(1, 2, 2, projection="3d")
    ax3.scatter(pts_w[:, 0], pts_w[:, 2], -pts_w[:, 1], c=col, s=1)
    ax3.plot(traj_o[:, 0], traj_o[:, 2], -traj_o[:, 1], "g-o", ms=3)
    ax3.plot(traj_f[:, 0], traj_f[:, 2], -traj_f[:, 1], "b-o", ms=3)
    ax3.view_init(elev=20, azim=-110)
    ax3.set_title("perspective")
    fig.suptitle(f"{sample.sequence} from frame {sample.end}: forecast point cloud, coloured by the last context RGB")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=90, format="png")
    plt.close(fig)
    return path


def error_curves(df, split: str, path: Path) -> Path | None:
    """AbsRel (scale & shift) and ATE vs horizon, one line per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = df[(df["split"] == split) & (df["region"] == "all")]
    if d.empty:
        return None
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    methods = method_order(d["method"].unique())
    labels, fr3d = labels_of(d), role_id(d, FR3D)
    colour = {m: f"C{i}" for i, m in enumerate(methods)}  # one colour per method in both panels
    for ax, metric, title in ((axes[0], "abs_rel_ss", "depth AbsRel (scale & shift)"), (axes[1], "ate", "ATE")):
        for m in methods:
            r = d[(d["method"] == m) & (d["metric"] == metric)].sort_values("steps")
            if len(r):
                ax.plot(r["steps"], r["value"], "-o", ms=3, label=labels[m], color=colour[m], lw=2 if m == fr3d else 1)
        ax.set_xlabel("forecast steps")
        ax.set_title(f"{split}: {title}")
        if ax.lines:
            ax.legend(fontsize=7)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=90, format="png")
    plt.close(fig)
    return path


def write_figures(df, samples: dict, out: Path) -> list[Path]:
    files = []
    for split, sample in samples.items():
        files.append(depth_rows(sample, out / f"{split}_depth_rows.png"))
        for p in (point_cloud(sample, out / f"{split}_pointcloud.png"), error_curves(df, split, out / f"{split}_errors.png")):
            if p is not None:
                files.append(p)
    return files
