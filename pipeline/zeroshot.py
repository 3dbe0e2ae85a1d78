"""Zero-shot evaluation over every dataset present: each split by its dataset's protocol, one table of all.

The candidates (:data:`PROTOCOLS`) are the synthetic zero-shot splits and the real test splits of the paper's
zero-shot table. A candidate is evaluated when it has a manifest and a token store of the chosen teacher;
otherwise it is skipped with a one-line reason (no manifest, no store). Each is one ordinary
:func:`pipeline.evaluate.evaluate_rollouts` run into ``<out>/<dataset>-<split>/`` with its protocol's
horizons (by the dataset's clock), window anchors and depth crop; the synthetic splits keep the settings
``make demo`` scores them with, so their numbers are the demo's. The combined table is
:func:`pipeline.report.render_zeroshot_report` of the runs' per-window tables.

Outputs under ``<out>`` (default ``$FR3D_CACHE/results/rollouts/<tag>``, ``zeroshot-all`` for the default
tag): ``zeroshot.csv`` (per dataset, split, method, horizon and metric: the mean over windows and its 95 %
interval over sequences), ``paired.csv`` (the FR3D under test minus each method, per split and horizon, as
every run's), ``skipped.csv`` and ``report.md``.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path

from cache_schema.errors import ValidationError
from fr3d_core.horizons import HORIZONS_10HZ, HORIZONS_12HZ, HORIZONS_INDOOR
from pipeline import paths
from pipeline.evaluate import EvalConfig, evaluate_rollouts
from pipeline.ingest import manifest_path
from pipeline.stores import resolve_stores, weights_path


@dataclass(frozen=True)
class Protocol:
    """How one zero-shot split is scored: the paper's protocol for its dataset's clock and ground truth."""

    dataset: str
    split: str
    horizons: tuple[float, ...] | str | None  # None: by the frame rate (the synthetic splits, as the demo scores)
    anchor: str | None = None  # extras flag of the frames forecasts start from (None: every stride-th window)
    depth_crop: str | None = None  # crop of the original frame depth is scored in (None: the whole frame)


PROTOCOLS = (
    Protocol("synthetic", "zs-wide", None),
    Protocol("synthetic", "zs-12hz", None),
    # 10 Hz; forecasts from the Eigen test frames; sparse LiDAR GT inside Garg's crop, up to 80 m
    Protocol("kitti", "eigen_test", HORIZONS_10HZ, anchor="eigen_test_frame", depth_crop="eigen"),
    # the ~12 Hz camera sweeps (keyframes and sweeps alike); the mini release's val split when that is ingested
    Protocol("nuscenes", "val", HORIZONS_12HZ),
    Protocol("nuscenes", "mini_val", HORIZONS_12HZ),
    Protocol("waymo", "validation", HORIZONS_10HZ),
    # indoor clips: timestamps carry no shared clock (D-RE10K's are frame numbers), horizons are frames
    Protocol("re10k", "test", HORIZONS_INDOOR),
    Protocol("dre10k", "test", HORIZONS_INDOOR),
)


ZEROSHOT_TAG = "zeroshot-all"  # results folder of a zero-shot run left at the default tag


@dataclass(frozen=True)
class Skipped:
    dataset: str
    split: str
    reason: str

    def line(self) -> str:
        return f"zero-shot: skipped {self.dataset}/{self.split}: {self.reason}"


def present(cfg: EvalConfig, protocols=PROTOCOLS) -> tuple[list[Protocol], list[Skipped]]:
    """The candidates with a manifest and a token store of ``cfg``'s teacher, and the others with the reason."""
    found, skipped = [], []
    teacher = weights_path(cfg.teacher_weights).name
    for p in protocols:
        if not manifest_path(p.dataset, p.split).is_file():
            skipped.append(Skipped(p.dataset, p.split, f"no manifest {manifest_path(p.dataset, p.split)} "
                                                       f"(run `fr3d ingest --dataset {p.dataset}`)"))
            continue
        try:
            resolve_stores((f"{p.dataset}/{p.split}",), cfg.teacher_weights)
        except ValidationError as e:
            skipped.append(Skipped(p.dataset, p.split, f"{e} (teacher {teacher}: `fr3d extract --dataset "
                                                       f"{p.dataset} --splits {p.split}`)"))
            continue
        found.append(p)
    return found, skipped


def protocol_config(cfg: EvalConfig, p: Protocol, out: Path) -> EvalConfig:
    """``cfg`` for one split: the protocol decides what is scored, ``cfg`` the methods and the machinery."""
    return dataclasses.replace(cfg, dataset=p.dataset, splits=(p.split,), horizons=p.horizons, anchor=p.anchor,
                               depth_crop=p.depth_crop, zeroshot=False, tag=f"{p.dataset}-{p.split}",
                               out=str(out / f"{p.dataset}-{p.split}"))


def evaluate_zeroshot(cfg: EvalConfig, log=print, command: str | None = None, progress: bool = False) -> dict:
    """Evaluate every zero-shot split present (``cfg.dataset`` / ``splits`` / ``horizons`` / ``anchor`` /
    ``depth_crop`` are the protocols'); write the combined tables and report. Returns their paths, the
    per-split results and the skipped candidates."""
    import pandas as pd

    from pipeline.atomic import atomic_path
    from pipeline.report import render_zeroshot_report, zeroshot_cells

    t0 = time.perf_counter()
    # a zero-shot run never means the val folder: the default tag becomes ZEROSHOT_TAG, a tag given is kept
    out = cfg.out_dir() if cfg.out or cfg.tag != EvalConfig.tag else paths.results_dir() / "rollouts" / ZEROSHOT_TAG
    found, skipped = present(cfg)  # the callers say the skipped ones (the command always, whatever its verbosity)
    if not found:
        raise ValidationError(str(paths.manifests_dir()), "no zero-shot dataset/split has both a manifest and a "
                              f"token store of teacher {weights_path(cfg.teacher_weights).name}; ingest and "
                              "extract one of " + ", ".join(f"{p.dataset}/{p.split}" for p in PROTOCOLS))
    out.mkdir(parents=True, exist_ok=True)
    runs = {(p.dataset, p.split): evaluate_rollouts(protocol_config(cfg, p, out), log=log, progress=progress)
            for p in found}
    windows = pd.concat([pd.read_parquet(Path(r["out"]) / "windows.parquet") for r in runs.values()],
                        ignore_index=True)
    paired = pd.concat([pd.read_csv(r["paired"]) for r in runs.values()], ignore_index=True)
    cells = zeroshot_cells(windows)
    skipped_df = pd.DataFrame([dataclasses.asdict(s) for s in skipped], columns=["dataset", "split", "reason"])
    for name, df in (("zeroshot.csv", cells), ("paired.csv", paired), ("skipped.csv", skipped_df)):
        with atomic_path(out / name) as tmp:
            df.to_csv(tmp, index=False)
    reports = {f"{d}/{s}": Path(r["report"]).relative_to(out) for (d, s), r in runs.items()}
    report = render_zeroshot_report(cells, paired, [s.line() for s in skipped], reports, command=command)
    with atomic_path(out / "report.md") as tmp:
        tmp.write_text(report)
    log(f"evaluate zero-shot: {len(runs)} splits, {len(skipped)} skipped in {time.perf_counter() - t0:.1f} s -> {out}")
    return {"out": str(out), "report": str(out / "report.md"), "zeroshot": str(out / "zeroshot.csv"),
            "paired": str(out / "paired.csv"), "cells": cells, "runs": runs, "skipped": skipped,
            "warnings": [w for r in runs.values() for w in r["warnings"]], "seconds": time.perf_counter() - t0}
