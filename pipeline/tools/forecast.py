"""``fr3d forecast INPUT``: what a student forecasts after a clip of your own, as files and a page for a browser.

INPUT is a folder of frames (png/jpg, sorted by name), a video file, or ``dataset/split:sequence`` of the
project's manifests (:mod:`pipeline.data.clips`). The frames go through the extraction stage's own code: the crop of
:func:`fr3d_core.teacher.preprocess.plan_crop` for the teacher, :func:`pipeline.data.frames.teacher_images`, and the
teacher stepped causally through every frame from the clip's first to the last context frame in batches of
``ENCODE_BATCH`` (:func:`pipeline.stages.extract.token_blocks`), so its state is what a token store would hold. A
manifest sequence whose split has a token store of the teacher reads the store's tokens instead, and so
forecasts exactly what ``fr3d export`` does for that window. The horizons are counted in the student's steps as
the evaluation counts them (:func:`pipeline.stages.evaluate.rollout_clock`), and the student rolls out as it does there
(:meth:`fr3d_core.rollout.methods.StudentMethod.rollout`).

Written to ``--out`` (default ``$FR3D_CACHE/results/forecast/<input>-<start>``), built in a temporary folder
beside it and renamed into place, so a failed run leaves nothing there (a previous forecast there is replaced;
any other folder with files in it is refused):

    depth_<h>.png, depth_<h>.npy      forecast z-depth at horizon h: 16-bit PNG (metres = value / 256, 0 = none)
                                      and float32 metres
    depth_<h>_colour.png              the same, colour-mapped (near red, far blue)
    forecast_<h>.ply                  the forecast point cloud of horizon h (binary PLY, last context RGB)
    context.ply, context_rgb.png,     the teacher's point cloud and depth of the last context frame, and that
    context_depth_colour.png          frame as the teacher saw it
    scene.glb                         the clouds, the camera path and a frustum per camera (glTF 2.0)
    forecast.json                     input, fps, frames used, horizons, camera poses of context and forecast,
                                      intrinsics, model hashes, files
    forecast.html                     the self-contained 3D viewer (:mod:`pipeline.reporting.viewer`)

Coordinates: the last context frame's camera, OpenCV axes (x right, y down, z forward), the teacher's metres.
"""

from __future__ import annotations

import hashlib
import json
import re
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from cache_schema.errors import ValidationError
from fr3d_core import rigid
from fr3d_core.horizons import Horizon, frame_interval_s
from fr3d_core.rollout.methods import Forecast, StudentMethod
from pipeline.infra import paths
from pipeline.data.clips import Clip, open_clip
from pipeline.reporting.rollout_figures import NEAR_M
from pipeline.tools.forecast_files import FORMAT, write_forecast

# The longest rollout the evaluation scores a student at: 10 of its steps (2.0 s at 10 Hz, 2.5 s at 12 Hz; the
# autoregressive training itself rolls out up to 5). Beyond it nothing says how good the forecast is.
MAX_STEPS = 10


@dataclass
class ForecastConfig:
    """Settings of one forecast (the CLI flags are these fields; ``input`` is the positional INPUT)."""

    input: str = ""  # a folder of frames (png/jpg, sorted by name), a video file, or dataset/split:sequence
    teacher: str | None = None  # teacher weights (None: the embedded cut3r-tiny-synthetic; or an official checkpoint)
    student: str | None = None  # student weights (None: the shipped FR3D, weights/fr3d-tiny-A6-full.safetensors)
    context: int = 4  # context frames (the student's own number: 4 for the shipped ones)
    # first context frame: a frame number, or seconds with an s ("1.5s"); None: the window ending on the last frame
    start: str | None = None
    horizons: tuple[float, ...] | str | None = None  # seconds, or "frames:1,3,5"; None: the paper's by frame rate
    # a folder's frame rate (None: 10 Hz); a video is resampled to it (None: the video's own rate)
    fps: float | None = None
    frame_stride: int | None = None  # frames per forecast step (None: matched to the student's trained step)
    max_steps: int = MAX_STEPS  # the longest rollout allowed, in steps (10: the longest the evaluation scores)
    intrinsics: tuple[float, ...] | None = None  # fx fy cx cy of the input frames in pixels (None: the teacher's focal)
    max_depth: float = NEAR_M  # farthest point in the clouds, metres from its camera
    device: str = "cpu"  # where the teacher and the student run: cpu, cuda or cuda:N
    out: str | None = None  # folder (None: $FR3D_CACHE/results/forecast/<input>-<start>)


@dataclass
class Window:
    """Which frames a forecast reads and how its horizons are counted."""

    start: int | None  # first context frame (None: known once the clip is read: the last window)
    context: int
    stride: int  # frames per step
    horizons: list[Horizon]
    frame_s: float  # seconds between frames

    @property
    def span(self) -> int:
        """Frames from the first context frame to the last, both included."""
        return (self.context - 1) * self.stride + 1

    @property
    def max_steps(self) -> int:
        return max(h.steps for h in self.horizons)

    def indices(self, end: int) -> list[int]:
        """The context frames of the window ending on frame ``end``."""
        return [end - self.stride * (self.context - 1 - i) for i in range(self.context)]


@dataclass
class ContextTokens:
    """The teacher's tokens of the context frames, and those frames as it saw them."""

    pose: torch.Tensor  # (N, C_z)
    spatial: torch.Tensor  # (N, h, w, C_s)
    rgb: np.ndarray  # (N, H, W, 3) uint8 at the teacher's input size
    indices: list[int]  # frame numbers in the clip
    read: int  # frames the teacher stepped through (0 when the tokens come from a store)
    source: str  # "teacher" or the token store's path
    input_size: tuple[int, int]  # (H, W) of the input frames


@dataclass
class ForecastResult:
    """One forecast, ready to be written."""

    cfg: ForecastConfig
    clip: Clip
    window: Window
    ctx: ContextTokens
    forecast: Forecast  # depth / points at the horizon steps, c2w (S, 4, 4) in the teacher's world
    ctx_c2w: np.ndarray  # (N, 4, 4) the teacher's context cameras, its world
    ctx_depth: np.ndarray  # (H, W) the teacher's depth of the last context frame
    ctx_points: np.ndarray  # (H, W, 3) ... its points, in its own camera
    K: np.ndarray  # (3, 3) intrinsics at the teacher's input size
    K_source: str  # "given" or "teacher focal"
    teacher: dict  # weights, preset, sha256
    student: dict  # weights, sha256, variant, label, step_s, teacher_weights_sha256

    def to_context(self) -> np.ndarray:
        """(4, 4) from the teacher's world to the last context camera."""
        return rigid.invert(self.ctx_c2w[-1])

    def forecast_cameras(self) -> np.ndarray:
        """(S, 4, 4) forecast camera-to-world in the last context camera."""
        return np.stack([self.to_context() @ c for c in self.forecast.c2w])

    def context_cameras(self) -> np.ndarray:
        return np.stack([self.to_context() @ c for c in self.ctx_c2w])

    def points(self, step: int) -> np.ndarray:
        """(H, W, 3) forecast points at ``step`` in that step's camera: the teacher's pointmap, or with given
        intrinsics its depth unprojected through them."""
        if self.K_source == "given":
            from fr3d_core.geometry import unproject

            return unproject(self.forecast.depth[step], self.K)
        return self.forecast.points[step]


# ------------------------------------------------------------------------------------------ settings


def file_sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def parse_start(text: str | None, frame_s: float) -> int | None:
    """``--start``: a frame number ("12") or seconds ("1.2s", rounded to the nearest frame)."""
    if text is None:
        return None
    m = re.fullmatch(r"\s*(\d+(?:\.\d*)?)\s*(s?)\s*", str(text))
    if m is None or (not m[2] and "." in m[1]):
        raise ValidationError(f"--start {text}", "give a frame number (12) or seconds (1.2s)")
    return int(round(float(m[1]) / frame_s)) if m[2] else int(m[1])


def default_out(cfg: ForecastConfig, clip: Clip) -> Path:
    name = re.sub(r"[^\w.-]+", "-", Path(clip.source).stem if clip.kind != "manifest" else clip.source).strip("-")
    return paths.artefact("forecast") / f"{name or 'clip'}-{cfg.start or 'last'}"


def check_out(out: Path) -> None:
    """Refuse an ``--out`` that holds something other than a previous forecast (which is replaced)."""
    if not out.exists():
        return
    if not out.is_dir():
        raise ValidationError(str(out), "--out exists and is not a folder")
    if any(out.iterdir()) and not _is_forecast(out / "forecast.json"):
        raise ValidationError(str(out), "--out exists and is not a previous forecast (no forecast.json of fr3d "
                                        "forecast in it); pick another folder or empty it")


def _is_forecast(record: Path) -> bool:
    try:
        return json.loads(record.read_text()).get("format") == FORMAT
    except (OSError, ValueError, AttributeError):
        return False


def load_student(cfg: ForecastConfig, teacher_config, teacher_sha: str) -> StudentMethod:
    """The student of ``cfg``, refused unless it reads this teacher's tokens with ``cfg.context`` frames."""
    from fr3d_core.student.checkpoint import load_student as load
    from pipeline.infra.devices import resolve_device
    from pipeline.reporting.report import student_label

    path = Path(cfg.student) if cfg.student else paths.WEIGHTS_DIR / paths.SHIPPED_STUDENTS["A6-shipped"]
    if not path.is_file():
        raise ValidationError(str(path), "no such student weights file")
    model, info = load(path)
    mc, tc = model.config, teacher_config
    if info.get("teacher_weights_sha256") not in (None, teacher_sha):
        raise ValidationError(str(path), f"the student was distilled from another teacher (sha256 "
                                         f"{str(info['teacher_weights_sha256'])[:12]}) than the one given "
                                         f"({teacher_sha[:12]}); pass its --teacher or a student of this one")
    if (mc.pose_dim, mc.spatial_dim) != (tc.dec_dim, tc.enc_dim + 3 * tc.dec_dim):
        raise ValidationError(str(path), f"the student reads {mc.pose_dim} pose / {mc.spatial_dim} spatial channels, "
                                         f"the teacher {tc.name} makes {tc.dec_dim} / {tc.enc_dim + 3 * tc.dec_dim}")
    if cfg.context != mc.context:
        raise ValidationError(f"--context {cfg.context}", f"the student {path.name} reads {mc.context} context "
                                                          "frames; pass a student trained with that many")
    variant = str(info.get("variant") or "student")
    s = StudentMethod(variant, student_label(variant), model.to(resolve_device(cfg.device)),
                      {**info, "weights_path": str(path)})
    s.info["sha256"] = file_sha256(path)
    return s


def plan_window(cfg: ForecastConfig, clip: Clip, step_s: float | None, log=print) -> Window:
    """Stride and horizon steps as the evaluation counts them, refusing horizons beyond ``cfg.max_steps``."""
    from pipeline.stages.evaluate import rollout_clock

    ts = clip.timestamps(max(clip.length or 0, 2))
    frame_s = frame_interval_s(ts)
    try:
        stride, horizons = rollout_clock(step_s, ts, cfg.horizons, cfg.frame_stride)
    except ValueError as e:
        raise ValidationError(f"--horizons {cfg.horizons}", str(e)) from None
    step = stride * frame_s
    for h in horizons:
        if h.steps > cfg.max_steps:
            raise ValidationError(f"--horizons {h.label}", f"{h.steps} steps of {step:g} s; the student rolls out at "
                                  f"most {cfg.max_steps} ({cfg.max_steps * step:g} s), the longest rollout the "
                                  "evaluation scores; --max-steps allows more")
    if step_s and abs(step - step_s) > 0.1 * step_s:
        log(f"forecast: note: {stride} frame(s) per step is {step:g} s, the student was trained at {step_s:g} s")
    return Window(parse_start(cfg.start, frame_s), cfg.context, stride, horizons, frame_s)


def _too_short(clip: Clip, have: int, w: Window, end: int | None = None) -> ValidationError:
    need = w.span if end is None else end + 1
    why = (f"the context needs {need} ({w.context} frames, {w.stride} apart)" if end is None else
           f"the window from frame {w.start} needs {need} ({w.context} context frames, {w.stride} apart)")
    return ValidationError(clip.source, f"{have} frame{'s' if have != 1 else ''}; {why}")


# -------------------------------------------------------------------------------------------- tokens


def teacher_tokens(teacher, clip: Clip, w: Window, long_side: int, patch: int, progress: bool) -> ContextTokens:
    """Step the teacher through the clip up to the window's last context frame (all of it for the last
    window), as the extraction does, keeping the tokens of the last ``span`` frames."""
    from tqdm import tqdm

    from fr3d_core.teacher.preprocess import plan_crop
    from pipeline.stages.extract import ENCODE_BATCH, token_blocks
    from pipeline.data.frames import crop_rgb, teacher_images

    stop = None if w.start is None else w.start + w.span
    known = None if clip.kind == "video" else clip.length  # a video's count is its container's claim, until read
    if known is not None and stop is not None and known < stop:
        raise _too_short(clip, known, w, stop - 1)
    if known is not None and known < w.span:
        raise _too_short(clip, known, w)
    seen = {"crop": None, "size": None}
    rgbs: deque = deque(maxlen=w.span)
    bar = tqdm(total=stop or clip.length, desc="forecast: teacher", unit="frame", disable=not progress, leave=False)

    def batches():
        chunk, first = [], 0
        for i, rgb in clip.frames(stop):
            if seen["crop"] is None:
                seen["size"] = rgb.shape[:2]
                seen["crop"] = plan_crop(rgb.shape[:2], long_side, patch)
            chunk.append(rgb)
            if len(chunk) == ENCODE_BATCH:
                yield first, np.stack(chunk)
                chunk, first = [], i + 1
        if chunk:
            yield first, np.stack(chunk)

    def images():
        for first, b in batches():
            rgbs.extend(zip(range(first, first + len(b)), crop_rgb(b, seen["crop"]).transpose(0, 2, 3, 1)))
            yield teacher_images(b, seen["crop"])  # on the CPU, as the extraction: the same crop numerics

    tokens: deque = deque(maxlen=w.span)
    try:
        for first, pose, spatial in token_blocks(teacher, images()):
            tokens.extend((first + j, pose[j], spatial[j]) for j in range(len(pose)))
            bar.update(len(pose))
    finally:
        bar.close()
    read = tokens[-1][0] + 1 if tokens else 0
    if read < w.span or (stop is not None and read < stop):
        raise _too_short(clip, read, w, None if stop is None else stop - 1)
    idx = w.indices(read - 1)
    by_frame, rgb_of = {t[0]: t for t in tokens}, dict(rgbs)
    return ContextTokens(torch.from_numpy(np.stack([by_frame[i][1] for i in idx])),
                         torch.from_numpy(np.stack([by_frame[i][2] for i in idx])),
                         np.stack([rgb_of[i] for i in idx]), idx, read, "teacher", seen["size"])


def store_tokens(clip: Clip, w: Window, store: Path) -> ContextTokens:
    """The context tokens of a manifest sequence from its split's token store (what evaluate and export read)."""
    import zarr

    import cache_schema.token_store as TS
    from pipeline.data.frames import crop_rgb, store_crop

    length = clip.length
    start = w.start if w.start is not None else length - w.span
    if start < 0 or start + w.span > length:
        raise _too_short(clip, length, w, None if w.start is None else start + w.span - 1)
    end = start + w.span - 1
    g = zarr.open_group(str(store), mode="r")
    sid = clip.source.split(":", 1)[1]
    ids = [str(s) for s in g[TS.SEQ_ID][:]]
    o = int(g[TS.SEQ_OFFSET][ids.index(sid)])
    pose = g[TS.POSE][o + start : o + end + 1].astype(np.float32)[:: w.stride]
    spatial = g[TS.SPATIAL][o + start : o + end + 1].astype(np.float32)[:: w.stride]
    idx = w.indices(end)
    frames = {i: rgb for i, rgb in clip.frames(end + 1) if i in idx}
    size = next(iter(frames.values())).shape[:2]
    rgb = crop_rgb(np.stack([frames[i] for i in idx]), store_crop(dict(g.attrs))).transpose(0, 2, 3, 1)
    return ContextTokens(torch.from_numpy(pose), torch.from_numpy(spatial), rgb, idx, 0, str(store), size)


def manifest_store(clip: Clip, teacher: str | None) -> Path | None:
    """The token store of a manifest clip's split for ``teacher``, if it has one (refused if stale)."""
    import cache_schema.token_store as TS
    from pipeline.data.clips import manifest_sequence
    from pipeline.stages.evaluate import check_fingerprint
    from pipeline.data.stores import store_path

    dataset, split, _, table, _ = manifest_sequence(clip.source)
    store = store_path(dataset, split, teacher)
    if not (store / "zarr.json").exists():
        return None
    check_fingerprint(store, TS.validate_token_store(store), table, dataset, split)
    return store


# ------------------------------------------------------------------------------------------ forecast


def forecast(cfg: ForecastConfig, progress: bool = True, log=print) -> ForecastResult:
    """Read the clip, run the teacher (or read a store), roll the student out and decode its forecast."""
    from fr3d_core.teacher.preprocess import transform_intrinsics
    from fr3d_core.teacher.tokens import FrameTokens
    from pipeline.infra.devices import resolve_device
    from pipeline.data.stores import frozen_teacher, teacher_identity, weights_path

    if cfg.intrinsics is not None and len(cfg.intrinsics) != 4:
        raise ValidationError(f"--intrinsics {' '.join(map(str, cfg.intrinsics))}", "give four values: fx fy cx cy")
    clip = open_clip(cfg.input, cfg.fps)
    ident = teacher_identity(cfg.teacher)
    device = resolve_device(cfg.device)
    teacher = frozen_teacher(weights_path(cfg.teacher), str(device))
    student = load_student(cfg, ident.config, ident.sha256)
    w = plan_window(cfg, clip, student.info.get("step_s"), log)
    store = manifest_store(clip, cfg.teacher) if clip.kind == "manifest" else None
    if store is not None:
        ctx = store_tokens(clip, w, store)
    else:
        ctx = teacher_tokens(teacher, clip, w, ident.config.long_side, ident.config.patch_size, progress)
    if w.start is None:
        w.start = ctx.indices[0]
    steps = sorted({h.steps for h in w.horizons})
    pose, spatial = ctx.pose.to(device)[None], ctx.spatial.to(device)[None]
    f = student.rollout(teacher, pose, spatial, steps)[0]
    with torch.no_grad():
        ctx_c2w = teacher.decode_pose(pose[0])["camera_pose"].double().cpu().numpy()
        dec = teacher.decode_geometry(FrameTokens(pose[0, -1:], spatial[0, -1:]), with_intrinsics=True)
    H, W = ctx.rgb.shape[1:3]
    if cfg.intrinsics is not None:
        from fr3d_core.teacher.preprocess import plan_crop

        fx, fy, cx, cy = cfg.intrinsics
        crop = plan_crop(ctx.input_size, ident.config.long_side, ident.config.patch_size)
        K = transform_intrinsics(torch.tensor([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]], dtype=torch.float64),
                                 crop).numpy()
        source = "given"
    else:
        K, source = dec["intrinsics"][0].double().cpu().numpy(), "teacher focal"
    sp = student.info["weights_path"]
    return ForecastResult(
        cfg, clip, w, ctx, f, ctx_c2w, dec["depth"][0].cpu().numpy(), dec["pts3d_self"][0].cpu().numpy(), K, source,
        teacher={"weights": str(ident.weights), "preset": ident.config.name, "sha256": ident.sha256,
                 "input_size": [H, W]},
        student={"weights": sp, "sha256": student.info["sha256"], "variant": student.id, "label": student.label,
                 "step_s": student.info.get("step_s"),
                 "teacher_weights_sha256": student.info.get("teacher_weights_sha256")})


def forecast_clip(cfg: ForecastConfig, progress: bool = True, log=print) -> dict:
    """The command: check ``--out``, forecast, write every output into a temporary folder and rename it onto
    ``--out``. Returns the forecast record (``forecast.json``) with ``out``."""
    from pipeline.infra.atomic import atomic_path

    if cfg.out is not None:
        check_out(Path(cfg.out))  # before any work: a refused --out costs nothing
    r = forecast(cfg, progress, log)
    out = Path(cfg.out) if cfg.out else default_out(cfg, r.clip)
    check_out(out)
    with atomic_path(out) as tmp:
        tmp.mkdir()
        record = write_forecast(r, tmp, out)
    log(f"forecast {r.clip.source}: frames {r.ctx.indices[0]}..{r.ctx.indices[-1]}, {len(r.window.horizons)} "
        f"horizons up to {max(h.steps for h in r.window.horizons) * r.window.stride * r.window.frame_s:g} s "
        f"-> {out}")
    return {**record, "out": str(out)}
