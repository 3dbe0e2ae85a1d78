"""LiDAR points to a sparse depth image: nearest point per pixel, rounding, the near floor."""

from __future__ import annotations

import numpy as np

from fr3d_core.sensors import lidar


def test_depth_image_nearest_point_and_rounding():
    pts = np.array(
        [[0.0, 0.0, 10.0], [0.0, 0.0, 5.0], [0.49 * 5 / 100, 0, 5.0], [0.51 * 5 / 100, 0, 5.0], [0, 0, 0.5]]
    )
    d = lidar.depth_image(pts, 100.0, 100.0, 4.0, 3.0, 8, 6)
    assert d[3, 4] == 5.0  # nearer of two points in one pixel; 0.49 px rounds to the same pixel
    assert d[3, 5] == 5.0  # 0.51 px rounds to the next pixel
    assert np.count_nonzero(d) == 2  # the point at 0.5 m is below the 1 m floor
    shifted = lidar.depth_image(pts, 100.0, 100.0, 4.0, 3.0, 8, 6, pixel_offset=-1)
    assert shifted[2, 3] == 5.0
