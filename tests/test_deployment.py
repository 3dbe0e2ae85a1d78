"""End to end: a local Prefect server serves the deployments; `prefect deployment run` extracts tokens."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

import cache_schema.token_store as TS
from pipeline.ingest import ingest_frames
from tests.factories import micro_teacher_file

BIN = Path(sys.executable).parent


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_health(url: str, timeout: float = 90.0) -> None:
    t0 = time.time()
    while time.time() - t0 < timeout:
        try:
            with urllib.request.urlopen(url, timeout=2) as r:
                if r.status == 200:
                    return
        except OSError:
            time.sleep(0.5)
    raise TimeoutError(f"Prefect server at {url} not healthy after {timeout} s")


@pytest.mark.slow
def test_extract_tokens_deployment_end_to_end(tiny_world_copy, roots, tmp_path):
    ingest_frames("synthetic", splits=["val"], log=lambda *_: None)
    weights = micro_teacher_file(tmp_path / "micro.safetensors")
    port = _free_port()
    api = f"http://127.0.0.1:{port}/api"
    env = {**os.environ, "PREFECT_HOME": str(tmp_path / "prefect"), "PREFECT_SERVER_UI_ENABLED": "false",
           "PREFECT_SERVER_ANALYTICS_ENABLED": "false", "DO_NOT_TRACK": "1", "PYTHONPATH": os.getcwd()}
    env.pop("PREFECT_API_URL", None)
    server = subprocess.Popen([str(BIN / "prefect"), "server", "start", "--host", "127.0.0.1", "--port", str(port),
                               "--no-ui"], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    served = None
    try:
        _wait_health(f"{api}/health")
        env_api = {**env, "PREFECT_API_URL": api, "PREFECT_RUNNER_POLL_FREQUENCY": "1"}
        served = subprocess.Popen([sys.executable, "-m", "flows.serve"], env=env_api,
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        # the deployment exists once the runner has registered it
        for _ in range(60):
            ls = subprocess.run([str(BIN / "prefect"), "deployment", "ls"], env=env_api, capture_output=True, text=True)
            if "extract-tokens/default" in ls.stdout:
                break
            time.sleep(1)
        run = subprocess.run(
            [str(BIN / "prefect"), "deployment", "run", "extract-tokens/default", "--param", "split=val",
             "--param", f"weights={weights}", "--param", "workers=1", "--watch", "--watch-interval", "1",
             "--watch-timeout", "240"],
            env=env_api, capture_output=True, text=True, timeout=300,
        )
        assert run.returncode == 0, run.stdout + run.stderr
        stores = list((roots[1] / "tokens" / "synthetic" / "val").glob("*/*.zarr"))
        assert len(stores) == 1
        attrs = TS.validate_token_store(stores[0])
        assert attrs["teacher_preset"] == "cut3r-micro"
    finally:
        for p in (served, server):
            if p is not None:
                p.terminate()
                try:
                    p.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    p.kill()
