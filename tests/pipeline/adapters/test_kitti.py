"""KITTI raw adapter on a fixture tree (real 2011_09_26 calibration, known synthetic scene)."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from tests.fixtures.kitti import EIGEN_DRIVE, TRAIN_DRIVE, write_kitti
from tests.fixtures.scene import PARKED, WALL, check_motion_mask, check_sparse_depth

from cache_schema.errors import ValidationError
from cache_schema.manifest import validate_records
from pipeline.adapters.kitti import KittiAdapter

from .helpers import by_sequence, read_depth, read_mask, validate_all


@pytest.fixture(scope="module")
def kitti(tmp_path_factory):
    root = tmp_path_factory.mktemp("kitti_raw")
    truth = write_kitti(root)
    derived = tmp_path_factory.mktemp("kitti_derived")
    adapter = KittiAdapter(root, derived_root=derived)
    return truth, adapter, {s: adapter.scan(s) for s in adapter.splits()}


def test_splits_and_validation(kitti):
    truth, adapter, results = kitti
    assert set(results) == {"eigen_test", "train"}
    for res in results.values():
        validate_all(res.records, truth.root, adapter.derived_root)
    seqs = by_sequence(results["eigen_test"].records)
    assert list(seqs) == ["2011_09_26_drive_0002"]
    assert [r.frame_index for r in seqs["2011_09_26_drive_0002"]] == [0, 1, 2]
    assert list(by_sequence(results["train"].records)) == ["2011_09_26_drive_0001"]


def test_poses_intrinsics_and_timestamps(kitti):
    truth, _, results = kitti
    rows = by_sequence(results["eigen_test"].records)["2011_09_26_drive_0002"]
    T_W_imu0 = truth.T_W_imu[EIGEN_DRIVE][0]
    for i, r in enumerate(rows):
        assert (r.width, r.height) == (1242, 375)
        assert (r.fx, r.fy, r.cx, r.cy) == (721.5377, 721.5377, 609.5593, 172.854)
        # World = the first IMU pose; the fixture's camera pose went through its own inverse Mercator.
        want = np.linalg.inv(T_W_imu0) @ truth.T_W_cam2(EIGEN_DRIVE, i)
        np.testing.assert_allclose(r.c2w(), want, atol=2e-6)
        dt = (r.timestamp_ns - rows[0].timestamp_ns) / 1e9
        assert dt == pytest.approx(truth.times[EIGEN_DRIVE][i], abs=1e-9)
    # Axes: the camera looks along the IMU's x (forward) and its y (down) is the IMU's -z.
    R0 = rows[0].c2w()[:3, :3]
    assert R0[:, 2] @ [1, 0, 0] > 0.999 and R0[:, 1] @ [0, 0, -1] > 0.999
    assert rows[0].timestamp_ns % 1000 == 123  # nanosecond digits survive


def test_velodyne_depth_matches_scene(kitti):
    truth, adapter, results = kitti
    rows = by_sequence(results["eigen_test"].records)["2011_09_26_drive_0002"]
    for i, r in enumerate(rows):
        velo = r.extras["depth_velodyne_path"]
        assert velo.startswith("derived://")
        depth = read_depth(velo, truth.root, adapter.derived_root)
        counts = check_sparse_depth(
            depth,
            truth.camera(EIGEN_DRIVE, i),
            truth.scene,
            truth.times[EIGEN_DRIVE][i],
            check_ids=(WALL, PARKED, 3),
        )
        assert counts[WALL] > 500 and counts[PARKED] > 100 and counts[3] > 100, counts


def test_annotated_depth_preferred_when_present(kitti):
    truth, adapter, results = kitti
    rows = by_sequence(results["eigen_test"].records)["2011_09_26_drive_0002"]
    assert [r.extras["depth_source"] for r in rows] == [
        "velodyne_eigen",
        "kitti_depth_annotated",
        "velodyne_eigen",
    ]
    assert rows[1].depth_path.startswith("data_depth_annotated/train/")
    # Passed through untouched: the adapter reads its size, never its values.
    dense = read_depth(rows[1].depth_path, truth.root, adapter.derived_root)
    assert dense.shape == (375, 1242) and (dense > 0).mean() > 0.5


def test_motion_masks_from_tracklets(kitti):
    truth, adapter, results = kitti
    rows = by_sequence(results["eigen_test"].records)["2011_09_26_drive_0002"]
    for i, r in enumerate(rows):
        assert r.extras["motion_mask_source"] == "tracklets"
        mask = read_mask(r.motion_mask_path, truth.root, adapter.derived_root)
        area = check_motion_mask(mask, truth.camera(EIGEN_DRIVE, i), truth.scene, truth.times[EIGEN_DRIVE][i])
        assert area > 2000
    train = results["train"].records
    assert all(r.motion_mask_path is None and r.extras["motion_mask_source"] == "none" for r in train)


def test_eigen_flags_and_skips(kitti):
    _, _, results = kitti
    rows = by_sequence(results["eigen_test"].records)["2011_09_26_drive_0002"]
    # Frame 0 of drive 0002 is an Eigen test frame outside the 652-frame benchmark subset.
    assert rows[0].extras["eigen_test_frame"] and not rows[0].extras["eigen_benchmark_frame"]
    assert not rows[1].extras["eigen_test_frame"]
    reasons = [s.reason for s in results["eigen_test"].skipped]
    assert reasons.count("drive not found under the root") == 27
    assert reasons.count("Eigen test frame not available") == 24
    train = results["train"]
    assert [r.depth_kind for r in train.records] == ["sparse", "none"]
    assert any("no Velodyne sweep" in s.reason for s in train.skipped)


@pytest.fixture()
def small_tree(tmp_path, kitti):
    """A copy of the fixture's train drive and calibration, to break one file at a time."""
    truth, _, _ = kitti
    shutil.copytree(
        truth.root / "2011_09_26", tmp_path / "2011_09_26", ignore=shutil.ignore_patterns(EIGEN_DRIVE)
    )
    return tmp_path


def test_missing_oxts_packet_is_reported(small_tree):
    (small_tree / "2011_09_26" / TRAIN_DRIVE / "oxts" / "data" / "0000000001.txt").unlink()
    res = KittiAdapter(small_tree, derived_root=small_tree / "d").scan("train")
    assert len(res.records) == 1
    assert any("OXTS packet missing" in s.reason for s in res.skipped)


def test_bad_calibration_line_names_file_and_line(small_tree):
    calib = small_tree / "2011_09_26" / "calib_cam_to_cam.txt"
    lines = calib.read_text().splitlines()
    lines[-1] = "P_rect_02: 7.215377e+02 0.000000e+00 six"
    calib.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValidationError) as e:
        KittiAdapter(small_tree, derived_root=small_tree / "d").scan("train")
    assert "calib_cam_to_cam.txt:" in e.value.where and "P_rect_02" in e.value.rule


def test_missing_calibration_field(small_tree):
    calib = small_tree / "2011_09_26" / "calib_velo_to_cam.txt"
    calib.write_text("\n".join(ln for ln in calib.read_text().splitlines() if not ln.startswith("T:")) + "\n")
    with pytest.raises(ValidationError) as e:
        KittiAdapter(small_tree, derived_root=small_tree / "d").scan("train")
    assert e.value.where.endswith("calib_velo_to_cam.txt") and "T" in e.value.rule


def test_bad_oxts_and_velodyne_files(small_tree):
    drive = small_tree / "2011_09_26" / TRAIN_DRIVE
    packet = drive / "oxts" / "data" / "0000000000.txt"
    good = packet.read_text()
    packet.write_text(" ".join(good.split()[:12]))
    with pytest.raises(ValidationError) as e:
        KittiAdapter(small_tree, derived_root=small_tree / "d").scan("train")
    assert e.value.where.endswith("0000000000.txt") and "30 values" in e.value.rule
    packet.write_text(good)
    bin_path = drive / "velodyne_points" / "data" / "0000000000.bin"
    bin_path.write_bytes(bin_path.read_bytes()[:-6])
    with pytest.raises(ValidationError) as e:
        KittiAdapter(small_tree, derived_root=small_tree / "d").scan("train")
    assert e.value.where.endswith("0000000000.bin") and "multiple of 16" in e.value.rule


def test_truncated_image_fails_validation(small_tree):
    png = small_tree / "2011_09_26" / TRAIN_DRIVE / "image_02" / "data" / "0000000000.png"
    png.write_bytes(png.read_bytes()[:-40])
    adapter = KittiAdapter(small_tree, derived_root=small_tree / "d")
    res = adapter.scan("train")
    with pytest.raises(ValidationError) as e:
        validate_records(res.records, small_tree, check_files=True, derived_root=adapter.derived_root)
    assert "0000000000.png" in e.value.where and "truncated PNG" in e.value.rule


def test_bad_timestamp_line(small_tree):
    ts = small_tree / "2011_09_26" / TRAIN_DRIVE / "image_02" / "timestamps.txt"
    ts.write_text(ts.read_text().replace("13:02", "13h02", 1))
    with pytest.raises(ValidationError) as e:
        KittiAdapter(small_tree, derived_root=small_tree / "d").scan("train")
    assert e.value.where.endswith("timestamps.txt:1")
