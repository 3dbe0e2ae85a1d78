"""Waymo v2 adapter: a fixture segment around the known scene, and the real vehicle_pose component."""

from __future__ import annotations

import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from tests.fixtures.scene import PARKED, WALL, check_motion_mask, check_sparse_depth
from tests.fixtures.waymo import (
    CAM_DELAY_S,
    FRAME_US,
    M_WAYMO_CV,
    SEGMENT,
    SPLIT,
    T0_US,
    T_V_FRONT,
    T_V_FRONT_LEFT,
    T_W_vehicle,
    write_waymo,
)

from cache_schema.errors import ValidationError
from cache_schema.manifest import validate_records
from fr3d_core import rigid
from pipeline.adapters import waymo_parquet as wp
from pipeline.adapters.waymo import WaymoAdapter

from .helpers import by_sequence, read_depth, read_mask, real_sample, validate_all

FRONT_SEQ = f"{SEGMENT}_FRONT"


@pytest.fixture(scope="module", params=[False, True], ids=["release-float64-int8", "devkit-float32-string"])
def waymo(request, tmp_path_factory):
    root = tmp_path_factory.mktemp("waymo")
    truth = write_waymo(root, float32=request.param)
    adapter = WaymoAdapter(root, derived_root=tmp_path_factory.mktemp("waymo_derived"))
    return truth, adapter, adapter.scan(SPLIT)


def test_records_validate(waymo):
    truth, adapter, res = waymo
    assert adapter.splits() == [SPLIT]
    validate_all(res.records, truth.root, adapter.derived_root)
    assert list(by_sequence(res.records)) == [FRONT_SEQ]  # FRONT only by default
    assert res.skipped == []


def test_poses_intrinsics_timestamps(waymo):
    truth, _, res = waymo
    rows = by_sequence(res.records)[FRONT_SEQ]
    T_ref = T_W_vehicle(0.0)  # the first vehicle_pose
    for r, us in zip(rows, FRAME_US):
        assert r.timestamp_ns == (T0_US + us) * 1000
        want = np.linalg.inv(T_ref) @ T_W_vehicle(us / 1e6 + CAM_DELAY_S) @ T_V_FRONT @ M_WAYMO_CV
        # float32 keeps ~1 mm at 15 km from the world origin; float64 is exact.
        np.testing.assert_allclose(r.c2w(), want, atol=3e-3 if truth.float32 else 1e-9)
        assert (r.fx, r.fy, r.cx, r.cy) == (160.0, 160.0, 95.8, 64.2)
        assert r.extras["distortion"]["k1"] == 0.03 and r.extras["waymo_intrinsic"]["c_u"] == 96.3
    # OpenCV axes: the FRONT camera looks along the car's x, image "down" is the car's -z.
    R = rows[0].c2w()[:3, :3]
    assert R[:, 2] @ [1, 0, 0] > 0.99 and R[:, 1] @ [0, 0, -1] > 0.99


def test_lidar_depth_matches_scene(waymo):
    truth, adapter, res = waymo
    for k, r in enumerate(by_sequence(res.records)[FRONT_SEQ]):
        assert (
            r.depth_kind == "sparse"
            and "TOP" in r.extras["depth_source"]
            and "FRONT" in r.extras["depth_source"]
        )
        depth = read_depth(r.depth_path, truth.root, adapter.derived_root)
        # At the image pose's time; the moving box moved during the spin, so only static surfaces.
        counts = check_sparse_depth(depth, truth.camera(k), truth.scene, truth.frame_s[k] + CAM_DELAY_S)
        assert counts[WALL] > 1500 and counts[PARKED] > 100, counts


def test_motion_masks_from_moving_boxes(waymo):
    truth, adapter, res = waymo
    for k, r in enumerate(by_sequence(res.records)[FRONT_SEQ]):
        assert r.extras["moving_boxes"] == 1 and r.extras["speed_threshold_mps"] == 0.5
        mask = read_mask(r.motion_mask_path, truth.root, adapter.derived_root)
        assert check_motion_mask(mask, truth.camera(k), truth.scene, truth.frame_s[k] + CAM_DELAY_S) > 500


def test_second_camera_selectable(waymo, tmp_path):
    truth, _, _ = waymo
    adapter = WaymoAdapter(truth.root, derived_root=tmp_path, cameras="FRONT,FRONT_LEFT")
    res = adapter.scan(SPLIT)
    seqs = by_sequence(res.records)
    assert set(seqs) == {FRONT_SEQ, f"{SEGMENT}_FRONT_LEFT"}
    validate_records(res.records, truth.root, check_files=True, derived_root=tmp_path)
    r = seqs[f"{SEGMENT}_FRONT_LEFT"][0]
    want = np.linalg.inv(T_W_vehicle(0.0)) @ T_W_vehicle(CAM_DELAY_S) @ T_V_FRONT_LEFT @ M_WAYMO_CV
    np.testing.assert_allclose(r.c2w(), want, atol=1e-3)
    assert WaymoAdapter(truth.root, derived_root=tmp_path, cameras=[2]).cameras == [2]


@pytest.fixture(scope="module")
def pristine(tmp_path_factory):
    root = tmp_path_factory.mktemp("waymo_pristine")
    write_waymo(root)
    return root


@pytest.fixture()
def copy(tmp_path, pristine):
    """A private copy of a fixture segment, to break one component at a time."""
    shutil.copytree(pristine, tmp_path / "wy")
    return tmp_path / "wy"


def _comp(root, comp):
    return root / SPLIT / comp / f"{SEGMENT}.parquet"


def test_missing_required_table(copy):
    _comp(copy, "camera_calibration").unlink()
    with pytest.raises(ValidationError) as e:
        WaymoAdapter(copy, derived_root=copy / "d").scan(SPLIT)
    assert "camera_calibration" in e.value.where and "missing camera_calibration" in e.value.rule


def test_lidar_without_lidar_pose(copy):
    _comp(copy, "lidar_pose").unlink()
    with pytest.raises(ValidationError) as e:
        WaymoAdapter(copy, derived_root=copy / "d").scan(SPLIT)
    assert "lidar_pose" in e.value.where


def test_missing_column_is_named(copy):
    path = _comp(copy, "lidar_box")
    t = pq.read_table(path)
    pq.write_table(t.drop_columns(["[LiDARBoxComponent].box.heading"]), path)
    with pytest.raises(ValidationError) as e:
        WaymoAdapter(copy, derived_root=copy / "d").scan(SPLIT)
    assert e.value.where == str(path) and "[LiDARBoxComponent].box.heading" in e.value.rule


def test_truncated_jpeg_in_parquet(copy):
    path = _comp(copy, "camera_image")
    t = pq.read_table(path)
    imgs = t.column("[CameraImageComponent].image").to_pylist()
    imgs[2] = imgs[2][: len(imgs[2]) // 2]
    i = t.column_names.index("[CameraImageComponent].image")
    pq.write_table(t.set_column(i, "[CameraImageComponent].image", pa.array(imgs, pa.binary())), path)
    with pytest.raises(ValidationError) as e:
        WaymoAdapter(copy, derived_root=copy / "d").scan(SPLIT)
    assert str(path) in e.value.where and "[CameraImageComponent].image" in e.value.where
    assert "truncated JPEG" in e.value.rule


def test_bad_transform_length(copy):
    path = _comp(copy, "vehicle_pose")
    t = pq.read_table(path)
    bad = pa.array([[1.0] * 12] * t.num_rows, pa.list_(pa.float64()))
    pq.write_table(t.set_column(2, "[VehiclePoseComponent].world_from_vehicle.transform", bad), path)
    with pytest.raises(ValidationError) as e:
        WaymoAdapter(copy, derived_root=copy / "d").scan(SPLIT)
    assert "vehicle_pose" in e.value.where and "12 numbers" in e.value.rule


def test_optional_components_missing_are_reported(copy):
    for comp in ("lidar", "lidar_box"):
        _comp(copy, comp).unlink()
    adapter = WaymoAdapter(copy, derived_root=copy / "d")
    res = adapter.scan(SPLIT)
    validate_records(res.records, copy, check_files=True, derived_root=adapter.derived_root)
    assert all(r.depth_kind == "none" and r.motion_mask_path is None for r in res.records)
    reasons = " | ".join(s.reason for s in res.skipped)
    assert "no lidar component" in reasons and "no lidar_box component" in reasons


# --- the real vehicle_pose component (shared/real-samples) -----------------------------------------


def test_real_vehicle_pose_cadence_and_recentring():
    path = next(real_sample("waymo_v2", "vehicle_pose").glob("*.parquet"))
    t = wp.read_columns(path, [wp.KEY_TS, wp.VP_TRANSFORM], "vehicle_pose")
    assert t.schema.field(wp.VP_TRANSFORM).type.value_type == pa.float32()  # float32 in this file
    ts = np.asarray(t.column(wp.KEY_TS).to_pylist())
    T = wp.transforms(t.column(wp.VP_TRANSFORM), str(path), wp.VP_TRANSFORM)
    assert T.shape == (199, 4, 4) and T.dtype == np.float64
    dt = np.diff(ts) / 1e6
    assert (
        np.all(dt > 0)
        and np.median(dt) == pytest.approx(0.1, abs=0.002)
        and (ts[-1] - ts[0]) / 1e6 == pytest.approx(19.8, abs=0.05)
    )
    # Hand check on the raw numbers: frame 0 sits ~(860, 15569, -651) m from the world origin.
    raw0 = t.column(wp.VP_TRANSFORM)[0].as_py()
    assert (raw0[3], raw0[7], raw0[11]) == pytest.approx(
        (860.5947875976562, 15568.6748046875, -651.4409790039062)
    )
    rel = rigid.relative_to(T[0], T)
    np.testing.assert_allclose(rel[0], np.eye(4), atol=1e-6)
    # Re-centring keeps distances: |t_i - t_0| in the world equals |t_i| after re-centring.
    np.testing.assert_allclose(
        np.linalg.norm(rel[:, :3, 3], axis=1), np.linalg.norm(T[:, :3, 3] - T[0, :3, 3], axis=1), atol=1e-6
    )
    # ...and matches a general matrix inverse (not the rigid shortcut).
    np.testing.assert_allclose(rel[1], np.linalg.inv(T[0]) @ T[1], atol=1e-6)
    assert rigid.orthonormality_error(rel) < 1e-5
    assert np.abs(rel[:, :3, 3]).max() < 500  # 20 s of driving, not kilometres
    # The car drives forward: consecutive displacements point along its own x axis.
    step = rel[1:, :3, 3] - rel[:-1, :3, 3]
    moving = np.linalg.norm(step, axis=1) > 0.05
    fwd = np.einsum("nij,nj->ni", np.swapaxes(rel[:-1, :3, :3], 1, 2), step)[moving]
    assert np.all(fwd[:, 0] > 0.9 * np.linalg.norm(fwd, axis=1))


def test_real_vehicle_pose_as_segment_component(tmp_path):
    # The adapter's own reader on the real file, laid out as a segment's vehicle_pose component.
    src = next(real_sample("waymo_v2", "vehicle_pose").glob("*.parquet"))
    dst = tmp_path / "training" / "vehicle_pose" / src.name
    dst.parent.mkdir(parents=True)
    shutil.copy(src, dst)
    poses = WaymoAdapter(tmp_path, derived_root=tmp_path / "d")._vehicle_poses(dst)
    assert len(poses) == 199 and min(poses) == 1552440195362591
