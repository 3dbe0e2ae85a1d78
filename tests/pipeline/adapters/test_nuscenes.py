"""nuScenes adapter on a fixture v1.0-mini release around the known scene."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from tests.fixtures.nuscenes import CAM_KEY, CAM_T_US, T_EGO_CAM, VERSION, T_W_ego, write_nuscenes
from tests.fixtures.scene import PARKED, WALL, check_motion_mask, check_sparse_depth

from cache_schema.errors import ValidationError
from cache_schema.manifest import validate_records
from pipeline.adapters.nuscenes import NuScenesAdapter
from pipeline.adapters.nuscenes_splits import split_scenes

from .helpers import by_sequence, read_depth, read_mask, reference_file, validate_all


@pytest.fixture(scope="module")
def nusc(tmp_path_factory):
    root = tmp_path_factory.mktemp("nuscenes")
    truth = write_nuscenes(root)
    adapter = NuScenesAdapter(root, derived_root=tmp_path_factory.mktemp("nuscenes_derived"))
    return truth, adapter, {s: adapter.scan(s) for s in adapter.splits()}


def test_splits_sequences_and_validation(nusc):
    truth, adapter, results = nusc
    assert list(results) == ["mini_train", "mini_val"]
    assert list(by_sequence(results["mini_train"].records)) == ["scene-0061_CAM_FRONT"]
    assert list(by_sequence(results["mini_val"].records)) == ["scene-0103_CAM_FRONT"]
    for res in results.values():
        validate_all(res.records, truth.root, adapter.derived_root)
        # CAM_FRONT sweeps included (12 Hz), CAM_FRONT_LEFT left out.
        assert len(res.records) == len(CAM_T_US)
        assert all("CAM_FRONT__" in r.image_path for r in res.records)
    skipped = results["mini_train"].skipped
    assert [s.where for s in skipped] == ["nuscenes/v1.0-mini/scene-9999"]


def test_poses_timestamps_intrinsics(nusc):
    _, _, results = nusc
    rows = results["mini_val"].records
    T0 = T_W_ego(CAM_T_US[0] / 1e6)
    for r, ts in zip(rows, CAM_T_US):
        want = np.linalg.inv(T0) @ T_W_ego(ts / 1e6) @ T_EGO_CAM
        np.testing.assert_allclose(r.c2w(), want, atol=1e-9)
        assert r.timestamp_ns == (1531883530000000 + ts) * 1000
        assert (r.fx, r.fy, r.cx, r.cy, r.width, r.height) == (253.2, 253.2, 160.3, 91.1, 320, 180)
        assert r.extras["is_key_frame"] == (ts in CAM_KEY)
    assert rows[0].image_path.startswith("samples/CAM_FRONT/") and rows[1].image_path.startswith(
        "sweeps/CAM_FRONT/"
    )


def test_depth_from_nearest_lidar_sweep(nusc):
    truth, adapter, results = nusc
    for r, ts in zip(results["mini_val"].records, CAM_T_US):
        # The nearest 20 Hz sweep; the offset is recorded.
        lidar_ts = round(ts / 50000) * 50000
        assert r.extras["lidar_time_offset_s"] == pytest.approx((lidar_ts - ts) / 1e6, abs=1e-9)
        depth = read_depth(r.depth_path, truth.root, adapter.derived_root)
        # The LiDAR rides 0.76 m behind and 0.33 m above the camera: it sees up to ~9 px of wall over the
        # parked box's top edge that the camera cannot (real nuScenes depth has the same leaks).
        counts = check_sparse_depth(depth, truth.camera(ts / 1e6), truth.scene, ts / 1e6, band=10)
        assert counts[WALL] > 150 and counts[PARKED] > 30, counts


def test_motion_masks_interpolated_between_keyframes(nusc):
    truth, adapter, results = nusc
    for split in results:
        for r, ts in zip(results[split].records, CAM_T_US):
            mask = read_mask(r.motion_mask_path, truth.root, adapter.derived_root)
            # At sweep times the box is between its two keyframe annotations.
            assert check_motion_mask(mask, truth.camera(ts / 1e6), truth.scene, ts / 1e6) > 200


def test_speed_threshold_decides_without_motion_attribute(tmp_path):
    # scene-0103's moving box has no attribute: a threshold above its 4.1 m/s leaves it static.
    truth = write_nuscenes(tmp_path)
    res = NuScenesAdapter(tmp_path, derived_root=tmp_path / "d", speed_threshold=5.0).scan("mini_val")
    for r in res.records:
        assert read_mask(r.motion_mask_path, tmp_path, tmp_path / "d").max() == 0
        assert r.extras["speed_threshold_mps"] == 5.0
    # ...while scene-0061's box is labelled vehicle.moving and stays moving.
    res = NuScenesAdapter(tmp_path, derived_root=tmp_path / "d", speed_threshold=5.0).scan("mini_train")
    assert read_mask(res.records[2].motion_mask_path, tmp_path, tmp_path / "d").max() == 255
    assert truth.scenes["scene-0061"] == "mini_train"


@pytest.fixture()
def copy(tmp_path, nusc):
    truth, _, _ = nusc
    shutil.copytree(truth.root, tmp_path / "nu")
    return tmp_path / "nu"


def test_missing_table(copy):
    (copy / VERSION / "ego_pose.json").unlink()
    with pytest.raises(ValidationError) as e:
        NuScenesAdapter(copy, derived_root=copy / "d").scan("mini_val")
    assert e.value.where.endswith("ego_pose.json") and "missing table" in e.value.rule


def test_missing_field_names_table_and_field(copy):
    path = copy / VERSION / "calibrated_sensor.json"
    rows = json.loads(path.read_text())
    del rows[0]["rotation"]
    path.write_text(json.dumps(rows))
    with pytest.raises(ValidationError) as e:
        NuScenesAdapter(copy, derived_root=copy / "d").scan("mini_val")
    assert e.value.where.endswith("calibrated_sensor.json") and "'rotation'" in e.value.rule


def test_bad_quaternion(copy):
    path = copy / VERSION / "calibrated_sensor.json"
    rows = json.loads(path.read_text())
    rows[0]["rotation"] = [1.0, 1.0, 0.0, 0.0]
    path.write_text(json.dumps(rows))
    with pytest.raises(ValidationError) as e:
        NuScenesAdapter(copy, derived_root=copy / "d").scan("mini_val")
    assert "calibrated_sensor.json" in e.value.where and "quaternion" in e.value.rule


def test_truncated_jpeg_and_lidar_file(copy):
    adapter = NuScenesAdapter(copy, derived_root=copy / "d")
    res = adapter.scan("mini_val")
    img = copy / res.records[2].image_path
    img.write_bytes(img.read_bytes()[:-100])
    with pytest.raises(ValidationError) as e:
        validate_records(res.records, copy, check_files=True, derived_root=adapter.derived_root)
    assert res.records[2].image_path in e.value.where and "truncated JPEG" in e.value.rule
    lidar = next((copy / "samples" / "LIDAR_TOP").glob("*.pcd.bin"))
    lidar.write_bytes(lidar.read_bytes()[:-7])
    with pytest.raises(ValidationError) as e:
        NuScenesAdapter(copy, derived_root=copy / "d").scan("mini_val")
    assert e.value.where.endswith(".pcd.bin")


def test_missing_lidar_and_annotations_are_reported(copy):
    for p in (copy / "sweeps" / "LIDAR_TOP").glob("*.pcd.bin"):
        p.unlink()
    (copy / VERSION / "sample_annotation.json").unlink()
    res = NuScenesAdapter(copy, derived_root=copy / "d").scan("mini_val")
    kinds = [r.depth_kind for r in res.records]
    assert kinds[0] == "sparse" and kinds.count("none") >= 4
    assert all(r.motion_mask_path is None for r in res.records)
    reasons = " | ".join(s.reason for s in res.skipped)
    assert "LIDAR_TOP file missing" in reasons and "no motion masks" in reasons


def test_split_module_matches_reference():
    want: dict[str, set] = {}
    for ln in reference_file("nuscenes_splits.txt").read_text().splitlines():
        if ln.strip() and not ln.startswith("#"):
            split, name = ln.split()
            want.setdefault(split, set()).add(name)
    assert {s: set(split_scenes(s)) for s in want} == want
    assert {s: len(v) for s, v in want.items()} == {
        "train": 700,
        "val": 150,
        "test": 150,
        "mini_train": 8,
        "mini_val": 2,
    }
