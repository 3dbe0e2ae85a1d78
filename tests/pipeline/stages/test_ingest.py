"""The ingest-frames stage: manifests right, idempotent, atomic, and loud about bad input."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.dataset as ds
import pyarrow.parquet as pq
import pytest

from cache_schema import ValidationError
from cache_schema import constants as C
from pipeline.infra.atomic import atomic_path, read_json, sweep_temporaries
from pipeline.stages.ingest import ingest_frames
from pipeline.data.manifests import load_manifest, manifest_path

quiet = {"log": lambda *_: None}


def test_manifest_matches_the_rendered_world(tiny_world_copy, roots):
    summary = ingest_frames("synthetic", **quiet)
    assert {s.split for s in summary.splits} == {"train", "val", "zs-wide", "zs-12hz"}
    by = {s.split: s for s in summary.splits}
    assert by["train"].sequences == 2 and by["train"].frames == 24
    assert by["zs-12hz"].fps == pytest.approx(12.0) and by["val"].fps == pytest.approx(10.0)
    assert by["val"].duration_s == pytest.approx(1.1)

    table = load_manifest("synthetic", "val", check_files=True)
    meta = read_json(tiny_world_copy / "val" / "seq_0000" / "meta.json")
    rows = table.to_pylist()
    assert [r["frame_index"] for r in rows] == list(range(12))
    assert rows[5]["timestamp_ns"] == meta["timestamps_ns"][5]
    assert np.allclose(rows[7]["cam_to_world"], meta["cam_to_world"][7])
    assert rows[0]["fx"] == meta["intrinsics"]["fx"] and rows[0]["width"] == 224
    # all partitions read back as one hive-partitioned dataset
    whole = ds.dataset(roots[1] / "manifests", partitioning="hive").to_table()
    assert whole.num_rows == sum(s.frames for s in summary.splits)
    assert set(whole.column("split").to_pylist()) == {"train", "val", "zs-wide", "zs-12hz"}


def test_rerun_does_no_work_and_changed_input_rebuilds(tiny_world_copy, roots):
    ingest_frames("synthetic", **quiet)
    path = manifest_path("synthetic", "val")
    before = path.stat().st_mtime_ns
    again = ingest_frames("synthetic", **quiet)
    assert all(s.status == "up to date" for s in again.splits)
    assert path.stat().st_mtime_ns == before
    # change one input file of val: only val is rebuilt
    meta_path = tiny_world_copy / "val" / "seq_0000" / "meta.json"
    meta = json.loads(meta_path.read_text())
    meta["timestamps_ns"] = [t + 5 for t in meta["timestamps_ns"]]
    meta_path.write_text(json.dumps(meta))
    third = {s.split: s.status for s in ingest_frames("synthetic", **quiet).splits}
    assert third == {"train": "up to date", "val": "built", "zs-wide": "up to date", "zs-12hz": "up to date"}
    assert load_manifest("synthetic", "val").column("timestamp_ns")[0].as_py() == 5


@pytest.mark.parametrize("damage", ["truncate_png", "delete_depth", "nan_pose", "non_monotonic"])
def test_bad_input_names_file_and_rule_and_keeps_old_manifest(tiny_world_copy, roots, damage):
    ingest_frames("synthetic", splits=["val"], **quiet)
    path = manifest_path("synthetic", "val")
    good = path.read_bytes()
    seq = tiny_world_copy / "val" / "seq_0000"
    meta = json.loads((seq / "meta.json").read_text())
    if damage == "truncate_png":
        png = seq / "rgb" / "frame_0003.png"
        png.write_bytes(png.read_bytes()[:100])
        expect = r"synthetic/val/seq_0000/frame 3: val/seq_0000/rgb/frame_0003.png: truncated PNG"
    elif damage == "delete_depth":
        (seq / "depth" / "frame_0004.png").unlink()
        expect = r"val/seq_0000/depth/frame_0004.png: file does not exist"
    elif damage == "nan_pose":
        meta["cam_to_world"][6][3] = float("nan")
        expect = r"synthetic/val/seq_0000/frame 6: cam_to_world has non-finite values"
    else:
        meta["timestamps_ns"][8] = meta["timestamps_ns"][7]
        expect = r"synthetic/val/seq_0000/frame 8: timestamps must increase strictly"
    if damage in ("nan_pose", "non_monotonic"):
        (seq / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(ValidationError, match=expect):
        ingest_frames("synthetic", splits=["val"], **quiet)
    assert path.read_bytes() == good  # the previous manifest is intact
    assert not list(path.parent.glob(".*tmp"))  # and no temporary is left behind


def test_write_is_atomic_under_a_crash(tiny_world_copy, roots, monkeypatch):
    """A crash while writing leaves the old manifest and no partial file."""
    ingest_frames("synthetic", splits=["val"], **quiet)
    path = manifest_path("synthetic", "val")
    good = path.read_bytes()

    def crash(table, where, **kw):
        with open(where, "wb") as f:
            f.write(b"PAR1 half a file")
        raise KeyboardInterrupt("killed mid-write")

    monkeypatch.setattr(pq, "write_table", crash)
    with pytest.raises(KeyboardInterrupt):
        ingest_frames("synthetic", splits=["val"], force=True, **quiet)
    assert path.read_bytes() == good
    assert sorted(p.name for p in path.parent.iterdir()) == [path.name]


def test_missing_root_and_unknown_dataset(roots):
    with pytest.raises(ValidationError, match="dataset root for 'synthetic' does not exist"):
        ingest_frames("synthetic", **quiet)
    (roots[0] / "nope").mkdir()
    with pytest.raises(KeyError, match="unknown dataset 'nope'"):
        ingest_frames("nope", **quiet)


def test_manifest_records_fingerprint_and_root(tiny_world_copy, roots):
    ingest_frames("synthetic", splits=["train"], **quiet)
    meta = pq.read_schema(manifest_path("synthetic", "train")).metadata
    assert meta[C.META_DATASET_ROOT].decode() == str(tiny_world_copy)
    rec = read_json(roots[1] / "manifests" / "dataset=synthetic" / C.INGEST_RECORD)
    assert rec["splits"]["train"]["fingerprint"] == meta[C.META_FINGERPRINT].decode()


def test_a_rerun_removes_what_a_killed_run_left_even_when_up_to_date(tiny_world_copy, roots):
    """A kill -9 inside an atomic write leaves a temporary beside its target (no ``finally`` runs); the next
    run, holding the dataset's lock, removes it although nothing needs rebuilding."""
    ingest_frames("synthetic", splits=["val"], **quiet)
    path = manifest_path("synthetic", "val")
    record = path.parent.parent / C.INGEST_RECORD
    left = [path.with_name(f".{path.name}.x1y2.tmp"), record.with_name(f".{record.name}.a3b4.tmp")]
    for f in left:
        f.write_bytes(b"half")
    again = ingest_frames("synthetic", splits=["val"], **quiet)
    assert [s.status for s in again.splits] == ["up to date"]
    assert not any(f.exists() for f in left)
    assert sorted(p.name for p in path.parent.iterdir()) == [path.name]
    assert not (record.parent / f"{C.INGEST_RECORD}.lock").exists()


def test_sweeping_puts_back_a_folder_whose_replacement_never_arrived(tmp_path):
    """The two renames of a folder replacement: killed between them, the old folder (whole) is put back;
    killed after them, the old one goes."""
    target = tmp_path / "seq_0000"
    with atomic_path(target) as tmp:
        tmp.mkdir()
        (tmp / "a").write_text("old")
    old = tmp_path / ".seq_0000.old"
    target.rename(old)  # what a kill between the renames leaves (beside the new folder's temporary)
    (tmp_path / ".seq_0000.k9.tmp").mkdir()
    assert sorted(sweep_temporaries(tmp_path)) == [".seq_0000.k9.tmp", ".seq_0000.old"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["seq_0000"] and (target / "a").read_text() == "old"
    old.mkdir()  # a replacement that did arrive: the folder aside is only left over
    sweep_temporaries(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["seq_0000"] and (target / "a").read_text() == "old"
