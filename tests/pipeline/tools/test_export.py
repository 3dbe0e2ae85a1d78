"""``fr3d export`` on the tiny world: the files are read back and checked against the rollout they show."""

from __future__ import annotations

import importlib.util
import json
import struct

import numpy as np
import pytest

from cache_schema.errors import ValidationError
from fr3d_core import rigid
from fr3d_core.rollout.methods import ORACLE
from pipeline.cli import main
from pipeline.tools.export import ExportConfig, rollout
from tests.rollout_cache import HORIZONS

PLY_TYPES = {"float": "<f4", "uchar": "u1", "int": "<i4"}


def read_ply(path):
    """(header lines, {element: structured array}) of an ascii or binary little-endian PLY."""
    raw = path.read_bytes()
    end = raw.index(b"end_header\n") + len(b"end_header\n")
    header = raw[:end].decode("ascii").splitlines()
    elements, fmt = [], header[1].split()[1]
    for line in header:
        words = line.split()
        if words[0] == "element":
            elements.append((words[1], int(words[2]), []))
        elif words[0] == "property":
            elements[-1][2].append((words[2], PLY_TYPES[words[1]]))
    out, body = {}, raw[end:]
    if fmt == "ascii":
        rows = body.decode("ascii").split("\n")
        for name, count, props in elements:
            out[name] = np.array([tuple(float(v) for v in r.split()) for r in rows[:count]], dtype=props)
            rows = rows[count:]
    else:
        offset = 0
        for name, count, props in elements:
            out[name] = np.frombuffer(body, dtype=props, count=count, offset=offset)
            offset += out[name].nbytes
        assert offset == len(body)
    return header, out


def read_glb(path):
    """(glTF JSON, binary chunk) of a .glb file."""
    raw = path.read_bytes()
    magic, version, length = struct.unpack_from("<4sII", raw, 0)
    assert (magic, version, length) == (b"glTF", 2, len(raw))
    n_json, kind = struct.unpack_from("<I4s", raw, 12)
    assert kind == b"JSON"
    doc = json.loads(raw[20 : 20 + n_json])
    n_bin, kind = struct.unpack_from("<I4s", raw, 20 + n_json)
    assert kind == b"BIN\0"
    return doc, raw[28 + n_json : 28 + n_json + n_bin]


def viewer_figure(path):
    """The plotly figure a viewer page (pipeline/reporting/viewer.py) holds."""
    import re

    page = path.read_text()
    return json.loads(re.search(r'id="fr3d-figure">(.*?)</script>', page, re.S)[1].replace("<\\/", "</"))


def test_export_writes_clouds_paths_and_pictures_that_read_back(tiny_trained, tmp_path, capsys):
    weights, student = tiny_trained
    out = tmp_path / "export"
    argv = ["export", "--student", str(student), "--teacher-weights", str(weights), "--horizons",
            *map(str, HORIZONS), "--start", "1", "--max-depth", "30", "--html", "--out", str(out)]
    assert main(argv) == 0
    assert "trajectories.glb" in capsys.readouterr().out
    record = json.loads((out / "rollout.json").read_text())
    assert (record["sequence"], record["start"], record["last_context_frame"]) == ("seq_0000", 1, 4)
    assert record["horizons"] == {"0.2s": 2, "0.4s": 4, "0.6s": 6}
    # the same rollout again, in memory: the files must be exactly its forecasts
    r = rollout(ExportConfig(student=str(student), teacher_weights=str(weights), horizons=HORIZONS, start=1))
    s = r.sample
    to_ctx = rigid.invert(s.ctx_c2w)
    for who, prefix in ((r.method, "forecast"), (ORACLE, "oracle")):
        f = s.forecasts[who]
        for label, k in record["horizons"].items():
            header, ply = read_ply(out / f"{prefix}_{label.replace('.', 'p')}.ply")
            pts = f.points[k].reshape(-1, 3)
            keep = np.isfinite(pts).all(1) & (pts[:, 2] > 0) & (pts[:, 2] < 30)
            v = ply["vertex"]
            assert len(v) == keep.sum() > 0 and "format binary_little_endian 1.0" in header
            xyz = np.stack([v["x"], v["y"], v["z"]], 1)
            np.testing.assert_allclose(xyz, rigid.apply(to_ctx @ f.c2w[k - 1], pts[keep]), rtol=1e-5, atol=1e-5)
            rgb = np.stack([v["red"], v["green"], v["blue"]], 1)
            moving = r.motion_last.reshape(-1)[keep]
            np.testing.assert_array_equal(rgb[~moving], s.rgb_last.reshape(-1, 3)[keep][~moving])
            assert (rgb[moving] == (255, 0, 255)).all()
    doc, blob = read_glb(out / "trajectories.glb")
    assert [m["name"] for m in doc["meshes"]] == ["oracle", "forecast"]
    S = max(record["horizons"].values())
    for i, (name, who) in enumerate((("oracle", ORACLE), ("forecast", r.method))):
        c2w = s.forecasts[who].c2w
        want = np.stack([np.zeros(3)] + [(to_ctx @ c)[:3, 3] for c in c2w])
        assert len(want) == S + 1 and doc["meshes"][i]["primitives"][0]["mode"] == 3  # a line strip
        acc = doc["accessors"][i]
        view = doc["bufferViews"][acc["bufferView"]]
        got = np.frombuffer(blob, "<f4", count=3 * acc["count"], offset=view["byteOffset"]).reshape(-1, 3)
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(record["trajectories"][name], want, atol=1e-9)
        _, line = read_ply(out / f"trajectory_{name}.ply")
        assert len(line["vertex"]) == S + 1 and len(line["edge"]) == S
        np.testing.assert_allclose(np.stack([line["vertex"][c] for c in "xyz"], 1), want, atol=1e-5)
        assert [tuple(e) for e in line["edge"]] == [(j, j + 1) for j in range(S)]
    # --html: the window's 3D viewer (pipeline/reporting/viewer.py), the Oracle beside the forecast
    fig = viewer_figure(out / "forecast.html")
    names = [t["name"] for t in fig["data"]]
    assert record["files"]["html"] == str(out / "forecast.html")
    assert {"forecast path", "Oracle path", "context (last frame)"} <= set(names)
    oracle = next(t for t in fig["data"] if t["name"] == "Oracle path")
    opencv = np.stack([oracle["x"], [-z for z in oracle["z"]], oracle["y"]], 1)  # the page's (x, forward, up)
    np.testing.assert_allclose(opencv, record["trajectories"]["oracle"], atol=1e-9)
    for png in ("pointcloud.png", "depth_rows.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    if importlib.util.find_spec("rerun") is not None:  # optional: a rerun recording only where rerun-sdk is
        assert (out / "rollout.rrd").read_bytes()[:4] == b"RRF2" and "rrd" in record["files"]
    else:
        assert not (out / "rollout.rrd").exists() and "rrd" not in record["files"]
    # a window or sequence that is not there is a one-line error naming it (same cache: no second build)
    with pytest.raises(ValidationError, match="no evaluation window of seq_0000 starts there; possible starts 0..2"):
        rollout(ExportConfig(student=str(student), teacher_weights=str(weights), horizons=HORIZONS, start=5))
    with pytest.raises(ValidationError, match="not a sequence of"):
        rollout(ExportConfig(student=str(student), teacher_weights=str(weights), horizons=HORIZONS, sequence="x"))
