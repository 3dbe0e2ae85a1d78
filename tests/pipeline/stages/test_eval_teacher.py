"""eval-teacher scores whole sequences against ground truth and writes its table and pictures."""

from __future__ import annotations

import json
import math

from pipeline.stages.eval_teacher import evaluate_teacher, results_markdown
from pipeline.stages.ingest import ingest_frames
from tests.factories import micro_teacher_file


def test_scores_table_and_figures(tiny_world_copy, roots, tmp_path):
    ingest_frames("synthetic", splits=["val", "zs-wide"], log=lambda *_: None)
    weights = micro_teacher_file(tmp_path / "micro.safetensors")
    out = tmp_path / "res" / "micro.json"
    res = evaluate_teacher(weights, splits=("val", "zs-wide"), out=out, log=lambda *_: None)
    assert set(res) == {"val", "zs-wide"}
    assert res["val"]["frames"] == 12 and res["val"]["input_size"] == [144, 224]
    assert res["zs-wide"]["input_size"] == [64, 224]  # 320x96 -> long side 224, cropped to 16-px multiples
    for r in res.values():
        for align in ("scale_shift", "median", "none"):
            assert math.isfinite(r["depth"][align]["abs_rel"]) and 0 <= r["depth"][align]["delta1"] <= 1
        assert r["pose"]["ate"] >= 0 and math.isfinite(r["pose"]["rpe_r"])
    # an untrained teacher is poor, but a per-frame scale+shift fit always beats predicting zero (AbsRel 1)
    assert res["val"]["depth"]["scale_shift"]["abs_rel"] < 1.0
    assert json.loads(out.read_text())["splits"]["val"]["frames"] == 12
    assert (out.parent / "micro_val.png").stat().st_size > 1000
    assert "| val |" in results_markdown(res)
    both = results_markdown(res, ("new", res), label="old").splitlines()  # two teachers, a split's rows together
    assert [r.split("|")[1:3] for r in both[2:4]] == [[" val ", " old "], [" val ", " new "]]
    assert len({r.count("|") for r in both}) == 1
    assert res["val"]["motion_ratio"]["late"] is None  # short sequences: no step from frame 16 on
    split = evaluate_teacher(weights, splits=("val",), out=out, late_from=3, log=lambda *_: None)["val"]
    ratio = split["motion_ratio"]
    assert ratio["early"] >= 0 and ratio["late"] >= 0 and split["late_from"] == 3
    assert split["motion_corr"] is None or -1 <= split["motion_corr"] <= 1
    assert "readout" not in res["val"]  # 6-frame sequences at 10 Hz: no frame a second after the 4th
    near = evaluate_teacher(weights, splits=("val",), out=out, readout_s=0.2, log=lambda *_: None)["val"]["readout"]
    assert near["seconds"] == 0.2 and 0 <= near["prompt"] < 1.0 and 0 <= near["copy_last"] < 1.0
    assert " s) |" in results_markdown({"val": {**res["val"], "readout": near}})
