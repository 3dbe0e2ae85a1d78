"""``fr3d evaluate``: rollouts of every method on some splits, scored, as tables, a report and pictures.

The flags are :class:`pipeline.evaluate.EvalConfig`'s fields (``pipeline.cli.config_args``)."""

from __future__ import annotations

import argparse


def parse_horizons(values: list[str] | None):
    """``--horizons 0.2 1.0`` -> seconds; ``--horizons frames:1,3,5`` -> the frame spec; none -> None."""
    if not values:
        return None
    return values[0] if values[0].startswith("frames:") else tuple(float(h) for h in values)


def _evaluate(args) -> int:
    from pipeline.cli.config_args import config_from_args
    from pipeline.evaluate import EvalConfig, evaluate_rollouts
    from pipeline.report import headline

    cfg = config_from_args(EvalConfig, args, horizons=parse_horizons(args.horizons))
    cmd = "fr3d evaluate " + " ".join(f"--{k} {v}" for k, v in (("splits", " ".join(cfg.splits)), ("tag", cfg.tag)))
    r = evaluate_rollouts(cfg, log=print if args.verbose else (lambda *_: None), command=cmd)
    for split in cfg.splits:
        print(f"{split}: AbsRel (scale & shift) by horizon")
        for m, row in headline(r["table"], split).items():
            print(f"  {m:28s} " + "  ".join(f"{h} {v:.3f}" for h, v in row.items()))
    print(f"report: {r['report']}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    from pipeline.cli.config_args import add_config_arguments
    from pipeline.evaluate import EvalConfig

    p = sub.add_parser(
        "evaluate",
        help="forecast rollouts of FR3D, its ablations and the baselines; depth/pose tables, report, pictures",
        description="From N = 4 context frames, every method forecasts the following frames (autoregressively "
        "for the students), the teacher's heads decode them, and depth (AbsRel, delta1; scale & shift and median "
        "scaling; all/static/dynamic pixels) and Sim(3)-aligned poses (ATE, RPE) are scored per horizon. Writes "
        "results.parquet/csv, report.md and PNGs under $FR3D_CACHE/results/rollouts/<tag>/.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    add_config_arguments(p, EvalConfig, skip=("horizons",), metavars={"students": "NAME=WEIGHTS"},
                         aliases={"students": ["--student"]})
    p.add_argument("--horizons", nargs="+", default=None,
                   help="seconds (e.g. 0.2 1.0 2.0) or frames:1,3,5 (default: the paper's by frame rate)")
    p.add_argument("--verbose", action="store_true", help="a line per sequence")
    p.set_defaults(func=_evaluate)
