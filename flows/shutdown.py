"""Stop a process's temporary Prefect server in order and quietly (the end of ``fr3d demo`` and of a test run).

A flow run with no ``PREFECT_API_URL`` starts a temporary server, which Prefect stops from ``atexit``. At that
point its event service is still flushing ("Still processing items"), the stop notice follows the command's
own last lines, and under pytest the console handler writes to a capture stream that is already closed
(``--- Logging error --- ValueError: I/O operation on closed file``). Draining the log and event services
first, then stopping the server while the streams are open, ends the output clean.
"""

from __future__ import annotations

import logging
import sys


def stop_temporary_server(timeout: float = 10.0) -> bool:
    """Drain Prefect's background services, then stop the temporary server; False if none was running."""
    module = sys.modules.get("prefect.server.api.server")
    if module is None:  # Prefect never started a server in this process: nothing to stop, nothing to import
        return False
    # The default (port None) instance is the one flow runs start; asking for it does not start one.
    server = module.SubprocessASGIServer()
    if not server.running:
        return False
    from prefect.events.worker import EventsWorker
    from prefect.logging.handlers import APILogWorker

    previous = logging.root.manager.disable
    logging.disable(logging.WARNING)  # the drain's progress notices and the stop notice say nothing to a user
    try:
        APILogWorker.drain_all(timeout=timeout)
        EventsWorker.drain_all(timeout=timeout)
        server.stop()
    finally:
        logging.disable(previous)
    return True
