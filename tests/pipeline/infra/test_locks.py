"""One writer at a time (``pipeline.infra.locks``): a held lock is a one-line error naming its holder, a wait ends
when the holder lets go, and a lock whose holder is gone (exited, or killed and not reaped) is taken over."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import threading
import time

import pytest

from cache_schema.errors import ValidationError
from pipeline.infra.locks import LockedError, hold_lock, lock_path


def test_a_held_lock_names_its_holder_in_one_line(tmp_path):
    target = tmp_path / "run"
    with hold_lock(target, "training run") as lock:
        assert lock == lock_path(target) and json.loads(lock.read_text())["pid"] == os.getpid()
        with pytest.raises(LockedError) as e:
            with hold_lock(target, "training run"):
                pass
    msg = str(e.value)
    assert isinstance(e.value, ValidationError) and "\n" not in msg
    assert msg.startswith(f"{target}: training run is being written by pid {os.getpid()} on {socket.gethostname()}")
    assert f"remove {lock_path(target)} if that process is gone" in msg
    assert not lock_path(target).exists()  # released on leaving the block


def test_a_waiting_writer_gets_the_lock_when_the_holder_lets_go(tmp_path):
    target = tmp_path / "store.zarr"
    held, release = threading.Event(), threading.Event()

    def holder():
        with hold_lock(target, "token store"):
            held.set()
            release.wait(10)

    t = threading.Thread(target=holder)
    t.start()
    held.wait(10)
    threading.Timer(0.5, release.set).start()
    t0 = time.monotonic()
    with hold_lock(target, "token store", wait=10):
        assert time.monotonic() - t0 >= 0.4
    t.join(10)


def _write_lock(target, pid: int, host: str | None = None, started: float = 0.0):
    lock_path(target).write_text(json.dumps({"pid": pid, "host": host or socket.gethostname(),
                                             "started": started, "since": "2026-01-01T00:00:00Z"}))


def test_the_lock_of_an_exited_or_unreaped_process_is_taken_over(tmp_path):
    target = tmp_path / "store.zarr"
    gone = subprocess.Popen(["sleep", "0"])
    gone.wait()
    _write_lock(target, gone.pid)
    with hold_lock(target, "token store"):
        assert json.loads(lock_path(target).read_text())["pid"] == os.getpid()
    zombie = subprocess.Popen(["sleep", "0"])  # exits at once; not reaped until wait(): a zombie
    deadline = time.monotonic() + 10
    while open(f"/proc/{zombie.pid}/stat").read().rsplit(")", 1)[1].split()[0] != "Z":
        assert time.monotonic() < deadline
        time.sleep(0.05)
    _write_lock(target, zombie.pid, started=time.time())
    with hold_lock(target, "token store"):
        pass
    zombie.wait()


def test_a_lock_from_another_host_or_a_live_process_is_honoured(tmp_path):
    target = tmp_path / "store.zarr"
    _write_lock(target, 1, host="other-host")
    with pytest.raises(LockedError, match="pid 1 on other-host"):
        with hold_lock(target, "token store"):
            pass
    live = subprocess.Popen(["sleep", "30"])
    try:
        _write_lock(target, live.pid, started=time.time())
        with pytest.raises(LockedError, match=f"pid {live.pid} on "):
            with hold_lock(target, "token store", wait=0.3):
                pass
    finally:
        live.kill()
        live.wait()
