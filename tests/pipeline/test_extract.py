"""The extract-tokens stage: store layout, exact tokens, skip, resume after kill -9, staleness, parallel."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys

import numpy as np
import pytest
import torch
import zarr

import cache_schema.token_store as TS
from cache_schema import ValidationError
from fr3d_core.teacher.checkpoint import load_teacher
from pipeline.extract import ExtractConfig, StaleStoreError, extract_tokens, sequence_tokens
from pipeline.ingest import ingest_frames, load_manifest
from tests.factories import micro_teacher_file

quiet = dict(progress=False, log=lambda *_: None)


@pytest.fixture
def setup(tiny_world_copy, roots, tmp_path):
    ingest_frames("synthetic", splits=["train", "val", "zs-wide"], log=lambda *_: None)
    return micro_teacher_file(tmp_path / "micro.safetensors")


def _arrays(store):
    g = zarr.open_group(store, mode="r")
    return {name: g[name][:] for name in TS.DIMS}


def test_store_layout_index_and_tokens_equal_a_direct_run(setup):
    s = extract_tokens(ExtractConfig(split="val", weights=str(setup)), **quiet)
    attrs = TS.validate_token_store(s.store)
    assert attrs["teacher_preset"] == "cut3r-micro" and attrs["input_size"] == [144, 224]
    assert attrs["manifest_fingerprint"] and attrs["codec"] == "blosc-zstd3-bitshuffle" and attrs["weights_sha256"]
    g = zarr.open_group(s.store, mode="r")
    assert g["spatial"].shape == (12, 9, 14, 32 + 3 * 32) and g["spatial"].dtype == np.float16
    assert g["spatial"].chunks == (1, 9, 14, 128) and g["pose"].shape == (12, 32)
    # frame index matches the manifest
    rows = load_manifest("synthetic", "val").to_pylist()
    assert list(g["sequence_id"][:]) == [r["sequence_id"] for r in rows]
    assert list(g["timestamp_ns"][:]) == [r["timestamp_ns"] for r in rows]
    assert list(g["frame_index"][:]) == [r["frame_index"] for r in rows]
    # tokens equal the teacher run directly on the same frames
    from pipeline import images
    from pipeline.ingest import dataset_root_of

    root = dataset_root_of(load_manifest("synthetic", "val"))
    imgs = np.stack([images.read_rgb(root / r["image_path"]) for r in rows])
    x = torch.from_numpy(imgs).permute(0, 3, 1, 2).float() / 127.5 - 1
    pose, spatial = sequence_tokens(load_teacher(setup), x)
    assert np.array_equal(g["spatial"][:], spatial.astype(np.float16))
    assert np.array_equal(g["pose"][:], pose.astype(np.float16))
    assert s.frames == 12 and s.compression_ratio > 0.9


def test_rerun_skips_complete_sequences(setup):
    first = extract_tokens(ExtractConfig(split="train", weights=str(setup)), **quiet)
    again = extract_tokens(ExtractConfig(split="train", weights=str(setup)), **quiet)
    assert first.extracted == 2 and again.extracted == 0 and again.frames == 0


def test_stale_store_is_refused_then_rebuilt_with_overwrite(setup, tmp_path):
    extract_tokens(ExtractConfig(split="val", weights=str(setup)), **quiet)
    # same teacher, other codec -> same path, other settings
    with pytest.raises(StaleStoreError, match="other codec"):
        extract_tokens(ExtractConfig(split="val", weights=str(setup), codec="lz4-bitshuffle"), **quiet)
    s = extract_tokens(ExtractConfig(split="val", weights=str(setup), codec="lz4-bitshuffle", overwrite=True), **quiet)
    assert TS.validate_token_store(s.store)["codec"] == "lz4-bitshuffle"
    # a changed manifest makes the store stale too
    extract_tokens(ExtractConfig(split="train", weights=str(setup)), **quiet)
    meta_path = tmp_path / "data" / "synthetic" / "train" / "seq_0000" / "meta.json"
    meta = json.loads(meta_path.read_text())
    meta["timestamps_ns"] = [t + 1 for t in meta["timestamps_ns"]]
    meta_path.write_text(json.dumps(meta))
    ingest_frames("synthetic", splits=["train"], log=lambda *_: None)
    with pytest.raises(StaleStoreError, match="manifest_fingerprint"):
        extract_tokens(ExtractConfig(split="train", weights=str(setup)), **quiet)


def test_incomplete_store_is_not_valid(setup, monkeypatch):
    import pipeline.extract as ex

    real = ex.extract_sequence

    def fail_second(store, i, threads=None):
        if i == 1:
            raise RuntimeError("worker died")
        return real(store, i, threads)

    monkeypatch.setattr(ex, "extract_sequence", fail_second)
    with pytest.raises(RuntimeError):
        extract_tokens(ExtractConfig(split="train", weights=str(setup)), **quiet)
    store = ex.plan_store(ExtractConfig(split="train", weights=str(setup)))[0]
    with pytest.raises(ValidationError, match="1 sequences not complete"):
        TS.validate_token_store(store)


_KILLABLE = """
import sys, time
import pipeline.extract as ex
real = ex.extract_sequence
def slow(store, i, threads=None):
    r = real(store, i, threads)
    print("done", i, flush=True)
    time.sleep(30)  # the test kills us here, after the first sequence is complete
    return r
ex.extract_sequence = slow
ex.extract_tokens(ex.ExtractConfig(split="train", weights=sys.argv[1]), progress=False, log=lambda *_: None)
"""


def test_kill9_then_rerun_equals_uninterrupted(setup, roots, tmp_path):
    env = {**os.environ, "PYTHONPATH": os.getcwd()}
    proc = subprocess.Popen([sys.executable, "-c", _KILLABLE, str(setup)], stdout=subprocess.PIPE, text=True, env=env)
    line = proc.stdout.readline()
    assert line.startswith("done"), line
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    store = extract_tokens(ExtractConfig(split="train", weights=str(setup)), **quiet)
    assert store.extracted == 1  # one sequence was already complete
    resumed = _arrays(store.store)
    # an uninterrupted run in a fresh cache
    os.environ["FR3D_CACHE"] = str(tmp_path / "cache2")
    ingest_frames("synthetic", splits=["train"], log=lambda *_: None)
    clean = extract_tokens(ExtractConfig(split="train", weights=str(setup)), **quiet)
    fresh = _arrays(clean.store)
    assert all(np.array_equal(resumed[k], fresh[k]) for k in TS.DIMS)


def test_two_parallel_workers_lose_nothing(setup, tmp_path):
    par = extract_tokens(ExtractConfig(split="train", weights=str(setup)), workers=2, **quiet)
    a = _arrays(par.store)
    os.environ["FR3D_CACHE"] = str(tmp_path / "cache_serial")
    ingest_frames("synthetic", splits=["train"], log=lambda *_: None)
    ser = extract_tokens(ExtractConfig(split="train", weights=str(setup)), workers=1, **quiet)
    b = _arrays(ser.store)
    assert all(np.array_equal(a[k], b[k]) for k in TS.DIMS)
    assert np.abs(a["spatial"].astype(np.float32)).sum(axis=(1, 2, 3)).min() > 0  # every frame written
