"""Run-wide fixtures: isolated data/cache roots, a tiny rendered synthetic world and its token cache with a trained
student, the official-format parity checkpoints."""

from __future__ import annotations

import hashlib
import lzma
import os
import shutil
import stat
from dataclasses import dataclass
from pathlib import Path

import pytest

# Prefect must never reach a real server or write outside the test's temporary home.
os.environ.pop("PREFECT_API_URL", None)
os.environ.setdefault("DO_NOT_TRACK", "1")
# One intra-op thread here and in every child (fr3d subprocesses, dask workers): on some CPUs (AVX-512 EPYC here)
# a float32 forward with 2 threads differs from 1 thread in the last bit, and the byte-for-byte store
# comparisons then fail between a 2-thread test process and its 1-thread children, not the code under test.
os.environ["OMP_NUM_THREADS"] = "1"
import torch  # noqa: E402  (after the variable, so this process starts with one thread too)

torch.set_num_threads(1)


@pytest.fixture
def roots(tmp_path, monkeypatch):
    """Fresh $FR3D_DATA and $FR3D_CACHE for one test."""
    data, cache = tmp_path / "data", tmp_path / "cache"
    data.mkdir()
    cache.mkdir()
    monkeypatch.setenv("FR3D_DATA", str(data))
    monkeypatch.setenv("FR3D_CACHE", str(cache))
    return data, cache


@pytest.fixture(scope="session")
def tiny_world_dir(tmp_path_factory) -> Path:
    """The 'tiny' synthetic world rendered once per test run (read-only for tests: copy before changing)."""
    from pipeline.stages.render import RenderConfig, render_world

    out = tmp_path_factory.mktemp("tiny_world") / "synthetic"
    render_world(RenderConfig(world="tiny", workers=2, out=out), progress=False, log=lambda *_: None)
    return out


@pytest.fixture
def tiny_world_copy(tiny_world_dir, roots) -> Path:
    """A private copy of the tiny world under this test's $FR3D_DATA/synthetic."""
    dst = roots[0] / "synthetic"
    shutil.copytree(tiny_world_dir, dst)
    return dst


@dataclass(frozen=True)
class TinyTokenCache:
    """What ``tests.rollout_cache.tiny_token_cache`` builds, in folders of its own."""

    data: Path  # $FR3D_DATA it was built with (the tiny world under synthetic/)
    cache: Path  # $FR3D_CACHE: the manifests and the micro teacher's token stores of train and val
    teacher: Path  # the micro teacher's weights
    student: Path  # the 3-step student's weights (its run folder beside them)
    digest: dict[str, str]  # sha256 of the frames, the teacher and the student's run folder, as built


def _read_only(*paths: Path) -> None:
    """Take the write bits off every file and folder under ``paths``: a test that writes there fails loudly
    (for a user without root's override; ``_digest`` catches it for root too)."""
    for top in paths:
        for p in [top, *top.rglob("*")] if top.is_dir() else [top]:
            p.chmod(p.stat().st_mode & ~(stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH))


def _digest(*paths: Path) -> dict[str, str]:
    """sha256 of every file under ``paths`` (the names included, so an added or removed file counts)."""
    files = [f for top in paths for f in ([top, *sorted(top.rglob("*"))] if top.is_dir() else [top]) if f.is_file()]
    return {str(f): hashlib.sha256(f.read_bytes()).hexdigest() for f in files}


@pytest.fixture(scope="session")
def tiny_token_cache_dir(tiny_world_dir, tmp_path_factory) -> TinyTokenCache:
    """The tiny world ingested, its tokens extracted by the micro teacher and a student trained on them, once per
    run (14 tests read it; a build is ~1.5 s on 2 busy cores). Its frames, teacher and student are read-only, so
    a test that would change them fails; tests take a private copy of the cache (``tiny_trained``)."""
    from tests.rollout_cache import tiny_token_cache

    root = tmp_path_factory.mktemp("tiny_token_cache")
    data, cache = root / "data", root / "cache"
    shutil.copytree(tiny_world_dir, data / "synthetic")
    cache.mkdir()
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("FR3D_DATA", str(data))
        mp.setenv("FR3D_CACHE", str(cache))
        teacher, student = tiny_token_cache(root)
    _read_only(data, teacher, student.parent)
    return TinyTokenCache(data, cache, teacher, student, _digest(data, teacher, student.parent))


@pytest.fixture
def tiny_trained(tiny_token_cache_dir, roots):
    """(teacher weights, student weights) of the run-wide tiny token cache, with this test's $FR3D_CACHE a copy
    of its cache (manifests, stores: the test may add to it). Frames, teacher and student stay shared and
    read-only: a test that changes them builds its own with ``tests.rollout_cache.tiny_token_cache``."""
    shared = tiny_token_cache_dir
    shutil.copytree(shared.cache, roots[1], dirs_exist_ok=True)
    yield shared.teacher, shared.student
    # root writes through the read-only bits (CI runs as root): the files themselves say whether a test changed them
    assert _digest(shared.data, shared.teacher, shared.student.parent) == shared.digest, \
        "a test changed the shared tiny token cache's frames, teacher or student; give it its own build"


# The official-format parity fixtures (tests/fixtures/cut3r_parity, see its README), read by the teacher tests
# and by those of `fr3d teacher inspect`.
PARITY = Path(__file__).resolve().parent / "fixtures" / "cut3r_parity"
PARITY_MODELS = ("dpt-small", "linear-small")


@pytest.fixture(scope="session")
def parity_checkpoints(tmp_path_factory) -> dict[str, Path]:
    """name -> the unpacked official checkpoint (``dpt-small.pth``, ``linear-small.pth``); read-only."""
    folder = tmp_path_factory.mktemp("cut3r_parity")
    out = {}
    for name in PARITY_MODELS:
        out[name] = folder / f"{name}.pth"
        out[name].write_bytes(lzma.decompress((PARITY / f"{name}.pth.xz").read_bytes()))
    return out


def pytest_sessionfinish(session, exitstatus):
    """Stop the temporary Prefect server of flows run outside a harness while pytest's streams are open.

    Left to Prefect's ``atexit`` hook, its stop notice goes to a closed capture stream and the run ends with a
    ``--- Logging error ---`` traceback (``flows/shutdown.py``; .ci/run fails on that line).
    """
    import sys

    if "prefect" in sys.modules:
        from flows.shutdown import stop_temporary_server

        stop_temporary_server()
