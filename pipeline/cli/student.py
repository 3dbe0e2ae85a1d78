"""``fr3d train-student``: distil the teacher's token dynamics into FR3D forecasters (one per variant)."""

from __future__ import annotations

import argparse


def _train(args) -> int:
    from pipeline.train_student import train_variants

    results = train_variants(variants=args.variants, schedule=args.schedule, train=tuple(args.train),
                             preset=args.preset, teacher_weights=args.teacher_weights, device=args.device,
                             nproc=args.nproc,
                             overrides={k: v for k, v in (("steps", args.steps), ("batch", args.batch),
                                                          ("lr", args.lr), ("seed", args.seed),
                                                          ("init", args.init), ("out", args.out)) if v is not None},
                             progress=not args.no_progress)
    for r in results:
        last = r.get("last") or {}
        print(f"{r['variant']}: {r['weights']} (loss {last.get('loss', float('nan')):.4f} at step {r['steps']})")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    from fr3d_core.student.config import PRESETS, VARIANTS
    from pipeline.train_student import SCHEDULES, StudentTrainConfig

    p = sub.add_parser(
        "train-student",
        help="train FR3D forecasters (ablation variants A2-A6) on teacher token stores (resumable)",
        description="Autoregressive distillation: SmoothL1 (beta 0.1) on the next frame's teacher tokens, "
        "spatial + 10 x pose, AdamW (0.9, 0.99) with a cosine schedule. Each variant gets its own run folder "
        "under $FR3D_CACHE/students/<variant>/, keyed by a hash of the config and the stores; rerunning "
        "resumes from the last checkpoint or skips a finished run.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--variants", nargs="+", default=["A6"],
                   help=f"ablation variants ({', '.join(f'{k}: {v.label}' for k, v in VARIANTS.items())}) or 'all'")
    p.add_argument("--schedule", default="demo", choices=sorted(SCHEDULES),
                   help="training recipe (steps, batch, lr): " + "; ".join(f"{k}: {v.about}" for k, v in SCHEDULES.items()))
    p.add_argument("--train", nargs="+", default=["synthetic/train"],
                   help="token stores: dataset/split (extracted with --teacher-weights) or .zarr paths")
    p.add_argument("--preset", default="fr3d-tiny", choices=sorted(PRESETS), help="student size")
    p.add_argument("--teacher-weights", default=None, help="teacher whose stores dataset/split means (default: shipped)")
    p.add_argument("--steps", type=int, default=None, help="override the schedule's optimiser steps")
    p.add_argument("--batch", type=int, default=None, help="override the schedule's windows per step")
    p.add_argument("--lr", type=float, default=None, help="override the schedule's peak learning rate")
    p.add_argument("--seed", type=int, default=None, help="seed of initialisation and batch sampling")
    p.add_argument("--init", default=None, help="finetune from these student weights")
    p.add_argument("--out", default=None, help="run folder (one variant only)")
    p.add_argument("--device", default=StudentTrainConfig.device,
                   help="where to train: cpu, cuda or cuda:N (with --nproc, one GPU per process)")
    p.add_argument("--nproc", type=int, default=1, help="data-parallel processes (torchrun; gloo on CPU, nccl on GPU)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_train)
