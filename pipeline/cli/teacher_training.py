"""``fr3d train-teacher`` and ``fr3d eval-teacher``: the small teacher, trained and scored on the synthetic world.

The flags are :class:`pipeline.stages.train_teacher.TeacherTrainConfig`'s fields (and ``EvalTeacherConfig``'s)."""

from __future__ import annotations

import argparse

# Set from Python only: a free dict of model sizes (tests, ablations). The loss weights are --loss-* flags.
PROGRAMMATIC = ("model_overrides",)


def _train(args) -> int:
    from pipeline.infra.config_args import config_from_args
    from pipeline.stages.train_teacher import TeacherTrainConfig, train_teacher

    r = train_teacher(config_from_args(TeacherTrainConfig, args), progress=not args.no_progress)
    print(f"teacher weights: {r['weights']} (run folder {r['run']})")
    return 0


def _pairs(args) -> int:
    from pipeline.stages.teacher_motion import PairStageConfig, train_pair_stage

    return _token_stage(args, PairStageConfig, train_pair_stage)


def _recurrent(args) -> int:
    from pipeline.stages.teacher_motion import RecurrentStageConfig, train_recurrent_stage

    return _token_stage(args, RecurrentStageConfig, train_recurrent_stage)


def _token_stage(args, config_cls, train) -> int:
    """Run one of the curriculum's token stages from its flags and say where its weights went."""
    from pipeline.infra.config_args import config_from_args

    r = train(config_from_args(config_cls, args), progress=not args.no_progress)
    print(f"teacher weights: {r['weights']} (run folder {r['run']}); val: {r['val']}")
    return 0


def _curriculum(args) -> int:
    from pipeline.infra.config_args import config_from_args
    from pipeline.teacher_curriculum import CurriculumConfig, run_curriculum

    r = run_curriculum(config_from_args(CurriculumConfig, args), progress=not args.no_progress)
    print(f"teacher weights: {r['weights']}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    from pipeline.cli.teacher import register_eval_teacher

    _register_train_teacher(sub)
    register_eval_teacher(sub)
    _register_motion_stages(sub)
    _register_curriculum(sub)


def _register_train_teacher(sub: argparse._SubParsersAction) -> None:
    from pipeline.infra.config_args import add_config_arguments
    from pipeline.stages.train_teacher import TeacherTrainConfig

    p = sub.add_parser(
        "train-teacher",
        help="train the small CUT3R-architecture teacher on synthetic ground truth (resumable)",
        description="Supervised training of the teacher: confidence-aware self/world pointmap regression, "
        "log-depth, pose and RGB losses over windows of consecutive frames, so the state and pose memory "
        "learn to carry the scene. Each config trains in a run folder of its own, <out>/<preset>-<key> (key: a "
        "hash of the settings that change the result, the init weights and the data); rerunning the same "
        "command resumes from its newest checkpoint, or reports the finished run's weights.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    add_config_arguments(p, TeacherTrainConfig, skip=PROGRAMMATIC, nested=("loss",))
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_train)


def _register_motion_stages(sub: argparse._SubParsersAction) -> None:
    from pipeline.infra.config_args import add_config_arguments
    from pipeline.stages.teacher_motion import PairStageConfig, RecurrentStageConfig

    p = sub.add_parser(
        "train-teacher-pairs",
        help="motion curriculum, stage 1: the teacher's decoders and pose path on pairs of cached encoder tokens",
        description="Pose supervision in volume: the encoder is frozen and its tokens cached once per frame; "
        "pairs (t, t + k) of them are read DUSt3R-style (the reference frame in the state stream) and scored on "
        "their metric relative pose. Run folder <out>/pair-<key>; rerunning the same command resumes. Every "
        "checkpoint scores fresh val pairs at k = 1 and 3 (val.csv).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    add_config_arguments(p, PairStageConfig)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_pairs)

    p = sub.add_parser(
        "train-teacher-recurrent",
        help="motion curriculum, stage 2: the pair-trained decoders read the motion through the state",
        description="Windows of cached encoder tokens stepped through the teacher (state and pose memory "
        "carried, backpropagation truncated every --chunk frames), growing from 2 frames to the evaluation's "
        "length; random strides, backwards and stop-and-go windows; frame-to-frame and absolute pose losses. "
        "Run folder <out>/recurrent-<key>; rerunning the same command resumes. Every checkpoint scores fresh "
        "val pairs and whole val sequences (val.csv).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("init", metavar="PAIR_WEIGHTS", help="the pair stage's teacher weights")
    add_config_arguments(p, RecurrentStageConfig, skip=("init",))
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_recurrent)


def _register_curriculum(sub: argparse._SubParsersAction) -> None:
    from pipeline import teacher_curriculum
    from pipeline.infra.config_args import add_config_arguments
    from pipeline.teacher_curriculum import CurriculumConfig

    p = sub.add_parser(
        "train-teacher-curriculum",
        help="the teacher's motion curriculum: pairs, recurrent, joint, readout, each resumed where it stopped",
        description=teacher_curriculum.__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_config_arguments(p, CurriculumConfig)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_curriculum)
