"""``fr3d train-student``: distil the teacher's token dynamics into FR3D forecasters (one per variant).

The flags are :class:`pipeline.training.student_runs.StudentTrainConfig`'s fields; the ones a named ``--schedule``
sets (steps, batch, lr, warmup, final lr ratio) come from it unless given."""

from __future__ import annotations

import argparse

# Set from Python only: a free dict of model sizes (tests, ablations). The loss weights are --loss-* flags.
PROGRAMMATIC = ("model_overrides",)


def _train(args) -> int:
    from pipeline.infra.config_args import fields_from_args
    from pipeline.stages.train_student import train_variants
    from pipeline.training.student_runs import StudentTrainConfig

    fields = fields_from_args(StudentTrainConfig, args)
    fields.pop("variant", None)
    results = train_variants(variants=args.variants, schedule=args.schedule, nproc=args.nproc,
                             at_once=args.at_once, overrides=fields, progress=not args.no_progress)
    for r in results:
        last = r.get("last") or {}
        print(f"{r['variant']}: {r['weights']} (loss {last.get('loss', float('nan')):.4f} at step {r['steps']})")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    from fr3d_core.student.config import PRESETS, VARIANTS
    from pipeline.infra.config_args import add_config_arguments
    from pipeline.training.schedules import SCHEDULED_FIELDS
    from pipeline.training.student_runs import SCHEDULES, StudentTrainConfig

    p = sub.add_parser(
        "train-student",
        help="train FR3D forecasters (ablation variants A2-A6) on teacher token stores (resumable)",
        description="Autoregressive distillation: SmoothL1 (beta 0.1) on the next frame's teacher tokens, "
        "spatial + 10 x pose, AdamW (0.9, 0.99) with a cosine schedule. Each variant gets its own run folder "
        "<out>/<variant>/<preset>-<key> (out: $FR3D_CACHE/students unless --out), keyed by a hash of the config "
        "and the stores; rerunning resumes from the newest checkpoint or skips a finished run.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--variants", nargs="+", default=["A6"],
                   help=f"ablation variants ({', '.join(f'{k}: {v.label}' for k, v in VARIANTS.items())}) or 'all'")
    p.add_argument("--schedule", default="demo", choices=sorted(SCHEDULES),
                   help="training recipe (steps, batch, lr): " + "; ".join(f"{k}: {v.about}" for k, v in SCHEDULES.items()))
    add_config_arguments(p, StudentTrainConfig, skip=("variant", *PROGRAMMATIC), choices={"preset": sorted(PRESETS)},
                         unset={f: "the schedule's" for f in SCHEDULED_FIELDS}, nested=("loss",))
    p.add_argument("--nproc", type=int, default=1, help="data-parallel processes (torchrun; gloo on CPU, nccl on GPU)")
    p.add_argument("--at-once", type=int, default=1,
                   help="train this many variants at the same time, one process each, the cores shared out as "
                   "torch threads (the tiny students barely use a second thread on a few cores)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_train)
