"""The fault suite: kill points and bad inputs, counted at the end of the run.

Mark each case ``@pytest.mark.kill_point(stage, where)`` (a process killed with SIGKILL at ``where`` of
``stage``, then rerun and compared with an uninterrupted run) or ``@pytest.mark.bad_input(name)`` (a bad file or
setting, the one-line message it must give, earlier outputs intact). Cases too slow for CI also carry
``@pytest.mark.exhaustive``: they run only with ``FR3D_FAULTS=full``.
"""

from __future__ import annotations

import os
from collections import Counter

import pytest

_outcomes: dict[str, Counter] = {"kill_point": Counter(), "bad_input": Counter()}


def pytest_collection_modifyitems(config, items):
    full = os.environ.get("FR3D_FAULTS") == "full"
    skip = pytest.mark.skip(reason="exhaustive fault case: run with FR3D_FAULTS=full")
    for item in items:
        if item.get_closest_marker("exhaustive") and not full:
            item.add_marker(skip)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    if report.when != "call" and not (report.when == "setup" and report.skipped):
        return
    for kind, counts in _outcomes.items():
        mark = item.get_closest_marker(kind)
        if mark is not None:
            label = "/".join(str(a) for a in mark.args) or item.name
            counts[(report.outcome, mark.args[0] if mark.args else label)] += 1


def pytest_terminal_summary(terminalreporter):
    if not any(_outcomes.values()):
        return
    tr = terminalreporter
    tr.section("fault suite")
    for kind, counts in _outcomes.items():
        by_outcome = Counter()
        by_stage = Counter()
        for (outcome, stage), n in counts.items():
            by_outcome[outcome] += n
            if outcome == "passed":
                by_stage[stage] += n
        # kill points are counted per stage; bad inputs are each their own case, so only their number
        stages = f" (passed per stage: {', '.join(f'{s} {n}' for s, n in sorted(by_stage.items()))})" \
            if kind == "kill_point" and by_stage else ""
        tr.write_line(f"{kind}: {by_outcome['passed']} passed, {by_outcome['failed']} failed, "
                      f"{by_outcome['skipped']} skipped{stages}")
