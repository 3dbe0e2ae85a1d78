"""LiDAR range images: beam inclinations, column azimuths, range image to points, by hand."""

from __future__ import annotations

import numpy as np
import pytest

from fr3d_core import rigid
from fr3d_core.sensors import range_image


def test_range_image_geometry():
    # Uniform beams at bin centres, reversed so that row 0 is the highest.
    inc = range_image.beam_inclinations(4, -0.4, 0.4)
    np.testing.assert_allclose(inc, [0.3, 0.1, -0.1, -0.3])
    with pytest.raises(ValueError):
        range_image.beam_inclinations(3, 0, 1, values=[0.1, 0.2])
    # Column W/2 - 0.5 looks straight ahead (azimuth 0) for a LiDAR without yaw.
    az = range_image.column_azimuths(8, np.eye(4))
    np.testing.assert_allclose(az[[0, 3, 4, 7]], np.pi * np.array([7, 1, -1, -7]) / 8)
    ranges = np.zeros((4, 8))
    ranges[1, 3] = 10.0
    T_vl = rigid.make(np.eye(3), [1.0, 0.0, 2.0])
    pts, mask = range_image.range_image_to_points(ranges, inc, T_vl)
    assert mask.sum() == 1
    a = np.pi / 8
    np.testing.assert_allclose(
        pts[0], [1 + 10 * np.cos(0.1) * np.cos(a), 10 * np.cos(0.1) * np.sin(a), 2 + 10 * np.sin(0.1)]
    )
