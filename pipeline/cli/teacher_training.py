"""``fr3d train-teacher`` and ``fr3d eval-teacher``: the small teacher, trained and scored on the synthetic world."""

from __future__ import annotations

import argparse
from pathlib import Path


def _train(args) -> int:
    from pipeline.train_teacher import TeacherTrainConfig, train_teacher

    cfg = TeacherTrainConfig(
        preset=args.preset,
        init=str(args.init) if args.init else None,
        data=tuple(args.data),
        steps=args.steps,
        frames_per_step=args.frames_per_step,
        window_lengths=tuple(args.window_lengths),
        lr=args.lr,
        warmup_steps=args.warmup_steps,
        seed=args.seed,
        checkpoint_every=args.checkpoint_every,
        device=args.device,
        out=str(args.out) if args.out else None,
    )
    r = train_teacher(cfg, progress=not args.no_progress)
    print(f"teacher weights: {r['weights']} (run folder {r['run']})")
    return 0


def _eval(args) -> int:
    from pipeline.eval_teacher import evaluate_teacher, results_markdown

    res = evaluate_teacher(args.weights, dataset=args.dataset, splits=tuple(args.splits),
                           max_sequences=args.max_sequences)
    print(results_markdown(res))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    from pipeline.train_teacher import TeacherTrainConfig

    fmt = argparse.ArgumentDefaultsHelpFormatter
    p = sub.add_parser(
        "train-teacher",
        help="train the small CUT3R-architecture teacher on synthetic ground truth (resumable)",
        description="Supervised training of the teacher: confidence-aware self/world pointmap regression, "
        "log-depth, pose and RGB losses over windows of consecutive frames, so the state and pose memory "
        "learn to carry the scene. Rerunning with the same --out resumes from the last checkpoint.",
        formatter_class=fmt,
    )
    p.add_argument("--preset", default="cut3r-tiny", help="teacher preset (see `fr3d teacher inspect`)")
    p.add_argument("--data", nargs="+", default=["synthetic/teacher-train", "synthetic/train"],
                   help="ingested dataset/split manifests to train on")
    p.add_argument("--init", type=Path, default=None,
                   help="fine-tune these teacher weights (our safetensors; their config replaces --preset)")
    p.add_argument("--steps", type=int, default=1000, help="optimisation steps (the cosine schedule spans them)")
    p.add_argument("--frames-per-step", type=int, default=16, help="frames per step (windows x window length)")
    p.add_argument("--window-lengths", type=int, nargs="+", default=[4, 8, 16],
                   help="window lengths drawn per step (consecutive frames, state carried through)")
    p.add_argument("--lr", type=float, default=1e-3, help="peak AdamW learning rate")
    p.add_argument("--warmup-steps", type=int, default=100, help="linear warm-up steps before the cosine decay")
    p.add_argument("--seed", type=int, default=0, help="seed of initialisation and batch sampling")
    p.add_argument("--checkpoint-every", type=int, default=100, help="steps between resumable checkpoints")
    p.add_argument("--device", default=TeacherTrainConfig.device,
                   help="where to train: cpu, cuda or cuda:N")
    p.add_argument("--out", type=Path, default=None, help="run folder (default: $FR3D_CACHE/teacher/<preset>)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_train)

    p = sub.add_parser(
        "eval-teacher",
        help="score a teacher's depth and poses against ground truth",
        description="Run the teacher over whole sequences (state carried) and report per-frame depth AbsRel "
        "/ delta1 (scale+shift, median and no alignment, GT up to 80 m) and Sim(3)-aligned ATE / RPE.",
        formatter_class=fmt,
    )
    p.add_argument("weights", type=Path, help="teacher weights (our safetensors)")
    p.add_argument("--dataset", default="synthetic", help="dataset of the manifests")
    p.add_argument("--splits", nargs="+", default=["val", "zs-wide", "zs-12hz"], help="splits to score")
    p.add_argument("--max-sequences", type=int, default=None, help="only the first N sequences of each split")
    p.set_defaults(func=_eval)
