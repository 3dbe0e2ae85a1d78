"""``fr3d evaluate``: rollouts of every method on some splits, scored, as tables, a report and pictures.

The flags are :class:`pipeline.stages.evaluate.EvalConfig`'s fields (``pipeline.infra.config_args``)."""

from __future__ import annotations

import argparse


def add_horizons_argument(p: argparse.ArgumentParser) -> None:
    """``--horizons``, which :func:`parse_horizons` reads (the configs' ``horizons`` field has no plain flag)."""
    p.add_argument("--horizons", nargs="+", default=None,
                   help="seconds (e.g. 0.2 1.0 2.0) or frames:1,3,5 (default: the paper's by frame rate)")


def parse_horizons(values: list[str] | None):
    """``--horizons 0.2 1.0`` -> seconds; ``--horizons frames:1,3,5`` -> the frame spec; none -> None."""
    if not values:
        return None
    return values[0] if values[0].startswith("frames:") else tuple(float(h) for h in values)


def _evaluate(args) -> int:
    import sys

    from pipeline.infra.config_args import config_from_args
    from pipeline.stages.evaluate import EvalConfig, run_evaluation
    from pipeline.reporting.report import headline

    cfg = config_from_args(EvalConfig, args, horizons=parse_horizons(args.horizons))
    given = (("splits", " ".join(cfg.splits)), ("tag", cfg.tag))
    if cfg.zeroshot:  # the protocols choose the splits; the default tag names no folder of a zero-shot run
        given = (("zeroshot", ""),) + ((("tag", cfg.tag),) if cfg.tag != EvalConfig.tag else ())
    cmd = "fr3d evaluate " + " ".join(f"--{k} {v}".strip() for k, v in given)
    r = run_evaluation(cfg, log=print if args.verbose else (lambda *_: None), command=cmd,
                       progress=not args.no_progress)
    for s in r.get("skipped", []):  # a zero-shot candidate that is absent: one line each, always
        print(s.line())
    for line in r["warnings"]:  # a diverged method: always said, whatever the verbosity
        print(f"fr3d evaluate: warning: {line}", file=sys.stderr)
    runs = r["runs"].values() if cfg.zeroshot else [r]
    for run in runs:
        for (dataset, split), _ in run["table"].groupby(["dataset", "split"], sort=False):
            print(f"{dataset}/{split}: AbsRel (scale & shift) by horizon")
            for m, row in headline(run["table"], split).items():
                print(f"  {m:28s} " + "  ".join(f"{h} {v:.3f}" for h, v in row.items()))
    print(f"report: {r['report']}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    from pipeline.infra.config_args import add_config_arguments
    from pipeline.stages.evaluate import DEPTH_CROPS, EvalConfig

    p = sub.add_parser(
        "evaluate",
        help="forecast rollouts of FR3D, its ablations and the baselines; depth/pose tables, report, pictures",
        description="From N = 4 context frames, every method forecasts the following frames (autoregressively "
        "for the students), the teacher's heads decode them, and depth (AbsRel, delta1; scale & shift and median "
        "scaling; all/static/dynamic pixels) and Sim(3)-aligned poses (ATE, RPE) are scored per horizon. Writes "
        "results.parquet/csv, report.md and PNGs under $FR3D_CACHE/results/rollouts/<tag>/. With --zeroshot: every "
        "zero-shot dataset/split that has a manifest and token stores (synthetic zs-wide / zs-12hz, kitti/eigen_test, "
        "nuscenes/val or mini_val, waymo/validation, re10k/test, dre10k/test), each by its dataset's protocol, and "
        "one table of them all; absent ones are skipped with a line saying why.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    add_config_arguments(p, EvalConfig, skip=("horizons",), metavars={"students": "NAME=WEIGHTS"},
                         aliases={"students": ["--student"]}, choices={"depth_crop": DEPTH_CROPS})
    add_horizons_argument(p)
    p.add_argument("--verbose", action="store_true", help="a line per sequence")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (one per split, over its sequences)")
    p.set_defaults(func=_evaluate)
