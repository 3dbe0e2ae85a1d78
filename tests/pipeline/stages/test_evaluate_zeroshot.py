"""Zero-shot evaluation over the datasets present: real-layout fixtures end to end, protocols, the table."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
from tests.fixtures.kitti import write_kitti
from tests.fixtures.nuscenes import write_nuscenes
from tests.fixtures.waymo import write_waymo

from fr3d_core.horizons import HORIZONS_10HZ, HORIZONS_12HZ
from pipeline.stages.evaluate import EvalConfig, depth_crop_mask, window_starts
from pipeline.stages.extract import ExtractConfig, extract_tokens
from pipeline.stages.ingest import ingest_frames
from pipeline.stages.train_student import train_student
from pipeline.training.student_runs import StudentTrainConfig
from pipeline.stages.evaluate import PROTOCOLS, present, protocol_config
from tests.factories import micro_teacher_file, TINY_STUDENT as TINY

quiet = dict(progress=False, log=lambda *_: None)
# The fixture datasets and what the protocol makes of them: (dataset, split) -> horizon labels. Frames: KITTI
# 27 (Eigen test frames every 3rd: anchors 3 and 6 leave room for 4 context frames and 2 s), nuScenes 35 sweeps
# at 12 Hz (4 context + 2.5 s = 30 sweeps), Waymo 24 frames of two cameras (two sequences: an interval).
EXPECTED = {("kitti", "eigen_test"): ["0.2s", "0.6s", "1s", "2s"], ("nuscenes", "mini_val"): ["0.75s", "1.25s", "2.5s"],
            ("waymo", "validation"): ["0.2s", "0.6s", "1s", "2s"]}
DEPTH_METHODS = {"oracle", "copy-last", "cut3r-prompt", "ego-warp-gt", "ego-warp-cv", "A6"}  # const-velocity forecasts poses only


@pytest.fixture
def real_datasets(roots, tmp_path):
    """KITTI (a drive with Velodyne and tracklets), a nuScenes mini release and a Waymo v2 segment, ingested
    and extracted with the micro teacher, and a tiny student trained on the Waymo tokens."""
    import torch

    # micro models on a shared CPU: one thread spends its time computing, several mostly wait for each other
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    data, _ = roots
    write_kitti(data / "kitti", eigen_frames=27)
    write_nuscenes(data / "nuscenes", seconds=34 / 12)
    write_waymo(data / "waymo", frames=24, split="validation")
    for dataset, options in (("kitti", None), ("nuscenes", None), ("waymo", {"cameras": "FRONT,FRONT_LEFT"})):
        ingest_frames(dataset, options=options, log=lambda *_: None)
    weights = micro_teacher_file(tmp_path / "micro.safetensors")
    for dataset, split in EXPECTED:
        extract_tokens(ExtractConfig(dataset=dataset, split=split, weights=str(weights)), **quiet)
    r = train_student(StudentTrainConfig(train=("waymo/validation",), teacher_weights=str(weights), steps=2, batch=2,
                                         max_horizon=2, model_overrides=TINY, frame_stride=1,
                                         out=str(tmp_path / "st")), **quiet)
    yield weights, r["weights"]
    torch.set_num_threads(threads)


@pytest.mark.slow  # ~20 s: three datasets ingested, extracted, a student trained
def test_zeroshot_on_real_layout_datasets_end_to_end(real_datasets, tmp_path, capsys):
    """What `make eval-zeroshot` runs, on the fixture datasets: their table, and a line per absent one."""
    from flows.cli import main

    weights, student = real_datasets
    out = tmp_path / "zs"
    assert main(["evaluate", "--zeroshot", "--student", f"A6={student}", "--teacher-weights", str(weights),
                 "--no-runtime", "--no-pictures", "--out", str(out)]) == 0
    captured = capsys.readouterr()
    stdout = captured.out.splitlines()
    for dataset, split in EXPECTED:  # without --verbose, a progress bar per split says what is running
        assert f"evaluate {dataset}/{split}:" in captured.err, (dataset, split)
    skipped = [x for x in stdout if x.startswith("zero-shot: skipped")]
    absent = {(p.dataset, p.split) for p in PROTOCOLS} - set(EXPECTED)
    assert len(skipped) == len(absent) == 5
    for dataset, split in absent:
        assert sum(f"skipped {dataset}/{split}: no manifest" in x for x in skipped) == 1

    cells = pd.read_csv(out / "zeroshot.csv")
    for (dataset, split), horizons in EXPECTED.items():
        d = cells[(cells["dataset"] == dataset) & (cells["split"] == split)]
        assert list(d[d["method"] == "oracle"].drop_duplicates("horizon")["horizon"]) == horizons
        for metric in ("abs_rel_ss", "delta1_ss", "abs_rel_med", "delta1_med"):
            m = d[d["metric"] == metric]
            assert set(m["method"]) == DEPTH_METHODS and len(m) == len(DEPTH_METHODS) * len(horizons)
            assert np.isfinite(m["value"]).all(), (dataset, metric)
        assert (d[d["metric"] == "nonfinite_frac"]["value"] == 0).all()
    # two Waymo cameras = two sequences: an interval over sequences that holds the mean
    w = cells[(cells["dataset"] == "waymo") & (cells["metric"] == "abs_rel_ss")]
    assert (w["sequences"] == 2).all() and (w["lo"] <= w["value"] + 1e-12).all() and (w["value"] <= w["hi"] + 1e-12).all()
    assert (cells[cells["dataset"] != "waymo"]["sequences"] == 1).all()

    text = (out / "report.md").read_text()
    head = next(x for x in text.splitlines() if x.startswith("| Method | KITTI eigen_test @0.2s AbsRel"))
    assert head.count("AbsRel") == head.count("δ1") == sum(map(len, EXPECTED.values()))
    assert "nuScenes mini_val @2.5s δ1" in head and "Waymo validation @2s AbsRel" in head
    for label in ("Oracle", "Copy Last", "CUT3R-Prompt", "FR3D (A6)"):
        row = next(x for x in text.splitlines() if x.startswith(f"| {label} |"))  # the scale & shift table's
        values = [float(c.strip(" *")) for c in row.strip(" |").split("|")[1:]]
        assert len(values) == head.count("|") - 2 and np.isfinite(values).all(), row
    assert "FR3D (A6) minus each method" in text and "## Skipped" in text and "`fr3d evaluate --zeroshot`" in text
    # each split's own report, with motion masks in all three: static and dynamic rows
    for dataset, split in EXPECTED:
        sub = (out / f"{dataset}-{split}" / "report.md").read_text()
        assert "static regions" in sub and "dynamic regions" in sub
    # KITTI scored only from Eigen test frames with room for context and 2 s: frames 3 and 6
    kw = pd.read_parquet(out / "kitti-eigen_test" / "windows.parquet")
    assert set(kw["start"]) == {0, 3}
    # another teacher has no stores of these splits: each is skipped, the line naming the store it lacks
    other = micro_teacher_file(tmp_path / "other.safetensors", seed=1)
    found, skipped = present(EvalConfig(teacher_weights=str(other)))
    assert found == [] and len(skipped) == len(PROTOCOLS)
    for s in skipped:
        if (s.dataset, s.split) in EXPECTED:
            assert f"no token store for {s.dataset}/{s.split}" in s.line() and ".zarr" in s.line()
            assert "other.safetensors" in s.line() and len(s.line().splitlines()) == 1


def test_each_split_gets_its_protocol(roots):
    cfg = EvalConfig(students={"A6": "s.safetensors"}, horizons=(0.5,), stride=2, tag="x")
    by = {(p.dataset, p.split): p for p in PROTOCOLS}
    k = protocol_config(cfg, by[("kitti", "eigen_test")], roots[1])
    assert (k.dataset, k.splits, k.horizons, k.anchor, k.depth_crop) == ("kitti", ("eigen_test",), HORIZONS_10HZ,
                                                                          "eigen_test_frame", "eigen")
    assert not k.zeroshot and k.students == cfg.students and k.stride == 2 and k.out.endswith("kitti-eigen_test")
    assert protocol_config(cfg, by[("nuscenes", "val")], roots[1]).horizons == HORIZONS_12HZ
    assert protocol_config(cfg, by[("re10k", "test")], roots[1]).horizons == "frames:1,3,5"
    # the synthetic splits as the demo scores them: horizons by frame rate, every stride-th window, whole frame
    s = protocol_config(cfg, by[("synthetic", "zs-12hz")], roots[1])
    assert (s.horizons, s.anchor, s.depth_crop) == (None, None, None)


def test_absent_datasets_are_skipped_with_a_reason(roots):
    found, skipped = present(EvalConfig())
    assert found == [] and len(skipped) == len(PROTOCOLS)
    assert all(s.line().startswith(f"zero-shot: skipped {s.dataset}/{s.split}: no manifest ") for s in skipped)
    assert all(len(s.line().splitlines()) == 1 for s in skipped)


def test_anchored_windows_and_the_eigen_crop():
    cfg = EvalConfig(anchor="eigen_test_frame")
    extras = [{"eigen_test_frame": i % 3 == 0} for i in range(30)]
    lines = []
    starts = window_starts(cfg, extras, context=4, max_steps=5, stride=2, where="kitti/eigen_test/d", log=lines.append)
    # last context frame s + 6 must be an anchor and s + 6 + 10 <= 29
    assert starts == [0, 3, 6, 9, 12] and all((s + 6) % 3 == 0 for s in starts)
    assert len(lines) == 1 and "5 of 10 eigen_test_frame frames lack 4 context frames or 5 forecast steps" in lines[0]
    assert window_starts(EvalConfig(stride=4), extras, 4, 5, 2, "x") == [0, 4, 8, 12]

    from fr3d_core.teacher.preprocess import plan_crop

    crop = plan_crop((375, 1242), 224)
    m = depth_crop_mask("eigen", (375, 1242), crop)
    assert m.shape == crop.out_size
    rows, cols = np.where(m)
    # Garg's crop, rows 0.408-0.992 H, columns 0.036-0.964 W, in the resized and cropped frame
    sy, sx = crop.scale
    assert math.isclose(rows.min(), int(0.40810811 * 375) * sy - crop.top, abs_tol=1.5)
    assert math.isclose(cols.min(), int(0.03594771 * 1242) * sx - crop.left, abs_tol=1.5)
    assert m[-1].any() and not m[0].any()


def test_region_tables_are_left_out_without_motion_masks():
    from pipeline.reporting.report import _method_tables

    rows = [{"dataset": "kitti", "split": "train", "method": m, "label": m, "role": "", "horizon": "1s",
             "seconds": 1.0, "steps": 5, "region": "all", "metric": k, "value": 0.2, "n": 3}
            for m in ("oracle", "copy-last") for k in ("abs_rel_ss", "delta1_ss")]
    text = "\n".join(_method_tables(pd.DataFrame(rows)))
    assert "Depth, scale & shift" in text and "static regions" not in text and "dynamic regions" not in text
    rows += [{**rows[0], "region": "static"}]
    assert "static regions" in "\n".join(_method_tables(pd.DataFrame(rows)))


def test_a_split_without_depth_gt_is_scored_on_poses():
    """RE10K-style data (depth_kind none): no depth record, no error; the poses are still scored."""
    from fr3d_core import rigid
    from fr3d_core.horizons import horizon_steps
    from fr3d_core.rollout.methods import Forecast
    from fr3d_core.rollout.scoring import score_window

    c2w = np.stack([rigid.make(rigid.rot_y(0.02 * t), np.array([0.1 * t, 0, 0.3 * t])) for t in range(10)])
    f = Forecast(depth={k: np.full((4, 6), 2.0) for k in (1, 3)}, c2w=c2w[4:7])
    recs = score_window(f, {"depth": None, "c2w": c2w}, 3, horizon_steps("frames:1,3", np.arange(10)), c2w[3],
                        None, static_camera=False)
    assert {r["metric"] for r in recs} == {"ate", "rpe_t", "rpe_r"} and {r["horizon"] for r in recs} == {"t+3"}
    assert recs[0]["value"] == pytest.approx(0, abs=1e-9)
