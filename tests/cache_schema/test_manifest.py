"""Manifest schema: round trip, and each validation rule fails with the frame and rule named."""

from __future__ import annotations

import dataclasses

import numpy as np
import pyarrow as pa
import pytest

from cache_schema import ValidationError
from cache_schema.manifest import (
    MANIFEST_SCHEMA,
    FrameRecord,
    records_to_table,
    table_to_records,
    validate_manifest,
    validate_records,
)
from pipeline.data import images


def _record(i=0, seq="seq_0000", **kw):
    base = dict(
        dataset="synthetic", split="val", sequence_id=seq, frame_index=i, timestamp_ns=i * 100_000_000,
        image_path=f"{seq}/rgb/{i}.png", width=8, height=6, fx=10.0, fy=10.0, cx=3.5, cy=2.5,
        cam_to_world=np.eye(4), depth_path=f"{seq}/depth/{i}.png", depth_kind="dense",
    )
    base.update(kw)
    return FrameRecord(**base)


def test_round_trip_keeps_every_field():
    recs = [_record(i, extras={"k": i}, motion_mask_path=None) for i in range(3)]
    recs[1].cam_to_world = np.arange(16, dtype=float).reshape(4, 4)
    table = records_to_table(recs)
    assert table.schema.equals(MANIFEST_SCHEMA, check_metadata=True)
    back = table_to_records(table)
    for a, b in zip(recs, back):
        for f in dataclasses.fields(FrameRecord):
            va, vb = getattr(a, f.name), getattr(b, f.name)
            assert np.array_equal(np.asarray(va), np.asarray(vb)) if f.name == "cam_to_world" else va == vb


def _rot(deg):
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    m = np.eye(4)
    m[:2, :2] = [[c, -s], [s, c]]
    return m


@pytest.mark.parametrize(
    "change, rule",
    [
        ({"fx": 0.0}, "intrinsic fx must be finite and positive"),
        ({"fy": float("nan")}, "intrinsic fy must be finite and positive"),
        ({"width": 0}, "image size must be positive"),
        ({"cam_to_world": np.full((4, 4), np.nan)}, "non-finite"),
        ({"cam_to_world": 2 * _rot(10)}, "last row"),
        ({"cam_to_world": np.diag([1.0, 1.0, 1.1, 1.0])}, "not orthonormal"),
        ({"cam_to_world": np.diag([1.0, 1.0, -1.0, 1.0])}, "not orthonormal"),
        ({"depth_kind": "lidar"}, "depth_kind must be one of"),
        ({"depth_kind": "none"}, "depth_path must be null exactly when"),
    ],
)
def test_bad_record_names_frame_and_rule(change, rule):
    recs = [_record(0), _record(1, **change), _record(2)]
    with pytest.raises(ValidationError) as e:
        validate_records(recs, check_files=False)
    assert e.value.where == "synthetic/val/seq_0000/frame 1"
    assert rule in e.value.rule


def test_timestamps_must_increase_and_frames_be_contiguous():
    recs = [_record(0), _record(1), _record(2, timestamp_ns=100_000_000)]
    with pytest.raises(ValidationError, match="frame 2: timestamps must increase strictly"):
        validate_records(recs, check_files=False)
    recs = [_record(0), _record(2)]
    with pytest.raises(ValidationError, match="frame_index must run 0..n-1 without gaps"):
        validate_records(recs, check_files=False)
    # the same frame numbers in another sequence are fine
    validate_records([_record(0), _record(1), _record(0, seq="b"), _record(1, seq="b")], check_files=False)


def test_files_must_exist_and_be_complete(tmp_path):
    recs = [_record(0), _record(1)]
    for r in recs:
        images.write_rgb(tmp_path / r.image_path, np.zeros((6, 8, 3), np.uint8))
        images.write_depth(tmp_path / r.depth_path, np.ones((6, 8)))
    validate_records(recs, tmp_path)
    (tmp_path / recs[1].depth_path).unlink()
    with pytest.raises(ValidationError, match=r"frame 1: seq_0000/depth/1.png: file does not exist"):
        validate_records(recs, tmp_path)
    images.write_depth(tmp_path / recs[1].depth_path, np.ones((6, 8)))
    data = (tmp_path / recs[0].image_path).read_bytes()
    (tmp_path / recs[0].image_path).write_bytes(data[: len(data) // 2])
    with pytest.raises(ValidationError, match=r"frame 0: seq_0000/rgb/0.png: truncated PNG"):
        validate_records(recs, tmp_path)


def test_table_level_checks():
    table = records_to_table([_record(0)])
    validate_manifest(table, check_files=False)
    with pytest.raises(ValidationError, match="no manifest schema version"):
        validate_manifest(table.replace_schema_metadata({}), check_files=False)
    with pytest.raises(ValidationError, match="incompatible"):
        validate_manifest(table.replace_schema_metadata({b"fr3d.manifest.schema_version": b"2.0"}),
                          check_files=False)
    bad = table.set_column(table.schema.get_field_index("fx"), "fx", pa.array(["10"]))
    with pytest.raises(ValidationError, match="column fx has type string"):
        validate_manifest(bad.replace_schema_metadata(table.schema.metadata), check_files=False)
