"""The shipped students: train them, copy their weights into ``weights/`` and write a card per file.

``fr3d ship-students`` (what ``make reproduce`` runs after rendering the full world and extracting its
stores): A2 and A6 with the ``ship`` schedule on the full world's training sequences (``train`` +
``extra-train``) with the shipped teacher; each final ``student.safetensors`` (config, variant and teacher hash
in its header) is copied to ``weights/fr3d-tiny-<variant>-full.safetensors``; then the evaluation scores them
next to the demo's students, and each card gets the command, data, schedule, seed, wall time on this
machine and the scores (AbsRel scale & shift, and the share of the Copy-Last-to-Oracle gap it closes).
The same recipe is trained with ``replicate_seeds`` too (not shipped; ids ``A2-seed1``, ``A6-seed1``) and scored
in the same evaluation, so the A6 card reports FR3D minus CUT3R-Foresight per training seed with its interval over
sequences (``seeds.csv`` in the evaluation's folder), beside the gap each closes and the paper's.
Training runs are resumable and finished ones are skipped, so a rerun only redoes what is missing.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType

import numpy as np

from pipeline.infra import paths
from pipeline.infra.atomic import atomic_path

SHIP_TRAIN = ("synthetic/train", "synthetic/extra-train")  # the full world's training sequences
SHIP_SPLITS = ("val", "zs-wide", "zs-12hz")


@dataclass
class ShipConfig:
    """Settings of ``fr3d ship-students``."""

    variants: tuple[str, ...] = ("A2", "A6")  # which shipped students (each is in pipeline.infra.paths.SHIPPED_STUDENTS)
    seed: int = 0  # training seed
    splits: tuple[str, ...] = SHIP_SPLITS  # splits the cards' scores come from
    # The autoregressive variants' (A6's) rollout loss; A2 trains one step either way
    # (docs/lab/2026-12-20-rollout-loss.md).
    rollout_loss: str = "all"
    # further frames per step of the training windows (StudentTrainConfig.extra_strides)
    extra_strides: tuple[int, ...] = ()
    # students trained at the same time, one process each (pipeline.training.concurrent_training); 1: one after another
    at_once: int = 2
    # the same recipe trained with these seeds too (not shipped; ids <variant>-seed<S>), scored beside the shipped
    # pair: FR3D minus CUT3R-Foresight per seed, in the A6 card
    replicate_seeds: tuple[int, ...] = (1,)


def _training_fields(variant: str, rollout_loss: str, extra_strides: tuple[int, ...]) -> dict:
    """The StudentTrainConfig fields a shipped student sets beyond the schedule (only those off their default,
    so a run keeps the folder it had)."""
    from fr3d_core.student.config import get_variant

    out = {"rollout_loss": rollout_loss} if get_variant(variant).autoregressive and rollout_loss != "last" else {}
    return {**out, "extra_strides": tuple(extra_strides)} if extra_strides else out


def ship_config(variant: str, seed: int = 0, rollout_loss: str = ShipConfig.rollout_loss,
                extra_strides: tuple[int, ...] = ShipConfig.extra_strides):
    """The training config of a shipped student (its checkpoints all kept: they are its learning curve)."""
    from pipeline.training.student_runs import schedule_config

    return schedule_config(variant, "ship", seed=seed, train=SHIP_TRAIN, checkpoint_every=100, keep_checkpoints=0,
                           **_training_fields(variant, rollout_loss, extra_strides))


def command_of(variant: str, seed: int, rollout_loss: str = ShipConfig.rollout_loss,
               extra_strides: tuple[int, ...] = ShipConfig.extra_strides) -> str:
    fields = _training_fields(variant, rollout_loss, extra_strides)
    flags = "".join(f" --{k.replace('_', '-')} {' '.join(map(str, v)) if isinstance(v, tuple) else v}"
                    for k, v in fields.items())
    return (f"fr3d train-student --variants {variant} --schedule ship --seed {seed} --train {' '.join(SHIP_TRAIN)} "
            f"--checkpoint-every 100 --keep-checkpoints 0{flags}")


def gap_rows(results, method: str) -> list[dict]:
    """Per split and horizon: the method's AbsRel (scale & shift), Copy Last's, the Oracle's and the share of
    the Copy-Last-to-Oracle gap it closes, from an evaluation's results table."""
    d = results[(results["metric"] == "abs_rel_ss") & (results["region"] == "all")]
    out = []
    for (split, horizon), g in d.groupby(["split", "horizon"], sort=False):
        v = g.set_index("method")["value"]
        if not {method, "copy-last", "oracle"} <= set(v.index):
            continue
        gap = v["copy-last"] - v["oracle"]
        out.append({"split": split, "horizon": horizon, "student": v[method], "copy_last": v["copy-last"],
                    "oracle": v["oracle"], "closed": (v["copy-last"] - v[method]) / gap if gap else np.nan})
    return out


# The paper's Waymo ablation at 224 px (Table "ablation_waymo": A0 Oracle, A1 Copy Last, A2 CUT3R-Foresight, A6 FR3D),
# AbsRel at 1.0 and 2.0 s: the gap its FR3D and its CUT3R-Foresight close, beside ours.
PAPER_ABSREL = MappingProxyType({
    "1s": MappingProxyType({"oracle": 0.136, "copy-last": 0.189, "foresight": 0.158, "fr3d": 0.142}),
    "2s": MappingProxyType({"oracle": 0.132, "copy-last": 0.210, "foresight": 0.183, "fr3d": 0.158})})


def _gap(v: Mapping[str, float]) -> tuple[float, float]:
    """The share of the Copy-Last-to-Oracle gap FR3D and CUT3R-Foresight close, from their AbsRel."""
    from pipeline.reporting.report import gap_share

    return tuple(gap_share(v["copy-last"], v["oracle"], v[m]) for m in ("fr3d", "foresight"))


def replicate_id(variant: str, seed: int) -> str:
    return f"{variant}-seed{seed}"


def seed_rows(windows, pairs: dict[int, tuple[str, str]], level: float = 0.95) -> list[dict]:
    """Per seed (``pairs``: seed -> (FR3D id, CUT3R-Foresight id)), split and the two longest horizons: FR3D minus
    CUT3R-Foresight in AbsRel (scale & shift, whole frame) on the same windows with its interval over sequences, and
    the gap each closes (means over the windows), beside the paper's where the horizon is one of its two."""
    from pipeline.reporting.report import compare_windows, horizons_of

    depth = {"metric": "abs_rel_ss", "region": "all"}
    out = []
    for (_, split), w in windows.groupby(["dataset", "split"], sort=False):
        for h in horizons_of(w)[-2:]:
            for seed, (fr3d, foresight) in pairs.items():
                r = compare_windows(w, {"method": fr3d, "horizon": h, **depth}, {"method": foresight, "horizon": h, **depth},
                                    level)
                if r is None:
                    continue
                d = w[(w["horizon"] == h) & (w["metric"] == depth["metric"]) & (w["region"] == "all")]
                v = d.groupby("method")["value"].mean()
                closed = _gap({"oracle": v["oracle"], "copy-last": v["copy-last"], "fr3d": v[fr3d],
                               "foresight": v[foresight]})
                paper = PAPER_ABSREL.get(h)
                out.append({"split": split, "horizon": h, "seed": seed, "mean": r["mean"], "lo": r["lo"], "hi": r["hi"],
                            "sequences": r["groups"], "fr3d_closed": closed[0], "foresight_closed": closed[1],
                            "paper_diff": paper["fr3d"] - paper["foresight"] if paper else np.nan,
                            "paper_fr3d_closed": _gap(paper)[0] if paper else np.nan,
                            "paper_foresight_closed": _gap(paper)[1] if paper else np.nan})
    return out


def seeds_section(rows: list[dict]) -> list[str]:
    """The card's table of :func:`seed_rows`."""
    from pipeline.reporting.report import interval_text

    if not rows:
        return []
    seeds = sorted({r["seed"] for r in rows})

    def fmt(v):
        return "-" if v is None or np.isnan(v) else f"{v:.2f}"

    lines = ["FR3D minus CUT3R-Foresight, AbsRel (scale & shift) on the same windows, with the 95 % interval over "
             "sequences, per training seed of the pair (seed "
             f"{seeds[0]} is the shipped one); gap closed = (Copy Last - method) / (Copy Last - Oracle), FR3D / "
             "CUT3R-Foresight; the paper's from its Waymo ablation at 224 px (A6 / A2):", "",
             "| split | horizon | " + " | ".join(f"seed {s}: FR3D - Foresight | seed {s}: gap closed" for s in seeds)
             + " | paper: FR3D - Foresight | paper: gap closed |",
             "|---|---|" + "---|---|" * len(seeds) + "---|---|"]
    for (split, h), group in _groups(rows):
        by = {r["seed"]: r for r in group}
        cells = []
        for s in seeds:
            r = by.get(s)
            diff = interval_text(r["mean"], r["lo"], r["hi"]) if r else "-"
            bold = r is not None and (r["lo"] > 0 or r["hi"] < 0)
            cells += [f"**{diff}**" if bold else diff,
                      f"{fmt(r['fr3d_closed'])} / {fmt(r['foresight_closed'])}" if r else "-"]
        p = group[0]
        paper = ("-", "-") if np.isnan(p["paper_diff"]) else (
            f"{p['paper_diff']:+.3f}", f"{fmt(p['paper_fr3d_closed'])} / {fmt(p['paper_foresight_closed'])}")
        lines.append(f"| {split} | {h} | " + " | ".join(cells) + f" | {paper[0]} | {paper[1]} |")
    return lines + ["", "**Bold**: the interval excludes 0 (this split resolves the difference)."]


def _groups(rows: list[dict]):
    seen: dict[tuple[str, str], list[dict]] = {}
    for r in rows:
        seen.setdefault((r["split"], r["horizon"]), []).append(r)
    return seen.items()


def token_fall(run: Path) -> str | None:
    """The training token loss on fixed windows at the first and last point of the run's learning curve."""
    import pandas as pd

    csv = run / "curve-val.csv"
    if not csv.exists():
        return None
    c = pd.read_csv(csv)
    t = c[c["metric"] == "train_token"].groupby(["method", "step"])["value"].mean()
    v = c[(c["metric"] == "token")].groupby(["method", "step", "horizon_s"])["value"].mean()
    last = int(c["step"].max())
    h0 = float(c.loc[c["metric"] == "token", "horizon_s"].min())
    return (f"One-step token loss (SmoothL1) on 64 fixed training windows: {t[('copy-last', 0)]:.4f} for Copy Last "
            f"(= the untrained student) -> {t[('student', last)]:.4f} at step {last} "
            f"({100 * (1 - t[('student', last)] / t[('copy-last', 0)]):.0f} % lower). On `val` at {h0:g} s: "
            f"{v[('copy-last', 0, h0)]:.4f} -> {v[('student', last, h0)]:.4f}. Curve: `{csv.name}` / "
            f"`{csv.with_suffix('.png').name}` in the run folder (`fr3d diagnose curve --run RUN`).")


def card_text(sid: str, weights: Path, run: Path, seed: int, results, extra: Sequence[str] = ()) -> str:
    """The card of one shipped student (``extra``: lines appended, e.g. :func:`seeds_section`)."""
    from fr3d_core.student.checkpoint import load_student
    from pipeline.infra.machine import machine_description
    from pipeline.reporting.report import student_label
    from pipeline.training.training_run import MetricsLog

    model, info = load_student(weights)
    rows = MetricsLog.read(run / "loss.csv")
    wall = MetricsLog.wall_seconds(rows)
    variant = info.get("variant", sid.split("-")[0])
    tc = json.loads((run / "config.json").read_text())["config"]
    n_params = sum(t.numel() for t in model.state_dict().values())  # every tensor the file holds
    lines = [f"# {weights.stem}: {student_label(sid)}", "",
             f"`{weights.name}`: a `fr3d-tiny` {info.get('label', variant)} forecaster ({n_params:,} parameters), "
             f"distilled from the tokens of the shipped teacher (`cut3r-tiny-synthetic`, sha256 "
             f"`{info.get('teacher_weights_sha256', '?')[:12]}`) on the full synthetic world's training sequences "
             f"({', '.join(SHIP_TRAIN)}: 256 sequences of 40 frames at 10 Hz). Config, variant and teacher hash are "
             "in the safetensors header.", "",
             "Made by `make reproduce` (`fr3d ship-students`), which runs:", "", "```bash",
             command_of(variant, seed, tc.get("rollout_loss", "last"), tuple(tc.get("extra_strides", ()))), "```", "",
             "| setting | value |", "|---|---|",
             f"| steps x windows | {tc['steps']} x {tc['batch']} |", f"| lr (peak, warm-up, final ratio) | "
             f"{tc['lr']:g}, {tc['warmup_steps']}, {tc['min_lr_ratio']:g} |", f"| seed | {seed} |",
             f"| rollout loss (autoregressive windows) | {tc.get('rollout_loss', 'last')} |",
             f"| frames per step of the training windows | {', '.join(map(str, (tc['frame_stride'], *tc.get('extra_strides', ()))))} |",
             f"| wall time of training | {wall:.0f} s |",
             f"| torch threads (the shipped students train side by side, `ShipConfig.at_once`) | "
             f"{tc.get('threads') or 'torch default'} |",
             f"| machine | {machine_description()['summary']} |", "",
             "Scores (`fr3d evaluate`, AbsRel with per-frame scale & shift; gap closed = (Copy Last - student) / "
             "(Copy Last - Oracle), same windows):", "",
             "| split | horizon | this student | Copy Last | Oracle | gap closed |", "|---|---|---|---|---|---|"]
    lines += [f"| {r['split']} | {r['horizon']} | {r['student']:.3f} | {r['copy_last']:.3f} | {r['oracle']:.3f} | "
              f"{r['closed']:.2f} |" for r in gap_rows(results, sid)]
    fall = token_fall(run)
    if fall:
        lines += ["", fall]
    if extra:
        lines += ["", *extra]
    return "\n".join(lines) + "\n"


def ship_students(cfg: ShipConfig, log=print) -> dict:
    """Train (or find) the shipped students and their seed replicates, copy the shipped ones into ``weights/``,
    evaluate them beside the demo's students and write their cards. Returns the weights and the evaluation's
    report."""
    import pandas as pd

    from pipeline.stages.evaluate import EvalConfig, run_evaluation, shipped_for
    from pipeline.studies.learning_curve import learning_curve
    from pipeline.studies.diagnose import DiagnoseConfig
    from pipeline.stages.train_student import train_configs
    from pipeline.training.student_runs import trained_students

    for v in cfg.variants:
        if f"{v}-shipped" not in paths.SHIPPED_STUDENTS:
            raise ValueError(f"no shipped student of variant {v}; shipped: {', '.join(paths.SHIPPED_STUDENTS)}")
    replicates = [(v, s) for s in cfg.replicate_seeds if s != cfg.seed for v in cfg.variants]
    tcfgs = [ship_config(v, s, cfg.rollout_loss, cfg.extra_strides)
             for v, s in [(v, cfg.seed) for v in cfg.variants] + replicates]
    done = [Path(r["weights"]) for r in train_configs(tcfgs, at_once=cfg.at_once, progress=False, log=log)]
    shipped = {}
    for v, weights in zip(cfg.variants, done):
        sid = f"{v}-shipped"
        target = paths.WEIGHTS_DIR / paths.SHIPPED_STUDENTS[sid]
        with atomic_path(target) as tmp:
            shutil.copyfile(weights, tmp)
        shipped[sid] = (target, weights.parent)
        if not (weights.parent / "curve-val.csv").exists():
            curve = learning_curve(DiagnoseConfig(run=str(weights.parent)), log)
            with atomic_path(weights.parent / "curve-val.csv") as tmp:
                curve.to_csv(tmp, index=False)
        log(f"{sid}: {target}")
    replicate = {replicate_id(v, s): str(w) for (v, s), w in zip(replicates, done[len(cfg.variants):])}
    # the evaluation's own choice of students (the shipped pair first, then the demo's), and the replicates
    students = {**shipped_for(None), **trained_students("demo"), **replicate}
    roles = {"fr3d": "A6-shipped", "foresight": "A2-shipped"} if {"A2", "A6"} <= set(cfg.variants) else {}
    r = run_evaluation(EvalConfig(splits=tuple(cfg.splits), tag="shipped", runtime=False, students=students, **roles),
                       log=log)
    results = pd.read_parquet(r["results"])
    seeds = []
    if roles:
        pairs = {cfg.seed: ("A6-shipped", "A2-shipped"),
                 **{s: (replicate_id("A6", s), replicate_id("A2", s)) for s in cfg.replicate_seeds if s != cfg.seed}}
        seeds = seed_rows(pd.read_parquet(Path(r["out"]) / "windows.parquet"), pairs)
        with atomic_path(Path(r["out"]) / "seeds.csv") as tmp:
            pd.DataFrame(seeds).to_csv(tmp, index=False)
    for sid, (target, run) in shipped.items():
        extra = seeds_section(seeds) if sid == "A6-shipped" else []
        with atomic_path(target.with_suffix(".md")) as tmp:
            tmp.write_text(card_text(sid, target, run, cfg.seed, results, extra))
    return {"weights": {k: str(t) for k, (t, _) in shipped.items()}, "report": r["report"], "seeds": seeds}
