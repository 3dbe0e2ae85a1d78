"""End to end as a user runs it: `make serve` serves the deployments, `prefect deployment run` extracts tokens,
`make serve-stop` returns once both processes have exited."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

import cache_schema.token_store as TS
from pipeline.stages.ingest import ingest_frames
from tests.factories import micro_teacher_file

REPO = Path(__file__).resolve().parents[1]
VENV = Path(sys.prefix)
BIN = VENV / "bin"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _make(target: str, env: dict, timeout: float, **make_vars: str) -> subprocess.CompletedProcess:
    """``make TARGET`` in the repository with this interpreter's venv, never rebuilding it (``-o`` its stamp)."""
    stamp = f"{VENV}/.installed"
    args = ["make", "-s", "-C", str(REPO), "-o", stamp, f"VENV={VENV}", *(f"{k}={v}" for k, v in make_vars.items())]
    return subprocess.run([*args, target], env=env, capture_output=True, text=True, timeout=timeout, check=False)


def _running(pid: int) -> bool:
    try:
        return psutil.Process(pid).status() != psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return False


def _served_names() -> set[str]:
    from flows.serve import deployments

    return {f"{d.flow_name}/{d.name}" for d in deployments()}


def test_readme_lists_the_deployments_as_served():
    readme = (REPO / "README.md").read_text()
    section = readme.split("### Deployments", 1)[1].split("\n### ", 1)[0]
    listed = set(re.findall(r"`([a-z-]+/default)`", section.split("Then:", 1)[0]))
    assert listed == _served_names()


@pytest.mark.slow
def test_extract_tokens_deployment_end_to_end(tiny_world_copy, roots, tmp_path):
    ingest_frames("synthetic", splits=["val"], log=lambda *_: None)
    weights = micro_teacher_file(tmp_path / "micro.safetensors")
    home, port = tmp_path / "prefect", _free_port()
    api = f"http://127.0.0.1:{port}/api"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    env.pop("PREFECT_API_URL", None)
    env_api = {**env, "PREFECT_API_URL": api}
    pids: list[int] = []
    try:
        serve = _make("serve", env, timeout=180, PREFECT_HOME=home, PREFECT_PORT=port)
        pids = [int((home / f"{name}.pid").read_text()) for name in ("serve", "server")]
        assert serve.returncode == 0, serve.stdout + serve.stderr
        # every deployment exists once the runner has registered them
        wanted, ls = _served_names(), None
        for _ in range(90):
            ls = subprocess.run([str(BIN / "prefect"), "deployment", "ls"], env=env_api, capture_output=True,
                                text=True, check=False)
            if all(name in ls.stdout for name in wanted):
                break
            time.sleep(1)
        assert all(name in ls.stdout for name in wanted), ls.stdout + ls.stderr
        run = subprocess.run(
            [str(BIN / "prefect"), "deployment", "run", "extract-tokens/default", "--param", "split=val",
             "--param", f"weights={weights}", "--param", "workers=1", "--watch", "--watch-interval", "1",
             "--watch-timeout", "240"],
            env=env_api, capture_output=True, text=True, timeout=300, check=False,
        )
        assert run.returncode == 0, run.stdout + run.stderr
        stores = list((roots[1] / "tokens" / "synthetic" / "val").glob("*/*.zarr"))
        assert len(stores) == 1
        attrs = TS.validate_token_store(stores[0])
        assert attrs["teacher_preset"] == "cut3r-micro"

        # After a run, stopping the server before the runner has exited left the runner retrying its
        # "pause deployments" calls for over a minute, while serve-stop had long returned.
        t0 = time.monotonic()
        stop = _make("serve-stop", env, timeout=240, PREFECT_HOME=home)
        print(f"make serve-stop: {time.monotonic() - t0:.1f} s")
        assert stop.returncode == 0, stop.stdout + stop.stderr
        assert [pid for pid in pids if _running(pid)] == []
        assert not (home / "serve.pid").exists() and not (home / "server.pid").exists()
    finally:
        for pid in pids:
            if _running(pid):
                os.kill(pid, signal.SIGKILL)
