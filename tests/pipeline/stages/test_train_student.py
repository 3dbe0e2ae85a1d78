"""Student training: loader windows, autoregressive windows, stop and resume (every RNG, without the ``last``
link), run folders keyed by config, 2-process DDP, devices."""

from __future__ import annotations

import random
import re
import signal
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
import zarr
from safetensors.torch import load_file, save_file

import cache_schema.token_store as TS
from cache_schema.errors import ValidationError
from fr3d_core.losses.distill import DistillLossWeights, distill_loss
from fr3d_core.student.checkpoint import load_student
from pipeline.stages import train_student as ts
from pipeline.training import student_runs as runs
from pipeline.infra.interrupts import Interrupted
from pipeline.training.schedules import LRSchedule, Schedule
from pipeline.data.token_windows import TokenWindows, batch_indices, token_statistics
from pipeline.training.training_run import MetricsLog, MetricsSpec, TrainingLoop, resume_checkpoint
from tests.factories import fake_token_store, TINY_STUDENT as TINY

quiet = {"progress": False, "log": lambda *_: None}


def _cfg(stores, out, **kw):
    base = {"train": tuple(str(s) for s in stores), "variant": "A6", "steps": 6, "batch": 4, "lr": 1e-3,
            "warmup_steps": 2, "log_every": 1, "checkpoint_every": 2, "model_overrides": TINY, "out": str(out),
            "max_horizon": 3, "horizon_ramp": 0.3, "frame_stride": 1}
    return runs.StudentTrainConfig(**{**base, **kw})


def _run_of(cfg: runs.StudentTrainConfig) -> Path:
    return runs.run_dir(cfg, [TS.validate_token_store(s) for s in cfg.train])


def _losses(run) -> list[tuple]:
    return [(r["step"], r["loss"], r["horizon"]) for r in MetricsLog.read(Path(run) / "loss.csv")]


def _same_weights(a, b) -> bool:
    a, b = load_student(a)[0].state_dict(), load_student(b)[0].state_dict()
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def _stop_at_read(monkeypatch, n: int):
    """ctrl-C at the ``n``-th window read (read ``n`` belongs to step n - 1 with prefetch 1)."""
    real = TokenWindows.read
    calls = {"n": 0}

    def stopped(self, idx, length):
        calls["n"] += 1
        if calls["n"] == n:
            raise KeyboardInterrupt
        return real(self, idx, length)

    monkeypatch.setattr(TokenWindows, "read", stopped)
    return lambda: monkeypatch.setattr(TokenWindows, "read", real)


def test_windows_match_the_store_and_stay_within_sequences(stores):
    w = TokenWindows(stores, max_length=7)
    # sequences of 9, 12 and 5 frames (5 is too short) in a, 10 frames in b: 3 + 6 + 0 + 4 windows
    assert len(w) == 3 + 6 + 4
    g = zarr.open_group(str(stores[0]), mode="r")
    for i in range(len(w)):
        pose, spatial = w.read([i], 7)
        si, start = w.starts[i]
        frames = pose[0, :, 0]  # the fake store's pose[f, 0] is the frame number f within its store
        assert np.array_equal(frames, np.arange(start, start + 7))
        seq_of = zarr.open_group(str(stores[si]), mode="r")["sequence_id"][:]
        assert len(set(seq_of[start : start + 7])) == 1  # one sequence
        if si == 0:
            assert np.array_equal(spatial[0], g["spatial"][start : start + 7].astype(np.float32))
    # shorter reads of the same window are its first frames
    assert np.array_equal(w.read([4], 5)[1][0], w.read([4], 7)[1][0, :5])
    # at stride 2 a window holds every second frame and needs 2 x 4 + 1 = 9 frames of its sequence
    w2 = TokenWindows(stores, max_length=5, stride=2)
    assert len(w2) == 1 + 4 + 0 + 2
    for i in range(len(w2)):
        assert np.array_equal(w2.read([i], 5)[0][0, :, 0], w2.starts[i][1] + 2 * np.arange(5))
    assert w2.frame_interval_s() == pytest.approx(0.1)
    with pytest.raises(ValueError, match="max_length"):
        w.lazy(0, 8)
    with pytest.raises(ValidationError, match="no sequence has 13 frames"):
        TokenWindows([stores[0]], max_length=13)


def test_token_statistics_and_batches_are_deterministic(stores):
    w = TokenWindows(stores, max_length=5)
    st = token_statistics(w, max_frames=10_000)
    g = zarr.open_group(str(stores[0]), mode="r")
    g2 = zarr.open_group(str(stores[1]), mode="r")
    allp = np.concatenate([g["pose"][:], g2["pose"][:]]).astype(np.float64)
    assert np.allclose(st["pose_mean"], allp.mean(0), atol=1e-4) and np.allclose(st["pose_std"], allp.std(0), atol=1e-4)
    a, b = batch_indices(len(w), 4, 0, 7), batch_indices(len(w), 4, 0, 7)
    assert np.array_equal(a, b) and len(set(a.tolist())) == 4
    assert not np.array_equal(a, batch_indices(len(w), 4, 0, 8))


def test_autoregressive_windows_use_the_students_own_predictions(stores):
    cfg = _cfg(stores, "unused")
    w = TokenWindows(stores, max_length=7)
    model = _perturbed_model(cfg, w)
    pose, spatial = (torch.from_numpy(a) for a in w.read([0, 5], 7))
    k, N = 3, 4
    loss, _parts = ts.window_loss(model, pose, spatial, k, DistillLossWeights())
    # by hand: two ungraded steps from the teacher's frames 0-3, then predict frame N + k - 1 = 6
    zp, sp = model.normalise(pose, spatial)
    cz, cs = zp[:, :N], sp[:, :N]
    for _ in range(k - 1):
        z, s = model.step(cz, cs)
        cz, cs = torch.cat([cz[:, 1:], z[:, None]], 1), torch.cat([cs[:, 1:], s[:, None]], 1)
    pz, ps = model.step(cz, cs)
    ref, _ = distill_loss(pz, ps, zp[:, 6], sp[:, 6])
    assert float(loss.detach()) == pytest.approx(float(ref.detach()), rel=1e-6)
    # teacher frames 4 and 5 are replaced by predictions: changing them changes nothing; the target does
    sp2 = spatial.clone()
    sp2[:, 4:6] += 5.0
    assert float(ts.window_loss(model, pose, sp2, k, DistillLossWeights())[0].detach()) == pytest.approx(float(loss), rel=1e-6)
    sp2[:, 6] += 5.0
    assert float(ts.window_loss(model, pose, sp2, k, DistillLossWeights())[0].detach()) != pytest.approx(float(loss), rel=1e-3)


def test_horizon_schedule():
    ar = runs.StudentTrainConfig(variant="A6", steps=100, batch=8, max_horizon=5, horizon_ramp=0.5)
    ks = np.stack([ts.horizons_at(s, ar) for s in range(100)])
    assert ks.shape == (100, 8) and (ks[0] == 1).all() and ks.max() == 5 and ks.min() == 1
    assert all((row <= 1 + int(4 * min(1, s / 50))).all() for s, row in enumerate(ks))  # never ahead of the ramp
    assert np.mean([len(set(row)) > 1 for row in ks[50:]]) > 0.9  # batches mix horizons
    assert np.array_equal(ks, np.stack([ts.horizons_at(s, ar) for s in range(100)]))  # seeded by (seed, step)
    per_batch = np.stack([ts.horizons_at(s, replace(ar, horizon_per="batch")) for s in range(100)])
    assert all(len(set(row)) == 1 for row in per_batch) and per_batch.max() == 5
    assert (np.stack([ts.horizons_at(s, runs.StudentTrainConfig(variant="A5", steps=100)) for s in range(100)]) == 1).all()
    with pytest.raises(ValueError, match="horizon_per"):
        ts.horizons_at(60, replace(ar, horizon_per="sample"))


def test_per_window_horizons_equal_each_window_on_its_own(stores):
    cfg = _cfg(stores, "unused")
    w = TokenWindows(stores, max_length=7)
    model = _perturbed_model(cfg, w)
    pose, spatial = (torch.from_numpy(a) for a in w.read([0, 2, 5], 7))
    ks = np.array([3, 1, 2])
    _, parts = ts.window_loss(model, pose, spatial, ks, DistillLossWeights())
    alone = [ts.window_loss(model, pose[i:i + 1], spatial[i:i + 1], int(k), DistillLossWeights())[1]["spatial"]
             for i, k in enumerate(ks)]
    assert parts["spatial"] == pytest.approx(np.mean(alone), rel=1e-5)
    assert parts["spatial"] != pytest.approx(ts.window_loss(model, pose, spatial, 1, DistillLossWeights())[1]["spatial"], rel=1e-3)


def _perturbed_model(cfg, w):
    model = ts.build_model(cfg, w, log=lambda *_: None).eval()
    with torch.no_grad():
        for p in model.parameters():  # non-trivial outputs (outputs are zero-initialised)
            p.add_(torch.randn_like(p) * 0.05)
    return model


def _grads(model, loss) -> torch.Tensor:
    model.zero_grad()
    loss.backward()
    return torch.cat([p.grad.flatten() for p in model.parameters() if p.grad is not None])


def _by_hand_rollout_loss(model, pose, spatial, ks, detach: bool = False) -> torch.Tensor:
    """Each window rolled alone for its k steps, every step graded; the mean over the (window, step) pairs.
    ``detach``: the fed-back predictions carry no gradient."""
    N = model.config.context
    zp, sp = model.normalise(pose, spatial)
    pairs = []
    for i, k in enumerate(ks):
        cz, cs = zp[i:i + 1, :N], sp[i:i + 1, :N]
        for j in range(k):
            z, s = model.step(cz, cs)
            pairs.append(distill_loss(z, s, zp[i:i + 1, N + j], sp[i:i + 1, N + j])[0])
            if detach:
                z, s = z.detach(), s.detach()
            cz, cs = torch.cat([cz[:, 1:], z[:, None]], 1), torch.cat([cs[:, 1:], s[:, None]], 1)
    return torch.stack(pairs).mean()


def test_the_all_steps_rollout_loss_grades_every_step_through_the_students_own_predictions(stores):
    cfg = _cfg(stores, "unused")
    w = TokenWindows(stores, max_length=7)
    model = _perturbed_model(cfg, w)
    pose, spatial = (torch.from_numpy(a) for a in w.read([0, 2, 5], 7))
    ks = np.array([3, 1, 2])
    loss, parts = ts.window_loss(model, pose, spatial, ks, DistillLossWeights(), rollout_loss="all")
    # by hand: each window alone, rolled with gradients, every step graded; the mean over the 6 (window, step) pairs
    ref = _by_hand_rollout_loss(model, pose, spatial, ks)
    assert float(loss.detach()) == pytest.approx(float(ref.detach()), rel=1e-5)
    assert parts["loss"] == pytest.approx(float(ref.detach()), rel=1e-5)
    assert torch.allclose(_grads(model, loss), _grads(model, ref), rtol=1e-4, atol=1e-7)
    # the gradient flows through the fed-back predictions: it differs from grading each step on detached context
    cut = _by_hand_rollout_loss(model, pose, spatial, ks, detach=True)
    assert float(cut) == pytest.approx(float(ref.detach()), rel=1e-5)
    again = ts.window_loss(model, pose, spatial, ks, DistillLossWeights(), rollout_loss="all")[0]  # a fresh graph
    assert not torch.allclose(_grads(model, again), _grads(model, cut), rtol=1e-3, atol=1e-6)
    # one-step windows are graded alike by both losses; an unknown name is refused
    one = [ts.window_loss(model, pose, spatial, 1, DistillLossWeights(), rollout_loss=r)[1]["loss"] for r in ("last", "all")]
    assert one[0] == pytest.approx(one[1], rel=1e-6)
    with pytest.raises(ValueError, match="rollout_loss"):
        ts.window_loss(model, pose, spatial, ks, DistillLossWeights(), rollout_loss="every")


def test_the_rollout_loss_is_keyed_only_when_it_is_not_the_default(stores):
    attrs = [TS.validate_token_store(s) for s in stores]
    base = _cfg(stores, "unused")
    assert runs.run_key(replace(base, rollout_loss="last"), attrs) == runs.run_key(base, attrs)
    assert runs.run_key(replace(base, rollout_loss="all"), attrs) != runs.run_key(base, attrs)


@pytest.mark.parametrize("dropout", [0.0, 0.3])
def test_an_interrupted_run_keeps_its_last_step_and_resumes_exactly(stores, tmp_path, monkeypatch, dropout):
    over = {**TINY, "dropout": dropout}
    # rows every 2 steps: the stop at step 3 falls between rows, so the resumed row 4 must still average 3-4
    full = ts.train_student(_cfg(stores, tmp_path / "full", log_every=2, model_overrides=over), **quiet)
    restore = _stop_at_read(monkeypatch, 4)  # steps 0-2 done, checkpoint at step 2, stop kept at step 3
    cfg = _cfg(stores, tmp_path / "resumed", prefetch=1, log_every=2, model_overrides=over)
    with pytest.raises(Interrupted, match=r"stopped after step 3 of 6; checkpoint kept at .*000003; resume"):
        ts.train_student(cfg, **quiet)
    assert (_run_of(cfg) / "checkpoints" / "last").resolve().name == "000003"
    restore()
    lines = []
    resumed = ts.train_student(_cfg(stores, tmp_path / "resumed", log_every=2, model_overrides=over), progress=False,
                               log=lines.append)
    assert "resuming from step 3" in lines
    assert _same_weights(full["weights"], resumed["weights"])
    assert _losses(full["run"]) == _losses(resumed["run"]) and [r[0] for r in _losses(full["run"])] == ["2", "4", "6"]
    assert (Path(full["run"]) / "loss.png").stat().st_size > 1000


def test_the_wall_time_of_a_resumed_run_sums_its_sessions():
    rows = [{"seconds": s} for s in ("1.0", "2.5", "0.7", "1.9", "3.0")]  # stopped after 2.5 s, resumed
    assert MetricsLog.wall_seconds(rows) == pytest.approx(5.5)
    assert MetricsLog.wall_seconds(rows[:2]) == pytest.approx(2.5)
    assert np.isnan(MetricsLog.wall_seconds([]))


def test_a_run_without_its_last_link_resumes_from_its_newest_checkpoint(stores, tmp_path, monkeypatch):
    full = ts.train_student(_cfg(stores, tmp_path / "full"), **quiet)
    restore = _stop_at_read(monkeypatch, 4)
    with pytest.raises(Interrupted):
        ts.train_student(_cfg(stores, tmp_path / "copy", prefetch=0), **quiet)
    restore()
    run = _run_of(_cfg(stores, tmp_path / "copy"))
    (run / "checkpoints" / "last").unlink()
    lines = []
    resumed = ts.train_student(_cfg(stores, tmp_path / "copy"), progress=False, log=lines.append)
    assert "resuming from step 3" in lines
    assert _same_weights(full["weights"], resumed["weights"]) and _losses(full["run"]) == _losses(resumed["run"])
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["000004", "000006", "last"]


class _Noisy(torch.nn.Module):
    """A model whose training draws from every RNG: torch (dropout, on its device), numpy and python."""

    def __init__(self):
        super().__init__()
        torch.manual_seed(0)
        self.a, self.b = torch.nn.Linear(8, 16), torch.nn.Linear(16, 1)

    def forward(self, x):
        return self.b(torch.nn.functional.dropout(torch.relu(self.a(x)), 0.5, training=self.training))


def _noisy_run(run: Path, device: str, stop_at: int | None = None) -> Path:
    from types import SimpleNamespace

    cfg = SimpleNamespace(steps=6, lr=1e-2, warmup_steps=0, min_lr_ratio=0.0, grad_clip=1.0, log_every=1,
                          checkpoint_every=2, keep_checkpoints=2)
    np.random.seed(0)
    random.seed(0)
    model = _Noisy().to(device)  # seeds torch
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr)
    x = torch.linspace(-1, 1, 32 * 8).reshape(32, 8)

    def make_batch(step):
        if step == stop_at:
            raise KeyboardInterrupt
        return [x[step % 4 * 8:][:8]]

    def micro_loss(batch):
        noise = float(np.random.standard_normal()) + random.random()
        loss = (model(batch.to(device)) - noise).pow(2).mean()
        return loss, {"loss": float(loss.detach())}

    def write_model(path):
        save_file(model.state_dict(), str(path))

    state = resume_checkpoint(run, lambda p: model.load_state_dict(load_file(str(p))), opt, log=lambda *_: None)
    spec = MetricsSpec(desc="noisy", title="noisy", columns=("loss",), plot=("loss",))
    final = run / "final.safetensors"
    TrainingLoop(cfg, run, model, opt, make_batch, micro_loss, write_model, spec).train(state, final, **quiet)
    return final


@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=[pytest.mark.gpu, pytest.mark.skipif(
    not torch.cuda.is_available(), reason="needs a CUDA device")])])
def test_the_loop_saves_and_restores_every_rng_state(tmp_path, device):
    """Dropout (CPU or CUDA generator), numpy and python draws continue after a resume as if never stopped."""
    full = load_file(str(_noisy_run(tmp_path / "full", device)))
    with pytest.raises(Interrupted):
        _noisy_run(tmp_path / "resumed", device, stop_at=3)
    # the resumed run starts from the seeds again: only restored states put its draws where they were at step 3
    resumed = load_file(str(_noisy_run(tmp_path / "resumed", device)))
    assert all(torch.equal(full[k], resumed[k]) for k in full)
    assert MetricsLog.read(tmp_path / "full" / "loss.csv")[-1]["loss"] == \
        MetricsLog.read(tmp_path / "resumed" / "loss.csv")[-1]["loss"]


def test_a_stop_before_the_first_step_keeps_nothing(stores, tmp_path, monkeypatch):
    def stopped(self, idx, length):
        raise KeyboardInterrupt

    monkeypatch.setattr(TokenWindows, "read", stopped)
    with pytest.raises(Interrupted, match="stopped after step 0 of 6; no step completed, nothing kept"):
        ts.train_student(_cfg(stores, tmp_path / "run"), progress=False, log=lambda *_: None)
    assert not (tmp_path / "run" / "checkpoints").exists()


def test_sigterm_stops_the_cli_with_a_checkpoint_of_the_last_step(tmp_path):
    """The real ``fr3d train-student``: SIGTERM once its bar shows a step -> exit 2, one line, a checkpoint."""
    store = fake_token_store(tmp_path / "long.zarr", [20])  # the CLI's defaults need 4 + 5 frames at stride 2
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "pipeline.cli", "train-student", "--variants", "A2", "--steps", "100000",
           "--batch", "2", "--train", str(store), "--out", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            cwd=Path(__file__).resolve().parents[3])
    err: list[bytes] = []
    reader = threading.Thread(target=lambda: err.extend(iter(lambda: proc.stderr.read1(4096), b"")), daemon=True)
    reader.start()
    deadline = time.monotonic() + 60
    while not re.search(rb" [1-9]\d*/100000", b"".join(err)) and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    proc.wait(timeout=60)
    reader.join(timeout=10)
    last = b"".join(err).decode().strip().splitlines()[-1]  # after the bar's own lines
    assert proc.returncode == 2, last
    m = re.fullmatch(r"fr3d train-student: interrupted: train-student A2 stopped after step (\d+) of 100000; "
                     r"checkpoint kept at (\S+); resume with the same command", last)
    assert m, last
    step, kept = int(m[1]), Path(m[2])
    run = kept.parent.parent  # --out holds <variant>/<preset>-<key> run folders
    assert run.parent == out / "A2" and run.name.startswith("fr3d-tiny-")
    assert step >= 1 and kept == run / "checkpoints" / f"{step:06d}"
    assert (run / "checkpoints" / "last").resolve() == kept and (kept / "model.safetensors").exists()


def test_the_device_is_checked_and_not_part_of_the_run_key(stores, tmp_path):
    attrs = [{"dataset": "synthetic", "split": "train", "weights_sha256": "ab", "input_size": [144, 224],
              "manifest_fingerprint": "x"}]
    demo = runs.schedule_config("A6", "demo", steps=400)  # the demo recipe as it was (400 steps until 2026-12-22)
    # the key of the demo run from before the device setting existed: existing run folders stay valid
    assert runs.run_key(demo, attrs) == runs.run_key(replace(demo, device="cuda:1"), attrs) == "489c55fed458"
    assert runs.run_key(replace(demo, lr=5e-4), attrs) != runs.run_key(demo, attrs)
    # the codec: a store of the codec every store had before keeps the key; another codec gets its own
    assert runs.run_key(demo, [{**attrs[0], "codec": "blosc-zstd3-bitshuffle"}]) == "489c55fed458"
    assert runs.run_key(demo, [{**attrs[0], "codec": "q8-groups"}]) != "489c55fed458"
    if not torch.cuda.is_available():
        with pytest.raises(ValidationError, match="device cuda: no CUDA device"):
            ts.train_student(_cfg(stores, tmp_path / "gpu", device="cuda"), progress=False, log=lambda *_: None)
        with pytest.raises(ValidationError, match="device cuda"):
            ts.launch_torchrun(_cfg(stores, tmp_path / "gpu", device="cuda"), nproc=2, log=lambda *_: None)
        assert not (tmp_path / "gpu").exists()
    with pytest.raises(ValidationError, match="device mps: unknown device type"):
        ts.train_student(_cfg(stores, tmp_path / "mps", device="mps"), progress=False, log=lambda *_: None)


def test_schedules_are_typed_recipes():
    demo = runs.SCHEDULES["demo"]
    assert isinstance(demo, Schedule) and demo.name == "demo"
    cfg = runs.schedule_config("A2", "demo", lr=5e-4)
    assert (cfg.steps, cfg.batch, cfg.lr, cfg.warmup_steps, cfg.min_lr_ratio) == (300, 16, 5e-4, 20, 0.02)
    pre = runs.schedule_config("A6", "paper-pretrain")
    assert (pre.steps, pre.batch, pre.lr, pre.min_lr_ratio) == (100_000, 32, 1e-4, 0.0)
    lr = LRSchedule.of(cfg)
    assert lr.at(0) == pytest.approx(5e-4 / 20) and lr.at(19) == pytest.approx(5e-4)
    assert lr.at(399) == pytest.approx(5e-4 * 0.02, rel=1e-3) and lr.at(209) < lr.at(100)
    with pytest.raises(ValueError, match="unknown schedule"):
        runs.schedule_config("A6", "fast")


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_training_on_cuda_follows_the_cpu_run(stores, tmp_path):
    quiet = {"progress": False, "log": lambda *_: None}
    cpu = ts.train_student(_cfg(stores, tmp_path / "cpu", steps=3, accum=2), **quiet)
    gpu = ts.train_student(_cfg(stores, tmp_path / "gpu", steps=3, accum=2, device="cuda"), **quiet)
    rows = [MetricsLog.read(Path(r["run"]) / "loss.csv") for r in (cpu, gpu)]
    assert [r["step"] for r in rows[0]] == [r["step"] for r in rows[1]] == ["1", "2", "3"]
    for a, b in zip(*rows):
        assert float(b["loss"]) == pytest.approx(float(a["loss"]), rel=1e-3)
    assert load_student(gpu["weights"])[0].spatial_in.weight.device.type == "cpu"  # weights files are device-free


@pytest.mark.parametrize("rollout_loss", ["last", "all"])
@pytest.mark.slow  # ~10-12 s a case: two gloo ranks
def test_two_process_ddp_step_equals_single_process_with_the_doubled_batch(stores, tmp_path, rollout_loss):
    kw = {"steps": 2, "batch": 4, "rollout_loss": rollout_loss, "horizon_ramp": 0.0}  # k up to 3 from step 0
    single = ts.train_student(_cfg(stores, tmp_path / "single", **kw), progress=False, log=lambda *_: None)
    ddp = ts.launch_torchrun(_cfg(stores, tmp_path / "ddp", **kw), nproc=2, log=lambda *_: None)
    assert ddp["world"] == 2
    a, b = load_student(single["weights"])[0].state_dict(), load_student(ddp["weights"])[0].state_dict()
    assert all(torch.allclose(a[k], b[k], atol=1e-6) for k in a)
    # and it is not trivially equal: a different batch gives different weights
    other = ts.train_student(_cfg(stores, tmp_path / "other", **kw, seed=1), progress=False,
                             log=lambda *_: None)
    c = load_student(other["weights"])[0].state_dict()
    assert not all(torch.allclose(a[k], c[k], atol=1e-6) for k in a)


def test_run_folders_are_keyed_by_config_and_finished_runs_are_skipped(stores, tmp_path, monkeypatch):
    monkeypatch.setenv("FR3D_CACHE", str(tmp_path / "cache"))
    fields = {"train": tuple(str(s) for s in stores), "model_overrides": TINY, "steps": 2, "batch": 4, "max_horizon": 3,
                  "frame_stride": 1}
    r1 = ts.train_variants(["A2", "fr3d"], "demo", overrides=fields, progress=False, log=lambda *_: None)
    assert [r["variant"] for r in r1] == ["A2", "A6"]
    assert "students/A2/fr3d-tiny-" in r1[0]["run"]
    lines = []
    r2 = ts.train_variants(["A2"], "demo", overrides=fields, progress=False, log=lines.append)
    assert r2[0]["skipped"] and r2[0]["weights"] == r1[0]["weights"] and "already trained" in lines[0]
    r3 = ts.train_variants(["A2"], "demo", overrides={**fields, "lr": 5e-4}, progress=False, log=lambda *_: None)
    assert r3[0]["run"] != r1[0]["run"]


def test_variants_sharing_one_out_folder_get_a_run_folder_each(stores, tmp_path):
    """``--variants all --out X``: each variant trains in X/<variant>/<preset>-<key>, none ships another's."""
    fields = {"train": tuple(str(s) for s in stores), "model_overrides": TINY, "steps": 2, "batch": 4,
              "max_horizon": 3, "frame_stride": 1, "out": str(tmp_path / "X")}
    runs = ts.train_variants(["A2", "A6"], "demo", overrides=fields, **quiet)
    assert [r.get("skipped", False) for r in runs] == [False, False]
    assert [Path(r["run"]).relative_to(tmp_path / "X").parts[0] for r in runs] == ["A2", "A6"]
    assert [load_student(r["weights"])[1]["variant"] for r in runs] == ["A2", "A6"]
    again = ts.train_variants(["A6"], "demo", overrides=fields, **quiet)
    assert again[0]["skipped"] and again[0]["weights"] == runs[1]["weights"]


def test_a_second_writer_of_a_run_fails_with_one_line_naming_the_holder(stores, tmp_path):
    import os

    from pipeline.infra.locks import LockedError, hold_lock

    cfg = _cfg(stores, tmp_path / "runs", steps=2)
    with hold_lock(_run_of(cfg), "student training run"), pytest.raises(LockedError) as e:
        ts.train_student(cfg, **quiet)
    assert str(e.value).startswith(f"{_run_of(cfg)}: student training run is being written by pid {os.getpid()}")
    assert not (_run_of(cfg) / "checkpoints").exists()


def test_finetuning_at_another_resolution_starts_from_the_pretrained_weights(stores, tmp_path):
    pre = ts.train_student(_cfg(stores, tmp_path / "pre", steps=2), progress=False, log=lambda *_: None)
    other = fake_token_store(tmp_path / "wide.zarr", [10], grid=(2, 6), seed=3)
    cfg = _cfg([other], tmp_path / "fine", steps=1, lr=5e-5, init=pre["weights"])
    w = TokenWindows([other], max_length=cfg.model_overrides.get("context", 4) + cfg.max_horizon)
    model = ts.build_model(cfg, w, log=lambda *_: None)
    base, _ = load_student(pre["weights"])
    assert model.config.grid == (2, 6) and model.spatial_pos.shape[:2] == (2, 6)
    assert torch.equal(model.spatial_in.weight, base.spatial_in.weight)
    assert torch.allclose(model.spatial_pos, base._spatial_positions(2, 6).reshape(2, 6, -1))
    ts.train_student(cfg, progress=False, log=lambda *_: None)  # and it trains


def test_depth_term_pulls_the_decoded_depth_of_the_forecast_to_the_teachers():
    """The output-space term: zero when forecast and true tokens agree, positive and differentiable otherwise."""
    import torch

    from fr3d_core.losses.distill import depth_term

    torch.manual_seed(0)
    mix = torch.randn(4, 3)

    def depth_of(s):  # a stand-in head: a positive depth map from the tokens
        return torch.nn.functional.softplus(s @ mix).sum(-1) + 1.0

    true = torch.randn(2, 3, 5, 4)
    assert float(depth_term(depth_of, true.clone(), true)) == 0.0
    pred = (true + 0.3 * torch.randn_like(true)).requires_grad_()
    d = depth_term(depth_of, pred, true)
    d.backward()
    assert float(d) > 0 and pred.grad is not None and float(pred.grad.abs().sum()) > 0


def test_the_encoder_weight_scales_the_encoder_channels_errors_and_keeps_the_loss_scale():
    from fr3d_core.losses.distill import channel_weights

    assert channel_weights(6, 2, 1.0) is None  # the paper's plain mean
    w = channel_weights(6, 2, 4.0)
    assert w.mean() == pytest.approx(1.0) and float(w[0] / w[5]) == pytest.approx(4.0)
    torch.manual_seed(0)
    tgt = torch.randn(2, 3, 4, 6)
    only_enc, only_dec = tgt.clone(), tgt.clone()
    only_enc[..., :2] += 1.0  # the same error, on the encoder's channels or on the others
    only_dec[..., 2:4] += 1.0
    z = torch.zeros(2, 5)
    plain = [distill_loss(None, p, z, tgt)[0] for p in (only_enc, only_dec)]
    weighted = [distill_loss(None, p, z, tgt, channels=w)[0] for p in (only_enc, only_dec)]
    assert plain[0] == pytest.approx(float(plain[1]))
    assert float(weighted[0]) == pytest.approx(4 * float(weighted[1]))
    assert float(distill_loss(None, only_enc, z, tgt, channels=torch.ones(6))[0]) == pytest.approx(float(plain[0]))
    with pytest.raises(ValueError, match="encoder weight"):
        channel_weights(6, 7, 2.0)


def test_an_encoder_weighted_run_gets_its_own_key_and_trains(stores, tmp_path):
    attrs = [{"dataset": "synthetic", "split": "train", "weights_sha256": "ab", "input_size": [144, 224],
              "manifest_fingerprint": "x"}]
    demo = runs.schedule_config("A6", "demo", steps=400)  # the 400-step demo recipe whose key is pinned below
    heavy = replace(demo, loss=DistillLossWeights(encoder_weight=3.0))
    assert runs.run_key(replace(demo, loss=DistillLossWeights(encoder_weight=1.0)), attrs) == "489c55fed458"
    assert runs.run_key(heavy, attrs) != "489c55fed458"
    cfg = _cfg(stores, tmp_path / "enc", steps=2, loss=DistillLossWeights(encoder_weight=3.0))
    r = ts.train_student(cfg, **quiet)
    plain = ts.train_student(_cfg(stores, tmp_path / "plain", steps=2), **quiet)
    assert not _same_weights(r["weights"], plain["weights"])


def test_no_student_is_trained_in_a_cache_without_training_stores(roots):
    """A cache holding only an evaluation split (e.g. val drawn with another world seed) has no trained
    students: the evaluation then runs the baselines and the named or shipped students, not an error about
    a missing train store."""
    assert runs.trained_students("demo") == {}
    with pytest.raises(ValidationError, match="no manifest for synthetic/train"):
        runs.finished_run(runs.schedule_config("A6", "demo"))  # training itself still says what is missing
