"""Teacher training: batches follow the data, the loss goes down, a stopped run resumes exactly, run folders
keyed by config and locked, devices."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from cache_schema.errors import ValidationError
from fr3d_core import rigid
from fr3d_core.losses.teacher import teacher_loss
from fr3d_core.teacher.checkpoint import load_teacher
from pipeline.stages import train_teacher as tt
from pipeline.stages.ingest import ingest_frames
from pipeline.infra.interrupts import Interrupted
from pipeline.infra.locks import LockedError, hold_lock
from pipeline.training.training_run import MetricsLog
from tests.factories import MICRO

quiet = {"progress": False, "log": lambda *_: None}


@pytest.fixture
def ingested(tiny_world_copy, roots):
    ingest_frames("synthetic", splits=["train", "val"], log=lambda *_: None)
    return roots


def _cfg(out, **kw):
    base = {"model_overrides": MICRO, "data": ("synthetic/train",), "steps": 4, "frames_per_step": 4,
            "window_lengths": (2, 4), "warmup_steps": 1, "log_every": 1, "checkpoint_every": 2, "out": str(out),
            "lr": 3e-3}
    return tt.TeacherTrainConfig(**{**base, **kw})


def _losses(run) -> list[tuple]:
    return [(r["step"], r["loss"], r["log_depth"]) for r in MetricsLog.read(Path(run) / "loss.csv")]


def _same_weights(a, b) -> bool:
    a, b = load_teacher(a).state_dict(), load_teacher(b).state_dict()
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def _stop_at(monkeypatch, at: int):
    """Make the batch of step ``at`` raise what ctrl-C (or SIGTERM under `fr3d`) raises."""
    real = tt.make_batch

    def stopped(seqs, cfg, step):
        if step == at:
            raise KeyboardInterrupt
        return real(seqs, cfg, step)

    monkeypatch.setattr(tt, "make_batch", stopped)
    return lambda: monkeypatch.setattr(tt, "make_batch", real)


def test_batches_are_windows_of_the_data_with_consistent_flips(ingested, tmp_path):
    cfg = _cfg(tmp_path, flip=True, brightness_jitter=0.0)
    seqs = tt.load_training_sequences(cfg.data, 224, log=lambda *_: None)
    index = {s["rgb"][t].tobytes(): (s, t, False) for s in seqs for t in range(len(s["rgb"]))}
    index.update({np.ascontiguousarray(s["rgb"][t][..., ::-1]).tobytes(): (s, t, True)
                  for s in seqs for t in range(len(s["rgb"]))})
    flips = set()
    for step in range(8):
        b = tt.make_batch(seqs, cfg, step)
        B, L = b["images"].shape[:2]
        assert B * L == cfg.frames_per_step and L in cfg.window_lengths
        assert torch.allclose(b["rel_c2w"][:, 0], torch.eye(4).expand(B, 4, 4), atol=1e-5)
        for i in range(B):
            u8 = ((b["images"][i] + 1) * 127.5).round().to(torch.uint8).numpy()
            s, t0, flip = index[u8[0].tobytes()]  # KeyError: not a frame of the data
            flips.add(flip)
            for k in range(L):  # consecutive frames of the same sequence, mirrored alike
                ref = s["rgb"][t0 + k][..., ::-1] if flip else s["rgb"][t0 + k]
                assert np.array_equal(u8[k], ref)
                dep = s["depth"][t0 + k][..., ::-1] if flip else s["depth"][t0 + k]
                assert np.array_equal(b["depth"][i, k].numpy(), dep)
            rel = rigid.invert(s["c2w"][t0]) @ s["c2w"][t0 + L - 1]
            if flip:
                rel = tt._FLIP @ rel @ tt._FLIP
                W = u8.shape[-1]
                assert b["K"][i, 0, 0, 2].item() == pytest.approx(W - 1 - s["K"][t0][0, 2])
            assert np.allclose(b["rel_c2w"][i, -1].numpy(), rel, atol=1e-4)
    assert flips == {False, True}


def test_an_interrupted_run_keeps_its_last_step_and_resumes_exactly(ingested, tmp_path, monkeypatch):
    # rows every 2 steps: the stop at step 3 falls between rows, so the resumed row 4 must still average 3-4
    full = tt.train_teacher(_cfg(tmp_path / "full", log_every=2), **quiet)
    restore = _stop_at(monkeypatch, 3)
    with pytest.raises(Interrupted, match=r"train-teacher stopped after step 3 of 4; checkpoint kept at .*000003"):
        tt.train_teacher(_cfg(tmp_path / "resumed", log_every=2), **quiet)
    run = _cfg(tmp_path / "resumed", log_every=2).run_dir()
    assert (run / "checkpoints" / "last").resolve().name == "000003"
    restore()
    lines = []
    resumed = tt.train_teacher(_cfg(tmp_path / "resumed", log_every=2), progress=False, log=lines.append)
    assert "resuming from step 3" in lines and resumed["run"] == str(run)
    assert _same_weights(full["weights"], resumed["weights"])
    assert _losses(full["run"]) == _losses(resumed["run"]) and [r[0] for r in _losses(full["run"])] == ["2", "4"]
    assert (run / "checkpoints" / "last").resolve().name == "000004"
    assert Path(full["run"], "loss.png").stat().st_size > 1000


@pytest.mark.parametrize("copy", ["link-removed", "link-dereferenced"])
def test_a_run_copied_without_symlinks_resumes_from_its_newest_checkpoint(ingested, tmp_path, monkeypatch, copy):
    """Without ``last`` (or with ``last`` copied as a folder) the run resumes from its newest checkpoint,
    not from step 0 (which rewrote loss.csv and left pruning to delete the new checkpoints)."""
    full = tt.train_teacher(_cfg(tmp_path / "full"), **quiet)
    restore = _stop_at(monkeypatch, 3)
    with pytest.raises(Interrupted):
        tt.train_teacher(_cfg(tmp_path / "copy"), **quiet)
    restore()
    run = _cfg(tmp_path / "copy").run_dir()
    if copy == "link-removed":
        (run / "checkpoints" / "last").unlink()
    else:  # what copying with symlinks followed gives: `last` a folder of its own
        shutil.move(run, tmp_path / "aside")
        shutil.copytree(tmp_path / "aside", run, symlinks=False)
        assert (run / "checkpoints" / "last").is_dir() and not (run / "checkpoints" / "last").is_symlink()
    lines = []
    resumed = tt.train_teacher(_cfg(tmp_path / "copy"), progress=False, log=lines.append)
    assert "resuming from step 3" in lines
    assert _same_weights(full["weights"], resumed["weights"]) and _losses(full["run"]) == _losses(resumed["run"])
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["000003", "000004", "last"]
    assert (run / "checkpoints" / "last").resolve().name == "000004"


def test_run_folders_are_keyed_by_config(ingested, tmp_path):
    """A run with other settings (fewer steps, a fine-tuning init) never ships an earlier run's weights; the
    same settings find their run again, whatever the logging and placement settings."""
    from tests.factories import micro_teacher_file

    first = tt.train_teacher(_cfg(tmp_path / "runs"), **quiet)
    lines = []
    again = tt.train_teacher(_cfg(tmp_path / "runs", log_every=2, threads=1), progress=False, log=lines.append)
    assert again["run"] == first["run"] and any(line.startswith("already trained") for line in lines)
    assert Path(first["run"]).parent == tmp_path / "runs" and Path(first["run"]).name.startswith("cut3r-tiny-")
    shorter = tt.train_teacher(_cfg(tmp_path / "runs", steps=2), **quiet)
    alone = tt.train_teacher(_cfg(tmp_path / "alone", steps=2), **quiet)
    assert shorter["run"] != first["run"] and not _same_weights(shorter["weights"], first["weights"])
    assert _same_weights(shorter["weights"], alone["weights"])
    init = micro_teacher_file(tmp_path / "init.safetensors", seed=5)
    tuned = tt.train_teacher(_cfg(tmp_path / "runs", init=str(init), model_overrides={}, steps=2), **quiet)
    assert tuned["run"] not in (first["run"], shorter["run"])
    # the init weights count by their content, not their path
    shutil.copy(init, tmp_path / "init-copy.safetensors")
    copied = _cfg(tmp_path / "runs", init=str(tmp_path / "init-copy.safetensors"), model_overrides={}, steps=2)
    assert str(copied.run_dir()) == tuned["run"]


def test_a_second_writer_of_a_run_fails_with_one_line_naming_the_holder(ingested, tmp_path):
    cfg = _cfg(tmp_path / "runs")
    with hold_lock(cfg.run_dir(), "teacher training run"), pytest.raises(LockedError) as e:
        tt.train_teacher(cfg, **quiet)
    msg = str(e.value)
    assert "\n" not in msg and str(cfg.run_dir()) in msg
    assert f"teacher training run is being written by pid {os.getpid()}" in msg
    assert not (cfg.run_dir() / "checkpoints").exists()
    assert tt.train_teacher(cfg, **quiet)["steps"] == 4  # and once the holder is gone, it runs


def test_an_absent_or_unknown_device_is_one_line_before_any_work(tmp_path):
    if not torch.cuda.is_available():
        with pytest.raises(ValidationError, match="device cuda:0: no CUDA device on this machine"):
            tt.train_teacher(_cfg(tmp_path / "gpu", device="cuda:0"), progress=False, log=lambda *_: None)
        assert not (tmp_path / "gpu").exists()
    with pytest.raises(ValidationError, match="device mps: unknown device type"):
        tt.train_teacher(_cfg(tmp_path / "mps", device="mps"), progress=False, log=lambda *_: None)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("bf16", [False, True])
def test_training_on_cuda_follows_the_cpu_run(ingested, tmp_path, bf16):
    cpu = tt.train_teacher(_cfg(tmp_path / "cpu", steps=2), **quiet)
    gpu = tt.train_teacher(_cfg(tmp_path / "gpu", steps=2, device="cuda", bf16=bf16), **quiet)
    rows = [MetricsLog.read(Path(r["run"]) / "loss.csv") for r in (cpu, gpu)]
    assert [r["step"] for r in rows[1]] == ["1", "2"]
    for a, b in zip(*rows):  # bf16 rounds the forward to ~3 significant digits
        assert float(b["loss"]) == pytest.approx(float(a["loss"]), rel=5e-2 if bf16 else 1e-3)
    assert load_teacher(gpu["weights"]).state_dict().keys() == load_teacher(cpu["weights"]).state_dict().keys()


def test_loss_decreases_on_a_fixed_batch(ingested, tmp_path):
    """The supervision is learnable: a few steps on one batch reduce depth and pose errors."""
    cfg = _cfg(tmp_path, window_lengths=(4,), frames_per_step=4)
    seqs = tt.load_training_sequences(cfg.data, 224, log=lambda *_: None)
    batch = tt.make_batch(seqs, cfg, 0)
    torch.manual_seed(0)
    import dataclasses

    from fr3d_core.losses.teacher import teacher_loss
    from fr3d_core.teacher.config import get_preset
    from fr3d_core.teacher.model import Teacher

    model = Teacher(dataclasses.replace(get_preset("cut3r-tiny"), **MICRO))
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    first = None
    for _ in range(15):
        loss, parts = teacher_loss(model(batch["images"]), batch)
        first = first or parts
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert parts["loss"] < 0.7 * first["loss"]
    assert parts["log_depth"] < first["log_depth"]


def test_batches_of_mixed_cameras_hold_one_input_size(tiny_world_copy, roots, tmp_path):
    ingest_frames("synthetic", splits=["train", "zs-wide"], log=lambda *_: None)
    cfg = _cfg(tmp_path, data=("synthetic/train", "synthetic/zs-wide"), window_lengths=(2,), frames_per_step=6)
    seqs = tt.load_training_sequences(cfg.data, 224, log=lambda *_: None)
    assert {s["rgb"].shape[-2:] for s in seqs} == {(144, 224), (64, 224)}
    sizes = set()
    for step in range(12):
        b = tt.make_batch(seqs, cfg, step)
        assert b["images"].shape[:2] == (3, 2)
        sizes.add(tuple(b["images"].shape[-2:]))
        assert b["depth"].shape[-2:] == b["images"].shape[-2:]
        assert torch.equal(b["images"], tt.make_batch(seqs, cfg, step)["images"])
    assert sizes == {(144, 224), (64, 224)}


def test_fine_tuning_starts_from_the_given_weights(ingested, tmp_path):
    from fr3d_core.teacher.checkpoint import weights_sha256
    from tests.factories import micro_teacher_file

    init = micro_teacher_file(tmp_path / "init.safetensors", seed=5)
    # zero steps: the saved teacher is the initial one, whatever the preset says
    same = tt.train_teacher(_cfg(tmp_path / "zero", init=str(init), model_overrides={}, steps=0), progress=False,
                            log=lambda *_: None)
    assert weights_sha256(load_teacher(same["weights"])) == weights_sha256(load_teacher(init))
    # two steps at a tiny learning rate stay next to the initial weights (a fresh model would not)
    r = tt.train_teacher(_cfg(tmp_path / "two", init=str(init), steps=2, lr=1e-6), progress=False,
                         log=lambda *_: None)
    a, b = load_teacher(init).state_dict(), load_teacher(r["weights"]).state_dict()
    assert a.keys() == b.keys()
    assert max((a[k] - b[k]).abs().max().item() for k in a) < 1e-3
    assert any(not torch.equal(a[k], b[k]) for k in a)


def test_training_the_ray_path_alone_leaves_every_image_path_weight_bit_for_bit(ingested, tmp_path):
    """--ray-path-only: the readouts of later cameras are scored and only the ray-map encoder moves, so the
    tokens a store holds (the image path's) cannot change; the readout loss is logged."""
    from fr3d_core.teacher.model import RAY_PATH
    from tests.factories import micro_teacher_file

    init = micro_teacher_file(tmp_path / "init.safetensors", seed=5)
    r = tt.train_teacher(_cfg(tmp_path / "ray", init=str(init), model_overrides={}, steps=3, prompt_views=2,
                              ray_path_only=True), **quiet)
    a, b = load_teacher(init).state_dict(), load_teacher(r["weights"]).state_dict()
    ray = [k for k in a if k.startswith(RAY_PATH)]
    assert ray and all(not torch.equal(a[k], b[k]) for k in ray if k.endswith("weight"))
    assert all(torch.equal(a[k], b[k]) for k in a if k not in ray)
    rows = MetricsLog.read(Path(r["run"]) / "loss.csv")
    assert all(float(row["prompt"]) == pytest.approx(float(row["loss"]), rel=1e-4) for row in rows)


def test_prompt_readouts_are_the_evaluations_state_queries(ingested, tmp_path):
    """The readouts trained on are what CUT3R-Prompt evaluates: step the teacher through frames 0..s, then
    `Teacher.query` with the GT ray map of each later camera relative to the window's first frame."""
    from fr3d_core.teacher.raymap import build_raymap
    from tests.factories import micro_teacher_file

    init = micro_teacher_file(tmp_path / "init.safetensors", seed=5)
    cfg = _cfg(tmp_path, init=str(init), model_overrides={}, window_lengths=(4,), prompt_views=2)
    seqs = tt.load_training_sequences(cfg.data, 224, log=lambda *_: None)
    batch = tt.make_batch(seqs, cfg, 0)
    s, frames = int(batch["prompt_from"]), batch["prompt_frames"].tolist()
    assert 0 <= s < 3 and len(frames) == min(2, 3 - s) and all(s < q < 4 for q in frames)
    model = load_teacher(init)
    with torch.no_grad():
        out = tt.prompt_readouts(model, batch, grad_through_images=False)
        state, memory = model.init_state(1)
        for t in range(s + 1):
            _, state, memory = model.step(state, memory, model.encode(batch["images"][:1, t]))
        H, W = batch["images"].shape[-2:]
        q = frames[-1]
        one = model.query(state, memory, build_raymap(batch["rel_c2w"][:1, q], batch["K"][:1, q], H, W))
    assert out["depth"].shape[:2] == (batch["images"].shape[0], len(frames))
    assert torch.allclose(out["depth"][0, -1], one["depth"][0], atol=1e-5)
    # a config without prompts draws the windows it always drew
    plain = tt.make_batch(seqs, _cfg(tmp_path, init=str(init), model_overrides={}, window_lengths=(4,)), 0)
    assert torch.equal(plain["images"], batch["images"]) and "prompt_frames" not in plain


def test_the_joint_prompt_loss_reads_the_image_pass_state_as_a_second_pass_would(ingested, tmp_path):
    """The full fine-tune reads the prompts out of the image views' own forward (no second pass over the
    frames): same loss, same gradient as stepping frames 0..s again with gradients."""
    from tests.factories import micro_teacher_file

    init = micro_teacher_file(tmp_path / "init.safetensors", seed=5)
    cfg = _cfg(tmp_path, init=str(init), model_overrides={}, window_lengths=(4,), prompt_views=2)
    batch = tt.make_batch(tt.load_training_sequences(cfg.data, 224, log=lambda *_: None), cfg, 1)
    model = load_teacher(init, frozen=False)
    encode, calls = model.encode, []
    model.encode = lambda images: calls.append(len(images)) or encode(images)
    loss, parts = tt.batch_loss(model, batch, cfg, torch.device("cpu"))
    del model.encode
    assert calls == [batch["images"].shape[0] * batch["images"].shape[1]]  # one batched pass over the frames
    loss.backward()
    grads = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
    model.zero_grad(set_to_none=True)
    out = model(batch["images"])
    again, _ = teacher_loss(out, batch, cfg.loss)
    q = batch["prompt_frames"]
    readouts = tt.prompt_readouts(model, batch, grad_through_images=True)
    p_loss, _ = teacher_loss(readouts, {k: batch[k][:, q] for k in ("depth", "K", "rel_c2w", "rgb")}, cfg.loss)
    (again + cfg.prompt_weight * p_loss).backward()
    expected = float((again + cfg.prompt_weight * p_loss).detach())
    assert parts["prompt"] > 0 and float(loss.detach()) == pytest.approx(expected, rel=1e-5)
    assert grads.keys() == {n for n, p in model.named_parameters() if p.grad is not None}
    assert all(torch.allclose(grads[n], p.grad, rtol=1e-4, atol=1e-7) for n, p in model.named_parameters() if n in grads)


def test_a_run_from_scratch_is_keyed_by_its_presets_structure(ingested, tmp_path, monkeypatch):
    """A preset changed since (the small teacher's state grew from 64 to 196 tokens) never finds the run of the
    old structure; a fine-tune takes its structure from its init, so the preset stays out of its key."""
    import dataclasses

    from fr3d_core.teacher import config as teacher_config
    from tests.factories import micro_teacher_file

    init = micro_teacher_file(tmp_path / "init.safetensors")
    scratch, tuned = _cfg(tmp_path), _cfg(tmp_path, init=str(init), model_overrides={})
    before = tt.run_key(scratch), tt.run_key(tuned)
    tiny = teacher_config.PRESETS["cut3r-tiny"]
    monkeypatch.setitem(teacher_config.PRESETS, "cut3r-tiny", dataclasses.replace(tiny, state_size=64))
    assert tt.run_key(scratch) != before[0]
    assert tt.run_key(tuned) == before[1]


def test_a_head_warmup_holds_all_but_the_heads_and_ray_path_then_trains_them_too(ingested, tmp_path):
    """--head-warmup-steps: below it the decoders, state and pose memory keep their weights bit for bit while the
    heads and the ray-map path train; from it on they train as well (the frozen encoder never does)."""
    from fr3d_core.teacher.model import IMAGE_ENCODER, RAY_PATH
    from tests.factories import micro_teacher_file

    init = micro_teacher_file(tmp_path / "init.safetensors", seed=5)
    r = tt.train_teacher(_cfg(tmp_path / "warm", init=str(init), model_overrides={}, steps=4, prompt_views=2,
                              head_warmup_steps=2, freeze_encoder=True), **quiet)
    a = load_teacher(init).state_dict()
    at2 = load_teacher(Path(r["run"]) / "checkpoints" / "000002" / "model.safetensors").state_dict()
    at4 = load_teacher(r["weights"]).state_dict()
    warm = [k for k in a if k.startswith(("downstream_head.", *RAY_PATH))]
    held = [k for k in a if k not in warm and not k.startswith(IMAGE_ENCODER)]

    def moved(b, keys):
        return [k for k in keys if not torch.equal(a[k], b[k])]

    assert moved(at2, warm) and not moved(at2, held)
    assert len(moved(at4, held)) > len(held) // 2
    assert not moved(at4, [k for k in a if k.startswith(IMAGE_ENCODER)])
    base = _cfg(tmp_path)
    assert tt.run_key(_cfg(tmp_path, head_warmup_steps=0)) == tt.run_key(base)
    assert tt.run_key(_cfg(tmp_path, head_warmup_steps=2)) != tt.run_key(base)


def test_ray_path_settings_are_checked_and_keyed_only_when_used(ingested, tmp_path):
    with pytest.raises(ValidationError, match="needs --init"):
        _cfg(tmp_path, ray_path_only=True, prompt_views=2)
    with pytest.raises(ValidationError, match="prompt-views"):
        _cfg(tmp_path, prompt_views=-1)
    base = _cfg(tmp_path)
    assert tt.run_key(_cfg(tmp_path, prompt_weight=3.0)) == tt.run_key(base)  # unused: the old key
    assert tt.run_key(_cfg(tmp_path, prompt_views=2)) != tt.run_key(base)


def test_a_run_scores_its_val_split_at_the_start_and_every_checkpoint_without_changing_its_weights(
        ingested, tmp_path, monkeypatch):
    plain = tt.train_teacher(_cfg(tmp_path / "plain"), **quiet)
    scored = tt.train_teacher(_cfg(tmp_path / "scored", val="synthetic/val"), **quiet)
    assert Path(scored["run"]).name == Path(plain["run"]).name  # the split scored is not in the run's key
    assert _same_weights(plain["weights"], scored["weights"]) and _losses(plain["run"]) == _losses(scored["run"])
    rows = MetricsLog.read(Path(scored["run"]) / "val.csv")
    assert [r["step"] for r in rows] == ["0", "2", "4"]
    assert all(0 < float(r["abs_rel_ss"]) < 1 and 0 <= float(r["delta1_ss"]) <= 1 for r in rows)
    assert float(rows[-1]["ate"]) >= 0 and rows[-1]["ratio_late"] == ""  # 12-frame sequences: no step from frame 16
    assert Path(scored["run"], "progress.png").stat().st_size > 1000

    # stopped at step 3 (a checkpoint, scored) and resumed: the rows of an uninterrupted run, plus step 3's
    restore = _stop_at(monkeypatch, 3)
    with pytest.raises(Interrupted):
        tt.train_teacher(_cfg(tmp_path / "stopped", val="synthetic/val"), **quiet)
    restore()
    resumed = tt.train_teacher(_cfg(tmp_path / "stopped", val="synthetic/val"), **quiet)
    again = MetricsLog.read(Path(resumed["run"]) / "val.csv")
    assert [r["step"] for r in again] == ["0", "2", "3", "4"]
    assert [again[i] for i in (0, 1, 3)] == rows and _same_weights(resumed["weights"], scored["weights"])
