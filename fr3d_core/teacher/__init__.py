"""The frozen CUT3R-style teacher: model, presets, preprocessing and checkpoint loading.

Pure compute apart from :mod:`fr3d_core.teacher.checkpoint` (the one place that reads and writes files).

    from fr3d_core.teacher import Teacher, get_preset, load_checkpoint
    teacher = load_checkpoint("cut3r_512_dpt_4_64.pth")          # frozen, strict, sized by the file
    encoded = teacher.encode(images)                             # (B, 3, H, W) in [-1, 1]
    state, memory = teacher.init_state(B)
    tokens, state, memory = teacher.step(state, memory, encoded)  # tokens.pose, tokens.spatial
    out = teacher.decode(tokens)                                  # depth, pointmaps, pose, K, ...

A sequence goes through :func:`fr3d_core.teacher.stream.stream`, the one frame loop (state and memory carried).
"""

from fr3d_core.teacher.checkpoint import (
    CheckpointError,
    load_checkpoint,
    load_official,
    load_teacher,
    save_teacher,
    weights_sha256,
)
from fr3d_core.teacher.config import CUT3R_224_LINEAR, CUT3R_512_DPT, CUT3R_TINY, PRESETS, TeacherConfig, get_preset
from fr3d_core.teacher.memory import PoseMemory
from fr3d_core.teacher.model import Teacher, token_shapes
from fr3d_core.teacher.tokens import EncodedFrame, FrameTokens

__all__ = [
    "CUT3R_224_LINEAR",
    "CUT3R_512_DPT",
    "CUT3R_TINY",
    "PRESETS",
    "CheckpointError",
    "EncodedFrame",
    "FrameTokens",
    "PoseMemory",
    "Teacher",
    "TeacherConfig",
    "get_preset",
    "load_checkpoint",
    "load_official",
    "load_teacher",
    "save_teacher",
    "token_shapes",
    "weights_sha256",
]
