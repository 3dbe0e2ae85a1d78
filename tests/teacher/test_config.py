"""Presets: the official preset reproduces the checkpoint's keys, shapes and parameter count."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from fr3d_core.teacher.config import CUT3R_512_DPT, CUT3R_TINY, PRESETS, TeacherConfig, get_preset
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
