"""``fr3d evaluate``: rollouts of every method on some splits, scored, as tables, a report and pictures."""

from __future__ import annotations

import argparse


def _evaluate(args) -> int:
    from pipeline.evaluate import EvalConfig, evaluate_rollouts
    from pipeline.report import headline
    from pipeline.train_student import trained_students

    students = dict(s.split("=", 1) for s in args.student) if args.student else trained_students(
        args.schedule, teacher_weights=args.teacher_weights)
    horizons = None
    if args.horizons:
        horizons = args.horizons[0] if args.horizons[0].startswith("frames:") else tuple(float(h) for h in args.horizons)
    cfg = EvalConfig(dataset=args.dataset, splits=tuple(args.splits), students=students, tag=args.tag,
                     stride=args.stride, max_windows=args.max_windows, teacher_weights=args.teacher_weights,
                     horizons=horizons, pictures=not args.no_pictures)
    cmd = "fr3d evaluate " + " ".join(f"--{k} {v}" for k, v in (("splits", " ".join(args.splits)), ("tag", args.tag)))
    r = evaluate_rollouts(cfg, log=print if args.verbose else (lambda *_: None), runtime=not args.no_runtime, command=cmd)
    for split in cfg.splits:
        print(f"{split}: AbsRel (scale & shift) by horizon")
        for m, row in headline(r["table"], split).items():
            print(f"  {m:28s} " + "  ".join(f"{h} {v:.3f}" for h, v in row.items()))
    print(f"report: {r['report']}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "evaluate",
        help="forecast rollouts of FR3D, its ablations and the baselines; depth/pose tables, report, pictures",
        description="From N = 4 context frames, every method forecasts the following frames (autoregressively "
        "for the students), the teacher's heads decode them, and depth (AbsRel, delta1; scale & shift and median "
        "scaling; all/static/dynamic pixels) and Sim(3)-aligned poses (ATE, RPE) are scored per horizon. Writes "
        "results.parquet/csv, report.md and PNGs under $FR3D_CACHE/results/rollouts/<tag>/.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--dataset", default="synthetic", help="dataset of the manifests and token stores")
    p.add_argument("--splits", nargs="+", default=["val"], help="splits to evaluate")
    p.add_argument("--student", nargs="*", default=None, metavar="NAME=WEIGHTS",
                   help="students to evaluate (default: every variant trained with --schedule)")
    p.add_argument("--schedule", default="demo", help="training schedule whose variants are evaluated by default")
    p.add_argument("--horizons", nargs="+", default=None,
                   help="seconds (e.g. 0.2 1.0 2.0) or frames:1,3,5 (default: the paper's by frame rate)")
    p.add_argument("--stride", type=int, default=4, help="frames between evaluation windows")
    p.add_argument("--max-windows", type=int, default=None, help="at most this many windows per split")
    p.add_argument("--teacher-weights", default=None, help="teacher whose token stores to use (default: shipped)")
    p.add_argument("--tag", default="val", help="results folder name")
    p.add_argument("--no-pictures", action="store_true", help="tables only")
    p.add_argument("--no-runtime", action="store_true", help="skip the runtime profile")
    p.add_argument("--verbose", action="store_true", help="a line per sequence")
    p.set_defaults(func=_evaluate)
