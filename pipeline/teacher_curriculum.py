"""The teacher's motion curriculum, every stage in order, each resumed where it stopped (CroCo -> DUSt3R -> CUT3R).

1. pairs (:func:`pipeline.stages.teacher_motion.train_pair_stage`): the decoders learn to match two views, DUSt3R-style,
   on cached encoder tokens, pose only;
2. recurrent (:func:`pipeline.stages.teacher_motion.train_recurrent_stage`): the same decoders read the motion through
   the state, on windows growing to the evaluation's length, pose only;
3. joint (:func:`pipeline.stages.train_teacher.train_teacher`): every head on images (pointmaps, depth, pose, RGB;
   the ray-map readouts only with ``joint_prompt_weight``), the heads alone first, then every weight, windows up to
   40 frames;
4. readout (:func:`pipeline.stages.train_teacher.train_teacher` with ``ray_path_only``): the ray-map encoder alone, so
   CUT3R-Prompt queries the state stage 3 left, every other weight (and every token a store holds) stage 3's.

Each stage's run folder is keyed by its config and its init's weights, so rerunning the same command after a
kill skips the finished stages and resumes the running one. ``fr3d train-teacher-curriculum`` runs it;
``make teacher-curriculum`` renders and ingests its data first.
"""

from __future__ import annotations

from dataclasses import dataclass

from fr3d_core.losses.teacher import TeacherLossWeights
from pipeline.stages.teacher_motion import MOTION_DATA, PairStageConfig, RecurrentStageConfig, motion_runs, train_pair_stage, train_recurrent_stage
from pipeline.stages.train_teacher import TeacherTrainConfig, train_teacher


@dataclass
class CurriculumConfig:
    """What differs between curricula; everything else is each stage's default."""

    init: str = PairStageConfig.init  # teacher whose encoder is kept and whose decoders start stage 1
    data: tuple[str, ...] = MOTION_DATA  # stages 1 and 2's ingested dataset/split manifests
    val: str = PairStageConfig.val  # the split every stage scores at its checkpoints
    pair_steps: int = PairStageConfig.steps  # stage 1 steps (64 pairs each)
    recurrent_steps: int = 8000  # stage 2 steps (160 frames each)
    joint_steps: int = 1500  # stage 3 steps (40 frames each)
    joint_head_warmup: int = 200  # stage 3's first steps that train only the heads and the ray-map path
    # weight of the ray-map readouts (CUT3R-Prompt's path) in stage 3's loss, 0 for none (the stage 3 pilots in
    # docs/teacher-curriculum.md: through the decoders they undid the motion)
    joint_prompt_weight: float = 0.0
    joint_data: tuple[str, ...] = (*MOTION_DATA, "synthetic/train")  # stages 3 and 4's ingested dataset/split manifests
    readout_steps: int = 400  # stage 4 steps (40 frames, 4 ray-map readouts each)
    seed: int = 0
    threads: int | None = None
    device: str = "cpu"
    out: str | None = None  # where the stages' run folders go (None: $FR3D_CACHE/teacher-motion)

    def pair(self) -> PairStageConfig:
        return PairStageConfig(init=self.init, data=self.data, val=self.val, steps=self.pair_steps, seed=self.seed,
                               threads=self.threads, device=self.device, out=self.out)

    def recurrent(self, init: str) -> RecurrentStageConfig:
        return RecurrentStageConfig(init=init, data=self.data, val=self.val, steps=self.recurrent_steps,
                                    seed=self.seed, threads=self.threads, device=self.device, out=self.out)

    def joint(self, init: str) -> TeacherTrainConfig:
        return TeacherTrainConfig(
            init=init, data=self.joint_data, steps=self.joint_steps, frames_per_step=40, window_lengths=(8, 16, 40),
            lr=2e-4, warmup_steps=50, seed=self.seed, checkpoint_every=50, val=self.val,
            prompt_views=2 if self.joint_prompt_weight else 0, prompt_weight=self.joint_prompt_weight,
            # the heads first, so their first errors do not undo stages 1-2's decoders; then every weight, the encoder
            # too (the stage 3 pilots in docs/teacher-curriculum.md: depth learnt faster with it, at the same cost)
            head_warmup_steps=self.joint_head_warmup,
            threads=self.threads, device=self.device,
            out=self._runs("joint"),
            # the frame-to-frame terms keep what stages 1-2 taught while the pointmap heads adapt to the decoders
            loss=TeacherLossWeights(pose_rel_t=2.0, pose_rel_r=1.0),
        )

    def _runs(self, stage: str) -> str:
        """Where a train-teacher stage's run folders go: ``<out>/<stage>``."""
        return str(motion_runs(self.out) / stage)

    def readout(self, init: str) -> TeacherTrainConfig:
        # a readout is scored as the evaluation reads one: from a state stepped up to 40 frames (the sequence's
        # start to a window's end), a camera up to the window's end ahead
        return TeacherTrainConfig(
            init=init, data=self.joint_data, steps=self.readout_steps, frames_per_step=40, window_lengths=(16, 40),
            lr=1e-3, warmup_steps=20, seed=self.seed, checkpoint_every=50, val=self.val, prompt_views=4,
            ray_path_only=True, threads=self.threads, device=self.device,
            out=self._runs("readout"),
        )


def run_curriculum(cfg: CurriculumConfig, progress: bool = True, log=print) -> dict:
    """Run (or resume) the four stages in order; returns each stage's result and the final weights."""
    pair = train_pair_stage(cfg.pair(), progress, log)
    log(f"stage 1 (pairs) done: {pair['weights']}")
    recurrent = train_recurrent_stage(cfg.recurrent(pair["weights"]), progress, log)
    log(f"stage 2 (recurrent) done: {recurrent['weights']}")
    joint = train_teacher(cfg.joint(recurrent["weights"]), progress, log)
    log(f"stage 3 (joint) done: {joint['weights']}")
    readout = train_teacher(cfg.readout(joint["weights"]), progress, log)
    log(f"stage 4 (readout) done: {readout['weights']}")
    return {"pairs": pair, "recurrent": recurrent, "joint": joint, "readout": readout, "weights": readout["weights"]}
