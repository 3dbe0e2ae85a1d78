"""``fr3d ship-teacher``: it refuses an unfinished curriculum; it puts the last stage's weights in place with the
curves and a card that scores the previous teacher beside the new one; a rerun after the swap still compares
against the previous teacher and scores nothing again."""

from __future__ import annotations

import json

import pytest
import torch

from cache_schema.errors import ValidationError
from fr3d_core.teacher.checkpoint import load_teacher
from pipeline.data.manifests import load_manifest
from pipeline.stages.ingest import ingest_frames
from pipeline.studies.ship_teacher import (ShipTeacherConfig, curriculum_flags, runs_from_final, ship_teacher, stage_runs,
                                           teacher_checks)
from pipeline.teacher_curriculum import CurriculumConfig, run_curriculum
from tests.factories import micro_teacher_file

quiet = {"log": lambda *_: None}


def _tables(markdown: str) -> list[list[str]]:
    tables, run = [], []
    for line in markdown.splitlines() + [""]:
        if line.startswith("|"):
            run.append(line)
        elif run:
            tables.append(run)
            run = []
    return tables


@pytest.fixture
def shipping(tiny_world_copy, roots, tmp_path):
    ingest_frames("synthetic", splits=["train", "val"], log=lambda *_: None)
    # as by default, the curriculum starts from the default teacher's file, which the shipping replaces
    (tmp_path / "weights").mkdir()
    init = micro_teacher_file(tmp_path / "weights" / "teacher.safetensors")
    return ShipTeacherConfig(init=str(init), data=("synthetic/train",), pair_steps=2, recurrent_steps=2,
                             joint_steps=2, readout_steps=2, joint_data=("synthetic/train",), out=str(tmp_path / "runs"),
                             splits=("val",), other_world="tiny", other_seed=5, probe_pairs=64,
                             name="teacher", weights_dir=str(tmp_path / "weights"), work=str(tmp_path / "work"))


@pytest.mark.slow
def test_ship_teacher_puts_the_curriculums_teacher_in_place_scored_beside_the_previous(shipping, roots, tmp_path):
    with pytest.raises(ValidationError, match="stage 'pairs' is not finished"):
        ship_teacher(shipping, **quiet)
    run_curriculum(shipping, progress=False, **quiet)
    runs = stage_runs(shipping)
    assert list(runs) == ["pairs", "recurrent", "joint", "readout"]
    assert runs_from_final(runs["readout"]) == runs
    # a curriculum that ended at the joint stage (before the readout stage existed) ships from it
    assert runs_from_final(runs["joint"]) == {k: runs[k] for k in ("pairs", "recurrent", "joint")}
    with pytest.raises(ValidationError, match="not a joint or readout run"):
        runs_from_final(runs["recurrent"])

    stale = tmp_path / "weights" / "teacher-loss.csv"  # the previous teacher's loose curve file
    stale.write_text("step,loss\n")
    r = ship_teacher(shipping, **quiet)
    target = tmp_path / "weights" / "teacher.safetensors"
    assert not stale.exists()
    assert r["weights"] == str(target)
    shipped, final = load_teacher(target).state_dict(), load_teacher(runs["readout"] / "teacher.safetensors").state_dict()
    assert shipped.keys() == final.keys() and all(torch.equal(shipped[k], final[k]) for k in final)
    curves = sorted(p.name for p in (tmp_path / "weights" / "teacher-curves").iterdir())
    assert {"pairs-loss.csv", "pairs-val.csv", "recurrent-val.csv", "joint-loss.csv", "readout-val.csv"} <= set(curves)

    card = (tmp_path / "weights" / "teacher.md").read_text()
    for stage in ("| pairs |", "| recurrent |", "| joint |", "| readout |"):
        assert stage in card
    assert "| val | previous |" in card and "| val | new |" in card  # eval-teacher, side by side
    assert "| previous |" in card and "| new |" in card  # the motion diagnosis' rows
    assert "world seed 5" in card
    assert "## Targets" in card and "| fresh val pairs, step-length corr at k = 1 |" in card
    assert "| val (other seed): step-length corr |" in card
    train = load_manifest("synthetic", "train")  # each stage's data with its counts
    n_seq = len(set(train.column("sequence_id").to_pylist()))
    assert card.count(f"synthetic/train ({n_seq:,} sequences, {train.num_rows:,} frames)") == 4
    for table in _tables(card):  # every row as wide as its header, the separator included
        assert len({row.count("|") for row in table}) == 1, table
    # the other seed's val is a world of its own, not the ingested val
    other = json.loads((tmp_path / "work" / "tiny-seed5" / "synthetic" / "val" / "_split.json").read_text())
    ours = json.loads((roots[0] / "synthetic" / "val" / "_split.json").read_text())
    assert other["split_hash"] != ours["split_hash"] and other["seed"] == 5
    new_scores = json.loads(next((tmp_path / "work").glob("new-*/eval-teacher.json")).read_text())
    assert new_scores["splits"]["val"]["frames"] > 0

    assert "From the previous default teacher" in card
    assert "(its encoder kept through stages 1 and 2, trained in stage 3 after its 200 heads-only steps)" in card
    assert "a pair stage, a recurrent stage, a joint stage, a readout stage" in card
    # after the swap the target (and the curriculum's init) is the new teacher; a rerun still finds the runs and
    # scores the previous one, from its files
    score_files = sorted((tmp_path / "work").glob("*-*/*.json"))
    stamps = [p.stat().st_mtime_ns for p in score_files]
    assert len(score_files) == 6  # eval-teacher, its other seed and the motion diagnosis, per teacher
    again = ship_teacher(shipping, **quiet)
    assert again["previous"]["splits"] == r["previous"]["splits"]
    assert [p.stat().st_mtime_ns for p in sorted((tmp_path / "work").glob("*-*/*.json"))] == stamps
    assert (tmp_path / "weights" / "teacher.md").read_text() == card

    # keyed otherwise (another stage-1 length: its key names no run), the runs are found from the last run's folder
    moved = ShipTeacherConfig(**{**shipping.__dict__, "pair_steps": 7})
    with pytest.raises(ValidationError, match="--final-run"):
        ship_teacher(moved, **quiet)
    by_folder = ship_teacher(ShipTeacherConfig(**{**moved.__dict__, "final_run": str(runs["readout"])}), **quiet)
    assert by_folder["runs"] == {k: str(v) for k, v in runs.items()}
    assert by_folder["previous"]["splits"] == r["previous"]["splits"]
    assert "From the previous default teacher" in (tmp_path / "weights" / "teacher.md").read_text()


def test_curriculum_flags_name_what_differs_from_the_default():
    assert curriculum_flags(CurriculumConfig()) == ""
    cfg = CurriculumConfig(pair_steps=5, data=("synthetic/a", "synthetic/b"), threads=1)
    assert curriculum_flags(cfg) == "--data synthetic/a synthetic/b --pair-steps 5"  # where it ran is not a flag


def test_ship_teacher_will_not_score_the_new_teacher_as_its_own_previous(shipping, tmp_path):
    run_curriculum(shipping, progress=False, **quiet)
    final = stage_runs(shipping)["readout"] / "teacher.safetensors"
    with pytest.raises(ValidationError, match="already the new teacher"):
        ship_teacher(ShipTeacherConfig(**{**shipping.__dict__, "previous": str(final)}), **quiet)


def _split(corr, early, late, ate=1.0, abs_rel=0.1):
    return {"motion_corr": corr, "motion_ratio": {"early": early, "late": late}, "late_from": 16,
            "pose": {"ate": ate}, "depth": {"scale_shift": {"abs_rel": abs_rel}}}


def test_the_targets_hold_where_each_score_meets_its_own():
    old = {"splits": {"val": _split(0.2, 0.6, 0.0, 6.4, 0.199), "zs-wide": _split(0.1, 0.7, 0.1, abs_rel=0.275)}}
    val = {**_split(0.85, 0.9, 1.3, 1.9, 0.16), "readout": {"prompt": 0.33, "copy_last": 0.334, "seconds": 1.0}}
    new = {"motion": {"fresh": {"k1": {"corr": 0.89}, "k3": {"corr": 0.93}}},
           "splits": {"val": val, "zs-wide": _split(0.81, 1.25, 0.8, abs_rel=0.276)},
           "other_seed": {"val": _split(0.79, 1.0, 1.0)}}
    got = {c["check"]: c["holds"] for c in teacher_checks(old, new)}
    assert got == {
        "fresh val pairs, step-length corr at k = 1": False, "fresh val pairs, step-length corr at k = 3": True,
        "val: step-length corr": True, "val: motion ratio before frame 16": True, "val: motion ratio from frame 16": False,
        "zs-wide: step-length corr": True, "zs-wide: motion ratio before frame 16": True,
        "zs-wide: motion ratio from frame 16": True,  # the range's ends are inside
        "val (other seed): step-length corr": False, "val (other seed): motion ratio before frame 16": True,
        "val (other seed): motion ratio from frame 16": True,
        "val: ATE (m)": True, "val: AbsRel s+s": True, "val: CUT3R-Prompt AbsRel s+s 1 s ahead": True,
        "zs-wide: AbsRel s+s": False}  # no worse than the previous teacher's 0.275
