"""How sure a comparison of two methods on the same evaluation windows is.

Windows cut from one sequence share its town, traffic and camera, so their errors are correlated: a split
of 8 sequences x 4 windows holds far fewer than 32 independent samples. :func:`paired_difference` therefore
resamples whole sequences (a cluster bootstrap), not windows.
"""

from __future__ import annotations

import numpy as np


def paired_difference(a, b, groups, level: float = 0.95, n_boot: int = 4000, seed: int = 0) -> dict:
    """Mean of ``a - b`` over paired samples and its cluster-bootstrap interval over ``groups``.

    Args:
        a, b: (N,) values of two methods on the same N samples (e.g. AbsRel per evaluation window). Pairs
            where either value is NaN are left out.
        groups: (N,) label of each sample's group (e.g. its sequence id).
        level: coverage of the interval.
        n_boot: bootstrap resamples; ``seed`` fixes them, so a report is reproducible.

    Returns:
        ``mean`` (the plain mean of the differences: the same number as the difference of the two methods'
        means in the results table), ``lo`` / ``hi`` (the percentile interval of that mean when whole groups
        are drawn with replacement; NaN with fewer than two groups, where it says nothing), ``n`` (pairs)
        and ``groups``.
    """
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    groups = np.asarray(groups)
    if not (a.shape == b.shape == groups.shape) or a.ndim != 1:
        raise ValueError(f"a, b and groups must be (N,) arrays of one length, got {a.shape}, {b.shape}, {groups.shape}")
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level}")
    keep = np.isfinite(a) & np.isfinite(b)
    d, g = a[keep] - b[keep], groups[keep]
    if d.size == 0:
        raise ValueError("no pair with both values finite")
    labels, inv = np.unique(g, return_inverse=True)
    sums = np.bincount(inv, weights=d)
    counts = np.bincount(inv).astype(np.float64)
    out = {"mean": float(d.mean()), "lo": float("nan"), "hi": float("nan"), "n": int(d.size), "groups": len(labels)}
    if len(labels) >= 2:
        draw = np.random.default_rng(seed).integers(len(labels), size=(n_boot, len(labels)))
        means = sums[draw].sum(axis=1) / counts[draw].sum(axis=1)
        tail = (1.0 - level) / 2.0
        out["lo"], out["hi"] = (float(v) for v in np.quantile(means, [tail, 1.0 - tail]))
    return out


__all__ = ["paired_difference"]
