"""Fault suite of the two trainers: kill -9 at each point of the training loop, then resume.

Each killed run (``python -m pipeline.stages.train_teacher`` / ``python -m pipeline.stages.train_student`` with a JSON config,
in a child process killed by ``pipeline.infra.faults`` where ``FR3D_FAULT_AT`` says) is rerun with the same config,
and its run folder must equal an uninterrupted run's: the same files (the ``last`` link at the same
checkpoint), the same loss curve (``loss.csv`` but its wall-clock columns), the same config but its ``out``,
the loss plot byte for byte; no temporary and no lock left behind. Two kinds of file compare by content, as
their bytes vary with the writing process for equal content: weights (header metadata and every tensor's
bytes; safetensors writes the metadata in a hash-map order drawn per process) and ``training_state.pt``
(every tensor, number and string of the optimiser, RNG and running-mean states; the pickler shares equal
strings by object identity, which differs between a resumed and an uninterrupted process).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from dataclasses import asdict
from pathlib import Path

import pytest
import torch
from safetensors import safe_open

from pipeline.stages import train_student as ts
from pipeline.training import student_runs as runs
from pipeline.stages import train_teacher as tt
from pipeline.stages.ingest import ingest_frames
from pipeline.infra.locks import lock_path
from pipeline.training.training_run import MetricsLog
from tests.factories import MICRO, fake_token_store

RUN_TIMEOUT_S = 300  # a child run takes seconds; this only bounds a hang
CLOCK = ("seconds", "windows_per_s")  # loss.csv columns that time the run, not its result
TINY_STUDENT = {"spatial_hidden": 16, "spatial_layers": 2, "spatial_heads": 2, "pose_hidden": 8, "pose_layers": 2,
                "pose_heads": 2, "cross_layers": 2, "mlp_ratio": 2.0, "dropout": 0.2}
# steps 4, a checkpoint every 2, only the newest kept: a kill between a checkpoint and its pruning shows
LOOP = {"steps": 4, "checkpoint_every": 2, "keep_checkpoints": 1, "log_every": 1, "warmup_steps": 1}


def run_folder(run: Path) -> dict[str, object]:
    """What must match between runs: every file's bytes, but loss.csv without its clock columns and
    config.json without ``out``; the ``last`` link as its target's name."""
    out: dict[str, object] = {}
    for p in sorted(run.rglob("*")):
        rel = str(p.relative_to(run))
        if p.is_symlink():
            out[rel] = ("link", os.readlink(p))
        elif p.name == "loss.csv":
            out[rel] = [{k: v for k, v in r.items() if k not in CLOCK} for r in MetricsLog.read(p)]
        elif p.name == "config.json":
            cfg = json.loads(p.read_text())
            (cfg.get("config") or cfg).pop("out")
            out[rel] = cfg
        elif p.suffix == ".safetensors":
            out[rel] = _safetensors(p)
        elif p.name == "training_state.pt":
            out[rel] = _plain(torch.load(p, weights_only=True))
        elif p.is_file():
            out[rel] = p.read_bytes()
    return out


def _plain(obj):
    """A checkpoint state as comparable plain values (tensors as dtype, shape and bytes)."""
    if isinstance(obj, torch.Tensor):
        return ("tensor", obj.dtype, tuple(obj.shape), obj.contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return (type(obj).__name__, [_plain(v) for v in obj])
    return obj


def _safetensors(path: Path) -> tuple[dict, dict]:
    """A safetensors file's content: its metadata and each tensor's dtype, shape and bytes."""
    with safe_open(str(path), framework="pt") as f:
        tensors = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 (not iterable)
        meta = f.metadata()
    return meta, {k: (t.dtype, tuple(t.shape), t.reshape(-1).view(torch.uint8).numpy().tobytes())
                  for k, t in tensors.items()}


def _killed(module: str, config: Path, env: dict, fault: str) -> tuple[int, str]:
    proc = subprocess.run([sys.executable, "-m", module, "--config", str(config)],
                          env={**os.environ, **env, "FR3D_FAULT_AT": fault}, capture_output=True, text=True,
                          timeout=RUN_TIMEOUT_S, check=False)
    return proc.returncode, proc.stderr


def _points(stage: str, points: list[tuple[str, str, bool]], quick_only=None) -> list:
    """The cases of ``stage``; those not ``quick`` (or not in ``quick_only``) run only with FR3D_FAULTS=full."""
    return [pytest.param(f, id=w, marks=[pytest.mark.kill_point(stage, w)]
                         + ([] if quick and (quick_only is None or w in quick_only) else [pytest.mark.exhaustive]))
            for w, f, quick in points]


# Where the loop dies (both trainers run it; the stage prefix differs). Several comma-separated points kill
# successive runs: the first run at the first point, its rerun at the second, and so on.
LOOP_POINTS = [
    ("between-checkpoints", "after-step:3", True),  # step 3 done, its checkpoint not due: resume from 2
    ("checkpoint-in-temporary", "checkpoint-before-rename:1", False),  # step 2's checkpoint whole, not in place
    ("checkpoint-not-linked", "checkpoint-renamed:2", True),  # 000004 in place, `last` still at 000002
    ("checkpoint-not-pruned", "checkpoint-linked:2", False),  # `last` at 000004, 000002 not yet removed
    ("final-weights-in-temporary", "final-before-rename", False),  # trained, final file not in place
    ("fresh-loss-log", "loss-log-before-rename", False),  # the first run's empty loss.csv not in place
    ("resumed-loss-log", "after-step:3;loss-log-before-rename", False),  # the rerun dies rewriting loss.csv
]


def _kill_and_resume(module: str, config: Path, env: dict, stage: str, fault: str, rerun) -> None:
    """Kill a child run at each of ``fault``'s points in turn, then rerun in this process."""
    for point in fault.split(";"):
        rc, err = _killed(module, config, env, f"{stage}:{point}")
        assert rc == -9, f"not killed at {stage}:{point}: rc {rc}, {err[-800:]}"
    rerun()


# ------------------------------------------------------------------------------------------------ teacher


@pytest.fixture(scope="module")
def teacher_world(tiny_world_dir, tmp_path_factory):
    """The tiny world's train split ingested once, and an uninterrupted micro-teacher run on it:
    (environment, config file, reference run folder)."""
    root = tmp_path_factory.mktemp("teacher_faults")
    shutil.copytree(tiny_world_dir / "train", root / "data" / "synthetic" / "train")
    env = {"FR3D_DATA": str(root / "data"), "FR3D_CACHE": str(root / "cache")}
    with pytest.MonkeyPatch.context() as mp:
        for k, v in env.items():
            mp.setenv(k, v)
        ingest_frames("synthetic", splits=["train"], log=lambda *_: None)
        cfg = tt.TeacherTrainConfig(model_overrides=MICRO, data=("synthetic/train",), frames_per_step=4,
                                    window_lengths=(2, 4), lr=3e-3, out=str(root / "reference"), **LOOP)
        ref = tt.train_teacher(cfg, progress=False, log=lambda *_: None)
    config = root / "run.json"
    config.write_text(json.dumps({**asdict(cfg), "out": str(root / "killed")}))
    return env, config, Path(ref["run"])


# The teacher's steps cost more than the student's: in CI it runs the one case that trains after a resume.
@pytest.mark.parametrize("fault", _points("train-teacher", LOOP_POINTS, quick_only={"between-checkpoints"}))
def test_a_killed_teacher_run_resumes_to_the_uninterrupted_run(teacher_world, monkeypatch, fault):
    env, config, reference = teacher_world
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    cfg = tt.config_from_json(config)
    run = cfg.run_dir()
    if run.parent.exists():
        shutil.rmtree(run.parent)
    _kill_and_resume("pipeline.stages.train_teacher", config, env, "train-teacher", fault,
                     lambda: tt.train_teacher(cfg, progress=False, log=lambda *_: None))
    assert run.name == reference.name  # same config, same key
    assert run_folder(run) == run_folder(reference)
    assert sorted(p.name for p in run.parent.iterdir()) == [run.name]  # no lock, no temporary


# ------------------------------------------------------------------------------------------------ student


@pytest.fixture(scope="module")
def student_stores(tmp_path_factory):
    """Two fake token stores and an uninterrupted student run on them: (config file, reference run folder)."""
    root = tmp_path_factory.mktemp("student_faults")
    stores = [fake_token_store(root / "a.zarr", [9, 12, 5]), fake_token_store(root / "b.zarr", [10], seed=1)]
    cfg = runs.StudentTrainConfig(train=tuple(str(s) for s in stores), variant="A6", batch=4, lr=1e-3,
                                model_overrides=TINY_STUDENT, max_horizon=3, horizon_ramp=0.3, frame_stride=1,
                                out=str(root / "reference"), **LOOP)
    ref = ts.train_student(cfg, progress=False, log=lambda *_: None)
    config = root / "run.json"
    config.write_text(json.dumps({"config": {**asdict(cfg), "out": str(root / "killed")}}))
    return config, Path(ref["run"])


@pytest.mark.parametrize("fault", _points("train-student", LOOP_POINTS))
def test_a_killed_student_run_resumes_to_the_uninterrupted_run(student_stores, fault):
    config, reference = student_stores
    cfg = runs.config_from_json(config)
    out = Path(cfg.out)
    if out.exists():
        shutil.rmtree(out)
    _kill_and_resume("pipeline.stages.train_student", config, {}, "train-student", fault,
                     lambda: ts.train_student(cfg, progress=False, log=lambda *_: None))
    run = out / reference.relative_to(reference.parents[1])
    assert run_folder(run) == run_folder(reference)
    assert sorted(p.name for p in run.parent.iterdir()) == [run.name]
    assert not lock_path(run).exists()
