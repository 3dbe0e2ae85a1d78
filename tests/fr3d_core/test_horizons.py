"""Horizons in seconds -> rollout steps at 10 and 12 Hz, frame horizons, constant velocity, window starts."""

from __future__ import annotations

import numpy as np
import pytest

from fr3d_core import rigid
from fr3d_core.horizons import default_horizons, eval_window_starts, horizon_steps
from fr3d_core.rigid import constant_velocity


def _ts(hz, n=50):
    return (np.arange(n) * 1e9 / hz).astype(np.int64)


def test_horizons_map_to_frames_by_each_sequences_rate():
    assert [h.steps for h in horizon_steps(default_horizons(_ts(10)), _ts(10))] == [2, 6, 10, 20]
    assert [h.label for h in horizon_steps((0.2, 0.6, 1.0, 2.0), _ts(10))] == ["0.2s", "0.6s", "1s", "2s"]
    assert [h.steps for h in horizon_steps(default_horizons(_ts(12)), _ts(12))] == [9, 15, 30]
    # nuScenes keyframes at 2 Hz: 0.75 s rounds to 2 steps (1.0 s), 2.5 s to 5 steps
    assert [h.steps for h in horizon_steps((0.75, 2.5), _ts(2))] == [2, 5]
    assert [(h.label, h.steps) for h in horizon_steps("frames:1,3,5", _ts(30))] == [("t+1", 1), ("t+3", 3), ("t+5", 5)]
    with pytest.raises(ValueError):
        horizon_steps("1,3", _ts(10))
    with pytest.raises(ValueError):
        horizon_steps((1.0,), np.array([5, 5, 5]))


def test_constant_velocity_repeats_the_last_motion():
    step = rigid.make(rigid.rot_y(np.deg2rad(2.0)), np.array([0.1, 0.0, 1.0]))
    start = rigid.make(rigid.rot_z(0.3), np.array([5.0, -1.0, 2.0]))
    ctx = np.stack([start, start @ step])
    out = constant_velocity(ctx, 3)
    assert np.allclose(out[0], start @ step @ step) and np.allclose(out[2], start @ np.linalg.matrix_power(step, 4))


def test_window_starts_fit_context_and_longest_horizon():
    assert eval_window_starts(40, 4, 20, 4) == [0, 4, 8, 12, 16]
    assert eval_window_starts(23, 4, 20, 4) == []
    assert eval_window_starts(24, 4, 20, 1) == [0]


def test_stride_matches_the_trained_step_like_the_paper():
    from fr3d_core.horizons import choose_stride

    assert choose_stride(0.2, _ts(10)) == 2  # Waymo / KITTI at 10 Hz: stride 2
    assert choose_stride(0.2, _ts(12)) == 3  # nuScenes-like 12 Hz: 0.25 s, so 0.75 / 1.25 / 2.5 s are 3 / 5 / 10 steps
    assert [h.steps for h in horizon_steps(default_horizons(_ts(12)), _ts(12), 3)] == [3, 5, 10]
    assert [h.steps for h in horizon_steps(default_horizons(_ts(10)), _ts(10), 2)] == [1, 3, 5, 10]
    assert choose_stride(0.1, _ts(10)) == 1 and choose_stride(None, _ts(10)) == 1
    assert choose_stride(0.2, _ts(30), "frames:1,3,5") == 1
    assert eval_window_starts(40, 4, 10, 4, stride=2) == [0, 4, 8, 12]  # needs (3 + 10) * 2 + 1 = 27 frames
