"""Extraction on an existing Dask cluster: a ``dask scheduler`` and ``dask worker`` processes on 127.0.0.1
(separate processes, as on many machines, not a LocalCluster), driven by ``fr3d extract --scheduler`` and by
the ``extract-tokens`` flow with ``scheduler=``; the store must equal a serial run's. A worker killed in the
middle of a sequence loses nothing: the scheduler hands the sequence to another worker, which writes it
again. Everything is bounded in time and listens on 127.0.0.1 only (ports chosen by the OS)."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from pipeline.cli import main
from pipeline.stages.extract import ExtractConfig, extract_tokens
from pipeline.stages.ingest import ingest_frames
from pipeline.infra.locks import LockedError, hold_lock
from tests.factories import micro_teacher_file
from tests.faults.test_faults_extract import assert_same_store

pytest.importorskip("distributed")

DASK = Path(sys.executable).with_name("dask")
START_TIMEOUT_S = 180  # a loaded CI machine starts a scheduler and workers in seconds; this bounds a hang
quiet = {"progress": False, "log": lambda *_: None}


@pytest.fixture
def serial(tiny_world_copy, roots, tmp_path, monkeypatch):
    """The serial run's store (its own cache), then a fresh cache over the same frames for the cluster."""
    weights = micro_teacher_file(tmp_path / "micro.safetensors")
    monkeypatch.setenv("FR3D_CACHE", str(tmp_path / "serial_cache"))
    ingest_frames("synthetic", splits=["train"], log=lambda *_: None)
    store = Path(extract_tokens(ExtractConfig(split="train", weights=str(weights)), **quiet).store)
    monkeypatch.setenv("FR3D_CACHE", str(roots[1]))
    ingest_frames("synthetic", splits=["train"], log=lambda *_: None)
    return weights, store


def _env(**extra) -> dict:
    env = {**os.environ, "PYTHONPATH": os.getcwd(), "OMP_NUM_THREADS": "1", "DASK_DISTRIBUTED__WORKER__DAEMON":
           "False", **extra}
    return {k: v for k, v in env.items() if v is not None}


class Cluster:
    """A scheduler and workers as separate processes; every process is stopped on exit."""

    def __init__(self, tmp: Path):
        self.file = tmp / "scheduler.json"
        self.procs: list[subprocess.Popen] = []
        self.logs = tmp

    def _spawn(self, name: str, args: list[str], **env) -> subprocess.Popen:
        log = open(self.logs / f"{name}.log", "w")  # noqa: SIM115 - closed with the process
        proc = subprocess.Popen([str(DASK), *args], env=_env(**env), stdout=log, stderr=subprocess.STDOUT)
        self.procs.append(proc)
        return proc

    def start_scheduler(self) -> str:
        self._spawn("scheduler", ["scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                                  "--scheduler-file", str(self.file)])
        deadline = time.monotonic() + START_TIMEOUT_S
        while not self.file.exists():
            assert time.monotonic() < deadline, (self.logs / "scheduler.log").read_text()
            time.sleep(0.2)
        time.sleep(0.2)  # the file is written in one go, but give the writer its close
        self.address = json.loads(self.file.read_text())["address"]
        return self.address

    def start_worker(self, name: str, **env) -> subprocess.Popen:
        # No nanny: a killed worker stays dead (a nanny would restart it, and the fault with it).
        return self._spawn(name, ["worker", "--scheduler-file", str(self.file), "--host", "127.0.0.1",
                                  "--nthreads", "1", "--no-nanny", "--no-dashboard", "--death-timeout", "60",
                                  "--name", name], **env)

    def wait_for_workers(self, n: int) -> None:
        from distributed import Client

        with Client(self.address, timeout=START_TIMEOUT_S) as client:
            client.wait_for_workers(n, timeout=START_TIMEOUT_S)

    def stop(self) -> None:
        for proc in reversed(self.procs):
            proc.terminate()
        for proc in self.procs:
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=30)


@contextlib.contextmanager
def cluster(tmp: Path):
    c = Cluster(tmp)
    try:
        yield c
    finally:
        c.stop()


def _cli_extract(weights: Path, address: str) -> int:
    return main(["extract", "--splits", "train", "--weights", str(weights), "--scheduler", address,
                 "--no-progress"])


@pytest.mark.slow  # ~50 s: a dask scheduler and two workers, the command, then the flow
def test_the_command_and_the_flow_on_an_existing_cluster_equal_a_serial_run(serial, roots, tmp_path):
    weights, serial_store = serial
    with cluster(tmp_path) as c:
        address = c.start_scheduler()
        assert address.startswith("tcp://127.0.0.1:")
        for i in range(2):
            c.start_worker(f"w{i}", FR3D_CACHE=str(roots[1]))
        c.wait_for_workers(2)
        assert _cli_extract(weights, address) == 0
        store = next((roots[1] / "tokens").rglob("*.zarr"))
        assert_same_store(store, serial_store)

        pytest.importorskip("prefect")
        from prefect.testing.utilities import prefect_test_harness

        from flows.tokens import extract_tokens_flow

        shutil.rmtree(store)
        os.environ["PREFECT_HOME"] = str(tmp_path / "prefect_home")
        with prefect_test_harness(server_startup_timeout=START_TIMEOUT_S):
            # one run per store: while another holds it (here this process, as a CLI run would), the
            # deployment's run stops with the one-line error naming the holder
            with hold_lock(store, "token store"), pytest.raises(LockedError, match=f"pid {os.getpid()} on"):
                extract_tokens_flow(split="train", weights=str(weights), scheduler=address)
            out = extract_tokens_flow(split="train", weights=str(weights), scheduler=address)
        assert out["extracted"] == 2 and Path(out["store"]) == store
        assert_same_store(store, serial_store)


@pytest.mark.slow  # ~20 s: a dask cluster, a worker killed and its sequence redone
def test_a_worker_killed_mid_sequence_loses_nothing(serial, roots, tmp_path):
    """Worker ``doomed`` dies with SIGKILL after writing a sequence's spatial tokens, before its flag; the
    sequence goes back to the scheduler, a worker started afterwards writes it again."""
    weights, serial_store = serial
    with cluster(tmp_path) as c:
        address = c.start_scheduler()
        doomed = c.start_worker("doomed", FR3D_CACHE=str(roots[1]), FR3D_FAULT_AT="extract:after-spatial")
        c.wait_for_workers(1)
        rc: list[int] = []
        run = threading.Thread(target=lambda: rc.append(_cli_extract(weights, address)), daemon=True)
        run.start()
        assert doomed.wait(timeout=START_TIMEOUT_S) == -9  # killed where the fault point said
        c.start_worker("survivor", FR3D_CACHE=str(roots[1]))
        run.join(timeout=START_TIMEOUT_S)
        assert not run.is_alive() and rc == [0]
    store = next((roots[1] / "tokens").rglob("*.zarr"))
    assert_same_store(store, serial_store)
