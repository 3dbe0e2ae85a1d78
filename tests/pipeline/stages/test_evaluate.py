"""evaluate-rollouts on the tiny world: tables, report, pictures; future-image blindness; scoring by hand."""

from __future__ import annotations

import json

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from fr3d_core import metrics as M
from fr3d_core import rigid
from fr3d_core.horizons import horizon_steps
from pipeline.data import images
from fr3d_core.rollout.methods import Forecast
from fr3d_core.rollout.scoring import score_window
from pipeline.stages.evaluate import EvalConfig, evaluate_rollouts
from pipeline.stages.extract import ExtractConfig, extract_tokens
from pipeline.stages.ingest import ingest_frames
from pipeline.data.manifests import dataset_root_of, load_manifest
from pipeline.stages.train_student import train_student
from pipeline.training.student_runs import StudentTrainConfig
from tests.factories import micro_teacher_file, TINY_STUDENT as TINY
from tests.pipeline.tools.test_export import viewer_figure

quiet = dict(progress=False, log=lambda *_: None)
COLUMNS = ["dataset", "split", "method", "label", "role", "horizon", "seconds", "steps", "region", "metric", "value", "n"]


@pytest.fixture
def trained(tiny_trained):
    """(teacher, student) of the run-wide tiny token cache (tests/conftest.py): a copy of its cache is this test's
    $FR3D_CACHE; its frames, teacher and student are shared and read-only. The student as train_student gives it
    (a str), as in ``trained_own``."""
    weights, student = tiny_trained
    return weights, str(student)


@pytest.fixture
def trained_own(tiny_world_copy, roots, tmp_path):
    """The same, built for this one test: for tests that change the frames, the ground truth or the teacher file."""
    ingest_frames("synthetic", splits=["train", "val"], log=lambda *_: None)
    weights = micro_teacher_file(tmp_path / "micro.safetensors")
    for split in ("train", "val"):
        extract_tokens(ExtractConfig(split=split, weights=str(weights)), **quiet)
    r = train_student(StudentTrainConfig(train=("synthetic/train",), teacher_weights=str(weights), steps=3, batch=2,
                                         max_horizon=2, model_overrides=TINY, frame_stride=1,
                                         out=str(tmp_path / "st")), **quiet)
    return weights, r["weights"]


def _cfg(weights, student, tmp_path, name="A6", **kw):
    return EvalConfig(splits=("val",), students={name: student}, teacher_weights=str(weights),
                      horizons=(0.2, 0.4, 0.6), stride=1, out=str(tmp_path / "eval"), **kw)


def test_report_tables_and_pictures_on_a_tiny_run(trained, tmp_path):
    weights, student = trained
    r = evaluate_rollouts(_cfg(weights, student, tmp_path), log=lambda *_: None)
    df = pd.read_parquet(r["results"])
    assert list(df.columns) == COLUMNS
    assert set(df["method"]) == {"oracle", "copy-last", "cut3r-prompt", "const-velocity", "ego-warp-gt", "ego-warp-cv",
                                 "A6"}
    assert set(df[df["method"] == "A6"]["label"]) == {"FR3D (A6)"} and set(df[df["method"] == "A6"]["role"]) == {"fr3d"}
    # 1 val sequence of 12 frames, context 4, longest horizon 6 steps, stride 1: 3 windows
    d = df[(df["metric"] == "abs_rel_ss") & (df["region"] == "all")]
    assert set(d["n"]) == {3} and set(d["horizon"]) == {"0.2s", "0.4s", "0.6s"}
    assert df[(df["method"] == "const-velocity")]["metric"].isin(["ate", "rpe_t", "rpe_r"]).all()
    assert not df[(df["method"] == "copy-last") & (df["metric"] == "ate")].size  # no pose forecast
    for warp in ("ego-warp-gt", "ego-warp-cv"):  # depth rows at every horizon, no poses
        rows = df[df["method"] == warp]
        assert set(rows[rows["metric"] == "abs_rel_ss"]["horizon"]) == {"0.2s", "0.4s", "0.6s"}
        assert not rows["metric"].isin(["ate", "rpe_t", "rpe_r"]).any()
    # the oracle at every horizon is the teacher on the real frame: its scale ratio to itself is 1
    assert np.allclose(df[(df["method"] == "oracle") & (df["metric"] == "scale_vs_oracle")]["value"], 1.0)
    text = open(r["report"]).read()
    for heading in ("Depth, scale & shift", "Camera pose", "Ablation", "static regions", "gap closed", "Runtime"):
        assert heading in text
    assert "| FR3D (A6) |" in text and "FR3D (A6) minus each method" in text and "claims checked" in text
    claims = pd.read_csv(r["claims"])
    assert "FR3D error grows with the horizon (AbsRel)" in set(claims["claim"])
    assert set(claims.loc[claims["about"] == "paper", "method"]) == {"A6"}
    assert "What the method needs of its teacher" in text and "| Oracle pose ATE beats Const. velocity |" in text
    assert "the FR3D under test (FR3D (A6)) should carry" in text  # which student the teacher checks are about
    # paired.csv: FR3D minus each method on the same windows = the difference of the two rows of results
    paired = pd.read_csv(r["paired"])
    assert set(paired["baseline"]) == {"oracle", "copy-last", "cut3r-prompt", "ego-warp-gt", "ego-warp-cv"}
    for row in paired.itertuples():
        sel = d[d["horizon"] == row.horizon].set_index("method")["value"]
        assert row.mean == pytest.approx(sel["A6"] - sel[row.baseline])
        assert row.n == 3 and row.sequences == 1 and np.isnan(row.lo)  # one sequence: no interval
    for f in r["figures"]:
        assert f.endswith(".png") and open(f, "rb").read(8) == b"\x89PNG\r\n\x1a\n"
    assert {p.split("/")[-1] for p in r["figures"]} == {"val_depth_rows.png", "val_pointcloud.png", "val_errors.png"}
    # the pictured window's 3D viewer, linked from the report
    assert [p.split("/")[-1] for p in r["viewers"]] == ["val_forecast.html"]
    assert "[val_forecast.html](val_forecast.html)" in text
    fig = viewer_figure(Path(r["viewers"][0]))
    assert {"FR3D (A6) t+0.6s", "Oracle t+0.6s", "Oracle path"} <= {t["name"] for t in fig["data"]}


def test_paired_differences_pair_windows_by_sequence_and_start():
    from pipeline.reporting.report import paired_differences, paired_table

    rows = []
    # two sequences x two windows; FR3D is 0.1 below Copy Last everywhere but in one window of s1 (0.3 below)
    for seq, start, fr3d, cl in (("s0", 0, 0.2, 0.3), ("s0", 4, 0.4, 0.5), ("s1", 0, 0.1, 0.4), ("s1", 4, 0.2, 0.3)):
        for method, role, v in (("A6", "fr3d", fr3d), ("copy-last", "", cl)):
            rows.append({"dataset": "synthetic", "split": "val", "sequence": seq, "start": start, "method": method,
                         "role": role, "horizon": "1s", "seconds": 1.0, "steps": 5, "region": "all", "metric": "abs_rel_ss",
                         "value": v})
    rows.append({**rows[0], "metric": "delta1_ss", "value": 0.9})  # other metrics are not paired
    rows.append({**rows[0], "method": "oracle", "role": "", "sequence": "s9", "value": 0.1})  # no FR3D window to pair with
    p = paired_differences(pd.DataFrame(rows))
    assert list(p["baseline"]) == ["copy-last"]
    r = p.iloc[0]
    assert r["mean"] == pytest.approx(-0.15) and (r["n"], r["sequences"]) == (4, 2)
    # resampling the two sequences: means -0.1 (s0 s0), -0.15, -0.2 (s1 s1)
    assert r["lo"] == pytest.approx(-0.2) and r["hi"] == pytest.approx(-0.1)
    assert "| Copy Last | **-0.150 [-0.200, -0.100]** |" in paired_table(p, ["1s"], {"copy-last": "Copy Last"})


def test_claim_checks_by_hand():
    from pipeline.reporting.report import claim_checks, claims_table

    rows = []

    roles = {"A6": "fr3d", "A2": "foresight"}

    def add(seq, start, method, horizon, metric, value, region="all"):
        steps = {"1s": 5, "2s": 10}[horizon]
        rows.append({"dataset": "synthetic", "split": "val", "sequence": seq, "start": start, "method": method,
                     "role": roles.get(method, ""),
                     "horizon": horizon, "seconds": steps / 5, "steps": steps, "region": region, "metric": metric,
                     "value": value})

    for seq, off in (("s0", 0.0), ("s1", 0.1)):  # s1 is harder for every method by 0.1
        for start in (0, 4):
            for h, grow in (("1s", 0.0), ("2s", 0.05)):
                add(seq, start, "A6", h, "abs_rel_ss", 0.20 + off + grow)
                add(seq, start, "copy-last", h, "abs_rel_ss", 0.30 + off + grow)  # FR3D 0.1 better everywhere
                # CUT3R-Foresight: 0.01 better than FR3D on s0, 0.01 worse on s1: a tie
                add(seq, start, "A2", h, "abs_rel_ss", 0.20 + off + grow + (-0.01 if seq == "s0" else 0.01))
                add(seq, start, "A6", h, "abs_rel_ss", 0.1 + off, region="static")
                add(seq, start, "A6", h, "abs_rel_ss", 0.4 + off, region="dynamic")
                add(seq, start, "A6", h, "ate", 2.0)
                add(seq, start, "const-velocity", h, "ate", 1.0)  # constant velocity is 1 m better
                add(seq, start, "oracle", h, "ate", 1.6)  # ... than the teacher too; FR3D within 1.5x the Oracle's
                add(seq, start, "cut3r-prompt", h, "abs_rel_ss", 0.35 + off + grow)  # 0.05 worse than Copy Last
    checks = claim_checks(pd.DataFrame(rows))
    assert checks.groupby("about").size().to_dict() == {"paper": 2 + 2 + 1 + 2 + 2, "teacher": 2 + 2 + 2}
    c = checks.set_index(["claim", "horizon"])
    cl = c.loc[("FR3D beats Copy Last (AbsRel)", "2s")]
    assert cl["mean"] == pytest.approx(-0.1) and cl["holds"] and cl["resolved"] and cl["sequences"] == 2
    tie = c.loc[("FR3D beats CUT3R-Foresight (AbsRel)", "1s")]
    assert tie["mean"] == pytest.approx(0.0, abs=1e-12) and not tie["resolved"]
    assert (tie["lo"], tie["hi"]) == (pytest.approx(-0.01), pytest.approx(0.01))
    grow = c.loc[("FR3D error grows with the horizon (AbsRel)", "1s -> 2s")]
    assert grow["mean"] == pytest.approx(0.05) and grow["holds"] and grow["resolved"]
    dyn = c.loc[("FR3D dynamic regions harder than static (AbsRel)", "1s")]
    assert dyn["mean"] == pytest.approx(0.3) and dyn["holds"]
    ate = c.loc[("FR3D pose ATE beats Const. velocity", "2s")]
    assert ate["mean"] == pytest.approx(1.0) and not ate["holds"] and ate["resolved"]
    text = claims_table(claim_checks(pd.DataFrame(rows)))
    assert "| FR3D pose ATE beats Const. velocity | 2s | +1.000 [+1.000, +1.000] | **no** | yes |" in text
    within = c.loc[("FR3D pose ATE below 1.5x the Oracle's", "2s")]  # 2.0 - 1.5 x 1.6
    assert within["mean"] == pytest.approx(-0.4) and within["holds"] and within["resolved"] and within["method"] == "A6"
    oracle = c.loc[("Oracle pose ATE beats Const. velocity", "1s")]
    assert oracle["mean"] == pytest.approx(0.6) and not oracle["holds"] and oracle["method"] == "oracle"
    prompt = c.loc[("CUT3R-Prompt beats Copy Last (AbsRel)", "2s")]
    assert prompt["mean"] == pytest.approx(0.05) and not prompt["holds"] and prompt["resolved"]
    # without the FR3D under test, only the teacher's checks
    bare = claim_checks(pd.DataFrame([r for r in rows if r["method"] not in ("A6", "A2")]))
    assert set(bare["about"]) == {"teacher"} and len(bare) == 4



def test_gap_closed_by_hand():
    from pipeline.reporting.report import gap_closed

    rows = [{"method": m, "role": r, "horizon": h, "steps": s, "metric": "abs_rel_ss", "region": "all", "value": v}
            for h, s, values in (("1s", 5, (0.30, 0.20, 0.225)), ("2s", 10, (0.25, 0.25, 0.20)))
            for (m, r), v in zip((("copy-last", ""), ("oracle", ""), ("A6", "fr3d")), values)]
    got = gap_closed(pd.DataFrame(rows))
    assert list(got) == ["1s", "2s"]
    assert got["1s"] == pytest.approx(0.75)  # (0.30 - 0.225) / (0.30 - 0.20)
    assert np.isnan(got["2s"])  # the Oracle no better than Copy Last: no gap to close

def test_corrupting_future_images_leaves_forecasts_unchanged(trained_own, tmp_path):
    weights, student = trained_own
    cfg = _cfg(weights, student, tmp_path, max_windows=1, baselines=("oracle",), pictures=False, runtime=False)
    before = pd.read_parquet(evaluate_rollouts(cfg, log=lambda *_: None)["results"])
    # the only window has context frames 0-3: overwrite every later image with noise
    table = load_manifest("synthetic", "val")
    root = dataset_root_of(table)
    rng = np.random.default_rng(0)
    for row in table.to_pylist():
        if row["frame_index"] >= 4:
            p = root / row["image_path"]
            images.write_rgb(p, rng.integers(0, 256, images.read_rgb(p).shape, dtype=np.uint8))
    ingest_frames("synthetic", splits=["val"], log=lambda *_: None)
    extract_tokens(ExtractConfig(split="val", weights=str(weights), overwrite=True), **quiet)
    after = pd.read_parquet(evaluate_rollouts(cfg, log=lambda *_: None)["results"])
    key = ["method", "horizon", "region", "metric"]
    a, b = before.set_index(key)["value"], after.set_index(key)["value"]
    # every FR3D number against GT is unchanged (its scale relative to the oracle moves with the oracle)
    fr3d = (a.index.get_level_values("method") == "A6") & (a.index.get_level_values("metric") != "scale_vs_oracle")
    assert fr3d.any() and np.array_equal(a[fr3d].values, b[fr3d].values)
    oracle = (a.index.get_level_values("method") == "oracle") & (a.index.get_level_values("metric") == "abs_rel_ss")
    assert not np.allclose(a[oracle].values, b[oracle].values)  # the corruption did reach the future frames


def test_score_window_by_hand():
    H, W, S = 6, 8, 3
    rng = np.random.default_rng(0)
    depth = rng.uniform(2, 40, (10, H, W))
    motion = np.zeros((10, H, W), bool)
    motion[:, :2] = True
    c2w = np.stack([rigid.make(rigid.rot_y(0.02 * t), np.array([0.1 * t, 0, 1.5 * t])) for t in range(10)])
    gt = {"depth": depth, "motion": motion, "c2w": c2w}
    e = 3
    hz = horizon_steps("frames:1,3", np.arange(10))
    # depth = 2 GT + 1 is exact after scale and shift; the poses are GT in another Sim(3) frame
    sim = rigid.make(rigid.rot_z(0.5), np.array([3.0, 1.0, -2.0]))
    pred_c2w = np.stack([sim @ np.diag([1, 1, 1, 1.0]) @ c2w[e + k] for k in range(1, S + 1)])
    for T in pred_c2w:
        T[:3, 3] *= 1.0
    f = Forecast(depth={k: 2 * depth[e + k] + 1 for k in (1, 3)}, c2w=pred_c2w)
    recs = {(r["horizon"], r["region"], r["metric"]): r["value"]
            for r in score_window(f, gt, e, hz, sim @ c2w[e], None, static_camera=False)}
    assert recs[("t+1", "all", "abs_rel_ss")] == pytest.approx(0, abs=1e-9)
    assert recs[("t+3", "dynamic", "delta1_ss")] == pytest.approx(1.0)
    assert recs[("t+3", "all", "ate")] == pytest.approx(0, abs=1e-9)
    assert ("t+1", "all", "ate") not in recs  # one forecast pose is not a trajectory
    assert recs[("t+1", "static", "abs_rel_med")] > 0.01  # median scaling cannot undo the shift
    # a forecast wrong only on the moving pixels (3 GT + 1 there): its own fit would hide that, the frame's does not
    wrong = np.where(motion[e + 3], 3 * depth[e + 3] + 1, 2 * depth[e + 3] + 1)
    f2 = Forecast(depth={1: f.depth[1], 3: wrong})
    recs2 = {(r["horizon"], r["region"], r["metric"]): r["value"]
             for r in score_window(f2, gt, e, hz, None, None, static_camera=False)}
    assert M.depth_errors(wrong, depth[e + 3], mask=motion[e + 3])["abs_rel"] == pytest.approx(0, abs=1e-9)
    assert recs2[("t+3", "dynamic", "abs_rel_ss")] > 0.1
    assert recs2[("t+3", "dynamic", "abs_rel_ss")] > 2 * recs2[("t+3", "static", "abs_rel_ss")]


@pytest.mark.slow  # ~40 s: Prefect flows, two students trained side by side
def test_train_and_evaluate_flows_skip_finished_work(trained, tmp_path):
    from flows.evaluate import evaluate_rollouts_flow
    from flows.student import train_student_flow

    weights, student = trained
    kw = dict(variants=["A2"], train=["synthetic/train"], teacher_weights=str(weights), steps=2, batch=2,
              frame_stride=1)
    first = train_student_flow(**kw)
    again = train_student_flow(**kw)
    assert first[0]["weights"] == again[0]["weights"] and again[0].get("skipped")
    # side by side (the demo's way): one task, a process per variant, a summary per variant in order
    both = train_student_flow(**{**kw, "variants": ["A2", "A6"], "steps": 3, "at_once": 2})
    assert [r["variant"] for r in both] == ["A2", "A6"] and not any(r.get("skipped") for r in both)
    assert all(Path(r["weights"]).exists() and r["steps"] == 3 for r in both)
    r = evaluate_rollouts_flow(splits=["val"], students={"A2": first[0]["weights"]},
                               teacher_weights=str(weights), tag="flow", stride=2, runtime=False,
                               horizons=[0.2, 0.6])
    text = open(r["report"]).read()
    assert "| CUT3R-Foresight (A2) |" in text and "## synthetic / val (2 windows, horizons 0.2s, 0.6s; 1 frames per forecast step" in text


def test_any_student_name_gets_the_same_paired_and_claims_tables(trained, tmp_path):
    """Statistics follow the student's role (its variant), never its name or label."""
    weights, student = trained
    tables = {}
    for name in ("FR3D", "mine"):
        r = evaluate_rollouts(_cfg(weights, student, tmp_path / name, name=name, pictures=False, runtime=False),
                              log=lambda *_: None)
        paired, claims = pd.read_csv(r["paired"]), pd.read_csv(r["claims"])
        paper = claims[claims["about"] == "paper"]
        assert not paired.empty and not paper.empty and set(paired["method"]) == set(paper["method"]) == {name}
        assert set(claims["method"]) == {name, "oracle", "cut3r-prompt"}  # the teacher's checks are about those too
        assert f"| {name} |" in open(r["report"]).read()
        tables[name] = (paired.drop(columns="method"), claims.drop(columns="method"))
    for a, b in zip(tables["FR3D"], tables["mine"]):
        pd.testing.assert_frame_equal(a, b)


def test_evaluate_cli_bad_student_files_are_one_line_errors(trained, tmp_path, capsys):
    import torch

    from flows.cli import main
    from fr3d_core.student.checkpoint import save_student
    from fr3d_core.student.config import StudentConfig
    from fr3d_core.student.model import Forecaster

    weights, _ = trained
    corrupt = tmp_path / "corrupt.safetensors"
    corrupt.write_bytes(b"\x00" * 40)
    torch.manual_seed(0)
    other = tmp_path / "other-teacher.safetensors"  # a student sized for another teacher's tokens
    save_student(Forecaster(StudentConfig(pose_dim=12, spatial_dim=20, grid=(2, 3), **TINY)), other, {"variant": "A6"})
    args = ["evaluate", "--splits", "val", "--teacher-weights", str(weights), "--out", str(tmp_path / "e"),
            "--no-pictures", "--no-runtime"]
    for path, rule in ((corrupt, "not a readable safetensors file"), (other, "reads tokens of 12 pose / 20 spatial")):
        assert main([*args, "--student", f"x={path}"]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and str(path) in err and rule in err and "Traceback" not in err


def test_evaluate_on_an_absent_gpu_is_a_one_line_error(trained, tmp_path):
    import torch

    from cache_schema.errors import ValidationError

    if torch.cuda.is_available():
        pytest.skip("this machine has a GPU")
    weights, student = trained
    with pytest.raises(ValidationError, match="device cuda: no CUDA device"):
        evaluate_rollouts(_cfg(weights, student, tmp_path, device="cuda", pictures=False, runtime=False),
                          log=lambda *_: None)


@pytest.mark.gpu
def test_evaluate_on_cuda_matches_cpu(trained, tmp_path):
    import torch

    if not torch.cuda.is_available():
        pytest.skip("needs a CUDA device")
    weights, student = trained
    kw = dict(pictures=False, runtime=False, shape_instances=False)
    tables = [pd.read_parquet(evaluate_rollouts(_cfg(weights, student, tmp_path / d, device=d, **kw),
                                                log=lambda *_: None)["results"]) for d in ("cpu", "cuda")]
    key = ["method", "horizon", "region", "metric"]
    a, b = (t.set_index(key)["value"].sort_index() for t in tables)
    assert a.index.equals(b.index) and np.allclose(a.values, b.values, rtol=1e-3, atol=1e-4)


def test_diagnosis_sensitivity_agrees_with_the_evaluation(trained, tmp_path):
    """Untouched true tokens score as the Oracle, the student's whole forecast as the student, window by window."""
    from pipeline.studies.diagnose import DiagnoseConfig, token_sensitivity

    weights, student = trained
    r = evaluate_rollouts(_cfg(weights, student, tmp_path, pictures=False, runtime=False, shape_instances=False),
                          log=lambda *_: None)
    w = pd.read_parquet(r["out"] + "/windows.parquet")
    w = w[(w["metric"] == "abs_rel_ss") & (w["region"] == "all")].set_index(["method", "start", "steps"])["value"]
    rows = token_sensitivity(DiagnoseConfig(student=student, teacher_weights=str(weights), horizons=(0.2, 0.4, 0.6),
                                            stride=1), log=lambda *_: None)
    special = {"none (Oracle)", "all (student)", "pose token"}
    groups = set(rows["replaced"]) - special
    import cache_schema.token_store as TS
    from pipeline.data.stores import resolve_stores

    attrs = TS.validate_token_store(resolve_stores(("synthetic/val",), str(weights))[0])
    assert special <= set(rows["replaced"]) and groups == set(attrs["channel_groups"]) and "encoder" in groups
    assert len(rows) > 0 and rows["abs_rel_ss"].notna().all()
    for name, method in (("none (Oracle)", "oracle"), ("all (student)", "A6")):
        d = rows[rows["replaced"] == name]
        mine = d.set_index(["start", "steps"])["abs_rel_ss"]
        theirs = w.loc[method].reindex(mine.index)
        assert np.allclose(mine.values, theirs.values, rtol=1e-5), name
    part = rows[rows["replaced"].isin(groups)]
    assert (part["student_rel_rms"] > 0).all() and (part["copy_last_rel_rms"] > 0).all()


def test_training_with_the_output_space_term_logs_it(trained, tmp_path):
    from fr3d_core.losses.distill import DistillLossWeights
    from pipeline.training.student_runs import run_key
    from pipeline.training.training_run import MetricsLog

    weights, _ = trained
    base = dict(train=("synthetic/train",), teacher_weights=str(weights), steps=2, batch=2, max_horizon=2,
                model_overrides=TINY, frame_stride=1, log_every=1)
    r = train_student(StudentTrainConfig(**base, loss=DistillLossWeights(depth_weight=1.0), out=str(tmp_path / "d")),
                      **quiet)
    rows = MetricsLog.read(Path(r["run"]) / "loss.csv")
    assert len(rows) == 2 and all(float(x["depth"]) > 0 for x in rows)
    assert float(rows[0]["loss"]) > float(rows[0]["spatial"]) + 10 * float(rows[0]["pose"])  # the term is added
    # a run without the term keeps the key it had before the term existed; with it, another key
    attrs = [{"dataset": "synthetic"}]
    assert run_key(StudentTrainConfig(**base), attrs) != run_key(
        StudentTrainConfig(**base, loss=DistillLossWeights(depth_weight=1.0)), attrs)
    assert r["weights"].endswith("student.safetensors")


def test_a_moved_teacher_file_is_found_by_its_hash_or_named(trained_own, tmp_path):
    """Stores record their teacher's path; once that file moves, the configured weights of the same hash are
    used, and without them the error names the store (not a traceback from deep inside the loader)."""
    import shutil

    import cache_schema.token_store as TS
    from cache_schema.errors import ValidationError
    from pipeline.data.stores import resolve_stores, store_teacher

    weights, student = trained_own
    moved = tmp_path / "moved" / "micro.safetensors"
    moved.parent.mkdir()
    shutil.move(str(weights), moved)
    r = evaluate_rollouts(EvalConfig(splits=("val",), students={"A6": student}, teacher_weights=str(moved),
                                     horizons=(0.2, 0.4), stride=2, out=str(tmp_path / "e"), pictures=False,
                                     runtime=False), log=lambda *_: None)
    assert len(pd.read_parquet(r["results"])) > 0
    store = resolve_stores(("synthetic/val",), str(moved))[0]
    attrs = TS.validate_token_store(store)
    assert attrs["weights_path"] == str(weights) and store_teacher(attrs, str(moved)) == moved
    with pytest.raises(ValidationError, match="its teacher .* is not there; pass --teacher-weights"):
        store_teacher(attrs, None, str(store))  # the shipped teacher is another one


def test_learning_curve_scores_every_checkpoint_as_the_evaluation_does(trained, tmp_path):
    """Every kept checkpoint is a point; the last point's depth equals the evaluation's of the final weights,
    step 0 is Copy Last's, and the token loss is SmoothL1 of the rollout against the true tokens."""
    import torch
    import torch.nn.functional as F
    import zarr

    import cache_schema.token_store as TS
    from pipeline.studies.diagnose import DiagnoseConfig
    from pipeline.studies.learning_curve import curve_summary, learning_curve, plot_curve

    weights, _ = trained
    r = train_student(StudentTrainConfig(train=("synthetic/train",), teacher_weights=str(weights), steps=3, batch=2,
                                         max_horizon=2, model_overrides=TINY, frame_stride=1, checkpoint_every=1,
                                         keep_checkpoints=0, out=str(tmp_path / "curve")), **quiet)
    rows = learning_curve(DiagnoseConfig(run=r["run"], teacher_weights=str(weights), horizons=(0.2, 0.4, 0.6),
                                         stride=1, train_windows=4), log=lambda *_: None)
    assert sorted(set(rows["step"])) == [0, 1, 2, 3]  # keep 0 kept every checkpoint
    assert set(rows[rows["step"] == 0]["method"]) == {"copy-last", "oracle"}
    assert (rows[(rows["method"] == "oracle") & (rows["metric"] == "token")]["value"] == 0).all()
    assert set(rows["metric"]) == {"token", "token_encoder", "abs_rel_ss", "abs_rel_med", "train_token"}
    ev = evaluate_rollouts(_cfg(weights, r["weights"], tmp_path, pictures=False, runtime=False,
                                shape_instances=False), log=lambda *_: None)
    w = pd.read_parquet(ev["out"] + "/windows.parquet")
    w = w[w["region"] == "all"]
    for step, method in ((3, "A6"), (0, "copy-last"), (0, "oracle")):
        for metric in ("abs_rel_ss", "abs_rel_med"):
            mine = rows[(rows["step"] == step) & (rows["metric"] == metric) & (rows["method"] == method.replace("A6", "student"))]
            mine = mine.sort_values(["horizon_s", "start"])
            theirs = w[(w["method"] == method) & (w["metric"] == metric)].sort_values(["seconds", "start"])
            assert len(mine) == len(theirs) == 9  # 3 windows x 3 horizons
            assert np.allclose(mine["value"].values, theirs["value"].values, rtol=1e-5), (step, metric)
    # Copy Last's token loss at 0.2 s by hand: the last context frame against the one k steps on (frame
    # stride 1; the split's one sequence starts at store frame 0)
    from pipeline.data.stores import resolve_stores

    store = zarr.open_group(str(resolve_stores(("synthetic/val",), str(weights))[0]), mode="r")
    sp = torch.from_numpy(np.asarray(store[TS.SPATIAL][:], dtype=np.float32))
    starts = rows[(rows["method"] == "copy-last") & (rows["metric"] == "token") & (rows["horizon_s"] == 0.2)]
    starts = starts.sort_values("start")
    assert len(starts) == 3
    for start, k, value in zip(starts["start"], starts["steps"], starts["value"]):
        e = int(start) + 3
        assert value == pytest.approx(float(F.smooth_l1_loss(sp[e], sp[e + int(k)], beta=0.1)), rel=1e-5)
    assert "token@0.2s" in curve_summary(rows)
    png = tmp_path / "curve.png"
    plot_curve(rows, png, "test")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_shipped_students_of_the_stores_teacher_are_evaluated_first_with_the_roles(trained, tmp_path, monkeypatch):
    """With no students named, weights/ students distilled from the stores' teacher join the evaluation as
    "FR3D (A6, shipped)" and take the FR3D role; one of another teacher is left out; the card reports the
    gap closed from the evaluation's own numbers."""
    from fr3d_core.student.checkpoint import load_student, save_student
    from pipeline.infra import paths
    from pipeline.stages.evaluate import load_students, shipped_for
    from pipeline.studies.ship import card_text, gap_rows

    weights, student = trained
    shipped = tmp_path / "weights"
    shipped.mkdir()
    model, info = load_student(student)
    save_student(model, shipped / paths.SHIPPED_STUDENTS["A6-shipped"], info)
    save_student(model, shipped / paths.SHIPPED_STUDENTS["A2-shipped"], {**info, "variant": "A2",
                                                                         "teacher_weights_sha256": "0" * 64})
    monkeypatch.setattr(paths, "WEIGHTS_DIR", shipped)
    cfg = EvalConfig(splits=("val",), teacher_weights=str(weights), horizons=(0.2, 0.4, 0.6), stride=1,
                     out=str(tmp_path / "eval"), pictures=False, runtime=False, shape_instances=False)
    students = load_students(cfg)
    assert [(s.id, s.label, s.role) for s in students] == [("A6-shipped", "FR3D (A6, shipped)", "fr3d")]
    assert load_students(EvalConfig(**{**cfg.__dict__, "shipped": False})) == []
    said = []  # the one left out is named, not dropped silently
    assert list(shipped_for(str(weights), log=said.append)) == ["A6-shipped"]
    assert len(said) == 1 and "A2-shipped" in said[0] and "000000000000" in said[0] and "make reproduce" in said[0]
    r = evaluate_rollouts(cfg, log=lambda *_: None)
    df = pd.read_parquet(r["results"])
    assert "FR3D (A6, shipped)" in set(df["label"])
    rows = gap_rows(df, "A6-shipped")
    assert len(rows) == 3
    d = df[(df["metric"] == "abs_rel_ss") & (df["region"] == "all") & (df["horizon"] == "0.4s")].set_index("method")
    v = d["value"]
    row = next(x for x in rows if x["horizon"] == "0.4s")
    assert row["closed"] == pytest.approx((v["copy-last"] - v["A6-shipped"]) / (v["copy-last"] - v["oracle"]))
    card = card_text("A6-shipped", shipped / paths.SHIPPED_STUDENTS["A6-shipped"], Path(student).parent, 0, df)
    assert card.startswith("# fr3d-tiny-A6-full: FR3D (A6, shipped)")
    assert f"| val | 0.4s | {v['A6-shipped']:.3f} | {v['copy-last']:.3f} | {v['oracle']:.3f} |" in card
    # the card's settings are the run's own: this fixture trained with the default one-step grading
    run_cfg = json.loads((Path(student).parent / "config.json").read_text())["config"]
    assert f"| rollout loss (autoregressive windows) | {run_cfg.get('rollout_loss', 'last')} |" in card


def test_the_shipped_fr3d_trains_on_its_own_rollouts():
    """ShipConfig.rollout_loss reaches the autoregressive variant's training config and command; A2 (one-step
    windows) keeps the default, so its run folder is the one it had."""
    from pipeline.studies.ship import ShipConfig, command_of, ship_config
    from pipeline.training.student_runs import schedule_config

    assert ship_config("A6", 1).rollout_loss == ShipConfig.rollout_loss == "all"
    assert ship_config("A6", 1, "last").rollout_loss == "last"
    a2 = ship_config("A2", 1)
    assert a2.rollout_loss == "last" and a2 == schedule_config("A2", "ship", seed=1, train=a2.train,
                                                                checkpoint_every=100, keep_checkpoints=0)
    assert command_of("A6", 1).endswith("--keep-checkpoints 0 --rollout-loss all")
    assert "--rollout-loss" not in command_of("A2", 1) and "--rollout-loss" not in command_of("A6", 1, "last")
    # further training strides reach both variants' configs and commands; none keeps the folders they had
    mixed = ship_config("A2", 1, extra_strides=(3,))
    assert mixed.extra_strides == (3,) and mixed.frame_stride == 2 and ship_config("A6", 1, "all", (3,)).extra_strides == (3,)
    assert command_of("A6", 1, "all", (3,)).endswith("--rollout-loss all --extra-strides 3")
    assert "--extra-strides" not in command_of("A6", 1)


def _counting_records(monkeypatch):
    """Count, per method id, the sequences whose records the evaluation computes (not found in the cache)."""
    import pipeline.stages.evaluate as E

    calls: dict[str, int] = {}
    real = E.window_records

    def counted(m, *a, **k):
        calls[m.id] = calls.get(m.id, 0) + 1
        return real(m, *a, **k)

    monkeypatch.setattr(E, "window_records", counted)
    return calls


def test_a_rerun_takes_every_record_from_the_cache_and_writes_the_same_tables(trained, tmp_path, monkeypatch):
    weights, student = trained
    cfg = _cfg(weights, student, tmp_path, pictures=False, runtime=False)
    calls = _counting_records(monkeypatch)
    first = evaluate_rollouts(cfg, log=lambda *_: None)
    assert set(calls) == {"oracle", "copy-last", "cut3r-prompt", "const-velocity", "ego-warp-gt", "ego-warp-cv", "A6"}
    raw1 = pd.read_parquet(Path(first["out"]) / "windows.parquet")
    calls.clear()
    second = evaluate_rollouts(cfg, log=lambda *_: None)
    assert calls == {}  # nothing recomputed
    pd.testing.assert_frame_equal(pd.read_parquet(Path(second["out"]) / "windows.parquet"), raw1)
    # the same records under another name and role: the run's names are attached, not the cached ones
    third = evaluate_rollouts(_cfg(weights, student, tmp_path, name="mine", pictures=False, runtime=False,
                                   fr3d="mine"), log=lambda *_: None)
    assert calls == {}
    raw3 = pd.read_parquet(Path(third["out"]) / "windows.parquet")
    assert set(raw3[raw3["role"] == "fr3d"]["method"]) == {"mine"}
    mine = raw3[raw3["method"] == "mine"].drop(columns=["method", "label"]).reset_index(drop=True)
    a6 = raw1[raw1["method"] == "A6"].drop(columns=["method", "label"]).reset_index(drop=True)
    pd.testing.assert_frame_equal(mine, a6)
    # reuse off: everything is computed again
    evaluate_rollouts(_cfg(weights, student, tmp_path, pictures=False, runtime=False, reuse=False), log=lambda *_: None)
    assert set(calls) == set(raw1["method"])


def test_a_changed_student_or_changed_gt_is_computed_again(trained_own, tmp_path, monkeypatch):
    """Entries are keyed by what the records come from: other weights miss for that student only; a changed
    GT depth frame misses for every method, and its new records differ from the old."""
    import torch

    from fr3d_core.student.checkpoint import load_student, save_student

    weights, student = trained_own
    calls = _counting_records(monkeypatch)
    base = dict(pictures=False, runtime=False, baselines=("oracle", "copy-last"))
    evaluate_rollouts(_cfg(weights, student, tmp_path, **base), log=lambda *_: None)
    model, info = load_student(student)
    with torch.no_grad():
        next(iter(model.parameters())).add_(0.01)
    other = tmp_path / "other.safetensors"
    save_student(model, other, info)
    calls.clear()
    r = evaluate_rollouts(_cfg(weights, str(other), tmp_path, **base), log=lambda *_: None)
    assert calls == {"A6": 1}
    before = pd.read_parquet(Path(r["out"]) / "windows.parquet")

    table = load_manifest("synthetic", "val")
    root = dataset_root_of(table)
    row = next(x for x in table.to_pylist() if x["frame_index"] == 8)  # a forecast frame of the first window
    p = root / row["depth_path"]
    images.write_depth(p, images.read_depth(p) * 1.5)
    calls.clear()
    r = evaluate_rollouts(_cfg(weights, str(other), tmp_path, **base), log=lambda *_: None)
    assert calls == {"oracle": 1, "copy-last": 1, "A6": 1}
    after = pd.read_parquet(Path(r["out"]) / "windows.parquet")
    key = ["method", "start", "horizon", "region", "metric"]
    a, b = before.set_index(key)["value"], after.set_index(key)["value"]
    assert not np.allclose(a.values, b.reindex(a.index).values, equal_nan=True)


@pytest.mark.slow  # ~30 s, minutes beside a busy CPU: the niced evaluations wait
def test_background_evaluations_run_at_the_lowest_priority_and_fill_the_cache(trained, tmp_path, monkeypatch):
    """What a background evaluation computed, the evaluation after it does not compute again; one that fails is
    named in the log and does not stop the caller."""
    import dataclasses
    import os

    from pipeline.training.background_eval import NICE, background_evaluations

    weights, student = trained
    bg = dataclasses.replace(_cfg(weights, student, tmp_path), out=str(tmp_path / "bg"))
    bad = dataclasses.replace(bg, splits=("no-such-split",), out=str(tmp_path / "bad"))
    lines = []
    with background_evaluations([bg, bad], log=lines.append) as procs:
        assert [os.getpriority(os.PRIO_PROCESS, p.pid) for p in procs] == [NICE, NICE]
        groups = Path("/proc/sys/kernel/sched_autogroup_enabled")
        if groups.exists() and groups.read_text().strip() == "1":  # the session's group is niced too
            assert all(Path(f"/proc/{p.pid}/autogroup").read_text().split()[-1] == str(NICE) for p in procs)
    assert [p.returncode for p in procs][0] == 0 and procs[1].returncode != 0
    assert any("background evaluation of no-such-split ended with exit code" in x for x in lines)
    assert (tmp_path / "bg" / "report.md").exists()
    calls = _counting_records(monkeypatch)
    evaluate_rollouts(_cfg(weights, student, tmp_path, runtime=False), log=lambda *_: None)
    # only the pictured sequence's forecasts are made again (for the pictures); no record is computed
    assert calls == {}
