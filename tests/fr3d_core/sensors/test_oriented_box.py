"""Oriented 3D boxes: the image footprint equals the projected hull, points inside a yawed box."""

from __future__ import annotations

import cv2
import numpy as np

from fr3d_core import rigid
from fr3d_core.sensors import oriented_box


def test_footprint_equals_projected_hull():
    K = (200.0, 200.0, 80.0, 60.0)
    rays = oriented_box.pixel_rays(160, 120, *K)
    T = rigid.make(rigid.rot_y(0.4) @ rigid.rot_x(0.2), [0.5, 0.3, 8.0])
    size = (2.0, 1.0, 1.5)
    fp = oriented_box.footprint(rays, T, size)
    c = oriented_box.corners(T, size)
    u, v = K[0] * c[:, 0] / c[:, 2] + K[2], K[1] * c[:, 1] / c[:, 2] + K[3]
    hull = cv2.convexHull(np.stack([u, v], 1).astype(np.float32))
    inside = np.array(
        [[cv2.pointPolygonTest(hull, (float(x), float(y)), True) for x in range(160)] for y in range(120)]
    )
    assert np.all(fp[inside > 0.01]) and not np.any(fp[inside < -0.01])
    assert fp.sum() > 500
    # A box behind the camera has no footprint; one straddling the camera plane still has one.
    assert not oriented_box.footprint(rays, rigid.make(np.eye(3), [0, 0, -5.0]), size).any()
    assert oriented_box.footprint(rays, rigid.make(np.eye(3), [0, 0, 0.5]), (2.0, 2.0, 2.0)).sum() > 1000


def test_points_inside_box():
    T = oriented_box.box_pose([10.0, 2.0, 1.0], np.pi / 2)
    # After a 90 degree yaw the 4 m length runs along world y.
    pts = np.array([[10.0, 3.9, 1.0], [11.9, 2.0, 1.0], [10.0, 4.1, 1.0]])
    assert oriented_box.points_inside(pts, T, (4.0, 2.0, 2.0)).tolist() == [True, False, False]
