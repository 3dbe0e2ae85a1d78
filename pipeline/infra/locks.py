"""One writer at a time for a store or a run folder: a lock file made with O_EXCL.

``with hold_lock(path, "token store"): ...`` creates ``<path>.lock`` beside ``path`` (a store, a run folder,
a file) atomically, writing the holder's pid, host and start time into it, and removes it on leaving the
block. A second writer sees the file and either waits up to ``wait`` seconds for it to go or fails at once
with one line naming the holder::

    cache/tokens/.../144x224-q8-groups.zarr: token store is being written by pid 4242 on host-a since 2026-12-15T10:02:11Z
    (another fr3d run); wait for it, or remove cache/tokens/.../144x224-q8-groups.zarr.lock if that process is gone

A lock whose holder is gone (same host, pid not alive, or a pid reused by a process started after the lock)
is stale and is taken over silently: a kill -9 never leaves a store locked for good. A lock from another
host cannot be checked and is honoured; the message says which file to remove. The lock lives beside the
target, not inside it, so deleting or renaming the target (``--overwrite``, atomic renames) under the lock
is fine.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import json
import os
import socket
import time
from collections.abc import Iterator
from pathlib import Path

from cache_schema.errors import ValidationError

POLL_S = 0.2


class LockedError(ValidationError):
    """Another live process holds the lock."""


def lock_path(path: str | os.PathLike) -> Path:
    """The lock file of a target: ``<target>.lock`` in the same folder."""
    path = Path(path)
    return path.with_name(path.name + ".lock")


def _proc_start(pid: int) -> float | None:
    """Start time of a process in seconds since the epoch (Linux /proc), None where it cannot be read;
    0.0 for a zombie (killed, not reaped yet: it holds nothing, though its pid still answers)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        if fields[0] == "Z":
            return 0.0
        ticks = int(fields[19])
        boot = next(float(line.split()[1]) for line in Path("/proc/stat").read_text().splitlines()
                    if line.startswith("btime"))
        return boot + ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError, StopIteration):
        return None


def _alive(holder: dict) -> bool:
    """Whether the process that wrote a lock may still hold it (a lock from another host: assume so)."""
    if holder.get("fresh") or holder.get("host") != socket.gethostname():
        return True
    pid = int(holder.get("pid", -1))
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # alive, owned by another user
    started = _proc_start(pid)
    if started == 0.0:
        return False  # a zombie, e.g. a torchrun rank killed and not reaped yet by its agent
    # A pid reused by a process started after the lock was taken is not the holder (1 s of clock slack).
    return started is None or started <= float(holder.get("started", 0)) + 1.0


def _read_holder(lock: Path) -> dict | None:
    """The lock's content; None if it vanished. A half-written lock (a kill between create and write)
    reads as an empty holder, treated as stale once it is older than a few seconds."""
    try:
        text = lock.read_text()
        mtime = lock.stat().st_mtime
    except FileNotFoundError:
        return None
    try:
        holder = json.loads(text)
        return holder if isinstance(holder, dict) else {}
    except ValueError:
        return {} if time.time() - mtime > 5 else {"fresh": True, "since": "a moment ago"}


def _try_create(lock: Path, what: str) -> bool:
    me = {"pid": os.getpid(), "host": socket.gethostname(), "started": _proc_start(os.getpid()) or time.time(),
          "since": dt.datetime.now(dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"), "what": what}
    try:
        fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
    except FileExistsError:
        return False
    with os.fdopen(fd, "w") as f:
        f.write(json.dumps(me))
    return True


def _message(target: Path, what: str, holder: dict) -> str:
    return (f"{what} is being written by pid {holder.get('pid', '?')} on {holder.get('host', '?')} since "
            f"{holder.get('since', '?')} (another fr3d run); wait for it, or remove {lock_path(target)} "
            f"if that process is gone")


def acquire(path: str | os.PathLike, what: str, wait: float = 0) -> Path:
    """Take the lock of ``path`` (see :func:`hold_lock`); returns the lock file. Caller releases it."""
    target = Path(path)
    lock = lock_path(target)
    lock.parent.mkdir(parents=True, exist_ok=True)
    deadline = time.monotonic() + wait
    while True:
        if _try_create(lock, what):
            return lock
        holder = _read_holder(lock)
        if holder is not None and not _alive(holder):
            _break_stale(lock, holder)
            continue
        if holder is not None and time.monotonic() >= deadline:
            raise LockedError(str(target), _message(target, what, holder))
        time.sleep(POLL_S)


def _break_stale(lock: Path, holder: dict) -> None:
    """Remove a stale lock. It is renamed away first and checked: if another process broke it and took the
    lock in between, the file renamed is that live lock, and it is put back (``link`` fails if a third
    process has taken the name meanwhile; that one then holds it)."""
    stale = lock.with_name(f"{lock.name}.stale.{os.getpid()}")
    try:
        os.rename(lock, stale)
    except FileNotFoundError:
        return
    if _read_holder(stale) != holder:
        with contextlib.suppress(FileExistsError):
            os.link(stale, lock)
    stale.unlink()


def release(lock: Path) -> None:
    """Remove a lock this process holds (a lock taken over by someone else is left alone)."""
    holder = _read_holder(lock)
    if holder and holder.get("pid") == os.getpid() and holder.get("host") == socket.gethostname():
        with contextlib.suppress(FileNotFoundError):
            lock.unlink()


@contextlib.contextmanager
def hold_lock(path: str | os.PathLike, what: str, wait: float = 0) -> Iterator[Path]:
    """Hold the lock of ``path`` (a store, run folder or file) for the block; ``what`` names it in messages.

    ``wait``: seconds to wait for another holder to finish (0: fail at once). Raises :class:`LockedError`
    (a :class:`ValidationError`, one line naming the holder's pid, host and start time) when a live
    process still holds it. Not re-entrant: a process that already holds the lock must not take it again.
    """
    lock = acquire(path, what, wait)
    try:
        yield lock
    finally:
        release(lock)
