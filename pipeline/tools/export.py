"""``fr3d export``: one rollout as files that common 3D viewers open, and its pictures, without a display.

One evaluation window (a sequence's context frames) is forecast by a student and by the Oracle, as
``fr3d evaluate`` does (:mod:`pipeline.stages.evaluate`), and written under ``<out>``:

    forecast_<horizon>.ply, oracle_<horizon>.ply   near-scene point cloud per horizon (binary PLY, x y z float32,
                                                   red green blue uchar: the last context RGB; moving pixels magenta)
    trajectories.glb                               oracle (green) and forecast (blue) camera paths as line strips
    trajectory_oracle.ply, trajectory_forecast.ply the same paths as PLY line sets (vertex + edge elements)
    pointcloud.png, depth_rows.png                 the paper-style pictures (:mod:`pipeline.reporting.rollout_figures`)
    rollout.rrd                                    for the rerun viewer, when rerun-sdk is installed
    forecast.html                                  with ``html``: the self-contained 3D viewer (pipeline.reporting.viewer)
    rollout.json                                   what was exported: window, method, horizons, files, frame

Coordinates: the last context frame's camera, OpenCV axes (x right, y down, z forward), teacher metres.
"""

from __future__ import annotations

import dataclasses
import json
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cache_schema.errors import ValidationError
from fr3d_core.rollout.methods import BASELINES, COPY_LAST, FR3D, ORACLE
from pipeline.infra import paths
from pipeline.reporting import rollout_figures as F
from pipeline.infra.atomic import atomic_path
from pipeline.reporting.viewer import write_sample_viewer


@dataclass
class ExportConfig:
    """Settings of one export (the CLI flags are these fields)."""

    dataset: str = "synthetic"  # dataset of the manifest and token store
    split: str = "val"  # split the window is cut from
    sequence: str | None = None  # sequence id (None: the first whose camera moves)
    start: int | None = None  # first context frame of the window (None: the sequence's middle window)
    student: str | None = None  # weights of the student rolled out (None: the FR3D trained with schedule)
    schedule: str = "demo"  # training schedule whose trained FR3D is rolled out when no student is given
    teacher_weights: str | None = None  # which teacher's store (None: the shipped one)
    horizons: tuple[float, ...] | str | None = None  # seconds, or "frames:1,3,5"; None: the paper's by frame rate
    frame_stride: int | None = None  # frames per forecast step (None: matched to the student's trained step)
    max_depth: float = F.NEAR_M  # farthest point exported and drawn, metres from its camera
    rrd: bool = True  # also write rollout.rrd for the rerun viewer when rerun-sdk is installed
    html: bool = False  # also write forecast.html, the window's self-contained 3D viewer (as fr3d forecast's)
    device: str = "cpu"  # where the teacher and the student run: cpu, cuda or cuda:N
    out: str | None = None  # folder (None: $FR3D_CACHE/results/export/<dataset>-<split>-<sequence>-<start>)


@dataclass
class Rollout:
    """One window forecast by a student, the Oracle and Copy Last (the teacher's last context depth)."""

    sample: object  # pipeline.stages.evaluate.PictureSample
    method: str  # the student's id
    motion_last: np.ndarray | None  # (H, W) bool moving pixels of the last context frame, where known


def _eval_config(cfg: ExportConfig):
    from pipeline.stages.evaluate import EvalConfig

    return EvalConfig(dataset=cfg.dataset, splits=(cfg.split,), students=None if cfg.student is None else
                      {"student": cfg.student}, schedule=cfg.schedule, baselines=(ORACLE, COPY_LAST),
                      teacher_weights=cfg.teacher_weights, horizons=cfg.horizons, stride=1,
                      frame_stride=cfg.frame_stride, device=cfg.device)


def _one_window(windows, start: int | None):
    """The window of ``windows`` whose first context frame is ``start`` (None: the middle one)."""
    b = len(windows) // 2 if start is None else next((i for i, s in enumerate(windows.starts) if s == start), None)
    if b is None:
        raise ValidationError(f"export --start {start}", f"no evaluation window of {windows.sequence} starts there; "
                                                         f"possible starts {windows.starts[0]}..{windows.starts[-1]}")
    per_window = ("ctx_pose", "ctx_spatial", "future_pose", "future_spatial", "ctx_c2w", "prev_c2w")
    return dataclasses.replace(windows, starts=[windows.starts[b]], ends=[windows.ends[b]],
                               **{k: getattr(windows, k)[b : b + 1] for k in per_window})


def rollout(cfg: ExportConfig) -> Rollout:
    """Forecast one window of ``cfg``'s split with the student and the Oracle."""
    from pipeline.stages.evaluate import PictureSample, SplitSource, check_students, load_students, sequence_case

    ecfg = _eval_config(cfg)
    students = load_students(ecfg)
    if not students:
        raise ValidationError(f"export --schedule {cfg.schedule}", "no trained student; pass --student WEIGHTS")
    student = next((s for s in students if s.role == FR3D), students[0])
    if cfg.student is not None:  # named by its variant, as `fr3d evaluate` names the trained ones
        from pipeline.reporting.report import student_label

        student.id = str(student.info.get("variant") or "student")
        student.label = student_label(student.id)
    src = SplitSource.open(ecfg, cfg.split)
    step_s = check_students([student], ecfg, src.attrs, src.store)
    seqs = [s for s in src.sequences() if cfg.sequence in (None, s[0])]
    if not seqs:
        raise ValidationError(f"export --sequence {cfg.sequence}", f"not a sequence of {src.store}")
    case = None
    for seq in seqs:
        c = sequence_case(src, ecfg, seq, student.model.config.context, step_s, None)
        if c is not None and (cfg.sequence is not None or not c.static_camera):
            case = c
            break
        case = case or c
    if case is None:
        raise ValidationError(str(src.store), "no sequence is long enough for the context and the longest horizon")
    case = dataclasses.replace(case, windows=_one_window(case.windows, cfg.start))
    methods = [BASELINES[ORACLE](), BASELINES[COPY_LAST](), student]
    forecasts = {m.id: m.forecast(src.teacher, case.windows) for m in methods}
    sample = PictureSample.of(case, methods, forecasts)
    motion = case.gt.get("motion")
    return Rollout(sample, student.id, None if motion is None else motion[sample.end])


# ------------------------------------------------------------------------------------------- writers


def write_ply_points(path: Path, xyz: np.ndarray, rgb: np.ndarray) -> Path:
    """Binary little-endian PLY of coloured points: x y z float32, red green blue uchar."""
    v = np.empty(len(xyz), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"),
                                  ("blue", "u1")])
    for i, c in enumerate("xyz"):
        v[c] = xyz[:, i]
    for i, c in enumerate(("red", "green", "blue")):
        v[c] = rgb[:, i]
    header = ("ply\nformat binary_little_endian 1.0\ncomment fr3d export: last context camera, OpenCV axes, metres\n"
              f"element vertex {len(v)}\nproperty float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    with atomic_path(path) as tmp:
        tmp.write_bytes(header.encode("ascii") + v.tobytes())
    return path


def write_ply_path(path: Path, xyz: np.ndarray, rgb: tuple[int, int, int]) -> Path:
    """ASCII PLY line set of a camera path: its vertices and an edge between consecutive ones."""
    lines = ["ply", "format ascii 1.0", f"element vertex {len(xyz)}", "property float x", "property float y",
             "property float z", "property uchar red", "property uchar green", "property uchar blue",
             f"element edge {len(xyz) - 1}", "property int vertex1", "property int vertex2", "end_header"]
    lines += [f"{x:.6f} {y:.6f} {z:.6f} {rgb[0]} {rgb[1]} {rgb[2]}" for x, y, z in xyz]
    lines += [f"{i} {i + 1}" for i in range(len(xyz) - 1)]
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n")
    return path


@dataclass
class GlbMesh:
    """One primitive of a :func:`write_glb` scene: points, a line strip or line segments."""

    name: str
    xyz: np.ndarray  # (n, 3) positions
    mode: int = 3  # glTF primitive mode: 0 points, 1 line segments (consecutive pairs), 3 line strip
    colour: tuple[float, float, float] = (1.0, 1.0, 1.0)  # base colour, linear RGB in [0, 1]
    rgb: np.ndarray | None = None  # (n, 3) uint8 per-vertex colours (COLOR_0), or None


def write_glb(path: Path, meshes: list[GlbMesh], generator: str = "fr3d export") -> Path:
    """glTF 2.0 binary with one mesh of one primitive per :class:`GlbMesh` (positions, optional vertex colours,
    a base colour); any glTF viewer opens it."""
    blob, views, accessors, out, materials = b"", [], [], [], []

    def add(data: bytes, accessor: dict) -> int:
        nonlocal blob
        views.append({"buffer": 0, "byteOffset": len(blob), "byteLength": len(data), "target": 34962})
        blob += data + b"\0" * (-len(data) % 4)
        accessors.append({"bufferView": len(views) - 1, **accessor})
        return len(accessors) - 1

    for i, m in enumerate(meshes):
        xyz = np.asarray(m.xyz, dtype="<f4").reshape(-1, 3)
        attrs = {"POSITION": add(xyz.tobytes(), {"componentType": 5126, "count": len(xyz), "type": "VEC3",
                                                 "min": xyz.min(0).tolist(), "max": xyz.max(0).tolist()})}
        if m.rgb is not None:  # normalised unsigned bytes, padded to 4 per vertex (glTF's alignment of VEC3 u8)
            rgba = np.concatenate([np.asarray(m.rgb, np.uint8), np.full((len(xyz), 1), 255, np.uint8)], 1)
            attrs["COLOR_0"] = add(rgba.tobytes(), {"componentType": 5121, "normalized": True, "count": len(xyz),
                                                    "type": "VEC4"})
        materials.append({"name": m.name, "pbrMetallicRoughness": {"baseColorFactor": [*m.colour, 1.0]}})
        out.append({"name": m.name, "primitives": [{"attributes": attrs, "mode": m.mode, "material": i}]})
    doc = {"asset": {"version": "2.0", "generator": generator}, "scene": 0,
           "scenes": [{"nodes": list(range(len(out)))}],
           "nodes": [{"mesh": i, "name": m["name"]} for i, m in enumerate(out)], "meshes": out,
           "materials": materials, "accessors": accessors, "bufferViews": views,
           "buffers": [{"byteLength": len(blob)}]}
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    body = struct.pack("<I4s", len(js), b"JSON") + js + struct.pack("<I4s", len(blob), b"BIN\0") + blob
    with atomic_path(path) as tmp:
        tmp.write_bytes(struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body)
    return path


def write_glb_paths(path: Path, paths_: dict[str, tuple[np.ndarray, tuple[float, float, float]]]) -> Path:
    """glTF 2.0 binary with one line-strip mesh per named path (positions and a base colour)."""
    return write_glb(path, [GlbMesh(name, xyz, 3, colour) for name, (xyz, colour) in paths_.items()])


def write_rrd(path: Path, clouds: dict[str, tuple[np.ndarray, np.ndarray]], trajectories: dict[str, np.ndarray]) -> Path | None:
    """The clouds and paths as a rerun recording; None when rerun-sdk is not installed (it is optional)."""
    try:
        import rerun as rr
    except ImportError:
        return None
    rec = rr.RecordingStream("fr3d-export")
    with atomic_path(path) as tmp:
        rec.save(str(tmp))  # the file sink first, so everything logged goes to it
        for name, (xyz, rgb) in clouds.items():
            rec.log(f"world/{name}", rr.Points3D(xyz, colors=rgb), static=True)
        for (name, xyz), colour in zip(trajectories.items(), ((50, 205, 50), (65, 105, 225))):
            rec.log(f"world/path_{name}", rr.LineStrips3D([xyz], colors=[colour]), static=True)
        rec.flush()
        rec.disconnect()
    return path


def horizon_file_name(label: str) -> str:
    return label.replace(".", "p")  # 0.2s -> 0p2s: one dot in a file name, before the suffix


def export_rollout(cfg: ExportConfig, log=print) -> dict:
    """Roll out one window and write its clouds, paths, pictures and ``rollout.json``; returns that record."""
    r = rollout(cfg)
    s, m = r.sample, r.method
    out = Path(cfg.out) if cfg.out else paths.artefact("export") / f"{cfg.dataset}-{cfg.split}-{s.sequence}-{s.start}"
    out.mkdir(parents=True, exist_ok=True)
    files, clouds = {}, {}
    for who, name in ((m, "forecast"), (ORACLE, "oracle")):
        for h in s.horizons:
            xyz, rgb, moving = F.cloud(s, who, h.steps, cfg.max_depth, r.motion_last)
            rgb = np.where(moving[:, None], np.array(F.MOVING_RGB, np.uint8), rgb)
            key = f"{name}_{horizon_file_name(h.label)}"
            files[key] = str(write_ply_points(out / f"{key}.ply", xyz, rgb))
            clouds[key] = (xyz, rgb)
    trajs = {"oracle": F.trajectory(s, ORACLE), "forecast": F.trajectory(s, m)}
    for name, colour in (("oracle", (50, 205, 50)), ("forecast", (65, 105, 225))):
        files[f"trajectory_{name}"] = str(write_ply_path(out / f"trajectory_{name}.ply", trajs[name], colour))
    files["trajectories"] = str(write_glb_paths(out / "trajectories.glb", {
        "oracle": (trajs["oracle"], (0.2, 0.8, 0.2)), "forecast": (trajs["forecast"], (0.25, 0.41, 0.88))}))
    files["pointcloud_png"] = str(F.point_cloud(s, out / "pointcloud.png", m, r.motion_last, cfg.max_depth))
    files["depth_rows_png"] = str(F.depth_rows(s, out / "depth_rows.png"))
    rrd = write_rrd(out / "rollout.rrd", clouds, trajs) if cfg.rrd else None
    if rrd is not None:
        files["rrd"] = str(rrd)
    page = write_sample_viewer(out / "forecast.html", s, m, r.motion_last, cfg.max_depth,
                               f"{cfg.dataset}/{cfg.split}/{s.sequence}") if cfg.html else None
    if page is not None:
        files["html"] = str(page)
    record = {"dataset": cfg.dataset, "split": cfg.split, "sequence": s.sequence, "start": s.start,
              "last_context_frame": s.end, "frame_stride": s.stride, "method": m, "label": s.labels[m],
              "horizons": {h.label: h.steps for h in s.horizons}, "max_depth_m": cfg.max_depth,
              "frame": "last context camera, OpenCV axes (x right, y down, z forward), teacher metres",
              "trajectories": {k: v.tolist() for k, v in trajs.items()}, "files": files}
    with atomic_path(out / "rollout.json") as tmp:
        tmp.write_text(json.dumps(record, indent=1))
    log(f"export {cfg.dataset}/{cfg.split}/{s.sequence} window at frame {s.start}: {len(files)} files -> {out}")
    return {**record, "out": str(out)}
