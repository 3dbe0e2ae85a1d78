"""The rollout's FLOP count: parts add up to the step, and the spatial input projection is what its shape says."""

from __future__ import annotations

import dataclasses

import pytest

from fr3d_core.student.config import FR3D_TINY, get_variant
from fr3d_core.student.model import Forecaster
from fr3d_core.teacher.model import Teacher
from pipeline.reporting.runtime import step_flops
from tests.factories import micro_config


def test_step_flops_parts_add_up_and_match_the_shapes():
    tc = micro_config()
    H, W = 2 * tc.patch_size, 3 * tc.patch_size
    sc = dataclasses.replace(FR3D_TINY, pose_dim=tc.dec_dim, spatial_dim=tc.enc_dim + 3 * tc.dec_dim, grid=(2, 3),
                             spatial_hidden=16, pose_hidden=16, spatial_heads=2, pose_heads=2)
    student = Forecaster(sc.with_variant(get_variant("A6")))
    f = step_flops(Teacher(tc).freeze(), student, H, W)
    assert f["context_step_gflop"] == pytest.approx(f["encode_gflop"] + f["state_step_gflop"])
    assert sum(f["forecast_parts_gflop"].values()) == pytest.approx(f["forecast_step_gflop"])
    # spatial_in: a Linear over every context frame's and location's tokens (the masked slot is a learned token)
    expected = 2 * sc.context * 2 * 3 * sc.spatial_dim * sc.spatial_hidden / 1e9
    assert f["forecast_parts_gflop"]["spatial_in"] == pytest.approx(expected)
    assert f["forecast_over_context_flops"] == pytest.approx(f["forecast_step_gflop"] / f["context_step_gflop"])
    assert f["decode_gflop"] > 0
