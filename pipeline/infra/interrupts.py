"""Stopping a long stage on purpose: ctrl-C (SIGINT) and SIGTERM become :class:`Interrupted`.

A stage that can resume catches the stop where its state is whole (a trainer after its last completed
step; :func:`signals_held` defers a stop past an optimiser update or a checkpoint write), keeps what it has (a checkpoint), and raises :class:`Interrupted` with a message that says where
it stopped and how to go on. The ``fr3d`` command prints that message as one line and exits with 2.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator


class Interrupted(Exception):
    """The user stopped a stage; the message says what was kept and how to resume."""


@contextlib.contextmanager
def sigterm_as_interrupt():
    """Within the block, SIGTERM raises KeyboardInterrupt in the main thread like ctrl-C does, so one
    handler covers both (a no-op outside the main thread, where signals cannot be handled)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise KeyboardInterrupt(f"signal {signum}")

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


@contextlib.contextmanager
def signals_held() -> Iterator[None]:
    """Within the block a ctrl-C (or a SIGTERM turned into one) waits for the block's end, so an optimiser
    update, the record of its step or a checkpoint is never left half done."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    held = {s: h for s in (signal.SIGINT, signal.SIGTERM) if callable(h := signal.getsignal(s))}
    caught: list[int] = []
    for s in held:
        signal.signal(s, lambda signum, frame: caught.append(signum))
    try:
        yield
    finally:
        for s, h in held.items():
            signal.signal(s, h)
    if caught:
        held[caught[0]](caught[0], None)  # the usual handler: raises KeyboardInterrupt
