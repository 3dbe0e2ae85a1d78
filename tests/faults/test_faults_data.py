"""Fault suite of the data stages, render and ingest: kill -9 at each point of a run, a second writer.

Each killed run (``fr3d render`` / ``fr3d ingest`` in a child process, killed by ``pipeline.infra.faults`` where
``FR3D_FAULT_AT`` says) is rerun, and its output folder must equal an uninterrupted run's byte for byte: no
half-written sequence or manifest, no temporary, no lock left behind.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from pipeline.cli import main
from pipeline.stages.ingest import ingest_frames
from pipeline.infra.locks import hold_lock, lock_path
from pipeline.stages.render import RenderConfig, render_world

RUN_TIMEOUT_S = 300  # a child run of the tiny world takes seconds; this only bounds a hang
SPLITS = ("train", "val")  # train: two sequences (a kill between them), val: a second split


def _fr3d(*args: str, fault: str) -> tuple[int, str]:
    """``fr3d <args>`` in a child process (this process's $FR3D_DATA / $FR3D_CACHE) killed at ``fault``."""
    env = {**os.environ, "FR3D_FAULT_AT": fault}
    proc = subprocess.run([sys.executable, "-m", "pipeline.cli", *args], env=env, capture_output=True, text=True,
                          timeout=RUN_TIMEOUT_S, check=False)
    return proc.returncode, proc.stderr


def _files(root: Path, splits=None) -> dict[str, bytes]:
    """Relative path -> bytes of every file under ``root`` (only under the ``splits`` folders if given)."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and (splits is None or p.relative_to(root).parts[0] in splits)}


# ------------------------------------------------------------------------------------------------ render


def _render(out: Path, splits=SPLITS) -> None:
    render_world(RenderConfig(world="tiny", splits=splits, workers=1, out=str(out)), progress=False,
                 log=lambda *_: None)


def _render_killed(out: Path, fault: str, splits=SPLITS, workers: int = 1) -> tuple[int, str]:
    return _fr3d("render", "--world", "tiny", "--splits", *splits, "--workers", str(workers), "--out", str(out),
                 "--no-progress", fault=fault)


RENDER_POINTS = [
    ("mid-sequence", "render:after-frame:3", False),  # frames 0-2 of train/seq_0000 in a temporary folder
    ("sequence-whole-in-temporary", "render:sequence-before-rename", True),  # not renamed into place yet
    ("between-sequences", "render:after-sequence:1", False),  # seq_0000 in place, seq_0001 not started
    ("before-split-record", "render:before-record", False),  # every train sequence, no _split.json
    ("split-record-in-temporary", "render:record-before-rename", False),
    ("second-split", "render:after-sequence:3", False),  # train complete, val's sequence without its record
]


@pytest.mark.parametrize("fault", [
    pytest.param(f, id=w, marks=[pytest.mark.kill_point("render", w)] + ([] if quick else [pytest.mark.exhaustive]))
    for w, f, quick in RENDER_POINTS])
def test_a_killed_render_then_a_rerun_equals_an_uninterrupted_render(tiny_world_dir, tmp_path, fault):
    out = tmp_path / "synthetic"
    rc, err = _render_killed(out, fault)
    assert rc == -9, f"not killed at {fault}: rc {rc}, {err[-500:]}"
    _render(out)
    assert _files(out) == _files(tiny_world_dir, SPLITS)
    assert not lock_path(out).exists()


@pytest.mark.kill_point("render", "re-rendering-a-stale-sequence")
@pytest.mark.exhaustive
def test_a_render_killed_while_replacing_a_stale_sequence_keeps_a_whole_one(tiny_world_dir, tmp_path):
    """Between the two renames of a folder replacement: the old sequence is aside, the new one not in place."""
    out = tmp_path / "synthetic"
    shutil.copytree(tiny_world_dir / "train", out / "train")
    meta = out / "train" / "seq_0001" / "meta.json"
    meta.write_text(json.dumps({**json.loads(meta.read_text()), "split_hash": "of another world"}))
    (out / "train" / "_split.json").unlink()
    rc, err = _render_killed(out, "render:sequence-moved-aside", splits=("train",))
    assert rc == -9, err[-500:]
    assert not (out / "train" / "seq_0001").exists() and (out / "train" / ".seq_0001.old").is_dir()
    _render(out, splits=("train",))
    assert _files(out) == _files(tiny_world_dir, ("train",))


@pytest.mark.kill_point("render", "worker-process")
@pytest.mark.exhaustive
def test_a_render_whose_worker_process_is_killed_recovers_on_rerun(tiny_world_dir, tmp_path):
    """SIGKILL of one of two render processes mid-sequence: the run fails, the rerun completes the split."""
    out = tmp_path / "synthetic"
    rc, err = _render_killed(out, "render:after-frame:5", splits=("train",), workers=2)
    assert rc != 0, err[-500:]
    _render(out, splits=("train",))
    assert _files(out) == _files(tiny_world_dir, ("train",))


@pytest.mark.bad_input("render-while-another-renders")
def test_a_second_render_into_the_same_folder_fails_with_one_line(tiny_world_dir, tmp_path, capsys):
    out = tmp_path / "synthetic"
    with hold_lock(out, "synthetic world rendering"):  # this process plays the other run
        rc = main(["render", "--world", "tiny", "--splits", "val", "--out", str(out), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1
    assert f"{out}: synthetic world rendering is being written by pid {os.getpid()} on " in err
    assert not out.exists()


# ------------------------------------------------------------------------------------------------ ingest


@pytest.fixture
def ingest_reference(tiny_world_copy, roots) -> dict[str, bytes]:
    """An uninterrupted ingest of the tiny world's train and val splits (its manifests' files), then an empty
    cache again, at the same paths (the manifests record the dataset root and their own path)."""
    manifests = roots[1] / "manifests"
    ingest_frames("synthetic", splits=list(SPLITS), log=lambda *_: None)
    files = _files(manifests)
    shutil.rmtree(manifests)
    return files


INGEST_POINTS = [
    ("scanned", "ingest:scanned", False),  # train validated, nothing written
    ("manifest-in-temporary", "ingest:manifest-before-rename", True),  # train's Parquet whole, not in place
    ("manifest-in-place", "ingest:manifest-renamed", False),  # train's manifest in place, not recorded
    ("record-in-temporary", "ingest:record-before-rename", False),
    ("between-splits", "ingest:after-split:1", True),  # train recorded, val not started
    ("second-manifest-in-place", "ingest:manifest-renamed:2", False),  # val's manifest in place, not recorded
]


@pytest.mark.parametrize("fault", [
    pytest.param(f, id=w, marks=[pytest.mark.kill_point("ingest", w)] + ([] if quick else [pytest.mark.exhaustive]))
    for w, f, quick in INGEST_POINTS])
def test_a_killed_ingest_then_a_rerun_equals_an_uninterrupted_ingest(ingest_reference, roots, fault):
    manifests = roots[1] / "manifests"
    rc, err = _fr3d("ingest", "--dataset", "synthetic", "--splits", *SPLITS, fault=fault)
    assert rc == -9, f"not killed at {fault}: rc {rc}, {err[-500:]}"
    ingest_frames("synthetic", splits=list(SPLITS), log=lambda *_: None)
    assert _files(manifests) == ingest_reference


@pytest.mark.bad_input("ingest-while-another-ingests")
def test_a_second_ingest_of_a_dataset_fails_with_one_line(ingest_reference, roots, capsys):
    record = roots[1] / "manifests" / "dataset=synthetic" / "_ingest.json"
    with hold_lock(record, "ingest of synthetic"):
        rc = main(["ingest", "--dataset", "synthetic", "--splits", "val"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1
    assert f"{record}: ingest of synthetic is being written by pid {os.getpid()} on " in err
    assert not (record.parent / "split=val").exists()
