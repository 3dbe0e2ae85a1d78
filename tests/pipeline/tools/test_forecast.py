"""``fr3d forecast`` with the shipped teacher and FR3D on a rendered val sequence (12 frames at 10 Hz): as a folder
of frames, as an mp4 of the same frames, and as ``synthetic/val:seq_0000`` of the manifests; and its bad inputs."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from fr3d_core import rigid
from pipeline.infra import paths
from pipeline.cli import main
from pipeline.tools.forecast import file_sha256
from pipeline.tools.forecast_files import FORMAT
from tests.pipeline.tools.test_export import read_glb, read_ply

SHIPPED_FR3D = paths.WEIGHTS_DIR / paths.SHIPPED_STUDENTS["A6-shipped"]


def _record(out):
    return json.loads((out / "forecast.json").read_text())


def test_a_folder_of_frames_gets_every_output_and_each_reads_back(shipped_forecasts):
    out = shipped_forecasts.folder_out
    r = _record(out)
    assert r["format"] == FORMAT and r["input"]["kind"] == "folder" and r["input"]["fps"] == 10.0
    assert r["input"]["frames"] == 12 and r["input"]["size"] == [144, 224]
    # the shipped FR3D steps 0.2 s: 2 frames at 10 Hz; the last window of 12 frames ends on frame 11
    assert [c["index"] for c in r["frames_used"]["context"]] == [5, 7, 9, 11]
    assert [c["name"] for c in r["frames_used"]["context"]] == [f"frame_{i:04d}.png" for i in (5, 7, 9, 11)]
    assert r["frames_used"]["teacher_read"] == {"first": 0, "last": 11, "count": 12}
    assert [(h["label"], h["steps"]) for h in r["horizons"]] == [("0.2s", 1), ("0.6s", 3), ("1s", 5), ("2s", 10)]
    assert r["window"]["frame_stride"] == 2 and r["window"]["step_s"] == pytest.approx(0.2)
    ctx, fc = np.array(r["cameras"]["context"]), np.array(r["cameras"]["forecast"])
    assert ctx.shape == (4, 4, 4) and fc.shape == (10, 4, 4)
    np.testing.assert_allclose(ctx[-1], np.eye(4), atol=1e-9)  # the frame of the poses: the last context camera
    assert all(rigid.orthonormality_error(c) < 1e-5 for c in fc)
    assert r["models"]["student"]["sha256"] == file_sha256(SHIPPED_FR3D)
    assert r["models"]["student"]["teacher_weights_sha256"] == r["models"]["teacher"]["sha256"]
    assert r["intrinsics"]["source"] == "teacher focal" and np.array(r["intrinsics"]["K"])[0, 0] > 0
    assert not (out / "stale.txt").exists()  # the previous forecast there was replaced whole
    assert not list(out.parent.glob(f".{out.name}*"))  # and no temporary is left beside it
    from pipeline.data.images import read_depth

    for h in r["horizons"]:
        f = h["files"]
        depth = np.load(out / f["depth_npy"])
        assert depth.shape == (144, 224) and depth.dtype == np.float32 and np.isfinite(depth).all()
        png = read_depth(out / f["depth_png"])  # 16-bit, metres = value / 256 as forecast.json says
        assert r["depth_png"]["scale"] == 256.0
        near = depth < 255  # the PNG keeps 0-256 m (0 = none)
        np.testing.assert_allclose(png[near], depth[near], atol=0.5 / 256 + 1e-6)
        assert (out / f["depth_colour_png"]).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        # the PLY: the pixels within 40 m of their camera, moved into the last context camera by the forecast pose
        _, ply = read_ply(out / f["ply"])
        v = ply["vertex"]
        xyz = np.stack([v["x"], v["y"], v["z"]], 1).astype(np.float64)
        own = rigid.apply(rigid.invert(fc[h["steps"] - 1]), xyz)
        keep = (depth > 0) & (depth < 40)
        assert len(v) == keep.sum() > 1000
        np.testing.assert_allclose(own[:, 2], depth[keep], rtol=1e-4, atol=1e-4)
    doc, blob = read_glb(out / "scene.glb")
    names = [m["name"] for m in doc["meshes"]]
    assert names[:5] == ["context", "forecast_0p2s", "forecast_0p6s", "forecast_1s", "forecast_2s"]
    assert {"camera_path", "context_frusta", "frustum_2s"} <= set(names)
    path = doc["meshes"][names.index("camera_path")]["primitives"][0]
    acc = doc["accessors"][path["attributes"]["POSITION"]]
    got = np.frombuffer(blob, "<f4", count=3 * acc["count"], offset=doc["bufferViews"][acc["bufferView"]]["byteOffset"])
    np.testing.assert_allclose(got.reshape(-1, 3), np.concatenate([ctx[:, :3, 3], fc[:, :3, 3]]), atol=1e-5)
    page = (out / "forecast.html").read_text()
    assert "<script src" not in page and "<link" not in page and "@import" not in page  # everything inline
    assert "plotly.js v" in page and "Plotly.newPlot" in page


def test_folder_and_video_give_the_same_forecast(shipped_forecasts):
    a, b = _record(shipped_forecasts.folder_out), _record(shipped_forecasts.video_out)
    assert b["input"]["kind"] == "video" and b["input"]["fps"] == 10.0 and b["input"]["frames"] == 12
    assert b["frames_used"]["context"][-1]["name"] == "clip.mp4 frame 11"
    assert [h["steps"] for h in a["horizons"]] == [h["steps"] for h in b["horizons"]]
    for ha, hb in zip(a["horizons"], b["horizons"]):
        da = np.load(shipped_forecasts.folder_out / ha["files"]["depth_npy"])
        db = np.load(shipped_forecasts.video_out / hb["files"]["depth_npy"])
        rel = np.abs(da - db) / da
        # mp4v's compression is all that differs: 0.5-1.3 % median at 2 cores on 2026-12-24
        assert np.median(rel) < 0.03, (ha["label"], np.median(rel))
        assert 0 < np.median(rel)  # they are two inputs, not one file read twice
    ca, cb = np.array(a["cameras"]["forecast"]), np.array(b["cameras"]["forecast"])
    moved = np.linalg.norm(ca[:, :3, 3], axis=1)
    assert moved[-1] > 1.0  # the camera does move over the 2 s ...
    assert np.linalg.norm(ca[:, :3, 3] - cb[:, :3, 3], axis=1).max() < 0.05  # ... and both inputs say by how much


def test_a_manifest_sequence_forecasts_exactly_what_export_does(tiny_world_copy, roots, shipped_forecasts, tmp_path):
    from pipeline.data.clips import open_clip
    from pipeline.tools.export import ExportConfig, rollout
    from pipeline.stages.extract import ExtractConfig, extract_tokens
    from pipeline.tools.forecast import ForecastConfig, manifest_store, plan_window, store_tokens, teacher_tokens
    from pipeline.stages.ingest import ingest_frames
    from pipeline.data.stores import frozen_teacher, teacher_identity, weights_path

    ingest_frames("synthetic", splits=["val"], log=lambda *_: None)
    extract_tokens(ExtractConfig(split="val"), progress=False, log=lambda *_: None)
    out = tmp_path / "manifest"
    assert main(["forecast", "synthetic/val:seq_0000", "--start", "1", "--horizons", "0.2", "0.4", "--out", str(out),
                 "--no-progress"]) == 0
    rec = _record(out)
    assert rec["frames_used"]["tokens"].startswith("token store ") and rec["window"]["last_context_frame"] == 7
    r = rollout(ExportConfig(student=str(SHIPPED_FR3D), start=1, horizons=(0.2, 0.4)))
    s = r.sample
    assert (s.start, s.end, s.stride) == (1, 7, 2)
    f = s.forecasts[r.method]
    for h in s.horizons:
        np.testing.assert_array_equal(np.load(out / f"depth_{h.label.replace('.', 'p')}.npy"), f.depth[h.steps])
    # the forecast cameras too, in the last context camera; export decodes that camera's pose for all its windows
    # of the sequence at once (two here), this one alone: float32's last bit apart
    to_ctx = rigid.invert(s.ctx_c2w)
    np.testing.assert_allclose(np.array(rec["cameras"]["forecast"]), np.stack([to_ctx @ c for c in f.c2w]),
                               rtol=0, atol=2e-6)
    # The folder of the same frames goes through the teacher, as the extraction did: the same pose tokens to the
    # bit (the store keeps them in float16), the spatial ones within the q8-groups codec's rounding.
    ident = teacher_identity(None)
    teacher = frozen_teacher(weights_path(None))
    folder = open_clip(str(shipped_forecasts.frames))
    w = plan_window(ForecastConfig(input="x", start="1", horizons=(0.2, 0.4)), folder, 0.2)
    mine = teacher_tokens(teacher, folder, w, ident.config.long_side, ident.config.patch_size, progress=False)
    manifest = open_clip("synthetic/val:seq_0000")
    stored = store_tokens(manifest, w, manifest_store(manifest, None))
    assert mine.indices == stored.indices == [1, 3, 5, 7] and mine.read == 8  # nothing after the window is read
    np.testing.assert_array_equal(mine.rgb, stored.rgb)
    np.testing.assert_array_equal(mine.pose.half().float().numpy(), stored.pose.numpy())
    x = mine.spatial.half().float()
    for lo, hi in (0, 128), (128, 224), (224, 320), (320, 416):  # the codec's channel groups, 8 bits a frame each
        g = x[..., lo:hi].flatten(1)
        step = (g.max(1).values - g.min(1).values) / 255
        err = (g - stored.spatial[..., lo:hi].flatten(1)).abs().max(1).values
        assert (err <= 0.55 * step).all(), (lo, (err / step).tolist())


@pytest.fixture
def frames_dir(tiny_world_dir, tmp_path):
    d = tmp_path / "frames"
    shutil.copytree(tiny_world_dir / "val" / "seq_0000" / "rgb", d)
    return d


def _bad_empty(d, tmp):
    for p in d.iterdir():
        p.unlink()
    return [str(d)], str(d), "no frames in the folder"


def _bad_short(d, tmp):
    for p in sorted(d.iterdir())[3:]:
        p.unlink()
    return [str(d)], str(d), "3 frames; the context needs 7 (4 frames, 2 apart)"


def _bad_not_video(d, tmp):
    f = tmp / "notes.mp4"
    f.write_text("not a video")
    return [str(f)], str(f), "not a video OpenCV can read"


def _bad_unreadable(d, tmp):
    p = d / "frame_0003.png"
    p.write_bytes(p.read_bytes()[:500])
    return [str(d)], "frame_0003.png", "truncated PNG"


def _bad_sizes(d, tmp):
    import cv2

    p = d / "frame_0004.png"
    cv2.imwrite(str(p), cv2.resize(cv2.imread(str(p)), (112, 72)))
    return [str(d)], "frame_0004.png", "frame is 112x72, the clip's first 224x144"


def _bad_horizon(d, tmp):
    return [str(d), "--horizons", "1.0", "3.0"], "--horizons 3s", "15 steps of 0.2 s; the student rolls out at most 10"


def _bad_start(d, tmp):
    return [str(d), "--start", "8"], str(d), "12 frames; the window from frame 8 needs 15 (4 context frames, 2 apart)"


def _bad_teacher(d, tmp):
    from tests.factories import micro_teacher_file

    return ([str(d), "--teacher", str(micro_teacher_file(tmp / "micro.safetensors"))], SHIPPED_FR3D.name,
            "the student was distilled from another teacher")


def _bad_out(d, tmp):
    out = tmp / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    return [str(d)], str(out), "--out exists and is not a previous forecast"


@pytest.mark.parametrize("make", [_bad_empty, _bad_short, _bad_not_video, _bad_unreadable, _bad_sizes, _bad_horizon,
                                  _bad_start, _bad_teacher, _bad_out], ids=lambda f: f.__name__[5:])
def test_bad_inputs_are_one_line_and_leave_out_as_it_was(make, frames_dir, roots, tmp_path, capsys):
    argv, where, rule = make(frames_dir, tmp_path)
    out = tmp_path / "out"
    before = sorted(p.name for p in out.iterdir()) if out.exists() else None
    assert main(["forecast", *argv, "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("fr3d forecast: error: ")
    assert where in err[0] and rule in err[0], err[0]
    assert (sorted(p.name for p in out.iterdir()) if out.exists() else None) == before  # nothing half-written
    assert not list(tmp_path.glob(".out*"))
