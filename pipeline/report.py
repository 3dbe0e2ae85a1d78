"""Markdown tables laid out like the paper's, from the aggregated rollout results table."""

from __future__ import annotations

import math

from fr3d_core.stats import paired_difference

STUDENT_NAMES = {"A2": "CUT3R-Foresight (A2)", "A3": "A3: A2 + M_z", "A4": "A4: A3 + autoregressive",
                 "A5": "A5: A3 + info share", "A6": "FR3D (A6)"}
ORDER = ["Oracle", "Copy Last", "CUT3R-Prompt", "Const. velocity", *STUDENT_NAMES.values()]
FR3D = STUDENT_NAMES["A6"]
FORESIGHT = STUDENT_NAMES["A2"]


def method_order(methods) -> list[str]:
    known = [m for m in ORDER if m in set(methods)]
    return known + sorted(set(methods) - set(known))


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


def _horizons(df) -> list[str]:
    h = df[df["steps"] > 0][["horizon", "steps"]].drop_duplicates().sort_values("steps")
    return h["horizon"].tolist()


def table(df, metrics: list[tuple[str, str]], region: str = "all", methods=None, horizons=None,
          bold_best: bool = True) -> str:
    """Rows = methods, column groups = horizons, columns = (metric, label). Lower is better except delta."""
    horizons = horizons or _horizons(df)
    methods = methods or method_order(df["method"].unique())
    head = "| Method | " + " | ".join(f"{label} @{h}" for h in horizons for _, label in metrics) + " |"
    sep = "|---|" + "---|" * (len(horizons) * len(metrics))
    vals = {(m, h, k): _value(df, method=m, horizon=h, metric=k, region=region)
            for m in methods for h in horizons for k, _ in metrics}
    best = {}
    for h in horizons:
        for k, _ in metrics:
            col = [(vals[(m, h, k)], m) for m in methods if m != "Oracle" and not math.isnan(vals[(m, h, k)])]
            if col:
                best[(h, k)] = (max if k.startswith("delta") else min)(col)[1]
    lines = [head, sep]
    for m in methods:
        if all(math.isnan(vals[(m, h, k)]) for h in horizons for k, _ in metrics):
            continue
        cells = []
        for h in horizons:
            for k, _ in metrics:
                s = _fmt(vals[(m, h, k)])
                cells.append(f"**{s}**" if bold_best and best.get((h, k)) == m and s != "-" else s)
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def gap_closed(df, metric: str = "abs_rel_ss", method: str = FR3D) -> dict[str, float]:
    """Fraction of the Copy-Last-to-Oracle gap a method closes per horizon: (CL - m) / (CL - Oracle)."""
    out = {}
    for h in _horizons(df):
        cl, orc, m = (_value(df, method=x, horizon=h, metric=metric, region="all") for x in ("Copy Last", "Oracle", method))
        out[h] = (cl - m) / (cl - orc) if abs(cl - orc) > 1e-9 else float("nan")
    return out


PAIRED_COLUMNS = ["dataset", "split", "method", "baseline", "horizon", "metric", "mean", "lo", "hi", "n", "sequences"]
CLAIM_COLUMNS = ["dataset", "split", "claim", "horizon", "mean", "lo", "hi", "n", "sequences", "holds", "resolved"]


def _compare(windows, a: dict, b: dict, level: float = 0.95) -> dict | None:
    """:func:`fr3d_core.stats.paired_difference` of the rows selected by ``a`` minus those selected by ``b``
    (column == value filters), paired by window (sequence, start); None where no window has both."""
    import pandas as pd

    def series(sel):
        return _select(windows, **sel).set_index(["sequence", "start"])["value"]

    j = pd.concat([series(a).rename("a"), series(b).rename("b")], axis=1, join="inner").dropna()
    if j.empty:
        return None
    return paired_difference(j["a"].to_numpy(), j["b"].to_numpy(), j.index.get_level_values("sequence").to_numpy(),
                             level=level)


def paired_differences(windows, method: str = FR3D, metric: str = "abs_rel_ss", region: str = "all",
                       level: float = 0.95):
    """``method`` minus every other method on the same windows, per split and horizon, with the interval of
    :func:`fr3d_core.stats.paired_difference` over sequences. ``windows`` is the per-window table
    (``windows.parquet``); returns a DataFrame of :data:`PAIRED_COLUMNS` (empty without ``method``)."""
    import pandas as pd

    w = windows[(windows["metric"] == metric) & (windows["region"] == region)]
    rows = []
    for (dataset, split, horizon), d in w.groupby(["dataset", "split", "horizon"], sort=False):
        if method not in set(d["method"]):
            continue
        for base in method_order(d["method"].unique()):
            r = None if base == method else _compare(d, {"method": method}, {"method": base}, level)
            if r is not None:
                rows.append({"dataset": dataset, "split": split, "method": method, "baseline": base,
                             "horizon": horizon, "metric": metric, "mean": r["mean"], "lo": r["lo"], "hi": r["hi"],
                             "n": r["n"], "sequences": r["groups"]})
    return pd.DataFrame(rows, columns=PAIRED_COLUMNS)


def claim_checks(windows, method: str = FR3D, level: float = 0.95):
    """The paper's claims about ``method`` checked per split on the same windows, each with the interval over
    sequences: it beats Copy Last and CUT3R-Foresight at the two longest horizons (AbsRel, scale & shift), its
    error grows from each horizon to the next, dynamic pixels are harder than static ones (under the frame's
    alignment), and its pose ATE beats constant-velocity extrapolation. ``holds``: the point estimate has the
    claimed sign; ``resolved``: the interval excludes 0. Returns a DataFrame of :data:`CLAIM_COLUMNS`."""
    import pandas as pd

    depth = {"metric": "abs_rel_ss", "region": "all"}
    rows = []
    for (dataset, split), w in windows.groupby(["dataset", "split"], sort=False):
        if method not in set(w["method"]):
            continue
        hs = _horizons(w)
        checks = []  # (claim, horizon label, a, b, sign of the difference a - b that the claim predicts)
        for base in ("Copy Last", FORESIGHT):
            checks += [(f"beats {base} (AbsRel)", h, {"method": method, "horizon": h, **depth},
                        {"method": base, "horizon": h, **depth}, -1) for h in hs[-2:]]
        checks += [("error grows with the horizon (AbsRel)", f"{h0} -> {h1}", {"method": method, "horizon": h1, **depth},
                    {"method": method, "horizon": h0, **depth}, 1) for h0, h1 in zip(hs, hs[1:])]
        checks += [("dynamic regions harder than static (AbsRel)", h, {"method": method, "horizon": h, **depth,
                    "region": "dynamic"}, {"method": method, "horizon": h, **depth, "region": "static"}, 1)
                   for h in hs[-2:]]
        checks += [("pose ATE beats Const. velocity", h, {"method": method, "horizon": h, "metric": "ate"},
                    {"method": "Const. velocity", "horizon": h, "metric": "ate"}, -1) for h in hs[-2:]]
        for claim, h, a, b, sign in checks:
            r = _compare(w, a, b, level)
            if r is None:
                continue
            rows.append({"dataset": dataset, "split": split, "claim": f"{method} {claim}", "horizon": h,
                         "mean": r["mean"], "lo": r["lo"], "hi": r["hi"], "n": r["n"], "sequences": r["groups"],
                         "holds": bool(sign * r["mean"] > 0), "resolved": bool(r["lo"] > 0 or r["hi"] < 0)})
    return pd.DataFrame(rows, columns=CLAIM_COLUMNS)


def _interval(m: float, lo: float, hi: float) -> str:
    return f"{m:+.3f} [{lo:+.3f}, {hi:+.3f}]" if not math.isnan(lo) else f"{m:+.3f}"


def claims_table(claims) -> str:
    lines = ["| Claim | Horizon | Difference [95 % interval] | Holds | Resolved by this split |", "|---|---|---|---|---|"]
    for r in claims.itertuples():
        lines.append(f"| {r.claim} | {r.horizon} | {_interval(r.mean, r.lo, r.hi)} | {'yes' if r.holds else '**no**'} | "
                     f"{'yes' if r.resolved else 'no'} |")
    return "\n".join(lines)


def paired_table(paired, horizons) -> str:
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
            s = _interval(m, lo, hi)
            cells.append(f"**{s}**" if hi < 0 else s)
        lines.append(f"| {base} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def render_report(df, cfg, figures=(), runtime: dict | None = None, command: str | None = None,
                  meta: dict | None = None, paired=None, claims=None) -> str:
    """The whole Markdown report: per split, the paper's tables (``paired``: :func:`paired_differences`,
    ``claims``: :func:`claim_checks`)."""
    lines = [f"# Rollout evaluation: {cfg.dataset} ({', '.join(cfg.splits)})", ""]
    if command:
        lines += [f"Regenerate with `{command}`.", ""]
    lines += ["Depth: AbsRel / delta1 (< 1.25) on GT pixels up to 80 m at the teacher's input resolution, mean "
              "over frames; `ss` = per-frame least-squares scale and shift, `med` = GT median scaling. Pose: ATE, "
              "RPE_t (metres, after the Sim(3) alignment to GT), RPE_R (degrees) after Sim(3) alignment "
              "of [last context frame, forecasts up to the horizon] to GT. n = windows (or instances) averaged.", ""]
    for split in cfg.splits:
        d = df[df["split"] == split]
        if d.empty:
            continue
        hs = _horizons(d)
        nwin = int(d[(d["method"] == "Oracle") & (d["metric"] == "abs_rel_ss") & (d["region"] == "all")]["n"].max()
                   if len(d[d["method"] == "Oracle"]) else 0)
        m = (meta or {}).get(split) or {}
        step = (f"; {'/'.join(map(str, m['frame_strides']))} frames per forecast step"
                + (f" (students trained at {m['step_s']:.2f} s per step)" if m.get("step_s") else "")
                if m.get("frame_strides") else "")
        lines += [f"## {cfg.dataset} / {split} ({nwin} windows, horizons {', '.join(hs)}{step})", ""]
        lines += ["### Depth, scale & shift", "", table(d, [("abs_rel_ss", "AbsRel"), ("delta1_ss", "δ1")]), ""]
        lines += ["### Depth, GT median scaling", "", table(d, [("abs_rel_med", "AbsRel"), ("delta1_med", "δ1")]), ""]
        lines += ["### Camera pose", "", table(d, [("ate", "ATE"), ("rpe_t", "RPE_t"), ("rpe_r", "RPE_R")],
                                                horizons=[h for h in hs if not d[(d["horizon"] == h) & (d["metric"] == "ate")].empty]), ""]
        abl = [m for m in method_order(d["method"].unique()) if m in ("Oracle", "Copy Last", *STUDENT_NAMES.values())]
        lines += ["### Ablation (paper Table 3 layout)", "",
                  table(d, [("abs_rel_ss", "AbsRel"), ("delta1_ss", "δ1"), ("ate", "ATE"), ("rpe_t", "RPE_t"),
                            ("rpe_r", "RPE_R")], methods=abl, horizons=hs[-2:]), ""]
        for region in ("static", "dynamic"):
            lines += [f"### Depth on {region} regions, scale & shift (the frame's alignment)", "",
                      table(d, [("abs_rel_ss", "AbsRel"), ("delta1_ss", "δ1")], region=region), ""]
        if FR3D in set(d["method"]):
            gc = gap_closed(d)
            lines += ["### Copy-Last-to-Oracle gap closed by FR3D (AbsRel, scale & shift)", "",
                      "| " + " | ".join(gc) + " |", "|" + "---|" * len(gc), "| " + " | ".join(_fmt(v, 2) for v in gc.values()) + " |", ""]
        pd_split = paired[paired["split"] == split] if paired is not None else None
        if pd_split is not None and not pd_split.empty:
            method = pd_split["method"].iloc[0]
            n_seq = int(pd_split["sequences"].max())
            lines += [f"### {method} minus each method: AbsRel (scale & shift) on the same windows, with the 95 % "
                      f"interval over the {n_seq} sequences", "",
                      "Negative = lower error than that method. The interval comes from resampling whole sequences "
                      "(their windows are correlated); **bold** where it lies entirely below 0, i.e. where this split "
                      "resolves the win.", "", paired_table(pd_split, [h for h in hs if h in set(pd_split["horizon"])]), ""]
        cl_split = claims[claims["split"] == split] if claims is not None else None
        if cl_split is not None and not cl_split.empty:
            lines += ["### The paper's claims checked on this split", "",
                      "Difference = the claim's left side minus its right side on the same windows (e.g. FR3D minus "
                      "Copy Last, the error at the later minus the earlier horizon, dynamic minus static), with the "
                      "95 % interval from resampling whole sequences. Holds: the difference has the claimed sign; "
                      "resolved: the interval excludes 0.", "", claims_table(cl_split), ""]
        if not d[d["metric"] == "scale_vs_oracle"].empty:
            lines += ["### Scale drift: median depth ratio forecast / oracle", "",
                      table(d[d["method"] != "Oracle"], [("scale_vs_oracle", "scale")], bold_best=False), ""]
        dis = d[d["metric"].str.startswith("logdepth_change")]
        if not dis.empty:
            lines += [f"### Fixed-camera disentanglement (static-camera sequences): mean |log depth ratio| (%) vs the "
                      f"{hs[0]} forecast", ""]
            for region in ("static", "dynamic"):
                lines += [f"{region} regions:", "",
                          table(dis, [("logdepth_change_pct", "raw"), ("logdepth_change_pct_aligned", "scale-aligned")],
                                region=region, horizons=[h for h in hs[1:]], bold_best=False), ""]
        sh = d[d["metric"] == "shape_chamfer"]
        if not sh.empty:
            lines += ["### Shape stability of dynamic instances: Chamfer between consecutive horizons (m)", "",
                      "| Method | Chamfer | instances |", "|---|---|---|"]
            for m in method_order(sh["method"].unique()):
                r = sh[sh["method"] == m]
                lines.append(f"| {m} | {_fmt(float(r['value'].iloc[0]), 4)} | {int(r['n'].iloc[0])} |")
            lines.append("")
    if runtime:
        lines += ["## Runtime (4 context + 10 forecast frames)", "", "| preset | device | context step (ms) | "
                  "forecast step (ms) | head decode (ms) | total (s) | peak memory (MB) |", "|---|---|---|---|---|---|---|"]
        for name, r in runtime.items():
            lines.append(f"| {name} | {r['device']} | {r['context_step_ms']:.1f} | {r['forecast_step_ms']:.1f} | "
                         f"{r['decode_ms']:.1f} | {r['total_s']:.2f} | {r['peak_mb']:.0f} |")
        lines.append("")
    if figures:
        lines += ["## Pictures", ""] + [f"![{f.stem}]({f.as_posix()})" for f in figures] + [""]
    return "\n".join(lines)


def headline(df, split: str) -> dict:
    """A few numbers for logs and closing notes: AbsRel (ss) per method at each horizon of a split."""
    d = df[(df["split"] == split) & (df["metric"] == "abs_rel_ss") & (df["region"] == "all")]
    return {m: {h: round(_value(d, method=m, horizon=h), 4) for h in _horizons(d)} for m in method_order(d["method"].unique())}


__all__ = ["CLAIM_COLUMNS", "FR3D", "FORESIGHT", "PAIRED_COLUMNS", "STUDENT_NAMES", "claim_checks", "claims_table",
           "gap_closed", "headline", "method_order", "paired_differences", "paired_table", "render_report", "table"]


def combine_reports(reports, out=None) -> str:
    """One Markdown file from several reports (picture links rewritten relative to it); returns its path."""
    from pathlib import Path

    from pipeline.atomic import atomic_path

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
