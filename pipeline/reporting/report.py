"""Markdown tables laid out like the paper's, from the aggregated rollout results table.

Rows are selected by method id and role (``fr3d``: the FR3D under test, ``foresight``: the CUT3R-Foresight it
is compared with; :mod:`fr3d_core.rollout.methods`); the ``label`` column is only printed.
"""

from __future__ import annotations

import itertools
import math
from types import MappingProxyType

from fr3d_core.rollout.methods import BASELINE_IDS, CONST_VEL, COPY_LAST, FORESIGHT, FR3D, ORACLE, PRIVILEGED, PROMPT
from fr3d_core.stats import paired_difference

# Display labels of the students trained by variant (their ids are the variant names).
STUDENT_LABELS = MappingProxyType({"A2": "CUT3R-Foresight (A2)", "A3": "A3: A2 + M_z", "A4": "A4: A3 + autoregressive",
                  "A5": "A5: A3 + info share", "A6": "FR3D (A6)"})
ROLE_NAMES = MappingProxyType({FR3D: "FR3D", FORESIGHT: "CUT3R-Foresight"})


SHIPPED = "-shipped"  # id suffix of the shipped students (pipeline.infra.paths.SHIPPED_STUDENTS)


def student_label(sid: str) -> str:
    """A student's display label: the variant's paper name for ids A2..A6 ("FR3D (A6, shipped)" for a shipped
    one), else the id itself."""
    base = STUDENT_LABELS.get(sid[: -len(SHIPPED)]) if sid.endswith(SHIPPED) else None
    if base is not None:
        return base[:-1] + ", shipped)" if base.endswith(")") else base + " (shipped)"
    return STUDENT_LABELS.get(sid, sid)


def method_order(ids) -> list[str]:
    """Baselines in the paper's order, then the variants A2..A6, then any other student by name."""
    ids = set(ids)
    known = [m for m in (*BASELINE_IDS, *STUDENT_LABELS) if m in ids]
    return known + sorted(ids - set(known))


def labels_of(df) -> dict[str, str]:
    """Method id -> display label, from a results table (ids without a label column are their own label)."""
    if "label" not in df.columns:
        return {m: m for m in df["method"].unique()}
    return dict(zip(df["method"], df["label"]))


def role_id(df, role: str) -> str | None:
    """The id of the method that has ``role`` in a results table, or None."""
    if "role" not in df.columns:
        return None
    ids = df.loc[df["role"] == role, "method"]
    return str(ids.iloc[0]) if len(ids) else None


def _fmt(v, digits=3) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}f}"


def _select(df, **sel):
    """Rows of ``df`` whose columns equal the given values."""
    for k, v in sel.items():
        df = df[df[k] == v]
    return df


def _value(df, **sel):
    q = _select(df, **sel)
    return float(q["value"].iloc[0]) if len(q) else float("nan")


def horizons_of(df) -> list[str]:
    h = df[df["steps"] > 0][["horizon", "steps"]].drop_duplicates().sort_values("steps")
    return h["horizon"].tolist()


def table(df, metrics: list[tuple[str, str]], region: str = "all", methods=None, horizons=None,
          bold_best: bool = True, keep=()) -> str:
    """Rows = methods, column groups = horizons, columns = (metric, label). Lower is better except delta.
    A method without any value is left out, but those in ``keep`` (diverged ones: shown, not hidden)."""
    horizons = horizons or horizons_of(df)
    methods = methods or method_order(df["method"].unique())
    label = labels_of(df)
    head = "| Method | " + " | ".join(f"{label} @{h}" for h in horizons for _, label in metrics) + " |"
    sep = "|---|" + "---|" * (len(horizons) * len(metrics))
    # one pass over the table, not one filter per cell (the first row of a cell, as _value takes it)
    sub = df[(df["region"] == region) & df["metric"].isin([k for k, _ in metrics])]
    first: dict = {}
    for key, v in zip(zip(sub["method"], sub["horizon"], sub["metric"]), sub["value"]):
        first.setdefault(key, float(v))
    vals = {(m, h, k): first.get((m, h, k), float("nan")) for m in methods for h in horizons for k, _ in metrics}
    best = {}
    for h in horizons:
        for k, _ in metrics:
            col = [(vals[(m, h, k)], m) for m in methods if m not in PRIVILEGED and not math.isnan(vals[(m, h, k)])]
            if col:
                best[(h, k)] = (max if k.startswith("delta") else min)(col)[1]
    lines = [head, sep]
    for m in methods:
        if m not in keep and all(math.isnan(vals[(m, h, k)]) for h in horizons for k, _ in metrics):
            continue
        cells = []
        for h in horizons:
            for k, _ in metrics:
                s = _fmt(vals[(m, h, k)])
                cells.append(f"**{s}**" if bold_best and best.get((h, k)) == m and s != "-" else s)
        lines.append(f"| {label.get(m, m)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def gap_closed(df, metric: str = "abs_rel_ss", method: str | None = None) -> dict[str, float]:
    """Fraction of the Copy-Last-to-Oracle gap a method (default: the FR3D under test) closes per horizon:
    (CL - m) / (CL - Oracle)."""
    method = method or role_id(df, FR3D)
    return {h: gap_share(*(_value(df, method=x, horizon=h, metric=metric, region="all")
                           for x in (COPY_LAST, ORACLE, method))) for h in horizons_of(df)}


def gap_share(copy_last: float, oracle: float, value: float) -> float:
    """(Copy Last - value) / (Copy Last - Oracle): the share of the gap a method closes; NaN where there is none."""
    return (copy_last - value) / (copy_last - oracle) if abs(copy_last - oracle) > 1e-9 else float("nan")


PAIRED_COLUMNS = ["dataset", "split", "method", "baseline", "horizon", "metric", "mean", "lo", "hi", "n", "sequences"]
CLAIM_COLUMNS = ["dataset", "split", "about", "method", "claim", "horizon", "mean", "lo", "hi", "n", "sequences", "holds",
                 "resolved"]
# How far above the Oracle's (the teacher on the true future frames) the FR3D under test's pose ATE may lie for its
# pose stream to count as carrying the teacher's motion (a check on the teacher, beside the paper's claims).
ORACLE_ATE_FACTOR = 1.5


def compare_windows(windows, a: dict, b: dict, level: float = 0.95, scale: float = 1.0) -> dict | None:
    """:func:`fr3d_core.stats.paired_difference` of the rows selected by ``a`` minus ``scale`` x those selected by
    ``b`` (column == value filters), paired by window (sequence, start); None where no window has both."""
    import pandas as pd

    def series(sel):
        return _select(windows, **sel).set_index(["sequence", "start"])["value"]

    j = pd.concat([series(a).rename("a"), series(b).rename("b")], axis=1, join="inner").dropna()
    if j.empty:
        return None
    return paired_difference(j["a"].to_numpy(), scale * j["b"].to_numpy(),
                             j.index.get_level_values("sequence").to_numpy(), level=level)


def paired_differences(windows, method: str | None = None, metric: str = "abs_rel_ss", region: str = "all",
                       level: float = 0.95):
    """``method`` (default: the FR3D under test) minus every other method on the same windows, per split and
    horizon, with the interval of :func:`fr3d_core.stats.paired_difference` over sequences. ``windows`` is the
    per-window table (``windows.parquet``); returns a DataFrame of :data:`PAIRED_COLUMNS` with method ids
    (empty without ``method``)."""
    import pandas as pd

    if windows.empty:
        return pd.DataFrame(columns=PAIRED_COLUMNS)
    method = method or role_id(windows, FR3D)
    w = windows[(windows["metric"] == metric) & (windows["region"] == region)]
    rows = []
    for (dataset, split, horizon), d in w.groupby(["dataset", "split", "horizon"], sort=False):
        if method not in set(d["method"]):
            continue
        for base in method_order(d["method"].unique()):
            r = None if base == method else compare_windows(d, {"method": method}, {"method": base}, level)
            if r is not None:
                rows.append({"dataset": dataset, "split": split, "method": method, "baseline": base,
                             "horizon": horizon, "metric": metric, "mean": r["mean"], "lo": r["lo"], "hi": r["hi"],
                             "n": r["n"], "sequences": r["groups"]})
    return pd.DataFrame(rows, columns=PAIRED_COLUMNS)


def claim_checks(windows, level: float = 0.95):
    """The paper's claims about the FR3D under test (role ``fr3d``) checked per split on the same windows, each with
    the interval over sequences (``about`` "paper"): it beats Copy Last and CUT3R-Foresight at the two longest
    horizons (AbsRel, scale & shift), its error grows from each horizon to the next, dynamic pixels are harder
    than static ones (under the frame's alignment), and its pose ATE beats constant-velocity extrapolation. Beside
    them what the method needs of its teacher (``about`` "teacher"), at the same horizons: the Oracle's pose ATE
    beats constant velocity (the teacher's future poses say more than a straight line through its context),
    CUT3R-Prompt beats Copy Last (the ray-map path forecasts), and the FR3D's ATE lies below
    :data:`ORACLE_ATE_FACTOR` x the Oracle's. ``holds``: the point estimate has the claimed sign; ``resolved``:
    the interval excludes 0. Returns a DataFrame of :data:`CLAIM_COLUMNS`."""
    import pandas as pd

    if windows.empty:
        return pd.DataFrame(columns=CLAIM_COLUMNS)
    method, foresight = role_id(windows, FR3D), role_id(windows, FORESIGHT)
    depth = {"metric": "abs_rel_ss", "region": "all"}
    rows = []
    for (dataset, split), w in windows.groupby(["dataset", "split"], sort=False):
        hs, present = horizons_of(w), set(w["method"])
        checks = []  # (about, claim, horizon label, a, b, scale of b, sign of a - scale b that the claim predicts)
        if method in present:
            for base, name in ((COPY_LAST, "Copy Last"), (foresight, ROLE_NAMES[FORESIGHT])):
                checks += [("paper", f"FR3D beats {name} (AbsRel)", h, {"method": method, "horizon": h, **depth},
                            {"method": base, "horizon": h, **depth}, 1.0, -1) for h in hs[-2:] if base is not None]
            checks += [("paper", "FR3D error grows with the horizon (AbsRel)", f"{h0} -> {h1}",
                        {"method": method, "horizon": h1, **depth}, {"method": method, "horizon": h0, **depth}, 1.0, 1)
                       for h0, h1 in itertools.pairwise(hs)]
            checks += [("paper", "FR3D dynamic regions harder than static (AbsRel)", h,
                        {"method": method, "horizon": h, **depth, "region": "dynamic"},
                        {"method": method, "horizon": h, **depth, "region": "static"}, 1.0, 1) for h in hs[-2:]]
            checks += [("paper", "FR3D pose ATE beats Const. velocity", h, {"method": method, "horizon": h, "metric": "ate"},
                        {"method": CONST_VEL, "horizon": h, "metric": "ate"}, 1.0, -1) for h in hs[-2:]]
            checks += [("teacher", f"FR3D pose ATE below {ORACLE_ATE_FACTOR:g}x the Oracle's", h,
                        {"method": method, "horizon": h, "metric": "ate"}, {"method": ORACLE, "horizon": h, "metric": "ate"},
                        ORACLE_ATE_FACTOR, -1) for h in hs[-2:]]
        checks += [("teacher", "Oracle pose ATE beats Const. velocity", h, {"method": ORACLE, "horizon": h, "metric": "ate"},
                    {"method": CONST_VEL, "horizon": h, "metric": "ate"}, 1.0, -1) for h in hs[-2:]]
        checks += [("teacher", "CUT3R-Prompt beats Copy Last (AbsRel)", h, {"method": PROMPT, "horizon": h, **depth},
                    {"method": COPY_LAST, "horizon": h, **depth}, 1.0, -1) for h in hs[-2:]]
        for about, claim, h, a, b, scale, sign in checks:
            r = compare_windows(w, a, b, level, scale)
            if r is None:
                continue
            rows.append({"dataset": dataset, "split": split, "about": about, "method": a["method"], "claim": claim,
                         "horizon": h, "mean": r["mean"], "lo": r["lo"], "hi": r["hi"], "n": r["n"],
                         "sequences": r["groups"], "holds": bool(sign * r["mean"] > 0),
                         "resolved": bool(r["lo"] > 0 or r["hi"] < 0)})
    return pd.DataFrame(rows, columns=CLAIM_COLUMNS)


def interval_text(m: float, lo: float, hi: float) -> str:
    return f"{m:+.3f} [{lo:+.3f}, {hi:+.3f}]" if not math.isnan(lo) else f"{m:+.3f}"


def claims_table(claims) -> str:
    lines = ["| Claim | Horizon | Difference [95 % interval] | Holds | Resolved by this split |", "|---|---|---|---|---|"]
    for r in claims.itertuples():
        lines.append(f"| {r.claim} | {r.horizon} | {interval_text(r.mean, r.lo, r.hi)} | {'yes' if r.holds else '**no**'} | "
                     f"{'yes' if r.resolved else 'no'} |")
    return "\n".join(lines)


def paired_table(paired, horizons, labels: dict[str, str]) -> str:
    """Rows = baselines, columns = horizons; a cell is ``mean [lo, hi]``, bold where the interval lies below 0."""
    lines = ["| Method | " + " | ".join(f"@{h}" for h in horizons) + " |", "|---|" + "---|" * len(horizons)]
    for base in method_order(paired["baseline"].unique()):
        cells = []
        for h in horizons:
            r = paired[(paired["baseline"] == base) & (paired["horizon"] == h)]
            if r.empty:
                cells.append("-")
                continue
            m, lo, hi = (float(r[k].iloc[0]) for k in ("mean", "lo", "hi"))
            s = interval_text(m, lo, hi)
            cells.append(f"**{s}**" if hi < 0 else s)
        lines.append(f"| {labels.get(base, base)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def render_report(df, cfg, figures=(), runtime: dict | None = None, command: str | None = None,
                  meta: dict | None = None, paired=None, claims=None, viewers=()) -> str:
    """The whole Markdown report: per split, the paper's tables (``paired``: :func:`paired_differences`,
    ``claims``: :func:`claim_checks`), the pictures and links to the 3D viewers (``viewers``: relative paths)."""
    lines = [f"# Rollout evaluation: {cfg.dataset} ({', '.join(cfg.splits)})", ""]
    if command:
        lines += [f"Regenerate with `{command}`.", ""]
    lines += [("Depth: AbsRel / delta1 (< 1.25) on GT pixels up to 80 m at the teacher's input resolution, mean "
              "over frames; `ss` = per-frame least-squares scale and shift, `med` = GT median scaling. Pose: ATE, "
              "RPE_t (metres, after the Sim(3) alignment to GT), RPE_R (degrees) after Sim(3) alignment "
              "of [last context frame, forecasts up to the horizon] to GT. n = windows (or instances) averaged."), ""]
    for split in cfg.splits:
        d = df[df["split"] == split]
        if d.empty:
            continue
        lines += _split_heading(d, cfg.dataset, split, (meta or {}).get(split) or {})
        d, notes = mark_diverged(d)
        lines += notes
        lines += _method_tables(d)
        lines += _comparisons(d, _of_split(paired, split), _of_split(claims, split))
        lines += _stability_tables(d)
    lines += _runtime_table(runtime or {})
    if figures:
        lines += ["## Pictures", ""] + [f"![{f.stem}]({f.as_posix()})" for f in figures] + [""]
    if viewers:
        lines += ["3D viewer of the pictured window (one self-contained HTML file; it opens offline): "
                  + ", ".join(f"[{v.name}]({v.as_posix()})" for v in viewers), ""]
    return "\n".join(lines)


def _of_split(df, split: str):
    return df[df["split"] == split] if df is not None and not df.empty else None


def _split_heading(d, dataset: str, split: str, m: dict) -> list[str]:
    orc = d[(d["method"] == ORACLE) & (d["metric"] == "abs_rel_ss") & (d["region"] == "all")]
    nwin = int(orc["n"].max()) if len(orc) else 0
    step = (f"; {'/'.join(map(str, m['frame_strides']))} frames per forecast step"
            + (f" (students trained at {m['step_s']:.2f} s per step)" if m.get("step_s") else "")
            if m.get("frame_strides") else "")
    return [f"## {dataset} / {split} ({nwin} windows, horizons {', '.join(horizons_of(d))}{step})", ""]


NONFINITE = "nonfinite_frac"  # the metric pipeline.stages.evaluate records per forecast: non-finite depth pixels
DIVERGED = " (diverged)"


def diverged_methods(df) -> dict[str, float]:
    """Method id -> its mean fraction of non-finite forecast depth pixels, for methods where it is not 0."""
    if "metric" not in df.columns:
        return {}
    frac = df[df["metric"] == NONFINITE].groupby("method", sort=False)["value"].mean()
    return {str(m): float(v) for m, v in frac.items() if v > 0}


def mark_diverged(d):
    """The table with every diverged method's label marked, and a note naming them with their fraction of
    non-finite pixels (nothing where every forecast is finite): their scores cover only their finite pixels."""
    div = diverged_methods(d)
    if not div:
        return d, []
    d = d.copy()
    labels = labels_of(d)
    d.loc[d["method"].isin(list(div)), "label"] = d["label"].astype(str) + DIVERGED
    lines = [("**Diverged methods**: their forecasts hold non-finite depth; the scores below cover only their "
             "finite pixels and frames."), "", "| Method | non-finite forecast depth pixels |", "|---|---|"]
    lines += [f"| {labels.get(m, m)} | {100 * v:.1f} % |" for m, v in div.items()]
    return d, lines + [""]


def _method_tables(d) -> list[str]:
    """Depth under both alignments, pose, the ablation layout, and depth per region (where there are motion
    masks: without them the static and dynamic tables are left out, not printed empty)."""
    keep = set(diverged_methods(d))
    hs = horizons_of(d)
    pose_hs = [h for h in hs if not d[(d["horizon"] == h) & (d["metric"] == "ate")].empty]
    abl = [m for m in method_order(d["method"].unique()) if m in (ORACLE, COPY_LAST) or m not in BASELINE_IDS]
    lines = ["### Depth, scale & shift", "", table(d, [("abs_rel_ss", "AbsRel"), ("delta1_ss", "δ1")], keep=keep), ""]
    lines += ["### Depth, GT median scaling", "", table(d, [("abs_rel_med", "AbsRel"), ("delta1_med", "δ1")],
                                                        keep=keep), ""]
    lines += ["### Camera pose", "", table(d, [("ate", "ATE"), ("rpe_t", "RPE_t"), ("rpe_r", "RPE_R")],
                                            horizons=pose_hs), ""]
    lines += ["### Ablation (paper Table 3 layout)", "",
              table(d, [("abs_rel_ss", "AbsRel"), ("delta1_ss", "δ1"), ("ate", "ATE"), ("rpe_t", "RPE_t"),
                        ("rpe_r", "RPE_R")], methods=abl, horizons=hs[-2:]), ""]
    for region in ("static", "dynamic"):
        if (d["region"] == region).any():
            lines += [f"### Depth on {region} regions, scale & shift (the frame's alignment)", "",
                      table(d, [("abs_rel_ss", "AbsRel"), ("delta1_ss", "δ1")], region=region), ""]
    return lines


def _comparisons(d, paired, claims) -> list[str]:
    """The gap the FR3D under test closes, its paired differences and the claims checked."""
    lines, labels, fr3d = [], labels_of(d), role_id(d, FR3D)
    if fr3d is not None:
        gc = gap_closed(d, method=fr3d)
        lines += [f"### Copy-Last-to-Oracle gap closed by {labels[fr3d]} (AbsRel, scale & shift)", "",
                  "| " + " | ".join(gc) + " |", "|" + "---|" * len(gc),
                  "| " + " | ".join(_fmt(v, 2) for v in gc.values()) + " |", ""]
    if paired is not None and not paired.empty:
        method = paired["method"].iloc[0]
        n_seq = int(paired["sequences"].max())
        hs = [h for h in horizons_of(d) if h in set(paired["horizon"])]
        lines += [(f"### {labels.get(method, method)} minus each method: AbsRel (scale & shift) on the same windows, "
                  f"with the 95 % interval over the {n_seq} sequences"), "",
                  ("Negative = lower error than that method. The interval comes from resampling whole sequences "
                  "(their windows are correlated); **bold** where it lies entirely below 0, i.e. where this split "
                  "resolves the win."), "", paired_table(paired, hs, labels), ""]
    paper = claims[claims["about"] == "paper"] if claims is not None and not claims.empty else None
    teacher = claims[claims["about"] == "teacher"] if claims is not None and not claims.empty else None
    if paper is not None and not paper.empty:
        method = paper["method"].iloc[0]
        lines += [f"### The paper's claims checked on this split (FR3D = {labels.get(method, method)})", "",
                  ("Difference = the claim's left side minus its right side on the same windows (e.g. FR3D minus "
                  "Copy Last, the error at the later minus the earlier horizon, dynamic minus static), with the "
                  "95 % interval from resampling whole sequences. Holds: the difference has the claimed sign; "
                  "resolved: the interval excludes 0."), "", claims_table(paper), ""]
    if teacher is not None and not teacher.empty:
        fr3d = teacher.loc[teacher["claim"].str.startswith("FR3D"), "method"]
        named = f" ({labels.get(fr3d.iloc[0], fr3d.iloc[0])})" if not fr3d.empty else ""
        lines += ["### What the method needs of its teacher, checked on this split", "",
                  ("The Oracle is the teacher run on the true future frames: its future poses should beat a straight "
                  "line through the context; CUT3R-Prompt queries the teacher's state with the future ray maps; the "
                  f"FR3D under test{named} should carry the teacher's motion (ATE minus {ORACLE_ATE_FACTOR:g} x the "
                  "Oracle's). Same differences and intervals as above."), "", claims_table(teacher), ""]
    return lines


def _stability_tables(d) -> list[str]:
    """Scale drift, fixed-camera disentanglement and the shape stability of moving instances."""
    lines, hs = [], horizons_of(d)
    if not d[d["metric"] == "scale_vs_oracle"].empty:
        lines += ["### Scale drift: median depth ratio forecast / oracle", "",
                  table(d[d["method"] != ORACLE], [("scale_vs_oracle", "scale")], bold_best=False), ""]
    dis = d[d["metric"].str.startswith("logdepth_change")]
    if not dis.empty:
        lines += [(f"### Fixed-camera disentanglement (static-camera sequences): mean |log depth ratio| (%) vs the "
                  f"{hs[0]} forecast"), ""]
        for region in ("static", "dynamic"):
            lines += [f"{region} regions:", "",
                      table(dis, [("logdepth_change_pct", "raw"), ("logdepth_change_pct_aligned", "scale-aligned")],
                            region=region, horizons=list(hs[1:]), bold_best=False), ""]
    sh = d[d["metric"] == "shape_chamfer"]
    if not sh.empty:
        labels = labels_of(d)
        lines += ["### Shape stability of dynamic instances: Chamfer between consecutive horizons (m)", "",
                  "| Method | Chamfer | instances |", "|---|---|---|"]
        for m in method_order(sh["method"].unique()):
            r = sh[sh["method"] == m]
            lines.append(f"| {labels.get(m, m)} | {_fmt(float(r['value'].iloc[0]), 4)} | {int(r['n'].iloc[0])} |")
        lines.append("")
    return lines


def _runtime_table(runtime: dict) -> list[str]:
    if not runtime:
        return []
    lines = ["## Runtime (4 context + 10 forecast frames)", "", ("| preset | device | context step (ms) | "
             "forecast step (ms) | head decode (ms) | total (s) | peak memory (MB) |"), "|---|---|---|---|---|---|---|"]
    for name, r in runtime.items():
        lines.append(f"| {name} | {r['device']} | {r['context_step_ms']:.1f} | {r['forecast_step_ms']:.1f} | "
                     f"{r['decode_ms']:.1f} | {r['total_s']:.2f} | {r['peak_mb']:.0f} |")
    return lines + [""]


def headline(df, split: str) -> dict:
    """A few numbers for logs and closing notes: AbsRel (ss) per method label at each horizon of a split."""
    d = df[(df["split"] == split) & (df["metric"] == "abs_rel_ss") & (df["region"] == "all")]
    labels = labels_of(d) if len(d) else {}
    return {labels.get(m, m): {h: round(_value(d, method=m, horizon=h), 4) for h in horizons_of(d)}
            for m in method_order(d["method"].unique())}


# ------------------------------------------------------------------------------------ the zero-shot table

DATASET_NAMES = MappingProxyType({"synthetic": "Synthetic", "kitti": "KITTI", "nuscenes": "nuScenes", "waymo": "Waymo",
                 "re10k": "RE10K", "dre10k": "D-RE10K"})
ZEROSHOT_METRICS = ("abs_rel_ss", "delta1_ss", "abs_rel_med", "delta1_med", "ate", NONFINITE)
ZEROSHOT_COLUMNS = ["dataset", "split", "method", "label", "role", "horizon", "seconds", "steps", "metric", "value",
                    "lo", "hi", "n", "sequences"]


def zeroshot_cells(windows, level: float = 0.95):
    """Per dataset, split, method, horizon and depth metric (all pixels): the mean over windows (the results
    table's number) and its interval over sequences (:func:`fr3d_core.stats.paired_difference` against 0:
    whole sequences resampled). Returns a DataFrame of :data:`ZEROSHOT_COLUMNS`."""
    import numpy as np
    import pandas as pd

    w = windows[windows["metric"].isin(ZEROSHOT_METRICS) & (windows["region"] == "all")] if len(windows) else windows
    keys = ["dataset", "split", "method", "label", "role", "horizon", "seconds", "steps", "metric"]
    rows = []
    for key, d in w.groupby(keys, sort=False, dropna=False):
        v = d["value"].to_numpy(dtype=float)
        r = paired_difference(v, np.zeros_like(v), d["sequence"].to_numpy(), level=level) if np.isfinite(v).any() \
            else {"mean": float("nan"), "lo": float("nan"), "hi": float("nan"), "n": 0, "groups": 0}
        rows.append({**dict(zip(keys, key)), "value": r["mean"], "lo": r["lo"], "hi": r["hi"], "n": r["n"],
                     "sequences": r["groups"]})
    return pd.DataFrame(rows, columns=ZEROSHOT_COLUMNS)


def _zs_columns(df) -> list[tuple[str, str, str]]:
    """(dataset, split, horizon) in the order the splits were evaluated, horizons by steps."""
    cols = []
    for (dataset, split), d in df.groupby(["dataset", "split"], sort=False):
        cols += [(dataset, split, h) for h in horizons_of(d)]
    return cols


def _zs_head(col, label: str = "") -> str:
    dataset, split, h = col
    return f"{DATASET_NAMES.get(dataset, dataset)} {split} @{h}" + (f" {label}" if label else "")


def zeroshot_table(cells, metrics: list[tuple[str, str]]) -> str:
    """Rows = methods, columns = dataset/split x horizon x metric (the paper's zero-shot layout); the best
    method of a column but the Oracle in bold; diverged methods are marked and kept. Columns no method has a
    value in are left out (RE10K has no depth GT, its poses are in the pose table)."""
    vals = {(r.method, r.dataset, r.split, r.horizon, r.metric): r.value for r in cells.itertuples()}
    keys = {k for k, _ in metrics}
    have = {(d, s, h) for (_, d, s, h, k), v in vals.items() if k in keys and not math.isnan(v)}
    cols = [c for c in _zs_columns(cells) if c in have]
    div = diverged_methods(cells)
    label = {m: lab + (DIVERGED if m in div else "") for m, lab in labels_of(cells).items()}
    methods = method_order(cells["method"].unique())
    lines = ["| Method | " + " | ".join(_zs_head(c, lab) for c in cols for _, lab in metrics) + " |",
             "|---|" + "---|" * (len(cols) * len(metrics))]
    best = {}
    for c in cols:
        for k, _ in metrics:
            col = [(vals[(m, *c, k)], m) for m in methods if m not in PRIVILEGED and not math.isnan(vals.get((m, *c, k), math.nan))]
            if col:
                best[(c, k)] = (max if k.startswith("delta") else min)(col)[1]
    for m in methods:
        cells_m = [vals.get((m, *c, k), math.nan) for c in cols for k, _ in metrics]
        if m not in div and all(math.isnan(v) for v in cells_m):
            continue
        out = [f"**{_fmt(v)}**" if best.get((c, k)) == m and not math.isnan(v) else _fmt(v)
               for v, (c, k) in zip(cells_m, [(c, k) for c in cols for k, _ in metrics])]
        lines.append(f"| {label.get(m, m)} | " + " | ".join(out) + " |")
    return "\n".join(lines)


def zeroshot_paired_table(paired, labels: dict[str, str]) -> str:
    """The FR3D under test minus each method, columns = dataset/split x horizon: ``mean [lo, hi]``, bold where
    the interval lies below 0."""
    cols = [(r.dataset, r.split, r.horizon) for r in paired[["dataset", "split", "horizon"]].drop_duplicates()
            .itertuples()]
    lines = ["| Method | " + " | ".join(_zs_head(c) for c in cols) + " |", "|---|" + "---|" * len(cols)]
    for base in method_order(paired["baseline"].unique()):
        out = []
        for dataset, split, h in cols:
            r = paired[(paired["baseline"] == base) & (paired["dataset"] == dataset) & (paired["split"] == split)
                       & (paired["horizon"] == h)]
            m, lo, hi = (float(r[k].iloc[0]) for k in ("mean", "lo", "hi")) if len(r) else (math.nan,) * 3
            s = "-" if math.isnan(m) else interval_text(m, lo, hi)
            out.append(f"**{s}**" if hi < 0 else s)
        lines.append(f"| {labels.get(base, base)} | " + " | ".join(out) + " |")
    return "\n".join(lines)


def render_zeroshot_report(cells, paired, skipped: list[str], reports: dict, command: str | None = None) -> str:
    """The zero-shot report: the table under both alignments, the paired intervals, what was skipped and
    links to each split's own report."""
    labels = labels_of(cells)
    lines = ["# Zero-shot evaluation", ""] + ([f"Regenerate with `{command}`.", ""] if command else [])
    lines += [("Each split by its dataset's protocol: horizons by its clock (10 Hz driving 0.2 / 0.6 / 1.0 / 2.0 s, "
              "nuScenes camera sweeps at 12 Hz 0.75 / 1.25 / 2.5 s, indoor clips t+1 / t+3 / t+5 frames, synthetic "
              "splits by their frame rate), depth AbsRel / δ1 (< 1.25) on valid GT pixels up to 80 m at the "
              "teacher's input resolution (sparse LiDAR: only pixels with a return), mean over windows; KITTI "
              "forecasts from the Eigen test frames, scored inside Garg's crop. `ss` = per-frame least-squares "
              "scale and shift, `med` = GT median scaling. 95 % intervals over sequences: `zeroshot.csv`."), ""]
    div = diverged_methods(cells)
    if div:
        lines += [(f"Marked diverged: {', '.join(labels.get(m, m) for m in div)} (non-finite forecast depth; "
                  "scores cover only the finite pixels)."), ""]
    for title, metrics in (("Depth, scale & shift", [("abs_rel_ss", "AbsRel"), ("delta1_ss", "δ1")]),
                           ("Depth, GT median scaling", [("abs_rel_med", "AbsRel"), ("delta1_med", "δ1")]),
                           ("Camera pose: ATE (m, after the Sim(3) alignment to GT)", [("ate", "ATE")])):
        if cells[cells["metric"].isin([k for k, _ in metrics])]["value"].notna().any():  # else no column to show
            lines += [f"## {title}", "", zeroshot_table(cells, metrics), ""]
    if paired is not None and not paired.empty:
        method = paired["method"].iloc[0]
        lines += [(f"## {labels.get(method, method)} minus each method: AbsRel (scale & shift) on the same windows, "
                  "with the 95 % interval over sequences"), "", zeroshot_paired_table(paired, labels), ""]
    if skipped:
        lines += ["## Skipped", ""] + [f"- {s}" for s in skipped] + [""]
    lines += ["## Per-split reports", ""] + [f"- [{k}]({v.as_posix()})" for k, v in reports.items()] + [""]
    return "\n".join(lines)


__all__ = ["CLAIM_COLUMNS", "PAIRED_COLUMNS", "STUDENT_LABELS", "claim_checks", "claims_table", "compare_windows",
           "gap_closed", "gap_share", "headline", "horizons_of", "interval_text", "labels_of", "method_order",
           "paired_differences", "paired_table", "render_report", "render_zeroshot_report", "role_id",
           "student_label", "table", "zeroshot_cells", "zeroshot_table"]


def combine_reports(reports, out=None) -> str:
    """One Markdown file from several reports (picture links rewritten relative to it); returns its path."""
    from pathlib import Path

    from pipeline.infra.atomic import atomic_path

    reports = [Path(r) for r in reports]
    out = Path(out) if out else reports[0].parent.parent / "results.md"
    parts = []
    for r in reports:
        rel = r.parent.relative_to(out.parent) if r.parent.is_relative_to(out.parent) else r.parent
        text = r.read_text().replace("](", f"]({rel.as_posix()}/").replace(f"]({rel.as_posix()}/http", "](http")
        parts.append(text)
    with atomic_path(out) as tmp:
        tmp.write_text("\n\n".join(parts))
    return str(out)
