"""Fault suite of the extract stage: kill -9 at each point of a run, races between runs, bad stores.

Every killed run is rerun, and the store must equal an uninterrupted run's: every file byte for byte but the
root ``zarr.json``, whose attributes may differ only in ``created`` and ``code_version``; nothing may be left
beside the store (lock, half-made store, staged poses). The kill comes from ``pipeline.infra.faults`` (the
``FR3D_FAULT_AT`` variable), the run is ``fr3d extract`` in a child process, as a user would run it.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import zarr

from pipeline.cli import main
from pipeline.data.stores import DEFAULT_CODEC
from pipeline.stages.extract import ExtractConfig, StaleStoreError, extract_tokens, plan_store
from pipeline.stages.ingest import ingest_frames
from pipeline.infra.locks import hold_lock, lock_path
from tests.factories import micro_teacher_file

quiet = {"progress": False, "log": lambda *_: None}
RUN_TIMEOUT_S = 300  # one child run of the tiny world takes seconds; this only bounds a hang
STAMPS = ("created", "code_version")


@pytest.fixture(scope="module")
def reference(tiny_world_dir, tmp_path_factory):
    """An uninterrupted run on the tiny world's train split: (data root, weights, store)."""
    root = tmp_path_factory.mktemp("extract_reference")
    data = root / "data"
    shutil.copytree(tiny_world_dir, data / "synthetic")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("FR3D_DATA", str(data))
        mp.setenv("FR3D_CACHE", str(root / "cache"))
        ingest_frames("synthetic", splits=["train"], log=lambda *_: None)
        weights = micro_teacher_file(root / "micro.safetensors")
        store = extract_tokens(ExtractConfig(split="train", weights=str(weights)), **quiet).store
    return data, weights, Path(store)


@pytest.fixture
def cache(reference, tmp_path, monkeypatch):
    """A fresh cache over the reference's frames (same manifest, same weights file): the store it gets."""
    data, weights, _ = reference
    monkeypatch.setenv("FR3D_DATA", str(data))
    monkeypatch.setenv("FR3D_CACHE", str(tmp_path / "cache"))
    ingest_frames("synthetic", splits=["train"], log=lambda *_: None)
    return plan_store(ExtractConfig(split="train", weights=str(weights)))[0]


def _fr3d_extract(weights: Path, *flags: str, fault: str | None = None) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": os.getcwd(), "OMP_NUM_THREADS": "1"}
    env.pop("FR3D_FAULT_AT", None)
    if fault:
        env["FR3D_FAULT_AT"] = fault
    cmd = [sys.executable, "-m", "pipeline.cli", "extract", "--splits", "train", "--weights", str(weights),
           "--no-progress", *flags]
    return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _finish(proc: subprocess.Popen) -> tuple[int, str]:
    try:
        _, err = proc.communicate(timeout=RUN_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        proc.kill()
        raise
    return proc.returncode, err


def _files(store: Path) -> dict[str, bytes]:
    return {str(p.relative_to(store)): p.read_bytes() for p in sorted(store.rglob("*")) if p.is_file()}


def assert_same_store(store: Path, reference: Path) -> None:
    """Byte-equal files, equal root metadata but for the stamps, and nothing left beside the store."""
    got, want = _files(store), _files(reference)
    assert sorted(got) == sorted(want)
    assert [k for k in got if k != "zarr.json" and got[k] != want[k]] == []
    meta = [json.loads(f["zarr.json"]) for f in (got, want)]
    for m in meta:
        for k in STAMPS:
            m["attributes"].pop(k)
    assert meta[0] == meta[1]
    assert [p.name for p in store.parent.iterdir()] == [store.name]


KILL_POINTS = [
    ("store-creating", "extract:store-creating"),  # the new store half made (beside its path)
    ("mid-sequence", "extract:after-spatial"),  # spatial tokens written, poses and flag not
    ("after-sequence", "extract:after-sequence:1"),  # first sequence complete, second not started
    ("all-sequences", "extract:after-sequence:2"),  # every sequence complete, nothing finalised
    ("poses-copied", "extract:poses-copied"),  # poses in place, staging still in the store
    ("staging-moved", "extract:staging-moved"),  # staging out of the store, not deleted yet
    ("marked-complete", "extract:marked-complete"),  # complete, metadata not consolidated
]


# Covered in CI by tests/pipeline/stages/test_extract.py's kill between sequences; here with FR3D_FAULTS=full.
EXHAUSTIVE = {"after-sequence", "all-sequences"}


@pytest.mark.parametrize("fault", [
    pytest.param(f, id=w, marks=[pytest.mark.kill_point("extract", w)]
                 + ([pytest.mark.exhaustive] if w in EXHAUSTIVE else []))
    for w, f in KILL_POINTS])
def test_a_kill_then_a_rerun_equals_an_uninterrupted_run(reference, cache, fault):
    _, weights, ref_store = reference
    rc, err = _finish(_fr3d_extract(weights, fault=fault))
    assert rc == -9, f"not killed at {fault}: rc {rc}, {err[-500:]}"
    assert lock_path(cache).exists()  # kill -9 leaves the lock behind: the rerun must find it stale
    again = extract_tokens(ExtractConfig(split="train", weights=str(weights)), **quiet)
    assert Path(again.store) == cache
    assert_same_store(cache, ref_store)


@pytest.mark.kill_point("extract", "two-runs-racing")
@pytest.mark.parametrize("lock_wait", ["0", "300"])
@pytest.mark.slow  # ~11 s a case: two extract processes
def test_two_runs_started_together_lose_nothing(reference, cache, lock_wait):
    """The issue's race (two ``fr3d extract --splits train`` at once): without waiting, one may be refused
    with one line naming the other; with ``--lock-wait`` both succeed. Never a traceback, never a store
    other than the uninterrupted run's."""
    _, weights, ref_store = reference
    procs = [_fr3d_extract(weights, "--lock-wait", lock_wait) for _ in range(2)]
    outcomes = [_finish(p) for p in procs]
    for rc, err in outcomes:
        assert rc == 0 or (rc == 2 and lock_wait == "0" and err.count("\n") == 1
                           and "token store is being written by pid" in err), (rc, err[-800:])
    assert 0 in [rc for rc, _ in outcomes]
    assert_same_store(cache, ref_store)


@pytest.mark.bad_input("overwrite-while-another-run-writes")
def test_overwrite_never_deletes_a_store_another_run_is_writing(reference, cache, capsys):
    _, weights, ref_store = reference
    extract_tokens(ExtractConfig(split="train", weights=str(weights)), **quiet)
    # a store at zstd1's path made with other settings (the default codec's): --overwrite would rebuild it
    other = cache.with_name(cache.name.replace(f"-{DEFAULT_CODEC}.zarr", "-zstd1.zarr"))
    shutil.copytree(cache, other)
    before = _files(other)
    with hold_lock(other, "token store"):  # this process plays the other run
        rc = main(["extract", "--splits", "train", "--weights", str(weights), "--no-progress", "--overwrite",
                   "--codec", "zstd1"])
        err = capsys.readouterr().err
        assert rc == 2 and err.count("\n") == 1
        assert f"{other}: token store is being written by pid {os.getpid()} on " in err
        assert f"remove {lock_path(other)} if that process is gone" in err
        assert _files(other) == before
    shutil.rmtree(other)
    assert_same_store(cache, ref_store)


@pytest.mark.bad_input("half-made-store")
def test_a_half_made_store_says_how_to_fix_it(reference, cache):
    """What a run killed while creating a store left with older code (a group without attributes)."""
    _, weights, ref_store = reference
    zarr.open_group(str(cache), mode="w")
    cfg = ExtractConfig(split="train", weights=str(weights))
    with pytest.raises(StaleStoreError, match=r"half-made token store .*rerun with --overwrite to rebuild it"):
        extract_tokens(cfg, **quiet)
    extract_tokens(ExtractConfig(split="train", weights=str(weights), overwrite=True), **quiet)
    assert_same_store(cache, ref_store)


@pytest.mark.bad_input("lock-of-a-dead-run")
def test_a_lock_left_by_a_dead_process_is_taken_over(reference, cache):
    _, weights, ref_store = reference
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True, check=True, timeout=60)
    lock = lock_path(cache)
    lock.parent.mkdir(parents=True)
    lock.write_text(json.dumps({"pid": int(dead.stdout), "host": os.uname().nodename, "started": 0.0,
                                "since": "2026-01-01T00:00:00Z", "what": "token store"}))
    extract_tokens(ExtractConfig(split="train", weights=str(weights)), **quiet)
    assert_same_store(cache, ref_store)
