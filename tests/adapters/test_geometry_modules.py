"""The pure modules behind the adapters: round trips and small hand-checked cases."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from fr3d_core import rigid
from fr3d_core.sensors import lidar, oriented_box, quaternion, range_image
from fr3d_core.sensors.distortion import RadialTangential, distort, undistort
from pipeline.adapters.common import encode_depth_png, image_size, jpeg_size, read_depth_png


def _random_rotations(n, seed=0):
    q = np.random.default_rng(seed).normal(size=(n, 4))
    return quaternion.wxyz_to_matrix(q), q / np.linalg.norm(q, axis=1, keepdims=True)


def test_quaternion_round_trip_and_order():
    R, q = _random_rotations(50)
    for Ri, qi in zip(R, q):
        back = quaternion.matrix_to_wxyz(Ri)
        assert np.allclose(back, qi) or np.allclose(back, -qi)
    # Scalar first: [cos(a/2), 0, 0, sin(a/2)] is a rotation by a about +z.
    a = 0.7
    np.testing.assert_allclose(
        quaternion.wxyz_to_matrix([np.cos(a / 2), 0, 0, np.sin(a / 2)]), rigid.rot_z(a), atol=1e-12
    )


def test_slerp_endpoints_and_midpoint():
    q0 = [1.0, 0, 0, 0]
    q1 = [np.cos(0.5), 0, 0, np.sin(0.5)]  # 1 rad about z
    np.testing.assert_allclose(quaternion.slerp_wxyz(q0, q1, 0.0), q0, atol=1e-12)
    np.testing.assert_allclose(quaternion.slerp_wxyz(q0, q1, 1.0), q1, atol=1e-12)
    np.testing.assert_allclose(
        quaternion.wxyz_to_matrix(quaternion.slerp_wxyz(q0, q1, 0.5)), rigid.rot_z(0.5), atol=1e-12
    )
    # The short way round: -q1 is the same rotation.
    np.testing.assert_allclose(
        quaternion.wxyz_to_matrix(quaternion.slerp_wxyz(q0, -np.asarray(q1), 0.5)),
        rigid.rot_z(0.5),
        atol=1e-12,
    )


def test_rigid_invert_round_trip():
    R, _ = _random_rotations(10, seed=1)
    T = rigid.make(R, np.random.default_rng(2).normal(size=(10, 3)) * 1000)
    np.testing.assert_allclose(rigid.invert(T) @ T, np.broadcast_to(np.eye(4), T.shape), atol=1e-9)
    np.testing.assert_allclose(rigid.invert(T), np.linalg.inv(T), atol=1e-9)
    # Euler 3-2-1 against its definition.
    np.testing.assert_allclose(
        rigid.euler_zyx(0.1, -0.2, 0.3), rigid.rot_z(0.3) @ rigid.rot_y(-0.2) @ rigid.rot_x(0.1)
    )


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


def test_depth_png_encoding(tmp_path):
    d = np.array([[0.0, 1.0, 12.3456], [300.0, np.nan, 255.9]])
    p = tmp_path / "d.png"
    p.write_bytes(encode_depth_png(d))
    assert image_size(p) == (3, 2)
    back = read_depth_png(p)
    assert back[0, 0] == 0 and back[0, 1] == 1.0 and abs(back[0, 2] - 12.3456) <= 0.5 / 256
    assert back[1, 0] == 0 and back[1, 1] == 0  # beyond 256 m and NaN are invalid, not clipped
    assert abs(back[1, 2] - 255.9) <= 0.5 / 256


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


def test_jpeg_header_size():
    data = cv2.imencode(".jpg", np.zeros((37, 53, 3), np.uint8))[1].tobytes()
    assert jpeg_size(data, "x") == (53, 37)
