"""The ``evaluate-rollouts`` stage: forecast from N context frames, decode with the teacher's heads, score.

For every evaluation window of a split (every ``stride``-th start whose context and longest horizon fit
in its sequence), each method of :mod:`fr3d_core.rollout.methods` forecasts the frames after the last
context frame: the Oracle, Copy Last, CUT3R-Prompt, Const. velocity, the two privileged ego-warp rows (how
far the GT camera motion alone moves the last depth; never a table's "best") and every student given. Results are
keyed by the method's id (``oracle``, ``copy-last``, ..., a student's name) and its role (``fr3d``: the FR3D
under test, ``foresight``: the CUT3R-Foresight it is compared with); labels are for display only.

Context tokens are the token store's: the teacher stepped causally through the sequence up to the last
context frame, so nothing after it is read (tests/pipeline/stages/test_evaluate.py corrupts future images to
prove it). Depth is scored at the teacher's input resolution against GT up to 80 m, per frame, after
least-squares scale-and-shift and after GT-median scaling, on all / static / dynamic pixels (motion
masks; the alignment is the whole frame's, so a region gets no fit of its own; without masks only "all"),
only where GT is valid (sparse LiDAR: pixels with a return) and, with ``depth_crop``, inside that crop of the
original frame (KITTI: Garg's); poses after Sim(3) alignment of [last context frame, forecasts up to the
horizon] to GT (:mod:`fr3d_core.rollout.scoring`). ``anchor`` limits the windows to those forecasting from
flagged frames (KITTI's Eigen test frames). Every forecast's fraction of non-finite depth pixels is recorded
(``nonfinite_frac``): a method with any is named in a warning line and marked diverged in the report. A
store extracted from another version of the manifest is refused (its frame index holds the old row numbers).

Outputs under ``<out>`` (default ``$FR3D_CACHE/results/rollouts/<tag>``): ``results.parquet`` and
``results.csv`` (dataset, split, method, label, role, horizon, seconds, steps, region, metric, value, n),
``windows.parquet`` (per-window values), ``paired.csv`` (the FR3D under test minus every other method on the
same windows, with a 95 % interval over sequences: :func:`pipeline.reporting.report.paired_differences`),
``claims.csv`` (the paper's claims, and what the method needs of its teacher, checked with the same intervals:
:func:`pipeline.reporting.report.claim_checks`),
``report.md`` and PNG pictures.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType

import numpy as np
import torch
import zarr

import cache_schema.token_store as TS
from cache_schema import constants as C
from cache_schema.errors import ValidationError
from fr3d_core import metrics as M
from fr3d_core.horizons import (
    HORIZONS_10HZ,
    HORIZONS_12HZ,
    HORIZONS_INDOOR,
    Horizon,
    choose_stride,
    default_horizons,
    eval_window_starts,
    horizon_steps,
)
from fr3d_core.rollout.methods import (
    BASELINE_IDS,
    BASELINES,
    FR3D,
    ORACLE,
    Forecast,
    Method,
    StudentMethod,
    Windows,
    assign_roles,
)
from fr3d_core.rollout.scoring import instance_clouds, score_window
from fr3d_core.student.checkpoint import load_student
from fr3d_core.teacher.preprocess import apply_crop
from pipeline.infra import paths
from pipeline.infra.faults import fault_point
from pipeline.infra.devices import resolve_device
from pipeline.data.frames import load_sequences, prepare_for_teacher, store_crop, teacher_images
from pipeline.data.manifests import dataset_root_of, load_manifest, manifest_path
from pipeline.data.record_cache import SplitEntries
from pipeline.reporting.report import NONFINITE, diverged_methods
from pipeline.data.stores import frozen_teacher, resolve_stores, store_teacher, weights_path

# The order methods run in (it decides the order of the per-window records, not any number).
RUN_ORDER = ("oracle", "copy-last", "students", "const-velocity", "ego-warp-gt", "ego-warp-cv", "cut3r-prompt")


@dataclass
class EvalConfig:
    """Settings of one evaluation run (the CLI flags and the flow's parameters are these fields)."""

    dataset: str = "synthetic"  # dataset of the manifests and token stores
    splits: tuple[str, ...] = ("val",)  # splits to evaluate
    # students as method id -> weights (NAME=WEIGHTS); none given: every variant trained with the schedule (ids A2..A6)
    students: dict[str, str] | None = None
    schedule: str = "demo"  # training schedule whose trained variants are evaluated when no students are given
    # with no students given, also the shipped students (weights/) of the stores' teacher, ids A2-shipped, A6-shipped;
    # they take the FR3D and CUT3R-Foresight roles unless --fr3d / --foresight say otherwise
    shipped: bool = True
    fr3d: str | None = None  # id of the student the FR3D claims are about (None: the first A6, else the first)
    foresight: str | None = None  # id of the CUT3R-Foresight it is compared with (None: the first A2)
    baselines: tuple[str, ...] = BASELINE_IDS  # baseline ids to run
    teacher_weights: str | None = None  # which teacher's stores (None: the shipped one)
    horizons: tuple[float, ...] | str | None = None  # seconds, or "frames:1,3,5"; None: the paper's by frame rate
    stride: int = 4  # frames between evaluation windows
    # only windows whose last context frame carries this extras flag (e.g. eigen_test_frame); None: every stride-th
    anchor: str | None = None
    depth_crop: str | None = None  # score depth only inside this crop of the original frame ("eigen"); None: all
    frame_stride: int | None = None  # frames per forecast step (None: matched to the students' trained step)
    max_windows: int | None = None  # at most this many windows per split (None: all)
    shape_instances: bool = True  # shape stability of dynamic instances (Oracle and students with poses)
    min_instance_pixels: int = 30  # smallest moving instance (pixels) whose shape stability is scored
    pictures: bool = True  # PNG pictures next to the tables
    # with the pictures, <split>_forecast.html: the pictured window's self-contained 3D viewer (pipeline.reporting.viewer)
    viewer: bool = True
    runtime: bool = True  # time a rollout of the FR3D under test (context, forecast, decode, memory)
    device: str = "cpu"  # where the teacher and the students run: cpu, cuda or cuda:N
    # reuse the records a run with the same inputs left (pipeline.data.record_cache: keyed by the tokens, GT, teacher,
    # method, settings and code, so never stale); False: compute every method on every sequence again
    reuse: bool = True
    tag: str = "val"  # results folder name
    out: str | None = None  # results folder (None: $FR3D_CACHE/results/rollouts/<tag>)
    # every zero-shot dataset/split with a manifest and token stores, each by its dataset's protocol (which sets
    # dataset, splits, horizons, anchor and depth_crop), and one table of them all (the zero-shot section below)
    zeroshot: bool = False

    def out_dir(self) -> Path:
        return Path(self.out) if self.out else paths.artefact("rollouts") / self.tag


# ------------------------------------------------------------------------------------------- methods


def load_students(cfg: EvalConfig) -> list[StudentMethod]:
    """The students of ``cfg`` (the trained variants when none are named), with their roles."""
    from pipeline.reporting.report import student_label
    from pipeline.training.student_runs import trained_students

    named = cfg.students if cfg.students is not None else {
        **(shipped_for(cfg.teacher_weights) if cfg.shipped else {}),
        **trained_students(cfg.schedule, teacher_weights=cfg.teacher_weights)}
    students = []
    for sid, weights in named.items():
        model, info = load_student(weights)
        students.append(StudentMethod(sid, student_label(sid), model.to(resolve_device(cfg.device)),
                                      {**info, "weights_path": str(weights)}))
    try:
        assign_roles(students, cfg.fr3d, cfg.foresight)
    except ValueError as e:
        raise ValidationError("evaluate --fr3d/--foresight", str(e)) from None
    return students


def shipped_for(teacher_weights: str | None, log=print) -> dict[str, str]:
    """The shipped students distilled from this teacher (None: the shipped one), id -> weights; the roles go
    to the first A6 and A2 listed, so these come first. A shipped student of another teacher is left out, and
    ``log`` says so (the FR3D role then goes to a trained student)."""
    from fr3d_core.student.checkpoint import read_student_header
    from pipeline.data.stores import teacher_identity

    sha = teacher_identity(teacher_weights).sha256
    kept = {}
    for sid, w in paths.shipped_students().items():
        theirs = read_student_header(w)[1].get("teacher_weights_sha256")
        if theirs == sha:
            kept[sid] = str(w)
        else:
            log(f"{w}: shipped student {sid} was distilled from teacher {str(theirs)[:12]}, not this one ({sha[:12]}): "
                "left out; `make reproduce` ships students of the current teacher")
    return kept


def check_students(students: list[StudentMethod], cfg: EvalConfig, attrs: dict, store: Path) -> float | None:
    """Refuse students that cannot read this store's tokens; returns their common trained step in seconds."""
    tc = attrs["teacher_config"]
    H, W = attrs["input_size"]
    sizes = (tc["dec_dim"], tc["enc_dim"] + 3 * tc["dec_dim"])
    for s in students:
        where = str((cfg.students or {}).get(s.id, s.id))
        if s.info.get("teacher_weights_sha256") not in (None, attrs["weights_sha256"]):
            raise ValidationError(where, f"student {s.id} was trained on tokens of another teacher than {store}; "
                                         "retrain it or pick the matching stores")
        mc = s.model.config
        if (mc.pose_dim, mc.spatial_dim) != sizes:
            raise ValidationError(where, f"student {s.id} reads tokens of {mc.pose_dim} pose / {mc.spatial_dim} "
                                         f"spatial channels, the store {store} holds {sizes[0]} / {sizes[1]} "
                                         f"({attrs['teacher_preset']} at {H}x{W}); train it on this teacher's tokens")
    steps_s = {round(float(s.info["step_s"]), 6) for s in students if s.info.get("step_s")}
    if len(steps_s) > 1:
        raise ValidationError(f"{cfg.dataset}/{attrs['split']}", f"students were trained with different steps "
                              f"{sorted(steps_s)} s; evaluate them separately or set frame_stride")
    return steps_s.pop() if steps_s else None


def methods_in_run_order(cfg: EvalConfig, students: list[StudentMethod]) -> list[Method]:
    unknown = set(cfg.baselines) - set(BASELINES)
    if unknown:
        raise ValidationError("evaluate --baselines", f"unknown baseline(s) {sorted(unknown)}; known: "
                                                      f"{', '.join(BASELINES)}")
    out: list[Method] = []
    for key in RUN_ORDER:
        out += students if key == "students" else [BASELINES[key]()] if key in cfg.baselines else []
    return out


# ------------------------------------------------------------------------------------------- windows


@dataclass
class SplitSource:
    """One split's token store, manifest and teacher, opened once for all its sequences."""

    dataset: str
    split: str
    store: Path
    attrs: dict
    group: zarr.Group
    table: object  # the split's manifest (pyarrow Table)
    teacher: torch.nn.Module
    device: torch.device

    @classmethod
    def open(cls, cfg: EvalConfig, split: str, store: Path | None = None) -> SplitSource:
        """``store``: an explicit ``.zarr`` store of that split (None: the split's store of the teacher)."""
        store = Path(store) if store is not None else resolve_stores((f"{cfg.dataset}/{split}",),
                                                                     cfg.teacher_weights)[0]
        attrs = TS.validate_token_store(store)
        table = load_manifest(cfg.dataset, split)
        check_fingerprint(store, attrs, table, cfg.dataset, split)
        device = resolve_device(cfg.device)
        return cls(cfg.dataset, split, store, attrs, zarr.open_group(str(store), mode="r"), table,
                   frozen_teacher(store_teacher(attrs, cfg.teacher_weights, store), device), device)

    def sequences(self) -> list[tuple[str, int, int]]:
        """(id, offset, length) of every sequence in store order."""
        g = self.group
        return [(str(s), int(o), int(n)) for s, o, n in zip(g[TS.SEQ_ID][:], g[TS.SEQ_OFFSET][:], g[TS.SEQ_LENGTH][:])]


def check_fingerprint(store: Path, attrs: dict, table, dataset: str, split: str) -> None:
    """Refuse a store extracted from another version of the manifest: its frame index holds the old
    manifest's row numbers, so reading the new manifest through it would pair tokens with the wrong frames."""
    have = (table.schema.metadata or {}).get(C.META_FINGERPRINT, b"").decode()
    if attrs.get("manifest_fingerprint") != have:
        raise ValidationError(str(store), f"extracted from another version of {manifest_path(dataset, split)} "
                                          f"(manifest fingerprint {str(attrs.get('manifest_fingerprint'))[:12]}, the "
                                          f"manifest's {have[:12]}); re-extract with `fr3d extract --dataset "
                                          f"{dataset} --splits {split} --overwrite`")


@dataclass
class SequenceCase:
    """What scoring needs of one sequence beyond the windows: GT at the teacher's input size, horizons."""

    windows: Windows
    gt: dict
    horizons: list[Horizon]
    static_camera: bool


def sequence_case(src: SplitSource, cfg: EvalConfig, seq: tuple[str, int, int], context: int,
                  step_s: float | None, budget: int | None, log=print) -> SequenceCase | None:
    """The evaluation windows of one sequence (at most ``budget``), or None when none fits."""
    sid, o, L = seq
    rows = src.group[TS.MANIFEST_ROW][o : o + L]
    frames = load_sequences(src.table.take(rows), dataset_root_of(src.table), sequences=[sid], depth=True,
                            motion=True, instance=True)[0]
    stride, horizons = rollout_clock(step_s, frames.timestamps_ns, cfg.horizons, cfg.frame_stride)
    steps = sorted({h.steps for h in horizons})
    starts = window_starts(cfg, frames.extras, context, max(steps), stride, f"{src.dataset}/{src.split}/{sid}",
                           log)[:budget]
    if not starts:
        return None
    crop = store_crop(src.attrs)
    gt = prepare_for_teacher(frames, 0, crop)
    gt["c2w"] = np.asarray(gt["c2w"], dtype=np.float64)
    if cfg.depth_crop is not None and gt["depth"] is not None:
        # pixels outside the crop become invalid GT: neither scored nor fitted by the alignment
        gt["depth"] = np.where(depth_crop_mask(cfg.depth_crop, frames.rgb.shape[1:3], crop), gt["depth"], 0)
    windows = token_windows(src, sid, o, L, starts, steps, stride, context, gt,
                            images=lambda n: teacher_images(frames.rgb[:n], crop).to(src.device))
    static = bool(frames.extras and frames.extras[0].get("static_camera"))
    return SequenceCase(windows, gt, horizons, static)


def rollout_clock(step_s: float | None, timestamps_ns: np.ndarray, horizons=None,
                  frame_stride: int | None = None) -> tuple[int, list[Horizon]]:
    """Frames per forecast step and the horizons in steps, for a sequence's timestamps: ``frame_stride``, else
    the stride matched to the student's trained step ``step_s`` (:func:`fr3d_core.horizons.choose_stride`);
    ``horizons`` in seconds or ``"frames:..."`` (None: the paper's for the frame rate). The evaluation, ``fr3d
    export`` and ``fr3d forecast`` all count their steps here."""
    stride = frame_stride or choose_stride(step_s, timestamps_ns, horizons)
    return stride, horizon_steps(horizons or default_horizons(timestamps_ns), timestamps_ns, stride)


def window_starts(cfg: EvalConfig, extras: list[dict], context: int, max_steps: int, stride: int, where: str,
                  log=print) -> list[int]:
    """First context frames of a sequence's windows: every ``cfg.stride``-th, or with ``cfg.anchor`` every
    window whose last context frame carries that flag (anchors without room for the context and the longest
    horizon are counted in one line, not dropped silently)."""
    if cfg.anchor is None:
        return eval_window_starts(len(extras), context, max_steps, cfg.stride, stride)
    anchors = [i for i, x in enumerate(extras) if x.get(cfg.anchor)]
    fits = eval_window_starts(len(extras), context, max_steps, 1, stride)
    starts = [s for s in fits if s + (context - 1) * stride in set(anchors)]
    if len(starts) < len(anchors):
        log(f"evaluate {where}: {len(anchors) - len(starts)} of {len(anchors)} {cfg.anchor} frames lack "
            f"{context} context frames or {max_steps} forecast steps at stride {stride}; not scored")
    return starts


# Crops of the original frame, as fractions (top, bottom, left, right): Garg et al.'s crop of the KITTI Eigen
# split, as monodepth2 and the depth literature apply it (rows 0.408-0.992 H, columns 0.036-0.964 W).
DEPTH_CROPS = MappingProxyType({"eigen": (0.40810811, 0.99189189, 0.03594771, 0.96405229)})


def depth_crop_mask(name: str, size: tuple[int, int], crop) -> np.ndarray:
    """(H', W') bool at the teacher's input: the named crop of an original frame of ``size`` (H, W), resized and
    cropped as the store's frames were."""
    if name not in DEPTH_CROPS:
        raise ValidationError("evaluate --depth-crop", f"unknown crop {name!r}; known: {', '.join(DEPTH_CROPS)}")
    H, W = size
    t, b, l, r = DEPTH_CROPS[name]
    m = np.zeros((1, 1, H, W), np.float32)
    m[..., int(t * H) : int(b * H), int(l * W) : int(r * W)] = 1
    return apply_crop(torch.from_numpy(m), crop, mode="nearest-exact")[0, 0].numpy() > 0.5


def token_windows(src: SplitSource, sid: str, o: int, L: int, starts: list[int], steps: list[int], stride: int,
                  context: int, gt: dict, images) -> Windows:
    """Context and future tokens of the windows of one sequence, and the teacher's last context poses."""
    pose_all = torch.from_numpy(src.group[TS.POSE][o : o + L].astype(np.float32)).to(src.device)
    spatial_all = torch.from_numpy(src.group[TS.SPATIAL][o : o + L].astype(np.float32)).to(src.device)
    ctx = torch.stack([s + stride * torch.arange(context) for s in starts])  # (B, N) frame indices
    ends = ctx[:, -1].tolist()
    fut = torch.stack([e + stride * torch.arange(1, max(steps) + 1) for e in ends])  # (B, S)
    ctx_pose = pose_all[ctx]
    with torch.no_grad():
        last, prev = (src.teacher.decode_pose(ctx_pose[:, i])["camera_pose"].double().cpu().numpy() for i in (-1, -2))
    return Windows(sid, list(starts), ends, steps, stride, ctx_pose, spatial_all[ctx], pose_all[fut],
                   spatial_all[fut], last, prev, gt["K"], gt["c2w"], images, gt["depth"])


# ------------------------------------------------------------------------------------------- scoring


def window_records(m: Method, forecasts: list[Forecast], oracle: list[Forecast], case: SequenceCase,
                   cfg: EvalConfig, base: dict) -> list[dict]:
    """The metric records of one method over the windows of one sequence."""
    w, out = case.windows, []
    for b, (s, e) in enumerate(zip(w.starts, w.ends)):
        key = {**base, "sequence": w.sequence, "start": s, "method": m.id, "label": m.label, "role": m.role or ""}
        out += [{**key, **r} for r in score_window(forecasts[b], case.gt, e, case.horizons, w.ctx_c2w[b],
                                                   oracle[b], case.static_camera, w.stride)]
        out += [{**key, **r} for r in nonfinite_records(forecasts[b], case.horizons)]
        if cfg.shape_instances and forecasts[b].c2w is not None and forecasts[b].depth:
            for clouds in instance_clouds(forecasts[b], case.gt, e, case.horizons, cfg.min_instance_pixels,
                                          w.stride).values():
                v = M.shape_stability(clouds)
                if np.isfinite(v):
                    out.append({**key, "horizon": "all", "seconds": None, "steps": 0, "region": "dynamic",
                                "metric": "shape_chamfer", "value": float(v)})
    return out


def nonfinite_records(f: Forecast, horizons) -> list[dict]:
    """Per horizon, the fraction of non-finite forecast depth pixels: the metrics skip such pixels (and a
    wholly non-finite frame), so without this a diverged method would be scored on whatever is left of it."""
    return [{"horizon": hz.label, "seconds": hz.seconds, "steps": hz.steps, "region": "all", "metric": NONFINITE,
             "value": float(np.mean(~np.isfinite(f.depth[hz.steps])))} for hz in horizons if hz.steps in f.depth]


def diverged(records: list[dict], students: list[StudentMethod], where: str) -> list[str]:
    """One line per method with non-finite forecast pixels: the file it came from (a student's weights) and
    the fraction."""
    import pandas as pd

    files = {s.id: s.info.get("weights_path", s.id) for s in students}
    return [f"{files.get(m, m)}: method {m} forecast {100 * v:.1f} % non-finite depth pixels on {where}; "
            "marked diverged in the report" for m, v in diverged_methods(pd.DataFrame.from_records(records)).items()]


@dataclass
class PictureSample:
    """One window of a split with every method's forecast: what the pictures draw."""

    sequence: str
    start: int
    end: int
    horizons: list[Horizon]
    static_camera: bool
    rgb_last: np.ndarray  # (H, W, 3) uint8, the last context frame
    K: np.ndarray  # (3, 3)
    gt_depth: dict[int, np.ndarray]  # step -> (H, W)
    gt_c2w: np.ndarray  # (S + 1, 4, 4) GT cameras of the last context frame and the forecast frames
    ctx_c2w: np.ndarray  # (4, 4) the teacher's pose of the last context frame
    stride: int
    forecasts: dict[str, Forecast]  # method id -> forecast
    labels: dict[str, str]  # method id -> display label
    roles: dict[str, str] = field(default_factory=dict)  # role -> method id
    motion_last: np.ndarray | None = None  # (H, W) bool: moving pixels of the last context frame, if known

    @classmethod
    def of(cls, case: SequenceCase, methods: list[Method], forecasts: dict[str, list[Forecast]]) -> PictureSample:
        w, gt = case.windows, case.gt
        b = len(w) // 2
        e, S = w.ends[b], w.max_steps
        return cls(w.sequence, w.starts[b], e, case.horizons, case.static_camera, gt["rgb"][e].transpose(1, 2, 0),
                   gt["K"][e], {h.steps: gt["depth"][e + h.steps * w.stride] for h in case.horizons},
                   gt["c2w"][e : e + S * w.stride + 1 : w.stride], w.ctx_c2w[b], w.stride,
                   {m.id: forecasts[m.id][b] for m in methods}, {m.id: m.label for m in methods},
                   {m.role: m.id for m in methods if m.role},
                   gt["motion"][e] if "motion" in gt else None)


@dataclass
class SplitResult:
    records: list[dict]
    sample: PictureSample | None
    windows: int
    frame_strides: list[int]
    step_s: float | None
    warnings: list[str] = field(default_factory=list)  # one line per diverged method

    @property
    def meta(self) -> dict:
        return {"windows": self.windows, "frame_strides": self.frame_strides, "step_s": self.step_s}


def evaluate_split(cfg: EvalConfig, split: str, students: list[StudentMethod], log=print,
                   progress: bool = False, store: Path | None = None) -> SplitResult:
    """Per-window metric records of every method on one split, and a sample window for the pictures
    (``progress``: a bar over the split's sequences; ``store``: an explicit token store of the split, e.g.
    one re-encoded by ``fr3d cache study``)."""
    from tqdm import tqdm

    src = SplitSource.open(cfg, split, store)
    step_s = check_students(students, cfg, src.attrs, src.store)
    methods = methods_in_run_order(cfg, students)
    context = students[0].model.config.context if students else 4
    entries = SplitEntries.of(cfg, src, methods)
    records, sample, strides, n = [], None, set(), 0
    for seq in tqdm(src.sequences(), desc=f"evaluate {cfg.dataset}/{split}", unit="seq", disable=not progress):
        budget = None if cfg.max_windows is None else cfg.max_windows - n
        if budget is not None and budget <= 0:
            break
        case = sequence_case(src, cfg, seq, context, step_s, budget, log)
        if case is None:
            continue
        n, w = n + len(case.windows), case.windows
        strides.add(w.stride)
        base = {"dataset": cfg.dataset, "split": split}
        found = entries.find(case, methods, base)
        hits = sum(r is not None for r in found.values())
        pictured = cfg.pictures and case.gt["depth"] is not None and (
            sample is None or (not case.static_camera and sample.static_camera))  # prefer a moving camera
        todo = methods if pictured else [m for m in methods if found[m.id] is None]
        if todo:
            oracle = BASELINES[ORACLE]().forecast(src.teacher, w)  # every method's scale is compared with it
            forecasts = {m.id: oracle if m.id == ORACLE else m.forecast(src.teacher, w) for m in todo}
        for m in methods:
            if found[m.id] is None:
                found[m.id] = window_records(m, forecasts[m.id], oracle, case, cfg, base)
                entries.keep(m, found[m.id])
            records += found[m.id]
        if pictured:
            sample = PictureSample.of(case, methods, forecasts)
        log(f"evaluate {cfg.dataset}/{split}/{w.sequence}: {len(w)} windows at stride {w.stride}, "
            f"{len(methods)} methods ({hits} from the record cache)")
    if n == 0:
        lengths = sorted({L for _, _, L in src.sequences()})
        raise ValidationError(str(src.store), f"no evaluation window fits in any sequence ({lengths} frames): a "
                              f"window needs {context} context frames and the longest horizon after them; "
                              f"ask for shorter ones, e.g. --horizons frames:1,3")
    return SplitResult(records, sample, n, sorted(strides), step_s, diverged(records, students, f"{cfg.dataset}/{split}"))


def aggregate(records: list[dict]):
    """Mean of each (dataset, split, method, label, role, horizon, region, metric) over windows, with n."""
    import pandas as pd

    df = pd.DataFrame.from_records(records)
    if df.empty:
        return df
    keys = ["dataset", "split", "method", "label", "role", "horizon", "seconds", "steps", "region", "metric"]
    df["seconds"] = df["seconds"].astype(float)
    agg = df.groupby(keys, dropna=False, sort=False)["value"].agg(["mean", "count"]).reset_index()
    return agg.rename(columns={"mean": "value", "count": "n"})


# -------------------------------------------------------------------------------------------- driver


def runtime_of(cfg: EvalConfig, students: list[StudentMethod]) -> dict:
    """The runtime profile of one rollout of the FR3D under test (else the first student)."""
    from pipeline.reporting.runtime import runtime_profile

    if not (cfg.runtime and students):
        return {}
    attrs = TS.validate_token_store(resolve_stores((f"{cfg.dataset}/{cfg.splits[0]}",), cfg.teacher_weights)[0])
    s = next((s for s in students if s.role == FR3D), students[0])
    H, W = attrs["input_size"]
    device = resolve_device(cfg.device)
    return {f"{attrs['teacher_preset']} + {s.model.config.name} ({s.label})": runtime_profile(
        frozen_teacher(store_teacher(attrs, cfg.teacher_weights), device), s.model, H, W, device=device, repeats=3)}


def write_tables(out: Path, raw, table, paired, claims) -> None:
    from pipeline.infra.atomic import atomic_path

    for name, df in (("windows.parquet", raw), ("results.parquet", table)):
        with atomic_path(out / name, fault="evaluate:table") as tmp:
            df.to_parquet(tmp, index=False)
    for name, df in (("results.csv", table), ("paired.csv", paired), ("claims.csv", claims)):
        with atomic_path(out / name, fault="evaluate:table") as tmp:
            df.to_csv(tmp, index=False)


def evaluate_rollouts(cfg: EvalConfig, log=print, command: str | None = None, progress: bool = False) -> dict:
    """Evaluate every split; write the tables, report and pictures. Returns paths and the aggregated table.
    ``progress``: a bar per split over its sequences (the command's default; quiet for library calls)."""
    import pandas as pd

    from pipeline.infra.atomic import atomic_path, sweep_temporaries
    from pipeline.reporting.report import claim_checks, paired_differences, render_report
    from pipeline.reporting.rollout_figures import write_figures

    t0 = time.perf_counter()
    out = cfg.out_dir()
    out.mkdir(parents=True, exist_ok=True)
    sweep_temporaries(out)  # what a killed evaluation left unrenamed (outputs are rewritten whole below)
    students = load_students(cfg)
    results = {}
    for split in cfg.splits:
        results[split] = evaluate_split(cfg, split, students, log, progress)
        fault_point("evaluate:after-split")
    profile = runtime_of(cfg, students)
    records = [r for res in results.values() for r in res.records]
    raw, table = pd.DataFrame.from_records(records), aggregate(records)
    paired, claims = paired_differences(raw), claim_checks(raw)
    write_tables(out, raw, table, paired, claims)
    fault_point("evaluate:tables-written")
    samples = {split: res.sample for split, res in results.items() if res.sample is not None}
    figures = write_figures(table, samples, out, windows=raw) if cfg.pictures else []
    viewers = write_viewers(samples, out, cfg.dataset) if cfg.pictures and cfg.viewer else []
    report = render_report(table, cfg, figures=[f.relative_to(out) for f in figures], runtime=profile, command=command,
                           meta={k: v.meta for k, v in results.items()}, paired=paired, claims=claims,
                           viewers=[v.relative_to(out) for v in viewers])
    fault_point("evaluate:figures-written")
    with atomic_path(out / "report.md", fault="evaluate:report") as tmp:  # written last: the run is whole
        tmp.write_text(report)
    log(f"evaluate-rollouts: {len(raw)} window values, {len(table)} table rows in {time.perf_counter() - t0:.1f} s -> {out}")
    return {"out": str(out), "report": str(out / "report.md"), "results": str(out / "results.parquet"),
            "paired": str(out / "paired.csv"), "claims": str(out / "claims.csv"),
            "figures": [str(f) for f in figures], "viewers": [str(v) for v in viewers], "table": table, "runtime": profile, "seconds": time.perf_counter() - t0,
            "warnings": [w for res in results.values() for w in res.warnings]}


def write_viewers(samples: dict[str, PictureSample], out: Path, dataset: str) -> list[Path]:
    """``<split>_forecast.html`` per pictured window: the 3D viewer of the FR3D under test's forecast (else the
    first student's), as ``fr3d export --html`` writes it."""
    from pipeline.reporting.viewer import write_sample_viewer
    from pipeline.reporting.rollout_figures import NEAR_M

    pages = []
    for split, s in samples.items():
        method = s.roles.get(FR3D) or next((m for m in s.forecasts if m not in BASELINES), None)
        page = None if method is None else write_sample_viewer(out / f"{split}_forecast.html", s, method,
                                                               s.motion_last, NEAR_M, f"{dataset}/{split}/{s.sequence}")
        if page is not None:
            pages.append(page)
    return pages


def run_evaluation(cfg: EvalConfig, log=print, command: str | None = None, progress: bool = False) -> dict:
    """The stage the command and the flow run: one evaluation of ``cfg``'s splits, or with ``cfg.zeroshot``
    every zero-shot dataset present, each by its protocol, and their combined table."""
    if cfg.zeroshot:
        return evaluate_zeroshot(cfg, log=log, command=command, progress=progress)
    return evaluate_rollouts(cfg, log=log, command=command, progress=progress)

# ------------------------------------------------------------------------------------------- zero-shot
# Zero-shot evaluation over every dataset present: each split by its dataset's protocol, one table of all.
#
# The candidates (:data:`PROTOCOLS`) are the synthetic zero-shot splits and the real test splits of the paper's
# zero-shot table. A candidate is evaluated when it has a manifest and a token store of the chosen teacher;
# otherwise it is skipped with a one-line reason (no manifest, no store). Each is one ordinary
# :func:`evaluate_rollouts` run into ``<out>/<dataset>-<split>/`` with its protocol's
# horizons (by the dataset's clock), window anchors and depth crop; the synthetic splits keep the settings
# ``make demo`` scores them with, so their numbers are the demo's. The combined table is
# :func:`pipeline.reporting.report.render_zeroshot_report` of the runs' per-window tables.
#
# Outputs under ``<out>`` (default ``$FR3D_CACHE/results/rollouts/<tag>``, ``zeroshot-all`` for the default
# tag): ``zeroshot.csv`` (per dataset, split, method, horizon and metric: the mean over windows and its 95 %
# interval over sequences), ``paired.csv`` (the FR3D under test minus each method, per split and horizon, as
# every run's), ``skipped.csv`` and ``report.md``.


@dataclass(frozen=True)
class Protocol:
    """How one zero-shot split is scored: the paper's protocol for its dataset's clock and ground truth."""

    dataset: str
    split: str
    horizons: tuple[float, ...] | str | None  # None: by the frame rate (the synthetic splits, as the demo scores)
    anchor: str | None = None  # extras flag of the frames forecasts start from (None: every stride-th window)
    depth_crop: str | None = None  # crop of the original frame depth is scored in (None: the whole frame)


PROTOCOLS = (
    Protocol("synthetic", "zs-wide", None),
    Protocol("synthetic", "zs-12hz", None),
    # 10 Hz; forecasts from the Eigen test frames; sparse LiDAR GT inside Garg's crop, up to 80 m
    Protocol("kitti", "eigen_test", HORIZONS_10HZ, anchor="eigen_test_frame", depth_crop="eigen"),
    # the ~12 Hz camera sweeps (keyframes and sweeps alike); the mini release's val split when that is ingested
    Protocol("nuscenes", "val", HORIZONS_12HZ),
    Protocol("nuscenes", "mini_val", HORIZONS_12HZ),
    Protocol("waymo", "validation", HORIZONS_10HZ),
    # indoor clips: timestamps carry no shared clock (D-RE10K's are frame numbers), horizons are frames
    Protocol("re10k", "test", HORIZONS_INDOOR),
    Protocol("dre10k", "test", HORIZONS_INDOOR),
)


ZEROSHOT_TAG = "zeroshot-all"  # results folder of a zero-shot run left at the default tag


@dataclass(frozen=True)
class Skipped:
    dataset: str
    split: str
    reason: str

    def line(self) -> str:
        return f"zero-shot: skipped {self.dataset}/{self.split}: {self.reason}"


def present(cfg: EvalConfig, protocols=PROTOCOLS) -> tuple[list[Protocol], list[Skipped]]:
    """The candidates with a manifest and a token store of ``cfg``'s teacher, and the others with the reason."""
    found, skipped = [], []
    teacher = weights_path(cfg.teacher_weights).name
    for p in protocols:
        if not manifest_path(p.dataset, p.split).is_file():
            skipped.append(Skipped(p.dataset, p.split, f"no manifest {manifest_path(p.dataset, p.split)} "
                                                       f"(run `fr3d ingest --dataset {p.dataset}`)"))
            continue
        try:
            resolve_stores((f"{p.dataset}/{p.split}",), cfg.teacher_weights)
        except ValidationError as e:
            skipped.append(Skipped(p.dataset, p.split, f"{e} (teacher {teacher}: `fr3d extract --dataset "
                                                       f"{p.dataset} --splits {p.split}`)"))
            continue
        found.append(p)
    return found, skipped


def protocol_config(cfg: EvalConfig, p: Protocol, out: Path) -> EvalConfig:
    """``cfg`` for one split: the protocol decides what is scored, ``cfg`` the methods and the machinery."""
    return dataclasses.replace(cfg, dataset=p.dataset, splits=(p.split,), horizons=p.horizons, anchor=p.anchor,
                               depth_crop=p.depth_crop, zeroshot=False, tag=f"{p.dataset}-{p.split}",
                               out=str(out / f"{p.dataset}-{p.split}"))


def evaluate_zeroshot(cfg: EvalConfig, log=print, command: str | None = None, progress: bool = False) -> dict:
    """Evaluate every zero-shot split present (``cfg.dataset`` / ``splits`` / ``horizons`` / ``anchor`` /
    ``depth_crop`` are the protocols'); write the combined tables and report. Returns their paths, the
    per-split results and the skipped candidates."""
    import pandas as pd

    from pipeline.infra.atomic import atomic_path
    from pipeline.reporting.report import render_zeroshot_report, zeroshot_cells

    t0 = time.perf_counter()
    # a zero-shot run never means the val folder: the default tag becomes ZEROSHOT_TAG, a tag given is kept
    out = cfg.out_dir() if cfg.out or cfg.tag != EvalConfig.tag else paths.artefact("rollouts") / ZEROSHOT_TAG
    found, skipped = present(cfg)  # the callers say the skipped ones (the command always, whatever its verbosity)
    if not found:
        raise ValidationError(str(paths.manifests_dir()), "no zero-shot dataset/split has both a manifest and a "
                              f"token store of teacher {weights_path(cfg.teacher_weights).name}; ingest and "
                              "extract one of " + ", ".join(f"{p.dataset}/{p.split}" for p in PROTOCOLS))
    out.mkdir(parents=True, exist_ok=True)
    runs = {(p.dataset, p.split): evaluate_rollouts(protocol_config(cfg, p, out), log=log, progress=progress)
            for p in found}
    windows = pd.concat([pd.read_parquet(Path(r["out"]) / "windows.parquet") for r in runs.values()],
                        ignore_index=True)
    paired = pd.concat([pd.read_csv(r["paired"]) for r in runs.values()], ignore_index=True)
    cells = zeroshot_cells(windows)
    skipped_df = pd.DataFrame([dataclasses.asdict(s) for s in skipped], columns=["dataset", "split", "reason"])
    for name, df in (("zeroshot.csv", cells), ("paired.csv", paired), ("skipped.csv", skipped_df)):
        with atomic_path(out / name) as tmp:
            df.to_csv(tmp, index=False)
    reports = {f"{d}/{s}": Path(r["report"]).relative_to(out) for (d, s), r in runs.items()}
    report = render_zeroshot_report(cells, paired, [s.line() for s in skipped], reports, command=command)
    with atomic_path(out / "report.md") as tmp:
        tmp.write_text(report)
    log(f"evaluate zero-shot: {len(runs)} splits, {len(skipped)} skipped in {time.perf_counter() - t0:.1f} s -> {out}")
    return {"out": str(out), "report": str(out / "report.md"), "zeroshot": str(out / "zeroshot.csv"),
            "paired": str(out / "paired.csv"), "cells": cells, "runs": runs, "skipped": skipped,
            "warnings": [w for r in runs.values() for w in r["warnings"]], "seconds": time.perf_counter() - t0}


def main(argv: list[str] | None = None) -> int:
    """``python -m pipeline.stages.evaluate CONFIG.json``: one evaluation of the EvalConfig fields in the file, on
    one torch thread and silent (what :mod:`pipeline.training.background_eval` starts)."""
    from pipeline.infra.config_args import config_from_values

    torch.set_num_threads(1)
    cfg = config_from_values(EvalConfig, json.loads(Path((argv or sys.argv[1:])[0]).read_text()))
    run_evaluation(cfg, log=lambda *_: None)
    return 0


if __name__ == "__main__":
    sys.exit(main())
