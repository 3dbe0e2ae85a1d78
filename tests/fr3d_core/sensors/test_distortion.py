"""Radial-tangential lens distortion: round trip, and the folded-back region rejected."""

from __future__ import annotations

import numpy as np

from fr3d_core.sensors.distortion import RadialTangential, distort, undistort


def test_distortion_round_trip():
    d = RadialTangential(0.03, -0.01, 0.001, -0.0005, 0.002)
    x, y = np.meshgrid(np.linspace(-0.6, 0.6, 13), np.linspace(-0.4, 0.4, 9))
    xd, yd, ok = distort(x, y, d)
    assert ok.all()
    xu, yu = undistort(xd, yd, d)
    np.testing.assert_allclose(xu, x, atol=1e-10)
    np.testing.assert_allclose(yu, y, atol=1e-10)
    # Radial factor outside [0.8, 1.2] is rejected (the polynomial folds back there).
    _, _, ok = distort(np.array([3.0]), np.array([0.0]), RadialTangential(k1=-0.1))
    assert not ok[0]
