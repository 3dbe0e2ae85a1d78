"""The teacher's pair stage: the token bank is the encoder's and is computed once, pairs are what they claim
(offsets, zero motion, direction, mirroring), only the pair path trains, and a stopped run resumes exactly."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from fr3d_core import rigid
from fr3d_core.teacher.checkpoint import load_teacher
from fr3d_core.teacher.model import RAY_PATH
from fr3d_core.teacher.pair import PAIR_PATH, pair_path_parameters, pair_pose_token
from pipeline.stages import teacher_motion as tm
from pipeline.data.frames import load_sequences, prepare_for_teacher
from pipeline.stages.ingest import ingest_frames
from pipeline.data.manifests import dataset_root_of, load_manifest
from pipeline.infra.interrupts import Interrupted
from pipeline.training.training_run import MetricsLog
from tests.factories import micro_teacher_file

quiet = {"progress": False, "log": lambda *_: None}


@pytest.fixture
def ingested(tiny_world_copy, roots, tmp_path):
    ingest_frames("synthetic", splits=["train", "val", "zs-wide"], log=lambda *_: None)
    return micro_teacher_file(tmp_path / "micro.safetensors")


def _cfg(init, out, **kw):
    base = {"init": str(init), "data": ("synthetic/train", "synthetic/zs-wide"), "steps": 4, "pairs_per_step": 6,
            "warmup_steps": 1, "log_every": 1, "checkpoint_every": 2, "out": str(out), "lr": 3e-3}
    return tm.PairStageConfig(**{**base, **kw})


def _same_weights(a, b) -> bool:
    a, b = load_teacher(a).state_dict(), load_teacher(b).state_dict()
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_the_bank_holds_the_encoders_tokens_of_every_frame_and_its_mirror_and_is_built_once(ingested):
    model = load_teacher(ingested)
    bank = tm.encoder_bank(model, ("synthetic/train", "synthetic/zs-wide"), log=lambda *_: None)
    assert len(bank) == 2  # the default and the wide camera: two input sizes
    table = load_manifest("synthetic", "train")
    seqs = [prepare_for_teacher(s, model.config.long_side)
            for s in load_sequences(table, dataset_root_of(table), depth=False)]
    g = bank[(9, 14)]
    assert list(g.lengths) == [len(s["rgb"]) for s in seqs]
    s, t = seqs[-1], 3
    x = torch.from_numpy(s["rgb"][t : t + 1]).float() / 127.5 - 1
    f = int(g.starts[-2]) + t
    with torch.no_grad():
        for side, img in ((0, x), (1, x.flip(-1))):
            ref = model.encode(img).tokens[0]
            assert torch.allclose(torch.from_numpy(np.asarray(g.tokens[f, side], np.float32)), ref, atol=2e-3)
    assert np.allclose(g.c2w[f], s["c2w"][t])
    files = sorted(tm._bank_dir(model, ("synthetic/train", "synthetic/zs-wide")).iterdir())
    mtimes = [p.stat().st_mtime_ns for p in files]
    tm.encoder_bank(model, ("synthetic/train", "synthetic/zs-wide"), log=lambda *_: None)
    assert [p.stat().st_mtime_ns for p in files] == mtimes
    other = load_teacher(micro_teacher_file(ingested.parent / "other.safetensors", seed=1))
    assert tm._bank_dir(other, ("synthetic/train",)) != tm._bank_dir(model, ("synthetic/train",))


def _find(group, tokens):
    """(frame, mirrored) of a pair member in the group; KeyError if it is not a cached frame."""
    flat = np.asarray(group.tokens, np.float32)
    for side in (0, 1):
        hits = np.flatnonzero((flat[:, side] == tokens[None]).all(axis=(1, 2)))
        if len(hits):
            return int(hits[0]), bool(side)
    raise KeyError("not a frame of the bank")


def test_pairs_are_frames_of_one_sequence_with_their_true_relative_pose(ingested):
    model = load_teacher(ingested)
    cfg = _cfg(ingested, "unused", max_offset=3, still_share=0.2, backward_share=0.4)
    bank = tm.encoder_bank(model, cfg.data, log=lambda *_: None)
    seen = {"still": 0, "back": 0, "mirror": 0, "forward": 0}
    for step in range(12):
        b = tm.make_pairs(bank, cfg, step)
        again = tm.make_pairs(bank, cfg, step)
        assert all(torch.equal(b[k], again[k]) for k in b)  # deterministic in (seed, step)
        group = next(g for g in bank.values() if g.grid == tuple(int(v) + 1 for v in b["pos"].max(0).values))
        for i in range(cfg.pairs_per_step):
            fa, ma = _find(group, b["ref"][i].numpy())
            fb, mb = _find(group, b["view"][i].numpy())
            assert ma == mb  # mirrored together
            seq = np.searchsorted(group.starts, fa, side="right")
            assert group.starts[seq - 1] <= fb < group.starts[seq]  # the same sequence
            assert abs(fb - fa) <= cfg.max_offset
            rel = rigid.invert(group.c2w[fa]) @ group.c2w[fb]
            if ma:
                rel = tm._FLIP @ rel @ tm._FLIP
            assert np.allclose(b["rel_c2w"][i].numpy(), rel, atol=1e-5)
            seen["still" if fa == fb else "back" if fb < fa else "forward"] += 1
            seen["mirror"] += ma
    assert all(seen.values())


def test_the_pair_readout_reads_the_reference_and_trains_only_the_pair_path(ingested):
    model = load_teacher(ingested, frozen=False)
    model.requires_grad_(False)
    for p in pair_path_parameters(model):
        p.requires_grad_(True)
    h, w, C = 2, 3, model.config.enc_dim
    from fr3d_core.teacher.encoder import grid_positions

    torch.manual_seed(0)
    ref, view, pos = torch.randn(2, h * w, C), torch.randn(2, h * w, C), grid_positions(h, w)
    z = pair_pose_token(model, ref, view, pos)
    assert not torch.allclose(z, pair_pose_token(model, torch.randn(2, h * w, C), view, pos))
    model.decode_pose(z)["pose_enc"].sum().backward()
    got = {n for n, p in model.named_parameters() if p.grad is not None and p.grad.abs().sum() > 0}
    assert got and all(n.startswith(PAIR_PATH) for n in got)
    assert any(n.startswith("pose_retriever.read_blocks") for n in got)
    assert any(n.startswith("dec_blocks_state") for n in got)  # the reference is read through the state stream


def _stop_at(monkeypatch, name: str, at: int):
    """Make ``tm.<name>`` (a stage's batch maker) raise what ctrl-C raises at step ``at``; returns the real one."""
    real = getattr(tm, name)

    def stopped(bank, cfg, step):
        if step == at:
            raise KeyboardInterrupt
        return real(bank, cfg, step)

    monkeypatch.setattr(tm, name, stopped)
    return real


def test_a_stopped_pair_stage_resumes_exactly_and_scores_each_checkpoint(ingested, tmp_path, monkeypatch):
    full = tm.train_pair_stage(_cfg(ingested, tmp_path / "full"), **quiet)
    real = _stop_at(monkeypatch, "make_pairs", 3)
    with pytest.raises(Interrupted, match="stopped after step 3 of 4"):
        tm.train_pair_stage(_cfg(ingested, tmp_path / "resumed"), **quiet)
    monkeypatch.setattr(tm, "make_pairs", real)
    resumed = tm.train_pair_stage(_cfg(ingested, tmp_path / "resumed"), **quiet)
    assert _same_weights(full["weights"], resumed["weights"])
    rows = lambda r: [(x["step"], x["loss"]) for x in MetricsLog.read(Path(r) / "loss.csv")]  # noqa: E731
    assert rows(full["run"]) == rows(resumed["run"])
    val = MetricsLog.read(Path(full["run"]) / "val.csv")
    assert [r["step"] for r in val] == ["0", "2", "4"] and all(r["corr_k1"] for r in val)
    assert [r["step"] for r in MetricsLog.read(Path(resumed["run"]) / "val.csv")] == ["0", "2", "3", "4"]
    picture = Path(full["run"]) / "progress.png"  # the loss beside the val scores, redrawn at each checkpoint
    assert picture.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and cv2.imread(str(picture)).shape[1] > 1000
    # the encoder never moves: every token a store holds stays the init's
    a, b = load_teacher(ingested).state_dict(), load_teacher(full["weights"]).state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a if not k.startswith(PAIR_PATH))
    assert not all(torch.equal(a[k], b[k]) for k in a if k.startswith(PAIR_PATH))


def test_fresh_pairs_are_two_frame_windows_through_the_teachers_own_step(ingested):
    from pipeline.stages.teacher_motion import fresh_pair_steps

    model = load_teacher(ingested)
    (group,) = tm.encoder_bank(model, ("synthetic/val",), log=lambda *_: None).values()
    pred, true = fresh_pair_steps(model, group, k=3)
    table = load_manifest("synthetic", "val")
    (s,) = [prepare_for_teacher(q, model.config.long_side) for q in load_sequences(table, dataset_root_of(table))]
    assert len(pred) == len(s["rgb"]) - 3
    for t in (0, len(pred) - 1):
        x = torch.from_numpy(s["rgb"][[t, t + 3]]).float()[None] / 127.5 - 1
        with torch.no_grad():
            step = model(x)["camera_pose"][0, 1, :3, 3].norm()
        assert float(step) == pytest.approx(pred[t], rel=2e-2, abs=1e-3)  # the bank's tokens are float16
        assert true[t] == pytest.approx(np.linalg.norm(s["c2w"][t + 3][:3, 3] - s["c2w"][t][:3, 3]), rel=1e-5)


def test_diagnose_motion_prints_the_figures_and_writes_them(ingested, capsys):
    from pipeline.cli import main

    assert main(["diagnose", "motion", str(ingested), "--probe-pairs", "256", "--no-sequences"]) == 0
    out = capsys.readouterr().out
    assert "fresh-pair corr k=1 / k=3" in out and "encoder probe R^2" in out
    results = __import__("json").loads(Path(out.split("results: ")[1].strip()).read_text())
    assert set(results["fresh"]) == {"k1", "k3"} and results["probe"]["pairs"] == 256
    corr = results["probe"]["corr"]
    assert set(corr) == {"k1", "k3"} and all(-1 <= v <= 1 for v in corr.values())
    # the table's probe cell carries R^2 and the per-k correlations, as the JSON has them
    assert f"| {results['probe']['r2']:.2f} ({corr['k1']:.2f} / {corr['k3']:.2f}) |" in out


def _rcfg(init, out, **kw):
    base = {"init": str(init), "data": ("synthetic/train", "synthetic/zs-wide"), "steps": 4, "frames_per_step": 8,
            "window_steps": (0, 2), "window_lengths": (2, 4), "state_size": 24, "chunk": 2, "warmup_steps": 1,
            "log_every": 1, "checkpoint_every": 2, "out": str(out), "lr": 3e-3}
    return tm.RecurrentStageConfig(**{**base, **kw})


def test_windows_follow_the_curriculum_with_strides_stops_directions_and_mirrors(ingested):
    model = load_teacher(ingested)
    cfg = _rcfg(ingested, "unused", window_steps=(0, 10), window_lengths=(3, 6), still_share=0.5, max_stride=3)
    bank = tm.encoder_bank(model, cfg.data, log=lambda *_: None)
    seen = {"stride": set(), "still": 0, "back": 0, "mirror": 0}
    for step in range(20):
        b = tm.make_windows(bank, cfg, step)
        B, L = b["tokens"].shape[:2]
        assert L == (3 if step < 10 else 6) and B == cfg.frames_per_step // L
        group = bank[b["grid"]]
        for i in range(B):
            found = [_find(group, b["tokens"][i, t].numpy()) for t in range(L)]
            f, m = np.array([x[0] for x in found]), {x[1] for x in found}
            assert len(m) == 1  # a window is mirrored whole or not at all
            steps = np.diff(f)
            direction = np.sign(steps[steps != 0])
            assert len(set(direction)) <= 1  # one direction per window
            seen["stride"].update(np.abs(steps[steps != 0]).tolist())
            seen["still"] += bool((steps == 0).any())
            seen["back"] += bool((direction < 0).any())
            seen["mirror"] += m.pop()
            rel = rigid.invert(group.c2w[f[0]]) @ group.c2w[f]
            if found[0][1]:
                rel = tm._FLIP @ rel @ tm._FLIP
            assert np.allclose(b["rel_c2w"][i].numpy(), rel, atol=1e-5)
    assert seen["stride"] >= {1, 2, 3} and seen["still"] and seen["back"] and seen["mirror"]


def test_the_recurrent_path_on_cached_tokens_is_the_teachers_forward(ingested):
    model = load_teacher(ingested)
    table = load_manifest("synthetic", "train")
    s = prepare_for_teacher(load_sequences(table, dataset_root_of(table))[0], model.config.long_side)
    x = torch.from_numpy(s["rgb"][:5]).float()[None] / 127.5 - 1
    with torch.no_grad():
        want = model(x)["pose_enc"][0]
        enc = model.encode(x[0])
        for chunk in (None, 2):  # truncating the gradient changes no value
            z = tm.recurrent_poses(model, enc.tokens[None], enc.pos, enc.grid, chunk)
            assert torch.allclose(model.decode_pose(z[0])["pose_enc"], want, atol=1e-5)


def test_the_recurrent_stage_grows_a_state_of_its_own_and_resumes_exactly(ingested, tmp_path, monkeypatch):
    full = tm.train_recurrent_stage(_rcfg(ingested, tmp_path / "full"), **quiet)
    trained = load_teacher(full["weights"])
    assert trained.config.state_size == 24 and trained.register_tokens.weight.shape[0] == 24
    real = _stop_at(monkeypatch, "make_windows", 3)
    with pytest.raises(Interrupted, match="stopped after step 3 of 4"):
        tm.train_recurrent_stage(_rcfg(ingested, tmp_path / "resumed"), **quiet)
    monkeypatch.setattr(tm, "make_windows", real)
    resumed = tm.train_recurrent_stage(_rcfg(ingested, tmp_path / "resumed"), **quiet)
    assert _same_weights(full["weights"], resumed["weights"])
    val = MetricsLog.read(Path(full["run"]) / "val.csv")
    assert [r["step"] for r in val] == ["0", "2", "4"] and all(r["fresh_k1"] and r["seq_corr"] for r in val)
    init = load_teacher(ingested).state_dict()
    encoder = [k for k in init if k.startswith(("patch_embed.", "enc_blocks.", "enc_norm."))]
    assert all(torch.equal(init[k], trained.state_dict()[k]) for k in encoder)


def test_the_curriculum_runs_its_stages_in_order_and_a_rerun_resumes_nothing(ingested, tmp_path):
    from pipeline.teacher_curriculum import CurriculumConfig, run_curriculum

    cfg = CurriculumConfig(init=str(ingested), data=("synthetic/train",), pair_steps=2, recurrent_steps=2,
                           joint_steps=2, readout_steps=2, joint_data=("synthetic/train",), out=str(tmp_path / "runs"))
    lines = []
    r = run_curriculum(cfg, progress=False, log=lines.append)
    assert [line.split(" done")[0] for line in lines if " done: " in line] == [
        "stage 1 (pairs)", "stage 2 (recurrent)", "stage 3 (joint)", "stage 4 (readout)"]
    assert r["recurrent"]["run"].startswith(str(tmp_path / "runs" / "recurrent-"))
    init, final = load_teacher(ingested).state_dict(), load_teacher(r["weights"]).state_dict()
    assert final["register_tokens.weight"].shape[0] == 196  # the recurrent stage's state
    assert all(torch.equal(init[k], final[k]) for k in init if k.startswith(("patch_embed.", "enc_blocks.", "enc_norm.")))
    joint = load_teacher(r["joint"]["weights"]).state_dict()  # stage 4 trained the ray-map path alone
    changed = {k for k in joint if not torch.equal(joint[k], final[k])}
    assert changed and all(k.startswith(RAY_PATH) for k in changed)
    val = MetricsLog.read(Path(r["readout"]["run"]) / "val.csv")  # it scores what it trains: the readout
    assert {"prompt_abs_rel", "copy_last_abs_rel"} <= set(val[0]) and [int(v["step"]) for v in val] == [0, 2]
    lines.clear()
    stages = [p for p in (tmp_path / "runs").rglob("*.safetensors") if not {"joint", "readout"} & set(p.parts)]
    stamps = [p.stat().st_mtime_ns for p in stages]
    again = run_curriculum(cfg, progress=False, log=lines.append)
    assert again["weights"] == r["weights"] and sum(line.startswith("already trained") for line in lines) == 4
    assert [p.stat().st_mtime_ns for p in stages] == stamps  # stages 1 and 2 wrote nothing
    assert _same_weights(again["weights"], r["weights"])


def test_the_curriculum_starts_from_the_shipped_teacher_whatever_the_working_directory(tmp_path, monkeypatch):
    from pipeline.data.stores import teacher_identity
    from pipeline.infra import paths
    from pipeline.teacher_curriculum import CurriculumConfig

    monkeypatch.chdir(tmp_path)  # not the checkout: a relative default would name no file here
    init = CurriculumConfig().pair().init
    assert teacher_identity(init).sha256 == teacher_identity(paths.default_teacher_weights()).sha256
