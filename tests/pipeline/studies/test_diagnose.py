"""The diagnosis: probes recover known relations, relative motion by hand, sensitivity agrees with evaluation."""

from __future__ import annotations

import numpy as np
import pytest

from fr3d_core import rigid
from pipeline.studies.diagnose import fit_mlp, fit_ridge, r2, relative_motion


def test_r2_of_perfect_and_of_mean_predictions():
    y = np.random.default_rng(0).normal(size=(50, 3))
    assert np.allclose(r2(y, y), 1.0)
    assert np.allclose(r2(np.broadcast_to(y.mean(0), y.shape), y), 0.0)


def test_probes_generalise_on_a_known_relation_and_ridge_misses_a_nonlinear_one():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(600, 6))
    y = np.stack([x[:, 0] - 2 * x[:, 1], np.abs(x[:, 2]), np.tanh(x[:, 3] * x[:, 4])], 1)
    tr, ev = slice(0, 500), slice(500, None)
    fit, pred = fit_mlp(x[tr], y[tr], x[ev], steps=1500)
    score = r2(pred, y[ev])
    assert score[0] > 0.95 and score[1] > 0.8 and score[2] > 0.5, score
    lin = r2(fit_ridge(x[tr], y[tr], x[ev], lam=1e-3), y[ev])
    assert lin[0] > 0.99 and lin[1] < 0.1  # |x| is not linear in x


def test_relative_motion_by_hand():
    # 1.5 m forward per frame along the camera's z, turning 2 degrees per frame about +y (towards +x)
    c2w = np.stack([rigid.make(rigid.rot_y(np.radians(2.0 * t)), np.zeros(3)) for t in range(6)])
    for t in range(1, 6):
        c2w[t, :3, 3] = c2w[t - 1, :3, 3] + c2w[t - 1, :3, :3] @ np.array([0.0, 0.0, 1.5])
    m = relative_motion(c2w, 1)
    assert m.shape == (5, 3)
    assert np.allclose(m[:, 0], 1.5) and np.allclose(m[:, 1], 0.0, atol=1e-12)
    assert np.allclose(m[:, 2], 2.0)
    assert relative_motion(c2w, 2)[0, 2] == pytest.approx(4.0)
