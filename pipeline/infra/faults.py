"""Kill points for the fault suite: a stage dies with SIGKILL exactly where a test asks it to.

A stage calls ``fault_point("<stage>:<point>")`` at each place where a crash would be interesting (after a
sequence is written, between the steps of a finalisation, ...). Normally that is a no-op costing one
environment lookup. A test sets ``FR3D_FAULT_AT`` to name one point, and the process kills itself there with
SIGKILL (no ``finally``, no atexit, no flush: what a power cut or the OOM killer does)::

    FR3D_FAULT_AT=extract:after-sequence        # die at the first hit of extract:after-sequence
    FR3D_FAULT_AT=extract:after-sequence:2      # die at the 2nd hit (hits are counted per process)
    FR3D_FAULT_AT=extract:after-sequence:2,train:after-checkpoint   # several points, comma-separated

Names are ``<stage>:<point>`` (lower case, dashes), e.g. ``extract:pose-copied``, ``render:after-frame``,
``ingest:before-rename``, ``train:after-checkpoint``, ``evaluate:after-window``; the optional ``:<n>`` in
``FR3D_FAULT_AT`` counts hits from 1. The rerun after the kill is the real test: it must equal an
uninterrupted run. Dask workers and torchrun ranks inherit the environment, so a point fires in whichever
process reaches it (counted in that process).
"""

from __future__ import annotations

import os
import signal
from collections import Counter

ENV = "FR3D_FAULT_AT"

_hits: Counter[str] = Counter()


def _armed(spec: str) -> dict[str, int]:
    """``"a:b:2,c:d"`` -> ``{"a:b": 2, "c:d": 1}``: which points kill, and at which hit."""
    points: dict[str, int] = {}
    for item in filter(None, (s.strip() for s in spec.split(","))):
        head, _, last = item.rpartition(":")
        if head and last.isdigit():
            points[head] = int(last)
        else:
            points[item] = 1
    return points


def fault_point(name: str) -> None:
    """Kill this process with SIGKILL if ``FR3D_FAULT_AT`` names ``name`` and this is the chosen hit.

    ``name`` is ``"<stage>:<point>"``. A no-op when the variable is unset, which is always the case
    outside the fault suite.
    """
    spec = os.environ.get(ENV)
    if not spec:
        return
    at = _armed(spec).get(name)
    if at is None:
        return
    _hits[name] += 1
    if _hits[name] == at:
        os.kill(os.getpid(), signal.SIGKILL)
