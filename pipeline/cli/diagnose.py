"""``fr3d diagnose sensitivity|probe|curve|motion``: where a student's token errors cost depth; what the tokens
carry; how a run's held-out token loss and depth error moved over its checkpoints; whether a teacher sees the
camera move.

The flags are :class:`pipeline.studies.diagnose.DiagnoseConfig`'s fields (``motion``:
:class:`pipeline.studies.motion_diagnosis.MotionDiagnosisConfig`'s)."""

from __future__ import annotations

import argparse
from pathlib import Path


def _run(args) -> int:
    from cache_schema.errors import ValidationError
    from pipeline.studies import diagnose as D
    from pipeline.infra import paths
    from pipeline.infra.atomic import atomic_path
    from pipeline.infra.config_args import config_from_args

    cfg = config_from_args(D.DiagnoseConfig, args)
    log = print if args.verbose else (lambda *_: None)
    if args.what == "sensitivity":
        if not cfg.student:
            raise ValidationError("diagnose sensitivity", "--student WEIGHTS is required")
        rows = D.token_sensitivity(cfg, log)
        text = D.sensitivity_summary(rows)
    elif args.what == "curve":
        from pipeline.studies import learning_curve as LC

        rows = LC.learning_curve(cfg, log)
        text = LC.curve_summary(rows)
        run = Path(cfg.run)
        out = Path(args.out) if args.out else run / f"curve-{cfg.split}.csv"
        LC.plot_curve(rows, out.with_suffix(".png"), f"{run.parent.name} {run.name} on {cfg.split}")
        text += f"\nplot: {out.with_suffix('.png')}"
    else:
        rows = D.ego_motion_probe(cfg, log)
        text = D.probe_summary(rows)
    if args.what != "curve":
        out = Path(args.out) if args.out else paths.artefact("diagnose") / f"{args.what}-{cfg.split}.csv"
    with atomic_path(out) as tmp:
        rows.to_csv(tmp, index=False)
    print(text)
    print(f"rows: {out}")
    return 0


def _motion(args) -> int:
    from pipeline.studies import motion_diagnosis as MD
    from pipeline.infra.config_args import config_from_args

    cfg = config_from_args(MD.MotionDiagnosisConfig, args)
    results = MD.diagnose_motion(cfg, log=print if args.verbose else (lambda *_: None))
    print(MD.motion_markdown(results))
    print(f"results: {cfg.out_path()}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    from pipeline.studies import diagnose
    from pipeline.studies import motion_diagnosis as MD
    from pipeline.infra.config_args import add_config_arguments, field_help

    p = sub.add_parser(
        "diagnose",
        help="diagnose a student: which token errors cost depth (sensitivity); what tokens carry (probe); "
             "learning curves of a run (curve); whether a teacher sees the camera move (motion)",
        description=diagnose.__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    which = p.add_subparsers(dest="what", required=True, metavar="{sensitivity,probe,curve,motion}")
    for what in ("sensitivity", "probe", "curve"):
        q = which.add_parser(what, help=f"the {what} diagnosis of a student (see above)",
                             formatter_class=argparse.ArgumentDefaultsHelpFormatter)
        add_config_arguments(q, diagnose.DiagnoseConfig)
        q.add_argument("--out", default=None, help="CSV of the rows (default: $FR3D_CACHE/results/diagnose/; "
                       "curve: curve-<split>.csv and .png in the run folder)")
        q.add_argument("--verbose", action="store_true", help="a line per sequence")
        q.set_defaults(func=_run)
    q = which.add_parser("motion", help="whether a teacher sees the camera move: encoder probe, pair readout, "
                         "fresh pairs through the recurrent path, whole sequences", description=MD.__doc__,
                         formatter_class=argparse.RawDescriptionHelpFormatter)
    q.add_argument("weights", metavar="WEIGHTS", help=field_help(MD.MotionDiagnosisConfig)["weights"])
    add_config_arguments(q, MD.MotionDiagnosisConfig, skip=("weights",))
    q.add_argument("--verbose", action="store_true", help="progress lines")
    q.set_defaults(func=_motion)
