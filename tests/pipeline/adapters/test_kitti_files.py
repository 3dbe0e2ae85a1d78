"""KITTI readers on the real 2011_09_26 files (shared/real-samples), against hand computation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fr3d_core.sensors import oxts
from pipeline.adapters import kitti_files as kf
from pipeline.adapters.kitti_eigen_split import eigen_test_drives, eigen_test_frames

from .helpers import real_sample, reference_file

DRIVE = "2011_09_26_drive_0001_sync"


@pytest.fixture(scope="module")
def calib():
    return kf.load_calib(real_sample("kitti_raw", "2011_09_26"))


def test_intrinsics_from_p_rect_02(calib):
    assert calib.K[0, 0] == 721.5377 and calib.K[1, 1] == 721.5377
    assert (calib.K[0, 2], calib.K[1, 2]) == (609.5593, 172.854)
    assert calib.size == (1242, 375)


def test_cam2_offset_from_p_rect_02(calib):
    # By hand: t = inv(K) P[:, 3] with K upper triangular -> tz = P23, then ty, tx by back-substitution.
    tz = 2.745884e-03
    ty = (2.163791e-01 - 172.854 * tz) / 721.5377
    tx = (44.85728 - 609.5593 * tz) / 721.5377
    np.testing.assert_allclose(calib.T_cam2_rect0[:3, 3], [tx, ty, tz], rtol=0, atol=1e-12)
    assert tx == pytest.approx(0.0598, abs=1e-4)  # camera 2 sits ~6 cm right of camera 0
    np.testing.assert_allclose(calib.T_cam2_rect0[:3, :3], np.eye(3))


def test_camera_axes_relative_to_imu(calib):
    # The camera looks along the IMU's forward x, its "down" is the IMU's -z, its "right" the IMU's -y.
    R = np.linalg.inv(calib.T_cam2_imu)[:3, :3]  # camera axes in IMU coordinates (columns)
    assert R[:, 2] @ [1, 0, 0] > 0.999
    assert R[:, 1] @ [0, 0, -1] > 0.999
    assert R[:, 0] @ [0, -1, 0] > 0.999
    # The camera is ahead of and above the IMU (the IMU sits near the rear axle, ~1 m lower).
    t = np.linalg.inv(calib.T_cam2_imu)[:3, 3]
    assert t[0] > 1.0 and t[2] > 0.5


def test_timestamps_are_10hz_with_nanoseconds():
    d = real_sample("kitti_raw", "2011_09_26", DRIVE)
    ts = kf.read_timestamps(d / "image_02" / "timestamps.txt")
    assert ts.size == 108
    # 2011-09-26 13:02:25.961661696, read as UTC, by hand:
    days = (np.datetime64("2011-09-26") - np.datetime64("1970-01-01")).astype(int)
    assert ts[0] == ((days * 24 + 13) * 60 + 2) * 60 * 10**9 + 25 * 10**9 + 961661696
    dt = np.diff(ts) / 1e9
    assert np.all(dt > 0)
    assert np.median(dt) == pytest.approx(0.1, abs=0.01)
    assert len(kf.read_timestamps(d / "oxts" / "timestamps.txt")) == 108


def test_oxts_packet_to_mercator_pose():
    packet = kf.read_oxts_packet(
        real_sample("kitti_raw", "2011_09_26", DRIVE, "oxts", "data", "0000000000.txt")
    )
    lat, lon, alt, _roll, pitch, yaw = packet[:6]
    assert (lat, lon) == (49.015003823272, 8.4342971002335)
    T = oxts.packets_to_poses(packet[None])[0]
    s = math.cos(lat * math.pi / 180)
    assert T[0, 3] == pytest.approx(s * 6378137 * lon * math.pi / 180, abs=1e-6)
    assert T[1, 3] == pytest.approx(s * 6378137 * math.log(math.tan((90 + lat) * math.pi / 360)), abs=1e-6)
    assert T[2, 3] == alt
    # Heading: yaw = -2.6087 rad (0 = east, counter-clockwise) -> forward axis points west-south-west.
    fwd = T[:3, 0]
    assert fwd[0] == pytest.approx(math.cos(yaw) * math.cos(pitch), abs=1e-12)
    assert fwd[1] == pytest.approx(math.sin(yaw) * math.cos(pitch), abs=1e-12)
    assert fwd[2] == pytest.approx(-math.sin(pitch), abs=1e-12)


def test_eigen_split_module_matches_reference():
    rows = [
        ln.split()
        for ln in reference_file("kitti_eigen_test_files.txt").read_text().splitlines()
        if ln.strip() and not ln.startswith("#")
    ]
    want = [(p.split("/image_02/")[0], int(p.rsplit("/", 1)[1][:-4]), f == "1") for p, f in rows]
    assert eigen_test_frames() == want
    assert len(want) == 697 and sum(b for *_, b in want) == 652
    assert len(eigen_test_drives()) == 28
