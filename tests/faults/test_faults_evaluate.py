"""Bad inputs of the evaluate stage: a token store of an older manifest, and a student that diverged.

Both were silently wrong before their rule existed: evaluation after a re-ingest read the new manifest
through the old store's row numbers, and NaN forecasts were dropped pixel by pixel (an all-NaN window
vanished), so a diverged method was scored on whatever was left of it.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
import torch
from tests.fixtures.waymo import SEGMENT, write_waymo

import cache_schema.token_store as TS
from cache_schema.errors import ValidationError
from fr3d_core.student.checkpoint import save_student
from fr3d_core.student.config import StudentConfig
from fr3d_core.student.model import Forecaster
from pipeline.infra.atomic import TMP_SUFFIX
from pipeline.stages.evaluate import EvalConfig, evaluate_rollouts
from pipeline.stages.extract import ExtractConfig, extract_tokens
from pipeline.stages.ingest import ingest_frames
from pipeline.data.manifests import manifest_path
from pipeline.data.stores import resolve_stores
from tests.factories import micro_teacher_file, TINY_STUDENT as TINY

quiet = dict(progress=False, log=lambda *_: None)


@pytest.fixture
def waymo_store(roots, tmp_path):
    """A 6-frame Waymo v2 segment, ingested and extracted with the micro teacher: (teacher weights, data root)."""
    data, _ = roots
    write_waymo(data / "waymo", frames=6, split="validation")
    ingest_frames("waymo", log=lambda *_: None)
    weights = micro_teacher_file(tmp_path / "micro.safetensors")
    extract_tokens(ExtractConfig(dataset="waymo", split="validation", weights=str(weights)), **quiet)
    return weights, data / "waymo"


def _cfg(weights, tmp_path, **kw):
    return EvalConfig(dataset="waymo", splits=("validation",), teacher_weights=str(weights), horizons="frames:1",
                      stride=1, pictures=False, runtime=False, out=str(tmp_path / "eval"), **kw)


def _tiny_student(weights, path, nan: bool = False):
    """A tiny A6 sized for the segment's store (seeded; every weight NaN with ``nan``), saved at ``path``."""
    attrs = TS.validate_token_store(resolve_stores(("waymo/validation",), str(weights))[0])
    tc, (H, W) = attrs["teacher_config"], attrs["input_size"]
    torch.manual_seed(0)
    model = Forecaster(StudentConfig(pose_dim=tc["dec_dim"], spatial_dim=tc["enc_dim"] + 3 * tc["dec_dim"],
                                     grid=(H // 16, W // 16), **TINY))
    if nan:
        with torch.no_grad():
            for p in model.parameters():
                p.fill_(float("nan"))
    save_student(model, path, {"variant": "A6", "teacher_weights_sha256": attrs["weights_sha256"]})
    return path


@pytest.mark.bad_input("token store of an older manifest")
def test_a_store_of_an_older_manifest_is_refused(waymo_store, tmp_path):
    weights, root = waymo_store
    store = resolve_stores(("waymo/validation",), str(weights))[0]
    old = TS.validate_token_store(store)["manifest_fingerprint"]
    # the segment's camera file is rewritten (here: only its mtime) and the split ingested again, not re-extracted
    cam = root / "validation" / "camera_image" / f"{SEGMENT}.parquet"
    os.utime(cam, ns=(cam.stat().st_atime_ns, cam.stat().st_mtime_ns + 10**9))
    assert ingest_frames("waymo", log=lambda *_: None).splits[0].status == "built"
    before = sorted(p.name for p in store.iterdir())
    with pytest.raises(ValidationError) as e:
        evaluate_rollouts(_cfg(weights, tmp_path, students={}), log=lambda *_: None)
    msg = str(e.value)
    assert len(msg.splitlines()) == 1 and str(store) in msg and str(manifest_path("waymo", "validation")) in msg
    assert "another version of" in msg and old[:12] in msg and "--overwrite" in msg
    assert sorted(p.name for p in store.iterdir()) == before and not (tmp_path / "eval" / "results.csv").exists()


@pytest.mark.bad_input("diverged student (NaN weights)")
def test_a_diverged_student_is_marked_not_quietly_scored(waymo_store, tmp_path, capsys):
    from flows.cli import main

    weights, _ = waymo_store
    nan = _tiny_student(weights, tmp_path / "nan-student.safetensors", nan=True)

    r = evaluate_rollouts(_cfg(weights, tmp_path, students={"A6": str(nan)}, baselines=("oracle", "copy-last")),
                          log=lambda *_: None)
    assert len(r["warnings"]) == 1
    line = r["warnings"][0]
    assert str(nan) in line and "100.0 % non-finite depth pixels on waymo/validation" in line
    df = pd.read_parquet(r["results"])
    frac = df[df["metric"] == "nonfinite_frac"].set_index("method")["value"]
    assert frac["A6"] == 1.0 and frac["oracle"] == 0.0 and frac["copy-last"] == 0.0
    assert not ((df["method"] == "A6") & df["metric"].str.startswith("abs_rel")).any()  # nothing finite to score
    text = open(r["report"]).read()
    assert "| FR3D (A6) (diverged) |" in text and "| FR3D (A6) | 100.0 % |" in text
    # the command says it in one line on stderr, whatever its verbosity
    args = ["evaluate", "--dataset", "waymo", "--splits", "validation", "--teacher-weights", str(weights),
            "--student", f"A6={nan}", "--horizons", "frames:1", "--stride", "1", "--baselines", "oracle",
            "--no-pictures", "--no-runtime", "--out", str(tmp_path / "cli")]
    assert main(args) == 0
    err = [x for x in capsys.readouterr().err.splitlines() if "fr3d evaluate" in x]
    assert len(err) == 1 and str(nan) in err[0] and "non-finite" in err[0] and "Traceback" not in err[0]
    assert np.isfinite(frac.values).all()


# ------------------------------------------------------------------------------------------ kill points

EVAL_TIMEOUT_S = 300  # a child evaluation of the 6-frame segment takes seconds; this only bounds a hang
EVAL_KILLS = ["evaluate:after-split", "evaluate:table-before-rename:3", "evaluate:tables-written",
              "evaluate:figures-written", "evaluate:report-before-rename"]


def _evaluate_child(weights, student, out, fault: str | None = None) -> subprocess.CompletedProcess:
    """``fr3d evaluate`` of the segment and a tiny student in a child process (this test's $FR3D_DATA /
    $FR3D_CACHE), killed at ``fault`` if given; pictures on, so the PNGs are compared too."""
    env = {**os.environ, "FR3D_FAULT_AT": fault or ""}
    args = ["evaluate", "--dataset", "waymo", "--splits", "validation", "--teacher-weights", str(weights),
            "--student", f"A6={student}",
            "--horizons", "frames:1", "--stride", "1", "--no-runtime", "--no-progress", "--out", str(out)]
    return subprocess.run([sys.executable, "-m", "pipeline.cli", *args], env=env, capture_output=True, text=True,
                          timeout=EVAL_TIMEOUT_S, check=False)


def _outputs(out) -> dict[str, bytes]:
    return {str(p.relative_to(out)): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}


@pytest.fixture
def evaluate_reference(waymo_store, tmp_path):
    """(teacher weights, student, output folder, the files of an uninterrupted evaluation), the folder emptied
    again."""
    weights, _ = waymo_store
    student = _tiny_student(weights, tmp_path / "student.safetensors")
    out = tmp_path / "eval-kill"
    done = _evaluate_child(weights, student, out)
    assert done.returncode == 0, done.stderr[-2000:]
    reference = _outputs(out)
    assert {"report.md", "results.csv", "windows.parquet", "paired.csv", "claims.csv"} <= set(reference)
    assert any(name.endswith(".png") for name in reference)
    shutil.rmtree(out)
    return weights, student, out, reference


# Only the last point runs in CI; the others are exhaustive, marked here so that they are skipped before their
# reference evaluation is made (the fixture costs ~10 s a case).
EVAL_CASES = [pytest.param(f, id=f.split(":", 1)[1], marks=[pytest.mark.kill_point("evaluate", f.split(":", 1)[1])]
                           + ([] if f == EVAL_KILLS[-1] else [pytest.mark.exhaustive])) for f in EVAL_KILLS]


@pytest.mark.parametrize("fault", EVAL_CASES)
@pytest.mark.slow  # ~26 s a case: three child evaluations
def test_a_killed_evaluation_then_a_rerun_equals_an_uninterrupted_one(evaluate_reference, fault):
    """Killed (SIGKILL) at each point, an evaluation leaves no half-written file under a final name and no
    report.md before everything else is written; the rerun's files equal an uninterrupted run's byte for
    byte."""
    weights, student, out, reference = evaluate_reference
    killed = _evaluate_child(weights, student, out, fault)
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-2000:]
    left = _outputs(out) if out.exists() else {}
    assert "report.md" not in left  # the report is written last: a folder without it is an unfinished run
    for name, data in left.items():
        if not name.endswith(TMP_SUFFIX):  # a temporary the kill left is swept by the rerun (checked below)
            assert data == reference[name], name  # whatever has its final name is whole
    assert _evaluate_child(weights, student, out).returncode == 0
    assert _outputs(out) == reference
