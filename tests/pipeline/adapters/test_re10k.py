"""RealEstate10K and Dynamic-RE10K adapters: real RE10K camera files, fixture trees, malformed inputs."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest
from tests.fixtures.re10k import (
    DRE_CLIP,
    DRE_FRAMES,
    DRE_FXFYCXCY,
    DRE_SIZE,
    DRE_TRAIN_CLIP,
    RE10K_CLIP,
    RE10K_INTR,
    RE10K_SIZE,
    RE10K_TS,
    dre10k_mask,
    re10k_c2w,
    write_dre10k,
    write_re10k,
)

from cache_schema.errors import ValidationError
from cache_schema.manifest import validate_records
from pipeline.adapters.dre10k import DynamicRE10KAdapter
from pipeline.adapters.re10k import RealEstate10KAdapter, read_camera_file

from .helpers import by_sequence, read_mask, real_sample, validate_all

# --- real camera files -----------------------------------------------------------------------------


def test_real_camera_files_parse():
    files = sorted(real_sample("re10k").glob("*.txt"))
    assert len(files) == 10
    for f in files:
        url, lines = read_camera_file(f)
        assert url.startswith("https://www.youtube.com/watch?v=")
        assert len(lines) == 16
        dt = np.diff([ln.timestamp_us for ln in lines]) / 1e6
        assert np.all(dt > 0) and dt.max() < 1.0
        # Subsampled video frames: every gap is a whole number of frames at one standard frame rate
        # (some files round timestamps to the millisecond, hence the tolerance).
        assert any(
            np.all(np.abs(dt * fps - np.round(dt * fps)) < 0.06)
            for fps in (24000 / 1001, 24, 25, 30000 / 1001, 30, 50, 60000 / 1001, 60)
        ), dt


def test_real_pixel_intrinsics_and_c2w(tmp_path):
    src = real_sample("re10k", "0f47577ab3441480.txt")
    (tmp_path / "test").mkdir()
    shutil.copy(src, tmp_path / "test" / src.name)
    _, lines = read_camera_file(src)
    frames = tmp_path / "frames" / "test" / src.stem
    frames.mkdir(parents=True)
    for ln in lines:
        cv2.imwrite(str(frames / f"{ln.timestamp_us}.jpg"), np.zeros((360, 640, 3), np.uint8))
    res = RealEstate10KAdapter(tmp_path).scan("test")
    validate_records(res.records, tmp_path, check_files=True)
    r = res.records[0]
    # First line of the file, by hand: 195562033 0.507650910 0.902490531 0.5 0.5 0 0 | 3x4 w2c.
    assert r.timestamp_ns == 195562033 * 1000
    assert (r.fx, r.fy, r.cx, r.cy) == pytest.approx((0.507650910 * 640, 0.902490531 * 360, 320.0, 180.0))
    R = np.array(
        [
            [0.999749303, -0.004518872, 0.021929268],
            [0.004613766, 0.999980211, -0.004278630],
            [-0.021909500, 0.004378735, 0.999750376],
        ]
    )
    t = np.array([0.038810557, 0.328177052, -0.278403591])
    np.testing.assert_allclose(r.c2w()[:3, :3], R.T, atol=1e-12)
    np.testing.assert_allclose(r.c2w()[:3, 3], -R.T @ t, atol=1e-12)
    assert r.extras["scale"] == "arbitrary" and r.depth_kind == "none" and r.motion_mask_path is None
    assert len(res.records) == 16 and res.skipped == []


# --- RE10K fixture ---------------------------------------------------------------------------------


@pytest.fixture()
def re10k(tmp_path):
    write_re10k(tmp_path)
    return tmp_path


def test_re10k_fixture_scan(re10k):
    adapter = RealEstate10KAdapter(re10k)
    assert adapter.splits() == ["test"]
    res = adapter.scan("test")
    validate_all(res.records, re10k)
    rows = by_sequence(res.records)[RE10K_CLIP]
    assert len(rows) == 3
    w, h = RE10K_SIZE
    for k, r in enumerate(rows):
        np.testing.assert_allclose(r.c2w(), re10k_c2w(k), atol=1e-8)
        assert (r.fx, r.fy, r.cx, r.cy) == pytest.approx((RE10K_INTR[0] * w, RE10K_INTR[1] * h, w / 2, h / 2))
        assert r.timestamp_ns == RE10K_TS[k] * 1000
    reasons = {s.where: s.reason for s in res.skipped}
    assert reasons[f"re10k/test/{RE10K_CLIP} t={RE10K_TS[-1]}"] == "frame not extracted"
    assert "no extracted frames" in reasons["re10k/test/ffffffffffffffff"]


def test_re10k_bad_line(re10k):
    f = re10k / "test" / f"{RE10K_CLIP}.txt"
    lines = f.read_text().splitlines()
    lines[2] = " ".join(lines[2].split()[:15])
    f.write_text("\n".join(lines))
    with pytest.raises(ValidationError) as e:
        RealEstate10KAdapter(re10k).scan("test")
    assert e.value.where == f"{f}:3" and "19 numbers" in e.value.rule


def test_re10k_non_rigid_pose(re10k):
    f = re10k / "test" / f"{RE10K_CLIP}.txt"
    lines = f.read_text().splitlines()
    parts = lines[1].split()
    parts[7] = "2.0"  # R[0, 0]
    lines[1] = " ".join(parts)
    f.write_text("\n".join(lines))
    with pytest.raises(ValidationError) as e:
        RealEstate10KAdapter(re10k).scan("test")
    assert e.value.where == f"{f}:2" and "w2c" in e.value.rule


def test_re10k_truncated_frame(re10k):
    res = RealEstate10KAdapter(re10k).scan("test")
    jpg = re10k / res.records[1].image_path
    jpg.write_bytes(jpg.read_bytes()[:-50])
    with pytest.raises(ValidationError) as e:
        validate_records(res.records, re10k, check_files=True)
    assert res.records[1].image_path in e.value.where and "truncated JPEG" in e.value.rule


# --- Dynamic-RE10K fixture -------------------------------------------------------------------------


@pytest.fixture()
def dre(tmp_path):
    root = write_dre10k(tmp_path)
    return root, DynamicRE10KAdapter(root, derived_root=tmp_path / "derived")


def test_dre10k_scan_poses_and_masks(dre):
    root, adapter = dre
    assert adapter.splits() == ["test", "train"]
    res = adapter.scan("test")
    validate_all(res.records, root, adapter.derived_root)
    rows = by_sequence(res.records)[DRE_CLIP]
    assert len(rows) == DRE_FRAMES
    for k, r in enumerate(rows):
        np.testing.assert_allclose(r.c2w(), re10k_c2w(k), atol=1e-12)
        assert (r.fx, r.fy, r.cx, r.cy) == DRE_FXFYCXCY and (r.width, r.height) == DRE_SIZE
        assert r.timestamp_ns == k and r.extras["timestamp_source"].startswith("frame index")
        assert r.image_path == f"test/images/{DRE_CLIP}/{k:05d}.png"
        assert r.extras["views"] == {"dre10k_final_context_2": ["context", "target", "target", "context"][k]}
    # Masks: 1-based files, 32x32 upsampled (nearest) to the 64x48 image.
    for k in range(DRE_FRAMES - 1):
        m = read_mask(rows[k].motion_mask_path, root, adapter.derived_root)
        want = cv2.resize(dre10k_mask(k), DRE_SIZE, interpolation=cv2.INTER_NEAREST) > 0
        np.testing.assert_array_equal(m > 0, want)
        assert want.sum() > 50
    assert rows[-1].motion_mask_path is None
    assert any("mask 00004.npy missing" in s.reason for s in res.skipped)


def test_dre10k_train_from_full_list_with_c2w(dre):
    root, adapter = dre
    res = adapter.scan("train")
    validate_records(res.records, root, check_files=True, derived_root=adapter.derived_root)
    rows = by_sequence(res.records)[DRE_TRAIN_CLIP]
    for k, r in enumerate(rows):
        np.testing.assert_allclose(r.c2w(), re10k_c2w(k), atol=1e-12)  # transform_matrix is c2w
        assert r.motion_mask_path is None and r.extras["views"] == {}


def test_dre10k_missing_pose_and_bad_json(dre):
    root, adapter = dre
    meta = root / "test" / "metadata" / f"{DRE_CLIP}.json"
    data = json.loads(meta.read_text())
    del data["frames"][1]["w2c"]
    meta.write_text(json.dumps(data))
    with pytest.raises(ValidationError) as e:
        adapter.scan("test")
    assert e.value.where == f"{meta}: frames[1]" and "w2c" in e.value.rule
    meta.write_text(meta.read_text()[:-20])
    with pytest.raises(ValidationError) as e:
        adapter.scan("test")
    assert e.value.where == str(meta) and "invalid JSON" in e.value.rule


def test_dre10k_full_list_entry_missing(dre):
    root, adapter = dre
    (root / "train" / "full_list.txt").write_text("dynamic_re10k/train/metadata/nope.json\n")
    with pytest.raises(ValidationError) as e:
        adapter.scan("train")
    assert e.value.where.endswith("full_list.txt:1") and "not found" in e.value.rule


def test_dre10k_bad_mask(dre):
    root, adapter = dre
    np.save(root / "test" / "binary_masks" / DRE_CLIP / "00002.npy", np.zeros((2, 3, 4)))
    with pytest.raises(ValidationError) as e:
        adapter.scan("test")
    assert e.value.where.endswith("00002.npy") and "2-D" in e.value.rule
