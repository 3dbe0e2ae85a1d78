"""Atomic writes: build beside the target, then rename over it, so readers never see half a file.

A process killed inside :func:`atomic_path` leaves at most a temporary (``.<name>.<random>.tmp``) or, while a
folder is being replaced, the old folder moved aside (``.<name>.old``). A stage that holds its folder's lock
calls :func:`sweep_temporaries` before writing, so a rerun after a crash leaves exactly the files an
uninterrupted run would.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

from pipeline.infra.faults import fault_point

TMP_SUFFIX = ".tmp"
OLD_SUFFIX = ".old"


@contextlib.contextmanager
def atomic_path(target: Path, fault: str | None = None) -> Iterator[Path]:
    """Yield a temporary path in the target's folder; on success rename it onto ``target``.

    Works for files and folders. On an exception the temporary is removed and ``target`` is untouched.
    ``fault`` names the fault-suite kill points of this write (``pipeline.infra.faults``): ``<fault>-before-rename``
    once the temporary is whole, and ``<fault>-moved-aside`` between the two renames of a folder replacement.
    """
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=TMP_SUFFIX, dir=target.parent))
    tmp.rmdir()  # the caller decides whether it is a file or a folder
    try:
        yield tmp
        if fault:
            fault_point(f"{fault}-before-rename")
        if target.is_dir() and not target.is_symlink():
            # A folder cannot be replaced by rename in one step: move the old one aside first.
            old = _old_of(target)
            if old.exists():
                shutil.rmtree(old)
            os.rename(target, old)
            if fault:
                fault_point(f"{fault}-moved-aside")
            os.rename(tmp, target)
            shutil.rmtree(old)
        else:
            os.replace(tmp, target)
    except OSError as e:
        if e.filename is None:  # e.g. pyarrow's ENOSPC names no file: name the target
            e.filename = str(target)
        raise
    finally:
        if tmp.is_dir():
            shutil.rmtree(tmp, ignore_errors=True)
        elif tmp.exists():
            tmp.unlink()


def _old_of(target: Path) -> Path:
    return target.with_name(f".{target.name}{OLD_SUFFIX}")


def sweep_temporaries(folder: Path) -> list[str]:
    """Clean up after writes into ``folder`` that a crash cut short; returns the names handled.

    Temporaries are removed; a folder moved aside whose replacement never arrived is put back (it was whole),
    one whose replacement did arrive is removed. Only safe while no other process writes there: call it under
    the folder's lock (``pipeline.infra.locks``).
    """
    folder = Path(folder)
    if not folder.is_dir():
        return []
    done = []
    for p in sorted(folder.iterdir()):
        if not p.name.startswith("."):
            continue
        if p.name.endswith(TMP_SUFFIX):
            shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()
        elif p.name.endswith(OLD_SUFFIX) and p.is_dir():
            target = folder / p.name[1:-len(OLD_SUFFIX)]
            if target.exists():
                shutil.rmtree(p)
            else:
                os.rename(p, target)
        else:
            continue
        done.append(p.name)
    return done


def write_json(path: Path, obj, fault: str | None = None) -> None:
    """Write JSON atomically (``fault``: kill points of the write, as for :func:`atomic_path`)."""
    with atomic_path(Path(path), fault) as tmp:
        tmp.write_text(json.dumps(obj, indent=2, sort_keys=True) + "\n")


def read_json(path: Path):
    return json.loads(Path(path).read_text())
