"""The extract-tokens stage: store layout, exact tokens, skip, resume after kill -9, staleness, parallel,
the device setting, one declaration of every setting, and store lookup without building the teacher."""

from __future__ import annotations

import dataclasses
import importlib
import inspect
import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import zarr

import cache_schema.token_store as TS
from cache_schema import ValidationError
from fr3d_core.teacher.checkpoint import load_teacher
import pipeline.data.stores as stores
from pipeline.infra import paths
from pipeline.stages.extract import (
    DEFAULT_CODEC,
    LOSSY_CODECS,
    ExtractConfig,
    StaleStoreError,
    extract_tokens,
    plan_extraction,
    sequence_tokens,
)
from pipeline.stages.ingest import ingest_frames
from pipeline.data.manifests import load_manifest
from tests.factories import micro_teacher_file

quiet = dict(progress=False, log=lambda *_: None)


@pytest.fixture
def setup(tiny_world_copy, roots, tmp_path):
    ingest_frames("synthetic", splits=["train", "val", "zs-wide"], log=lambda *_: None)
    return micro_teacher_file(tmp_path / "micro.safetensors")


def _arrays(store):
    g = zarr.open_group(store, mode="r")
    return {name: g[name][:] for name in TS.DIMS}


@pytest.mark.parametrize("codec", ["blosc-zstd3-bitshuffle", DEFAULT_CODEC])
def test_store_layout_index_and_tokens_equal_a_direct_run(setup, codec):
    s = extract_tokens(ExtractConfig(split="val", weights=str(setup), codec=codec), **quiet)
    attrs = TS.validate_token_store(s.store)
    assert attrs["teacher_preset"] == "cut3r-micro" and attrs["input_size"] == [144, 224]
    assert attrs["manifest_fingerprint"] and attrs["codec"] == codec and attrs["weights_sha256"]
    g = zarr.open_group(s.store, mode="r")
    assert g["spatial"].shape == (12, 9, 14, 32 + 3 * 32) and g["spatial"].dtype == np.float16
    assert g["spatial"].chunks == (1, 9, 14, 128) and g["pose"].shape == (12, 32)
    # frame index matches the manifest
    rows = load_manifest("synthetic", "val").to_pylist()
    assert list(g["sequence_id"][:]) == [r["sequence_id"] for r in rows]
    assert list(g["timestamp_ns"][:]) == [r["timestamp_ns"] for r in rows]
    assert list(g["frame_index"][:]) == [r["frame_index"] for r in rows]
    # tokens equal the teacher run directly on the same frames
    from pipeline.data import images
    from pipeline.data.manifests import dataset_root_of

    root = dataset_root_of(load_manifest("synthetic", "val"))
    imgs = np.stack([images.read_rgb(root / r["image_path"]) for r in rows])
    x = torch.from_numpy(imgs).permute(0, 3, 1, 2).float() / 127.5 - 1
    pose, spatial = sequence_tokens(load_teacher(setup), x)
    assert np.array_equal(g["pose"][:], pose.astype(np.float16))  # poses are lossless under every codec
    want = spatial.astype(np.float16).astype(np.float32)
    if codec not in LOSSY_CODECS:
        assert np.array_equal(g["spatial"][:], spatial.astype(np.float16))
        assert s.compression_ratio > 0.9
    else:  # 8-bit codes per frame and channel group: within half a step of that group's range, plus float16
        got = g["spatial"][:].astype(np.float32)
        for a, b in attrs["channel_groups"].values():
            x = want[..., a:b].reshape(len(want), -1)
            step = (x.max(1) - x.min(1)) / 255
            err = np.abs(got[..., a:b].reshape(len(want), -1) - x)
            assert np.all(err <= step[:, None] / 2 + 1e-3 * np.abs(x) + 1e-6)
            assert np.abs(err).mean() > 0  # lossy indeed: not a lossless store under a lossy name
        assert s.compression_ratio > 1.8
    assert s.frames == 12


def test_rerun_skips_complete_sequences(setup):
    first = extract_tokens(ExtractConfig(split="train", weights=str(setup)), **quiet)
    again = extract_tokens(ExtractConfig(split="train", weights=str(setup)), **quiet)
    assert first.extracted == 2 and again.extracted == 0 and again.frames == 0


def test_stale_store_is_refused_then_rebuilt_with_overwrite(setup, tmp_path):
    first = extract_tokens(ExtractConfig(split="val", weights=str(setup)), **quiet)
    # same teacher, other codec -> a store of its own beside it, never the first one reused
    other = extract_tokens(ExtractConfig(split="val", weights=str(setup), codec="lz4-bitshuffle"), **quiet)
    assert other.store != first.store and other.extracted == first.extracted == 1
    assert TS.validate_token_store(other.store)["codec"] == "lz4-bitshuffle"
    assert TS.validate_token_store(first.store)["codec"] == DEFAULT_CODEC
    # a store at a codec's path made with another codec (renamed by hand) is refused, rebuilt with overwrite
    shutil.rmtree(other.store)
    shutil.copytree(first.store, other.store)
    with pytest.raises(StaleStoreError, match="other codec"):
        extract_tokens(ExtractConfig(split="val", weights=str(setup), codec="lz4-bitshuffle"), **quiet)
    s = extract_tokens(ExtractConfig(split="val", weights=str(setup), codec="lz4-bitshuffle", overwrite=True), **quiet)
    assert TS.validate_token_store(s.store)["codec"] == "lz4-bitshuffle" and s.extracted == 1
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
    import pipeline.stages.extract as ex

    real = ex.extract_sequence

    def fail_second(store, i, threads=None, device="cpu", reader=None):
        if i == 1:
            raise RuntimeError("worker died")
        return real(store, i, threads, device, reader=reader)

    monkeypatch.setattr(ex, "extract_sequence", fail_second)
    with pytest.raises(RuntimeError):
        extract_tokens(ExtractConfig(split="train", weights=str(setup)), **quiet)
    store = ex.plan_store(ExtractConfig(split="train", weights=str(setup)))[0]
    with pytest.raises(ValidationError, match="1 sequences not complete"):
        TS.validate_token_store(store)


def test_a_failure_in_the_reader_or_the_writer_thread_is_raised_as_it_was(setup, monkeypatch):
    import threading

    import pipeline.stages.extract as ex

    cfg = ExtractConfig(split="train", weights=str(setup))

    def disk_full(*_):
        raise OSError("No space left on device")

    def corrupt(*_, **__):
        raise ValidationError("seq_0000/frame 3.png", "cannot decode image (corrupt or truncated)")

    real_write = ex._write_spatial
    monkeypatch.setattr(ex, "_write_spatial", disk_full)
    with pytest.raises(OSError, match="^No space left on device$"):
        extract_tokens(cfg, **quiet)
    monkeypatch.setattr(ex, "_write_spatial", real_write)
    monkeypatch.setattr(ex, "load_sequences", corrupt)
    with pytest.raises(ValidationError, match="frame 3.png: cannot decode image"):
        extract_tokens(cfg, **quiet)
    g = zarr.open_group(ex.plan_store(cfg)[0], mode="r")
    assert not g[TS.SEQ_COMPLETE][:].any()  # no flag without its tokens
    assert not [t for t in threading.enumerate() if t.name.startswith("fr3d-extract")]  # no reader or writer left


_KILLABLE = """
import sys, time
import pipeline.stages.extract as ex
real = ex.extract_sequence
def slow(store, i, threads=None, device="cpu", reader=None):
    r = real(store, i, threads, device, reader=reader)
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


@pytest.mark.slow  # ~20 s: two worker processes
def test_two_parallel_workers_lose_nothing(setup, tmp_path, monkeypatch):
    monkeypatch.delenv("MALLOC_TRIM_THRESHOLD_", raising=False)
    par = extract_tokens(ExtractConfig(split="train", weights=str(setup), workers=2), **quiet)
    assert "MALLOC_TRIM_THRESHOLD_" not in os.environ  # Dask's leak into this process is undone
    a = _arrays(par.store)
    os.environ["FR3D_CACHE"] = str(tmp_path / "cache_serial")
    ingest_frames("synthetic", splits=["train"], log=lambda *_: None)
    ser = extract_tokens(ExtractConfig(split="train", weights=str(setup), workers=1), **quiet)
    b = _arrays(ser.store)
    assert all(np.array_equal(a[k], b[k]) for k in TS.DIMS)
    assert np.abs(a["spatial"].astype(np.float32)).sum(axis=(1, 2, 3)).min() > 0  # every frame written


# One writer process of one sequence: its spatial writes wait for the other process's first write, so both
# are writing the same store at the same time (the Dask test above leaves that to the scheduler's timing).
_WRITER = """
import json, sys, time
from pathlib import Path
import pipeline.stages.extract as ex
store, i, meet = sys.argv[1], int(sys.argv[2]), Path(sys.argv[3])
real, seen = ex._write_spatial, []
def write(array, start, spatial):
    real(array, start, spatial)
    (meet / f"wrote{i}").touch()
    deadline = time.monotonic() + 120
    while not (meet / f"wrote{1 - i}").exists() and time.monotonic() < deadline:
        time.sleep(0.01)
    seen.append((meet / f"wrote{1 - i}").exists())
ex._write_spatial = write
print(json.dumps({**ex.extract_sequence(store, i), "overlapped": all(seen), "writes": len(seen)}))
"""


@pytest.mark.slow  # ~15 s: two writer processes
def test_two_writer_processes_of_one_store_lose_nothing(setup, tmp_path):
    from pipeline.stages.extract import finalize_extraction
    from tests.faults.test_faults_extract import assert_same_store

    env = {**os.environ, "PYTHONPATH": os.getcwd(), "OMP_NUM_THREADS": "1"}
    env.pop("FR3D_FAULT_AT", None)
    with plan_extraction(ExtractConfig(split="train", weights=str(setup))) as plan:
        assert plan.todo == [0, 1]
        meet = tmp_path / "meet"
        meet.mkdir()
        procs = [subprocess.Popen([sys.executable, "-c", _WRITER, str(plan.store), str(i), str(meet)],
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
                 for i in plan.todo]
        outs = [p.communicate(timeout=300) for p in procs]
        assert [p.returncode for p in procs] == [0, 0], [err[-800:] for _, err in outs]
        results = [json.loads(out.strip().splitlines()[-1]) for out, _ in outs]
        assert all(r["overlapped"] and r["writes"] >= 1 and not r["skipped"] for r in results), results
        summary = finalize_extraction(plan, results, 1.0)  # validates the store
    os.environ["FR3D_CACHE"] = str(tmp_path / "cache_single")
    ingest_frames("synthetic", splits=["train"], log=lambda *_: None)
    single = extract_tokens(ExtractConfig(split="train", weights=str(setup)), **quiet)
    assert summary.extracted == single.extracted == 2 and summary.frames == single.frames
    assert_same_store(plan.store, Path(single.store))


def test_every_setting_has_one_default_for_the_command_and_the_flow():
    from pipeline.cli import build_parser

    defaults = {f.name: f.default for f in dataclasses.fields(ExtractConfig)}
    args = vars(build_parser().parse_args(["extract"]))
    assert {k: args[k] for k in defaults if k != "split"} == {k: v for k, v in defaults.items() if k != "split"}
    pytest.importorskip("prefect")
    from flows.tokens import extract_tokens_flow

    params = inspect.signature(extract_tokens_flow.fn).parameters
    assert {k: p.default for k, p in params.items()} == defaults


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without a CUDA device")
def test_cuda_without_a_gpu_is_a_one_line_error_before_any_work(setup, roots, capsys):
    with pytest.raises(ValidationError, match="no CUDA device"):
        with plan_extraction(ExtractConfig(split="val", weights=str(setup), device="cuda")):
            pass
    assert not (roots[1] / "tokens").exists()  # refused before a store was made
    from pipeline.cli import main

    assert main(["extract", "--splits", "val", "--weights", str(setup), "--device", "cuda", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no CUDA device" in err


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_a_store_extracted_on_cuda_is_the_cpu_store(setup):
    cfg = ExtractConfig(split="val", weights=str(setup))
    cpu = extract_tokens(cfg, **quiet)
    on_cpu, attrs_cpu = _arrays(cpu.store), dict(zarr.open_group(cpu.store, mode="r").attrs)
    # the device is not in the store's key: the complete CPU store is taken as it is
    assert extract_tokens(dataclasses.replace(cfg, device="cuda"), **quiet).extracted == 0
    shutil.rmtree(cpu.store)
    gpu = extract_tokens(dataclasses.replace(cfg, device="cuda"), **quiet)
    assert gpu.store == cpu.store and gpu.extracted == 1
    on_gpu, attrs_gpu = _arrays(gpu.store), dict(zarr.open_group(gpu.store, mode="r").attrs)
    for k in TS.DIMS:
        if k in (TS.POSE, TS.SPATIAL):  # fp32 on both devices: at most a rounding step of float16 apart
            np.testing.assert_allclose(on_gpu[k].astype(np.float32), on_cpu[k].astype(np.float32),
                                       rtol=2e-3, atol=1e-3)
        else:
            assert np.array_equal(on_gpu[k], on_cpu[k])
    stamps = ("created", "code_version")
    assert {k: v for k, v in attrs_gpu.items() if k not in stamps} == \
        {k: v for k, v in attrs_cpu.items() if k not in stamps}


def _no_teacher(*_, **__):
    raise AssertionError("the teacher was built")


def test_store_lookup_in_a_fresh_process_builds_no_teacher(setup, monkeypatch):
    import pipeline.stages.extract as ex

    made = extract_tokens(ExtractConfig(split="val", weights=str(setup)), **quiet)
    first = stores.store_path("synthetic", "val", setup)
    stores._identity.cache_clear()  # a new process: only the memo file remembers the teacher
    for module in (stores, ex):
        monkeypatch.setattr(module, "frozen_teacher", _no_teacher)
    monkeypatch.setattr(stores, "load_checkpoint", _no_teacher)
    assert stores.store_path("synthetic", "val", setup) == first == Path(made.store)
    assert stores.resolve_stores(["synthetic/val"], str(setup)) == [first]
    # a rerun over the complete store plans and finishes without the teacher too
    assert extract_tokens(ExtractConfig(split="val", weights=str(setup)), **quiet).extracted == 0


def test_rewritten_weights_are_another_identity(setup, roots, monkeypatch):
    first = stores.teacher_identity(setup)
    mtime = setup.stat().st_mtime_ns
    micro_teacher_file(setup, seed=1)
    os.utime(setup, ns=(mtime + 10**9, mtime + 10**9))  # a later mtime even where the clock is coarse
    second = stores.teacher_identity(setup)
    assert second.sha256 != first.sha256 and second.store_name != first.store_name
    assert stores.store_path("synthetic", "val", setup).parent.name == second.store_name
    stores._identity.cache_clear()
    monkeypatch.setattr(stores, "frozen_teacher", _no_teacher)
    assert stores.teacher_identity(setup).sha256 == second.sha256  # remembered for the new file too
    assert len(json.loads((paths.artefact("teacher-identities", roots[1])).read_text())) == 2


@pytest.mark.parametrize("corrupt", ["truncated", "not a mapping", "entry without config"])
def test_a_corrupt_identity_memo_is_hashed_again(setup, roots, monkeypatch, corrupt):
    first = stores.teacher_identity(setup)
    memo = paths.artefact("teacher-identities", roots[1])
    key = next(iter(json.loads(memo.read_text())))
    memo.write_text({"truncated": '{"' + key[:10], "not a mapping": "[]",
                     "entry without config": json.dumps({key: {"sha256": first.sha256}})}[corrupt])
    stores._identity.cache_clear()
    built = []
    real = stores.frozen_teacher
    monkeypatch.setattr(stores, "frozen_teacher", lambda *a, **k: built.append(a) or real(*a, **k))
    again = stores.teacher_identity(setup)
    assert built and again.sha256 == first.sha256 and again.config.to_dict() == first.config.to_dict()
    assert json.loads(memo.read_text())[key]["sha256"] == first.sha256  # the memo is whole again


@pytest.mark.parametrize("home", ["pipeline.stages.extract", "flows.tokens"])
def test_a_local_cluster_leaves_the_environment_of_later_processes_as_it_was(home, monkeypatch):
    """Dask's nanny writes its workers' pre-spawn variables (MALLOC_TRIM_THRESHOLD_=65536 among them) into this
    process's environment; the demo's students, started after its extraction, inherited them and ran 1.5x
    slower. Here a probe variable makes the leak certain, so the test sees it happen and be undone."""
    import dask
    import distributed  # noqa: F401  (its config defaults first: a set() before them would hide them)

    monkeypatch.delenv("MALLOC_TRIM_THRESHOLD_", raising=False)
    before = dict(os.environ)
    local_cluster = importlib.import_module(home).local_cluster
    with dask.config.set({"distributed.nanny.pre-spawn-environ.FR3D_LEAK_PROBE": "1"}):
        with local_cluster(1):
            leaked = {k: os.environ.get(k) for k in ("FR3D_LEAK_PROBE", "MALLOC_TRIM_THRESHOLD_")}
    assert leaked["FR3D_LEAK_PROBE"] == "1"  # the leak happened while the cluster ran
    assert dict(os.environ) == before
    child = subprocess.run([sys.executable, "-c", "import os; print(os.environ.get('MALLOC_TRIM_THRESHOLD_'))"],
                           capture_output=True, text=True, check=True)
    assert child.stdout.strip() == "None"
