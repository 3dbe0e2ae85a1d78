"""Presets: the official preset reproduces the checkpoint's keys, shapes and parameter count."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from fr3d_core.teacher.config import (
    CUT3R_224_LINEAR,
    CUT3R_512_DPT,
    CUT3R_TINY,
    PRESETS,
    TeacherConfig,
    get_preset,
)
from fr3d_core.teacher.model import Teacher

from .helpers import is_alias, official_key_shapes


@pytest.fixture(scope="module")
def official_meta() -> Teacher:
    with torch.device("meta"):
        return Teacher(CUT3R_512_DPT)


def test_official_parameter_count(official_meta):
    assert official_meta.num_parameters() == 793_307_858


def test_official_keys_and_shapes_match_the_spec_table(official_meta):
    spec = official_key_shapes()
    assert len(spec) == 1248
    ours = {k: tuple(v.shape) for k, v in official_meta.state_dict().items()}
    canonical = {k: s for k, s in spec.items() if not is_alias(k)}
    assert ours == canonical
    # The spec's element count, aliases included.
    assert sum(torch.Size(s).numel() for s in spec.values()) == pytest.approx(803.26e6, rel=1e-4)


def test_official_preset_dimensions():
    c = CUT3R_512_DPT
    assert c.hooks == (0, 6, 9, 12)
    assert c.spatial_dim == 3328
    assert c.mem_dim == 1536
    assert c.state_grid_width == 28  # int(sqrt(768)) = 27, bumped to even


def test_tiny_preset_is_small_with_the_same_hook_pattern():
    with torch.device("meta"):
        model = Teacher(CUT3R_TINY)
    assert 3e6 <= model.num_parameters() <= 6.5e6
    assert CUT3R_TINY.hooks == (0, 3, 4, 6)
    assert CUT3R_TINY.long_side == 224


def test_config_round_trip_and_validation():
    for cfg in PRESETS.values():
        assert TeacherConfig.from_dict(cfg.to_dict()) == cfg
    assert get_preset("cut3r-tiny") is CUT3R_TINY
    with pytest.raises(ValueError, match="cut3r-512-dpt"):
        get_preset("cut3r-huge")
    with pytest.raises(ValueError, match="unknown TeacherConfig fields"):
        TeacherConfig.from_dict({**CUT3R_TINY.to_dict(), "depth_head": True})
    with pytest.raises(ValueError, match="multiple of 4"):
        dataclasses.replace(CUT3R_TINY, dec_heads=16)  # head dim 6
    with pytest.raises(ValueError, match="positive"):
        dataclasses.replace(CUT3R_TINY, state_size=0)


def test_config_dicts_without_the_new_fields_keep_their_behaviour():
    """The project's own teachers were saved before ``ray_enc_heads`` and ``head_type`` existed: their dicts
    (in safetensors files and as token-store keys) read back as they ran, and write back unchanged."""
    old = CUT3R_TINY.to_dict()
    assert "ray_enc_heads" not in old and "head_type" not in old
    back = TeacherConfig.from_dict(old)
    assert back == CUT3R_TINY and back.ray_heads == back.enc_heads and back.head_type == "dpt"
    assert CUT3R_512_DPT.to_dict()["ray_enc_heads"] == 16 and CUT3R_224_LINEAR.to_dict()["head_type"] == "linear"
    with pytest.raises(ValueError, match="field ray_enc_heads must be int, got str"):
        TeacherConfig.from_dict({**old, "ray_enc_heads": "16"})
    with pytest.raises(ValueError, match="head_type 'mlp' is not one of dpt, linear"):
        TeacherConfig.from_dict({**old, "head_type": "mlp"})
