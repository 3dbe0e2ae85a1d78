"""Cluster-bootstrap interval of a paired difference, against hand-worked cases."""

from __future__ import annotations

import numpy as np
import pytest

from fr3d_core.stats import paired_difference


def test_constant_difference_has_a_zero_width_interval():
    a = np.array([0.3, 0.5, 0.2, 0.9, 0.4, 0.1])
    r = paired_difference(a, a - 0.05, groups=[0, 0, 1, 1, 2, 2])
    assert r["mean"] == pytest.approx(0.05)
    assert r["lo"] == pytest.approx(0.05) and r["hi"] == pytest.approx(0.05)
    assert (r["n"], r["groups"]) == (6, 3)


def test_two_equal_groups_give_the_hand_worked_bootstrap_distribution():
    # group x differs by 0, group y by 1, two samples each. Drawing two groups with replacement gives a mean
    # of 0 (xx, p = 1/4), 0.5 (xy or yx, p = 1/2) or 1 (yy, p = 1/4): the 2.5 % / 97.5 % points are 0 and 1,
    # and the 30 % / 70 % points are 0.5.
    a = np.array([1.0, 2.0, 4.0, 5.0])
    b = np.array([1.0, 2.0, 3.0, 4.0])
    g = np.array(["x", "x", "y", "y"])
    r = paired_difference(a, b, g)
    assert r["mean"] == pytest.approx(0.5)
    assert (r["lo"], r["hi"]) == (pytest.approx(0.0), pytest.approx(1.0))
    mid = paired_difference(a, b, g, level=0.4)
    assert (mid["lo"], mid["hi"]) == (pytest.approx(0.5), pytest.approx(0.5))


def test_unequal_groups_weigh_every_sample_once():
    # three samples of group 0 (difference 1), one of group 1 (difference 0): the point estimate is the
    # mean over samples, 0.75, not the mean of group means, 0.5
    r = paired_difference(np.array([1.0, 1.0, 1.0, 0.0]), np.zeros(4), [0, 0, 0, 1])
    assert r["mean"] == pytest.approx(0.75)
    assert 0.0 <= r["lo"] < r["mean"] < r["hi"] <= 1.0


def test_correlated_windows_widen_the_interval():
    rng = np.random.default_rng(3)
    seq_effect = np.repeat(rng.normal(0.0, 0.05, 8), 4)  # 8 sequences x 4 windows sharing an offset
    d = seq_effect + rng.normal(0.0, 0.005, 32)
    by_sequence = paired_difference(d, np.zeros(32), np.repeat(np.arange(8), 4))
    as_if_independent = paired_difference(d, np.zeros(32), np.arange(32))
    assert by_sequence["mean"] == pytest.approx(as_if_independent["mean"])
    width = lambda r: r["hi"] - r["lo"]  # noqa: E731
    assert width(by_sequence) > 1.5 * width(as_if_independent)


def test_nan_pairs_are_left_out_and_the_draw_is_seeded():
    a = np.array([0.1, np.nan, 0.3, 0.7, 0.2, 0.4])
    b = np.array([0.0, 0.2, 0.1, 0.5, np.nan, 0.1])
    g = [0, 0, 1, 1, 2, 2]
    r = paired_difference(a, b, g)
    assert r["n"] == 4 and r["mean"] == pytest.approx(np.mean([0.1, 0.2, 0.2, 0.3]))
    d = np.random.default_rng(0).normal(size=40)
    first = paired_difference(d, np.zeros(40), np.arange(40) % 10, n_boot=200)
    assert first == paired_difference(d, np.zeros(40), np.arange(40) % 10, n_boot=200)
    assert first["lo"] != paired_difference(d, np.zeros(40), np.arange(40) % 10, n_boot=200, seed=1)["lo"]


def test_one_group_has_no_interval_and_bad_input_raises():
    r = paired_difference(np.array([0.2, 0.4]), np.array([0.1, 0.1]), ["s", "s"])
    assert r["mean"] == pytest.approx(0.2) and np.isnan(r["lo"]) and np.isnan(r["hi"])
    with pytest.raises(ValueError, match="one length"):
        paired_difference(np.zeros(3), np.zeros(2), [0, 1, 2])
    with pytest.raises(ValueError, match="finite"):
        paired_difference(np.array([np.nan]), np.array([0.0]), [0])
    with pytest.raises(ValueError, match="level"):
        paired_difference(np.zeros(2), np.zeros(2), [0, 1], level=1.0)
