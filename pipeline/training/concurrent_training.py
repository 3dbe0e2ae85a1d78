"""Several student runs at the same time, one process each, the machine's cores shared out between them.

Why: on a few CPU cores the tiny students' steps do not use a second thread (the same 40 A2 steps took 67.0 s
on one torch thread and 64.4 s on two, docs/performance.md "Training several students at once"), so two runs
side by side on one thread each finish in about the time of the longer one. Each process is
``python -m pipeline.stages.train_student --config run.json`` (the entry point torchrun launches too), so a run trained
here is the same run, same folder, resumable the same way, as one trained alone; ``threads`` is placement, not
part of the run's key.

When the last run is left with nothing waiting, it is told (SIGUSR1) to take every core: the ship's A6, trained
with the rollout loss ``all``, does use a second thread (3.9 s a step on two, 5.6 s on one).

The children's messages come back through ``log`` with the variant in front; one progress bar counts the steps
of all of them from their ``loss.csv``. Ctrl-C or SIGTERM reaches every child (each stops after its current
step with a checkpoint); a child that fails is named once the others have finished.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

from pipeline.infra.interrupts import Interrupted, sigterm_as_interrupt
from pipeline.infra.machine import usable_cores
from pipeline.infra.paths import REPO_ROOT
from pipeline.training.training_run import MetricsLog

POLL_S = 2.0  # seconds between looks at the children's loss.csv


@dataclass
class _Child:
    variant: str
    run: Path
    steps: int
    proc: subprocess.Popen
    config: str
    stdout: list[str]
    readers: list[threading.Thread]
    grown: threading.Event
    chosen: bool  # its threads were chosen here (not named by its config), so it may take more

    def done_steps(self) -> int:
        rows = MetricsLog.read(self.run / "loss.csv") if (self.run / "loss.csv").exists() else []
        return int(rows[-1]["step"]) if rows else 0


def threads_each(n_runs: int) -> int:
    """Torch threads per run when ``n_runs`` share this machine's cores."""
    return max(1, usable_cores() // max(1, n_runs))


GREW = "now on "  # how a child's message that it took every core begins (pipeline.stages.train_student._take_every_core)


def _forward(stream, prefix: str, sink, grown: threading.Event | None = None) -> None:
    for line in iter(stream.readline, ""):
        if grown is not None and line.startswith(GREW):
            grown.set()
        sink(prefix + line.rstrip("\n"))
    stream.close()


def _ignore_usr1() -> None:  # in the child before exec: a SIGUSR1 before its handler exists must not kill it
    signal.signal(signal.SIGUSR1, signal.SIG_IGN)


def config_file(cfg) -> str:
    """A temporary JSON file of ``cfg`` (a StudentTrainConfig) for the entry point
    ``python -m pipeline.stages.train_student --config`` (the caller removes it)."""
    with tempfile.NamedTemporaryFile("w", suffix=".json", delete=False) as f:
        json.dump({"config": asdict(cfg)}, f)
    return f.name


def _start(cfg, run: Path, threads: int, log) -> _Child:
    chosen = not cfg.threads
    cfg = replace(cfg, threads=cfg.threads or threads)
    config = config_file(cfg)
    env = {**os.environ, "OMP_NUM_THREADS": str(cfg.threads), "MKL_NUM_THREADS": str(cfg.threads)}
    # A session of its own: a ctrl-C at the terminal reaches the parent only, which passes one SIGTERM on (a
    # second signal could cut a child's last checkpoint short).
    proc = subprocess.Popen([sys.executable, "-m", "pipeline.stages.train_student", "--config", config, "--no-progress"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO_ROOT, env=env,
                            start_new_session=True, preexec_fn=_ignore_usr1 if hasattr(signal, "SIGUSR1") else None)
    stdout: list[str] = []
    grown = threading.Event()
    readers = [threading.Thread(target=_forward, args=(proc.stderr, f"{cfg.variant}: ", log, grown), daemon=True),
               threading.Thread(target=_forward, args=(proc.stdout, "", stdout.append), daemon=True)]
    for t in readers:
        t.start()
    log(f"{cfg.variant}: training in process {proc.pid} on {cfg.threads} thread(s), run {run}")
    return _Child(cfg.variant, run, cfg.steps, proc, config, stdout, readers, grown, chosen)


def _grow(child: _Child) -> None:
    """Tell a run that it is the last one: it then sets torch's threads to every core (SIGUSR1, sent again at
    every poll until the child says so: it ignores the signal until its handler is in place)."""
    if hasattr(signal, "SIGUSR1") and child.chosen and threads_each(1) > 1 and not child.grown.is_set():
        with contextlib.suppress(ProcessLookupError):
            child.proc.send_signal(signal.SIGUSR1)


def _finish(child: _Child, log) -> dict | None:
    """The finished child's summary, or None (logged with its exit code and signal) when it failed."""
    child.proc.wait()
    for t in child.readers:
        t.join()
    with contextlib.suppress(OSError):
        os.unlink(child.config)
    rc = child.proc.returncode
    if rc or not child.stdout:
        log(f"{child.variant}: its process ended with exit code {rc}" + (f" ({signal.Signals(-rc).name})" if rc < 0 else ""))
        return None
    return json.loads(child.stdout[-1])


def train_at_once(planned: list[tuple], at_once: int, progress: bool = True, log=print) -> list[dict]:
    """Train ``planned`` runs, (config, run folder) pairs, up to ``at_once`` at a time, each in its own process
    with ``threads_each(at_once)`` torch threads unless its config names them; returns each run's summary, in
    the order given.

    Raises:
        RuntimeError: naming every run that failed (after the others have finished).
    """
    from tqdm.auto import tqdm

    threads = threads_each(min(at_once, len(planned)))
    waiting = list(range(len(planned)))
    running: dict[int, _Child] = {}
    results: dict[int, dict | None] = {}
    bar = tqdm(total=sum(c.steps for c, _ in planned), desc="train-student " + " ".join(c.variant for c, _ in planned),
               unit="step", disable=not progress)
    try:
        with sigterm_as_interrupt():
            while waiting or running:
                while waiting and len(running) < at_once:
                    i = waiting.pop(0)
                    running[i] = _start(*planned[i], threads, log)
                time.sleep(POLL_S)
                for i in [i for i, c in running.items() if c.proc.poll() is not None]:
                    results[i] = _finish(running.pop(i), log)
                if results and not waiting and len(running) == 1:  # the last run takes every core
                    _grow(next(iter(running.values())))
                bar.n = sum(planned[i][0].steps for i in results) + sum(c.done_steps() for c in running.values())
                bar.refresh()
    except BaseException as e:
        for c in running.values():  # each child checkpoints its last step and stops
            with contextlib.suppress(ProcessLookupError):
                c.proc.send_signal(signal.SIGTERM)
        for c in running.values():
            _finish(c, lambda *_: None)  # stopped on purpose: their exit codes say nothing new
        if isinstance(e, KeyboardInterrupt):
            raise Interrupted(f"stopped: {', '.join(c.variant for c in running.values())} kept a checkpoint of "
                              "the last step; the same command resumes") from None
        raise
    finally:
        bar.close()
    failed = [planned[i][0].variant for i, r in sorted(results.items()) if r is None]
    if failed:
        raise RuntimeError(f"training failed for {', '.join(failed)}; the messages of each are above, "
                           "prefixed with its variant")
    return [results[i] for i in range(len(planned))]
