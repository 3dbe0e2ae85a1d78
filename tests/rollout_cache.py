"""A tiny world's manifests, micro-teacher token stores and a 3-step student: what the Jupyter API, the
notebook, ``fr3d export`` and the evaluation read (tests of pipeline/data/api.py, pipeline/tools/export.py,
notebooks/ and pipeline/stages/evaluate.py). ``tiny_token_cache_dir`` (tests/conftest.py) builds it once a run."""

from __future__ import annotations

from pathlib import Path

from tests.factories import micro_teacher_file

QUIET = {"progress": False, "log": lambda *_: None}
TINY_STUDENT = {"spatial_hidden": 16, "spatial_layers": 2, "spatial_heads": 2, "pose_hidden": 8, "pose_layers": 2,
                "pose_heads": 2, "cross_layers": 2, "mlp_ratio": 2.0}
HORIZONS = (0.2, 0.4, 0.6)  # steps 2, 4, 6 at 10 Hz: the tiny val sequence (12 frames) has 3 windows of 4 + 6


def tiny_token_cache(tmp_path: Path, student: bool = True) -> tuple[Path, Path | None]:
    """Ingest the tiny world (already under $FR3D_DATA/synthetic), extract the micro teacher's tokens of
    val (and train), and train a student on train. Returns (teacher weights, student weights or None)."""
    from pipeline.stages.extract import ExtractConfig, extract_tokens
    from pipeline.stages.ingest import ingest_frames
    from pipeline.stages.train_student import train_student
    from pipeline.training.student_runs import StudentTrainConfig

    splits = ["train", "val"] if student else ["val"]
    ingest_frames("synthetic", splits=splits, log=lambda *_: None)
    weights = micro_teacher_file(tmp_path / "micro.safetensors")
    for split in splits:
        extract_tokens(ExtractConfig(split=split, weights=str(weights)), **QUIET)
    if not student:
        return weights, None
    r = train_student(StudentTrainConfig(train=("synthetic/train",), teacher_weights=str(weights), steps=3, batch=2,
                                         max_horizon=2, model_overrides=TINY_STUDENT, frame_stride=1,
                                         out=str(tmp_path / "student")), **QUIET)
    return weights, Path(r["weights"])
