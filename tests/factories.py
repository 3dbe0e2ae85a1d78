"""Builders shared across test folders: a micro teacher config and weights file."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import torch

from fr3d_core.teacher.checkpoint import save_teacher
from fr3d_core.teacher.config import CUT3R_TINY, TeacherConfig
from fr3d_core.teacher.model import Teacher

# Same structure and hook pattern as cut3r-tiny, a few thousand times cheaper: seconds per test.
MICRO = dict(enc_dim=32, enc_depth=1, enc_heads=2, ray_enc_depth=1, dec_dim=32, dec_depth=2, dec_heads=2,
             state_size=16, state_dec_heads=2, mem_size=8, mem_heads=2, dpt_dims=(8, 8, 8, 8), dpt_features=8,
             dpt_head_dim=8)


def micro_config() -> TeacherConfig:
    return dataclasses.replace(CUT3R_TINY, name="cut3r-micro", **MICRO)


def micro_teacher_file(path: Path, seed: int = 0) -> Path:
    torch.manual_seed(seed)
    save_teacher(Teacher(micro_config()), path)
    return path
