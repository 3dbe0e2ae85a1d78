"""`fr3d cache study` on the tiny world: two codecs, a micro teacher and a tiny student of a few steps."""

from __future__ import annotations

import json

import pytest
import zarr

from cache_schema.codecs import Uint8Quantize
from cache_schema.errors import ValidationError
from pipeline.cli import main as cli_main
from pipeline.stages.extract import ExtractConfig, extract_tokens
from pipeline.stages.ingest import ingest_frames
from pipeline.data.stores import store_path
from tests.factories import micro_teacher_file, TINY_STUDENT as TINY


def test_study_table_for_two_codecs(tiny_world_copy, roots, tmp_path, capsys):
    from pipeline.studies.cache_study import CacheStudyConfig, run_study

    ingest_frames("synthetic", splits=["train", "val"], log=lambda *_: None)
    weights = micro_teacher_file(tmp_path / "micro.safetensors")
    lossless = "blosc-zstd3-bitshuffle"
    for split in ("train", "val"):
        extract_tokens(ExtractConfig(split=split, weights=str(weights), codec=lossless), progress=False,
                       log=lambda *_: None)
    val, train = (store_path("synthetic", s, weights, codec=lossless) for s in ("val", "train"))
    # a lossy store is no reference: its errors would be measured from rounded tokens
    extract_tokens(ExtractConfig(split="val", weights=str(weights)), progress=False, log=lambda *_: None)
    lossy = store_path("synthetic", "val", weights)
    assert lossy != val and lossy.parent == val.parent  # side by side, the codec in the name
    with pytest.raises(ValidationError, match=r"q8-groups is lossy"):
        run_study(CacheStudyConfig(store=str(lossy), codecs=("zstd3",), depth_frames=1,
                                   teacher_weights=str(weights), workdir=str(tmp_path / "w0")))
    before = {p: sorted(x.name for x in p.rglob("*")) for p in (val, train)}
    cfg = CacheStudyConfig(store=str(val), train=str(train), codecs=("zstd3", "q8"), student_steps=2,
                           student_batch=2, horizon_s=0.4, depth_frames=3, teacher_weights=str(weights),
                           student_fields={"model_overrides": TINY, "frame_stride": 1, "max_horizon": 2},
                           workdir=str(tmp_path / "work"), keep_stores=True, out=str(tmp_path / "study"))
    r = run_study(cfg, log=lambda *_: None)
    rows = {row["codec"]: row for row in r["rows"]}
    assert set(rows) == {"zstd3", "q8"}
    ll, q8 = rows["zstd3"], rows["q8"]
    assert ll["lossless"] and ll["token_rel_rms"]["all"] == 0 and ll["depth_change"] == 0
    assert ll["forecast_abs_rel"] == r["reference"]["forecast"] and ll["within"]  # bit-identical: shared
    assert not q8["lossless"] and 0 < q8["token_rel_rms"]["all"] < 0.02 and q8["ratio"] > ll["ratio"]
    assert q8["forecast_abs_rel"] is not None and q8["forecast_abs_rel"] > 0 and q8["student"] != ll["student"]
    assert set(q8["token_rel_rms"]) == {*zarr.open_group(str(val), mode="r").attrs["channel_groups"], "all"}
    # the re-encoded store is a valid store of its codec; the given stores are untouched
    # (train and val stores have the same folder and file names: the re-encoded ones must stay apart)
    for role, split in (("eval", "val"), ("train", "train")):
        g = zarr.open_group(str(tmp_path / "work" / "stores" / "q8" / role / val.name), mode="r")
        assert g.attrs["codec"] == "q8" and isinstance(g["spatial"].metadata.codecs[0], Uint8Quantize)
        assert g.attrs["split"] == split
    assert before == {p: sorted(x.name for x in p.rglob("*")) for p in (val, train)}
    md = (tmp_path / "study" / "study.md").read_text()
    assert "| q8" in md and "| zstd3" in md and "bytes/frame" in md and "within 1 %" in md
    saved = json.loads((tmp_path / "study" / "study.json").read_text())
    assert saved["smallest_within_bounds"] == r["smallest_within_bounds"]
    assert r["smallest_within_bounds"] in ("q8", "zstd3")

    # the command: no student, one codec, the table printed
    assert cli_main(["cache", "study", str(val), "--codecs", "bitround-k5", "--depth-frames", "2",
                     "--teacher-weights", str(weights), "--out", str(tmp_path / "cli"), "--quiet",
                     "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "| bitround-k5" in out and (tmp_path / "cli" / "study.md").is_file()
