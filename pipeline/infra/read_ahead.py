"""One read-ahead: items of an iterator made in a daemon thread, a bounded number ahead of the consumer.

The extraction decodes a sequence's frames while the teacher runs on the batch before; the training loop
reads the next batches of windows while the current step trains. Both hand an iterator factory to
:class:`ReadAhead` and iterate it.
"""

from __future__ import annotations

import queue
import threading
from typing import Callable, Iterator

_END = object()


class ReadAhead:
    """Iterates ``produce()`` in a daemon thread, at most ``depth`` items ahead of the consumer.

    An exception in the thread is raised, as it was, where the consumer takes the next item; ``close`` stops
    the thread (also one whose items were never taken). With ``threaded=False`` the items are made in the
    caller as it iterates (where a thread would only compete with the consumer for the cores)."""

    def __init__(self, produce: Callable[[], Iterator], depth: int = 2, threaded: bool = True,
                 name: str = "fr3d-read-ahead"):
        self._q: queue.Queue = queue.Queue(maxsize=depth)
        self._closed = threading.Event()
        self._inline = None if threaded else produce
        self._thread = threading.Thread(target=self._run, args=(produce,), name=name, daemon=True)
        if threaded:
            self._thread.start()

    def _put(self, item) -> bool:
        while not self._closed.is_set():
            try:
                self._q.put(item, timeout=0.1)
                return True
            except queue.Full:
                pass
        return False

    def _run(self, produce: Callable[[], Iterator]) -> None:
        try:
            for item in produce():
                if not self._put((None, item)):
                    return
        except BaseException as e:  # noqa: BLE001 - handed to the consumer, raised there
            self._put((e, None))
            return
        self._put((None, _END))

    def __iter__(self) -> Iterator:
        if self._inline is not None:
            yield from self._inline()
            return
        while True:
            err, item = self._q.get()
            if err is not None:
                raise err
            if item is _END:
                return
            yield item

    def close(self) -> None:
        self._closed.set()
        if self._inline is None:
            self._thread.join()
