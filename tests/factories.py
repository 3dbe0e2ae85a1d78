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


# A student small enough for a test step in milliseconds (StudentTrainConfig.model_overrides)
TINY_STUDENT = {"spatial_hidden": 16, "spatial_layers": 2, "spatial_heads": 2, "pose_hidden": 8, "pose_layers": 2,
                "pose_heads": 2, "cross_layers": 2, "mlp_ratio": 2.0}


def micro_config() -> TeacherConfig:
    return dataclasses.replace(CUT3R_TINY, name="cut3r-micro", **MICRO)


def micro_teacher_file(path: Path, seed: int = 0) -> Path:
    torch.manual_seed(seed)
    save_teacher(Teacher(micro_config()), path)
    return path


def fake_token_store(path: Path, seq_lengths: list[int], pose_dim: int = 16, grid: tuple[int, int] = (3, 4),
                     enc_dim: int = 8, dec_dim: int = 8, seed: int = 0, codec: str = "zstd1",
                     channel_groups: dict | None = None) -> Path:
    """A complete token store in the real layout (written by the extract stage's own functions) holding
    known tokens: frame f of the store has pose[f] = f + 0.25 * arange(pose_dim) / pose_dim (exact in
    float16 for the small f used in tests) and random spatial tokens; ``codec`` is a name in
    ``pipeline.stages.extract.CODECS``; ``channel_groups`` the attribute of that name (default: the encoder's)."""
    import numpy as np

    from pipeline.stages.extract import POSE_STAGING, finalize_store, open_or_create_store

    cfg = dataclasses.replace(micro_config(), enc_dim=enc_dim, dec_dim=dec_dim, dec_heads=2, enc_heads=2)
    H, W = grid[0] * cfg.patch_size, grid[1] * cfg.patch_size
    attrs = {"schema_version": "1.0", "dataset": "fake", "split": path.stem, "teacher_preset": cfg.name,
             "teacher_config": cfg.to_dict(), "weights_sha256": "0" * 64, "weights_path": "none",
             "input_size": [H, W], "crop": {}, "normalisation": "none", "manifest_fingerprint": "f",
             "codec": codec,
             "channel_groups": channel_groups or {"encoder": [0, enc_dim]}}
    seqs, off = [], 0
    for i, L in enumerate(seq_lengths):
        seqs.append({"id": f"s{i}", "offset": off, "length": L, "rows": list(range(off, off + L)),
                     "timestamps": [t * 100_000_000 for t in range(L)]})
        off += L
    g = open_or_create_store(path, attrs, seqs)
    n = off
    rng = np.random.default_rng(seed)
    g[POSE_STAGING][:] = (np.arange(n)[:, None] + 0.25 * np.arange(pose_dim)[None] / pose_dim).astype(np.float16)
    g["spatial"][:] = rng.standard_normal((n, *grid, enc_dim + 3 * dec_dim)).astype(np.float16)
    g["seq_complete"][:] = 1
    finalize_store(str(path))
    return path
