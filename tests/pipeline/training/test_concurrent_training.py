"""Several variants trained at the same time (``train_variants(at_once=N)``, ``fr3d train-student --at-once N``):
the same runs as trained one after another, failures named, a stop keeps every run's checkpoint."""

from __future__ import annotations

import contextlib
import json
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import torch

from fr3d_core.student.checkpoint import load_student
from pipeline.stages import train_student as ts
from pipeline.training import student_runs as runs
from pipeline.training.concurrent_training import threads_each
from pipeline.infra.machine import usable_cores
from pipeline.training.training_run import MetricsLog, last_checkpoint
from tests.factories import fake_token_store, TINY_STUDENT as TINY

ROOT = Path(__file__).resolve().parents[3]


def _fields(stores, out, **kw):
    return {"train": tuple(str(s) for s in stores), "model_overrides": TINY, "steps": 4, "batch": 4,
            "max_horizon": 3, "frame_stride": 1, "log_every": 1, "checkpoint_every": 2, "threads": 1,
            "out": str(out), **kw}


@pytest.mark.slow  # ~12 s: four runs of 10 steps
def test_variants_trained_at_once_are_the_runs_trained_one_after_another(stores, tmp_path):
    # 10 steps: the loop's first log line (every 10 rows), which must come back through the launcher
    one_by_one = ts.train_variants(["A2", "A6"], "demo", overrides=_fields(stores, tmp_path / "seq", steps=10),
                                   progress=False, log=lambda *_: None)
    lines: list[str] = []
    at_once = ts.train_variants(["A2", "A6"], "demo", overrides=_fields(stores, tmp_path / "par", steps=10),
                                at_once=2, progress=False, log=lines.append)
    assert [r["variant"] for r in at_once] == ["A2", "A6"]
    for a, b in zip(one_by_one, at_once):
        assert Path(a["run"]).relative_to(tmp_path / "seq") == Path(b["run"]).relative_to(tmp_path / "par")
        wa, wb = load_student(a["weights"])[0].state_dict(), load_student(b["weights"])[0].state_dict()
        assert all(torch.equal(wa[k], wb[k]) for k in wa)
        assert [r["loss"] for r in MetricsLog.read(Path(a["run"]) / "loss.csv")] == \
               [r["loss"] for r in MetricsLog.read(Path(b["run"]) / "loss.csv")]
    # each child's messages come back with its variant in front, and both were started before either ended
    started = [i for i, x in enumerate(lines) if re.match(r"A[26]: training in process \d+ on 1 thread", x)]
    assert started == [0, 1]
    assert {v: [x for x in lines if x.startswith(f"{v}: step 10/10: loss ")] != [] for v in ("A2", "A6")} == \
        {"A2": True, "A6": True}
    again = ts.train_variants(["A2", "A6"], "demo", overrides=_fields(stores, tmp_path / "par", steps=10), at_once=2,
                              progress=False, log=lambda *_: None)
    assert [r.get("skipped") for r in again] == [True, True]


@pytest.mark.slow  # ~10 s: a process per variant
def test_a_failing_variant_is_named_and_the_others_still_finish(stores, tmp_path):
    from pipeline.infra.locks import hold_lock

    fields = _fields(stores, tmp_path / "par")
    lines: list[str] = []
    # A6's run is held by another writer, so its process fails; A2's trains to the end
    with hold_lock(runs.planned_run(runs.schedule_config("A6", "demo", **fields)), "student training run"), \
            pytest.raises(RuntimeError, match=r"training failed for A6; the messages of each are above"):
        ts.train_variants(["A2", "A6"], "demo", overrides=fields, at_once=2, progress=False, log=lines.append)
    assert any(x.startswith("A6: ") and "LockedError" in x or "held" in x for x in lines), lines
    assert "A6: its process ended with exit code 1" in lines, lines
    a2 = runs.finished_run(runs.schedule_config("A2", "demo", **fields))
    assert a2 is not None and a2.exists()


def test_at_once_and_several_ranks_are_refused_together(stores, tmp_path):
    with pytest.raises(ValueError, match="at_once=2.*nproc=2"):
        ts.train_variants(["A2", "A6"], "demo", overrides=_fields(stores, tmp_path), at_once=2, nproc=2)


def test_the_cores_are_shared_out():
    assert threads_each(1) == usable_cores()
    assert threads_each(2) == max(1, usable_cores() // 2)
    assert threads_each(10 * usable_cores()) == 1


def _run_until(cmd, ready, timeout=120) -> tuple[list[str], int]:
    """Start ``cmd``, SIGTERM it once ``ready(lines)`` holds; its output lines and exit code."""
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(iter(proc.stdout.readline, "")), daemon=True)
    reader.start()
    deadline = time.monotonic() + timeout
    while not ready(lines) and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.1)
    assert proc.poll() is None, "".join(lines[-30:])
    proc.send_signal(signal.SIGTERM)
    proc.wait(timeout=timeout)
    reader.join(timeout=10)
    return lines, proc.returncode


@pytest.mark.slow  # ~23 s: the command twice, stopped once
def test_sigterm_stops_every_run_with_a_checkpoint_and_the_same_command_resumes(tmp_path):
    """The real ``fr3d train-student --at-once 2``: SIGTERM once both runs logged steps -> exit 2, one line,
    each run a checkpoint, no child left; the same command again -> both resume from their checkpoints."""
    store = fake_token_store(tmp_path / "long.zarr", [20])
    out = tmp_path / "runs"
    cmd = [sys.executable, "-m", "pipeline.cli", "train-student", "--variants", "A2", "A6", "--at-once", "2",
           "--steps", "100000", "--batch", "2", "--train", str(store), "--out", str(out), "--log-every", "1",
           "--checkpoint-every", "1000", "--no-progress"]

    def logged(v):
        csvs = list((out / v).glob("*/loss.csv"))
        return bool(csvs) and len(MetricsLog.read(csvs[0])) >= 1

    lines, rc = _run_until(cmd, lambda _: logged("A2") and logged("A6"))
    assert rc == 2, "".join(lines[-20:])
    assert re.fullmatch(r"fr3d train-student: interrupted: stopped: A2, A6 kept a checkpoint of the last step; "
                        r"the same command resumes", lines[-1].strip()), lines[-1]
    pids = [int(m[1]) for line in lines for m in [re.search(r"training in process (\d+)", line)] if m]
    assert len(pids) == 2
    for pid in pids:  # no child outlives its launcher
        assert not Path(f"/proc/{pid}").exists() or "zombie" in Path(f"/proc/{pid}/status").read_text().lower()
    steps = {}
    for v in ("A2", "A6"):
        ck = last_checkpoint(next((out / v).glob("fr3d-tiny-*")))
        assert ck is not None, f"{v}: no checkpoint"
        steps[v] = int(ck[1]["step"])
        assert steps[v] >= 1
    again, rc = _run_until(cmd, lambda ls: sum("resuming from step" in x for x in ls) == 2)
    assert rc == 2
    assert sorted(int(m[1]) for x in again for m in [re.search(r"resuming from step (\d+)", x)] if m) == \
        sorted(steps.values())


@pytest.mark.skipif(usable_cores() < 2, reason="needs two cores to share")
@pytest.mark.slow  # ~9-12 s: a process per variant
def test_the_last_run_left_takes_every_core(tmp_path):
    """A2's process fails at once (another writer holds its run), so A6 is the last one running: the launcher
    tells it to take every core and it says so."""
    from pipeline.infra.locks import hold_lock

    store = fake_token_store(tmp_path / "long.zarr", [20])
    out = tmp_path / "runs"
    a2 = runs.schedule_config("A2", "demo", steps=100000, batch=2, train=(str(store),), out=str(out))
    cmd = [sys.executable, "-m", "pipeline.cli", "train-student", "--variants", "A2", "A6", "--at-once", "2",
           "--steps", "100000", "--batch", "2", "--train", str(store), "--out", str(out), "--no-progress"]
    with hold_lock(runs.planned_run(a2), "student training run"):
        lines, rc = _run_until(cmd, lambda ls: any(x.startswith("A6: now on") for x in ls))
    assert rc == 2
    assert any(re.fullmatch(rf"A6: now on {usable_cores()} torch threads", x.strip()) for x in lines), lines[-20:]
    assert any(x.startswith("A6: training in process") and "on 1 thread" in x for x in lines)


@pytest.mark.skipif(not hasattr(signal, "SIGUSR1"), reason="SIGUSR1 is POSIX")
def test_a_run_told_to_grow_at_any_moment_of_its_life_still_finishes(stores, tmp_path):
    """The launcher resends "take every core" until the last run confirms, so the signal can reach a run at
    any moment, its interpreter's shutdown included (where Python gives SIGUSR1 back its default: death).
    A run flooded with it from its start to its exit must finish with its summary, as the launcher reads it."""
    from pipeline.training.concurrent_training import _ignore_usr1

    cfg = runs.schedule_config("A2", "demo", **_fields(stores, tmp_path, steps=2, threads=None))
    config = ts.config_file(cfg)
    proc = subprocess.Popen([sys.executable, "-m", "pipeline.stages.train_student", "--config", config, "--no-progress"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                            preexec_fn=_ignore_usr1)
    while proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            proc.send_signal(signal.SIGUSR1)
        time.sleep(0.002)
    out, err = proc.communicate()
    Path(config).unlink()
    assert proc.returncode == 0, (proc.returncode, err[-2000:])
    assert json.loads(out.splitlines()[-1])["steps"] == 2
