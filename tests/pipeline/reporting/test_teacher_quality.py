"""The whole-sequence motion figures: the step-length correlation over a split, and before and from ``late_from``."""

from __future__ import annotations

import numpy as np
import pytest

from fr3d_core.metrics import step_correlation
from pipeline.reporting.teacher_quality import SequenceScores


def _path(steps: np.ndarray) -> np.ndarray:
    """Camera-to-world poses of a camera moving forward by ``steps`` metres, one step per frame."""
    c2w = np.repeat(np.eye(4)[None], len(steps) + 1, axis=0)
    c2w[1:, 2, 3] = np.cumsum(steps)
    return c2w


def test_the_correlation_splits_at_late_from_as_the_motion_ratio_does():
    rng = np.random.default_rng(0)
    scores, pred_all, true_all = SequenceScores(), [], []
    for _ in range(4):
        true = rng.uniform(0.2, 2.0, 24)
        # the steps into frames 1..7 follow the truth; from frame 8 on they are noise around the mean
        pred = np.concatenate([true[:7] * 1.1, rng.uniform(0.9, 1.1, 17)])
        s = {"depth": np.ones((25, 4, 4)), "c2w": _path(true)}
        scores.add(np.ones((25, 4, 4)), s, _path(pred), max_depth=80.0, late_from=8)
        pred_all.append(pred), true_all.append(true)
    m = scores.means()
    pred, true = np.concatenate(pred_all), np.concatenate(true_all)
    assert m["motion_corr"] == pytest.approx(step_correlation(pred, true))
    early = np.concatenate([p[:7] for p in pred_all]), np.concatenate([t[:7] for t in true_all])
    late = np.concatenate([p[7:] for p in pred_all]), np.concatenate([t[7:] for t in true_all])
    assert m["motion_corr_parts"]["early"] == pytest.approx(step_correlation(*early)) == pytest.approx(1.0)
    assert m["motion_corr_parts"]["late"] == pytest.approx(step_correlation(*late))
    assert abs(m["motion_corr_parts"]["late"]) < 0.5


def test_sequences_shorter_than_late_from_have_no_late_correlation():
    scores = SequenceScores()
    steps = np.array([0.5, 1.0, 1.5])
    scores.add(np.ones((4, 4, 4)), {"depth": np.ones((4, 4, 4)), "c2w": _path(steps)}, _path(steps), 80.0, 16)
    assert scores.means()["motion_corr_parts"] == {"early": pytest.approx(1.0), "late": None}
