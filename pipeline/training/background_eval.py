"""Evaluations run in the background at the lowest CPU priority, to fill the record cache while other work runs.

Why: on a few cores the demo's second student trains alone for minutes after the first has finished, and it
gains little from a second core (docs/performance.md, "Training several students at once"). Everything its
evaluation scores besides the students it trains (the baselines, the shipped students) does not depend on
that training, so it can be computed on the idle core meanwhile. Each background evaluation is a process of
its own (``python -m pipeline.stages.evaluate CONFIG.json``) on one torch thread, niced to 19 so that it
takes only what the training leaves; its records land in the record cache (:mod:`pipeline.data.record_cache`), where the
evaluation that follows finds them. A background evaluation that fails costs nothing but time: it is named in
the log and the evaluation after it computes what is missing.
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import tempfile
from dataclasses import asdict, replace
from pathlib import Path

from pipeline.infra.paths import REPO_ROOT

NICE = 19


def _lowest_priority() -> None:
    """In the child, before exec, in a session of its own: nice 19 for the process and for its session's group.
    With the kernel's autogroups (``/proc/sys/kernel/sched_autogroup_enabled``) the scheduler shares the CPU between
    session groups first, so a niced process in an ordinary group still takes a group's full share from the
    training children (each in a session of its own): measured in the demo, three niced evaluations in the demo's
    group took a third of the CPU from the two students until the group itself was niced."""
    os.nice(NICE)
    with contextlib.suppress(OSError):
        Path("/proc/self/autogroup").write_text(str(NICE))


@contextlib.contextmanager
def background_evaluations(cfgs: list, log=print):
    """Start one background evaluation per EvalConfig (tables and report under each one's ``out``; pictures
    and the runtime profile off: they are the foreground's); on leaving, wait for them. Interrupted: they are
    stopped. Yields the processes."""
    procs, files, errs = [], [], []
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    try:
        for cfg in cfgs:
            cfg = replace(cfg, pictures=False, runtime=False, reuse=True)
            with tempfile.NamedTemporaryFile("w", suffix=".json", delete=False) as f:
                json.dump(asdict(cfg), f)
            files.append(f.name)
            # stderr into a file, not a pipe: nobody reads a pipe until the end, and a full one would stall the child
            errs.append(tempfile.TemporaryFile("w+"))
            procs.append(subprocess.Popen([sys.executable, "-m", "pipeline.stages.evaluate", f.name], cwd=REPO_ROOT,
                                          env=env, stdout=subprocess.DEVNULL, stderr=errs[-1], text=True,
                                          start_new_session=True, preexec_fn=_lowest_priority))
            log(f"background evaluation of {', '.join(cfg.splits)} in process {procs[-1].pid} (nice {NICE})")
        yield procs
    except BaseException:
        for p in procs:
            p.terminate()
        raise
    finally:
        for p, cfg, err in zip(procs, cfgs, errs):
            p.wait()
            err.seek(0)
            if p.returncode:
                tail = " | ".join(err.read().strip().splitlines()[-3:])
                log(f"background evaluation of {', '.join(cfg.splits)} ended with exit code {p.returncode}; the "
                    f"evaluation after it computes what is missing ({tail})")
        for err in errs:
            err.close()
        for name in files:
            with contextlib.suppress(OSError):
                os.unlink(name)
