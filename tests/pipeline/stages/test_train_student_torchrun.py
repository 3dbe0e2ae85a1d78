"""A rank killed under torchrun: with ``--max-restarts`` the elastic agent starts the ranks again, they resume
from the last checkpoint, and the run ends with the weights of a run that was never killed."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from dataclasses import asdict

import pytest
import torch

from fr3d_core.student.checkpoint import load_student
from pipeline.stages import train_student as ts
from tests.pipeline.stages.test_train_student import _cfg

TORCHRUN_TIMEOUT_S = 420  # two ranks start twice and train 6 tiny steps; this only bounds a hang


@pytest.mark.slow  # ~14-17 s: torchrun starts two ranks twice
def test_a_killed_rank_restarts_and_resumes_from_the_last_checkpoint(stores, tmp_path):  # noqa: F811
    cfg = _cfg(stores, tmp_path / "ddp", steps=6, batch=4, checkpoint_every=2)
    config = tmp_path / "run.json"
    config.write_text(json.dumps({"config": asdict(cfg)}))
    # Every rank dies with SIGKILL right after its 5th step, before that step's checkpoint: the last one
    # kept is step 4. Hits are counted per process, so the restarted ranks (steps 5, 6) pass the point.
    env = {**os.environ, "FR3D_FAULT_AT": "train-student:after-step:5", "OMP_NUM_THREADS": "1",
           "PYTHONPATH": os.getcwd(), "FR3D_CACHE": str(tmp_path / "cache")}
    # One restart allowed, so a restart that fails is a failure here: before the trainer kept its store keys
    # apart per attempt (train_student._attempt_store), restarted gloo ranks failed to connect or hung in 4
    # of 9 runs.
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", "--max-restarts=1",
           "-m", "pipeline.stages.train_student", "--config", str(config)]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        out, err = proc.communicate(timeout=TORCHRUN_TIMEOUT_S)
    finally:
        if proc.poll() is None:  # a hang: stop the agent and its ranks (one process group), then fail
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
    assert proc.returncode == 0, err[-3000:]
    assert "resuming from step 4" in err  # the restarted ranks resumed from the last checkpoint
    summary = json.loads(out.strip().splitlines()[-1])  # stdout holds only rank 0's summary line
    assert len(out.strip().splitlines()) == 1
    assert summary["world"] == 2
    single = ts.train_student(_cfg(stores, tmp_path / "single", steps=6, batch=4, checkpoint_every=2),
                              progress=False, log=lambda *_: None)
    a, b = load_student(single["weights"])[0].state_dict(), load_student(summary["weights"])[0].state_dict()
    assert all(torch.allclose(a[k], b[k], atol=1e-6) for k in a)
