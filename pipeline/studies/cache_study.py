"""``fr3d cache study``: what each token-store codec costs in size, speed, token error, decoded depth and FR3D.

Per codec of ``codecs``, the given float16 store (and the ``train`` store, if given) is re-encoded into a
temporary store of that codec: every array and attribute copied through the extract stage's own
``create_store`` / ``finalize_store``, the ``codec`` attribute changed, the tokens re-encoded (no teacher
run). Reported per codec:

* bytes/frame of the spatial tokens on disk and the ratio to raw float16 (the pose array is lossless for
  every codec and 0.2 % of the bytes); write and read MB/s of the spatial tokens (raw float16 MB per s);
* the token error: relative RMS (||decoded - original|| / ||original||) per channel group and overall;
* decoded depth: the store teacher's depth of ``depth_frames`` frames of the store from the codec's tokens,
  AbsRel (scale & shift) against GT, and AbsRel against the depth of the original tokens (no alignment);
* with ``train``: FR3D (``variant``, A6) trained with the demo schedule for ``student_steps`` steps (same
  seed for every codec) on the re-encoded train store, its forecast AbsRel (scale & shift, all pixels) at
  ``horizon_s`` on the re-encoded store, scored by the evaluation's own ``evaluate_split``.

The reference is the given stores as they are (their codec is lossless); a codec whose decoded tokens are
bit-identical to them shares the reference's numbers instead of training again. A codec is within bounds
when both depth AbsRel vs GT and the forecast AbsRel change by at most ``tolerance`` relative to the
reference. Outputs in ``out`` (default ``$FR3D_CACHE/cache-study/<store name>``): ``study.md``, ``study.json``.
"""

from __future__ import annotations

import json
import math
import shutil
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import zarr

import cache_schema.token_store as TS
from cache_schema.errors import ValidationError
from pipeline.infra import paths

FRAME_BLOCK = 32  # frames written / read per zarr call when re-encoding and timing
DEFAULT_CODECS = ("blosc-zstd3-bitshuffle", "bitround-k5", "bitround-k3", "q8", "q8-groups")


@dataclass
class CacheStudyConfig:
    """Settings of one codec study."""

    store: str = ""  # the float16 token store (.zarr) whose codecs are compared; the student is scored on it
    train: str | None = None  # token store the students train on (None: no student, no forecast column)
    codecs: tuple[str, ...] = DEFAULT_CODECS  # codec names of pipeline.stages.extract.CODECS
    student_steps: int = 150  # optimiser steps of each codec's student (demo schedule, same seed)
    student_batch: int = 16  # windows per step of the students
    variant: str = "A6"  # student variant (A6: FR3D)
    seed: int = 0  # seed of every student
    # further StudentTrainConfig fields of every student (tests: model_overrides, frame_stride); not a flag
    student_fields: dict = field(default_factory=dict)
    horizon_s: float = 1.0  # forecast horizon scored, seconds
    max_windows: int | None = None  # at most this many evaluation windows (None: all)
    depth_frames: int | None = 64  # frames of the store decoded for depth, evenly spaced (None: all)
    tolerance: float = 0.01  # largest relative change of depth and forecast AbsRel of a codec within bounds
    teacher_weights: str | None = None  # the store's teacher, if its recorded weights moved
    device: str = "cpu"  # where the teacher and the students run
    workdir: str | None = None  # where the re-encoded stores and students go (None: a temporary folder)
    keep_stores: bool = False  # keep the re-encoded stores and students (in workdir)
    out: str | None = None  # study.md / study.json folder (None: $FR3D_CACHE/cache-study/<store name>)

    def out_dir(self) -> Path:
        if self.out:
            return Path(self.out)
        s = Path(self.store)
        return paths.artefact("cache-study") / f"{s.parent.parent.name}-{s.parent.name}-{s.stem}"


@dataclass
class CodecRow:
    """One codec's measurements (``reference``: the given stores themselves)."""

    codec: str
    bytes_per_frame: float
    ratio: float  # raw float16 bytes / encoded bytes of the spatial tokens
    write_mb_s: float
    read_mb_s: float
    token_rel_rms: dict[str, float]  # channel group (and "all") -> relative RMS error
    depth_abs_rel_gt: float  # decoded depth vs GT, scale & shift
    depth_abs_rel_vs_ref: float  # decoded depth vs the original tokens' depth
    forecast_abs_rel: float | None = None  # FR3D's AbsRel (scale & shift) at horizon_s; None without a student
    lossless: bool = False  # decoded tokens bit-identical to the original
    depth_change: float = 0.0  # relative change of depth_abs_rel_gt over the reference
    forecast_change: float | None = None  # relative change of forecast_abs_rel over the reference
    within: bool = False  # both changes within the tolerance
    student: str | None = None  # the student's weights
    notes: list[str] = field(default_factory=list)


# ---------------------------------------------------------------------------------------- re-encoding


def spatial_bytes(store: Path) -> int:
    """Bytes of the spatial tokens' chunk files."""
    return sum(p.stat().st_size for p in (Path(store) / TS.SPATIAL).rglob("*") if p.is_file() and p.name != "zarr.json")


def _sequences_of(g: zarr.Group) -> list[dict]:
    """The store's sequences as the extract stage's ``create_store`` takes them."""
    rows, ts = g[TS.MANIFEST_ROW][:], g[TS.TIMESTAMP][:]
    out = []
    for sid, o, L in zip(g[TS.SEQ_ID][:], g[TS.SEQ_OFFSET][:], g[TS.SEQ_LENGTH][:]):
        o, L = int(o), int(L)
        out.append({"id": str(sid), "offset": o, "length": L, "rows": rows[o : o + L].tolist(),
                    "timestamps": ts[o : o + L].tolist()})
    return out


def reencode_store(src: Path, dst: Path, codec: str) -> dict:
    """Copy the token store ``src`` into a new store ``dst`` of ``codec`` (attributes and arrays; the tokens
    re-encoded), through the extract stage's own create and finalise steps, so it validates like an extracted
    one. Returns the spatial tokens' write seconds and raw bytes."""
    from pipeline.stages.extract import CODECS, POSE_STAGING, create_store, finalize_store

    if codec not in CODECS:
        raise ValidationError(f"codec {codec}", f"unknown codec; use one of {', '.join(sorted(CODECS))}")
    g = zarr.open_group(str(src), mode="r")
    attrs = {k: v for k, v in g.attrs.items() if k not in ("created", "code_version", "complete")}
    out = create_store(Path(dst), {**attrs, "codec": codec, "reencoded_from": str(src)}, _sequences_of(g))
    n = g[TS.SPATIAL].shape[0]
    out[POSE_STAGING][:] = g[TS.POSE][:]
    seconds = 0.0
    for s in range(0, n, FRAME_BLOCK):
        block = g[TS.SPATIAL][s : s + FRAME_BLOCK]
        t0 = time.perf_counter()
        out[TS.SPATIAL][s : s + FRAME_BLOCK] = block
        seconds += time.perf_counter() - t0
    out[TS.SEQ_COMPLETE][:] = 1
    finalize_store(str(dst))
    return {"write_s": seconds, "raw_bytes": n * int(np.prod(g[TS.SPATIAL].shape[1:])) * 2, "frames": n}


def read_seconds(store: Path) -> float:
    """Seconds to read (decode) every spatial token of a store."""
    a = zarr.open_group(str(store), mode="r")[TS.SPATIAL]
    t0 = time.perf_counter()
    for s in range(0, a.shape[0], FRAME_BLOCK):
        a[s : s + FRAME_BLOCK]
    return time.perf_counter() - t0


def token_errors(ref: Path, other: Path, groups: dict) -> tuple[dict[str, float], bool]:
    """Relative RMS of ``other``'s spatial tokens against ``ref``'s, per channel group and "all"; and whether
    they are bit-identical."""
    a, b = (zarr.open_group(str(p), mode="r")[TS.SPATIAL] for p in (ref, other))
    bounds = {name: (int(lo), int(hi)) for name, (lo, hi) in groups.items()}
    err = {k: 0.0 for k in (*bounds, "all")}
    norm = dict(err)
    same = True
    for s in range(0, a.shape[0], FRAME_BLOCK):
        x, y = a[s : s + FRAME_BLOCK], b[s : s + FRAME_BLOCK]
        same = same and np.array_equal(x.view(np.uint16), y.view(np.uint16))
        x, y = x.astype(np.float64), y.astype(np.float64)
        d2, x2 = (y - x) ** 2, x**2
        for name, (lo, hi) in bounds.items():
            err[name] += float(d2[..., lo:hi].sum())
            norm[name] += float(x2[..., lo:hi].sum())
        err["all"] += float(d2.sum())
        norm["all"] += float(x2.sum())
    return {k: math.sqrt(err[k] / max(norm[k], 1e-30)) for k in err}, same


# -------------------------------------------------------------------------------------------- scoring


def depth_frames(n: int, count: int | None) -> np.ndarray:
    """``count`` store frames evenly spaced over ``n`` (all for None)."""
    if count is None or count >= n:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, count).round().astype(int))


def decoded_depth(store: Path, frames: np.ndarray, teacher_weights: str | None, device: str) -> np.ndarray:
    """The store teacher's depth (n, H, W) of the given frames (``pipeline.data.api.decode``)."""
    from pipeline.data import api

    ds = api.open_store("", "", path=store)
    return api.decode(ds.isel(frame=frames.tolist()), teacher_weights, device)["depth"]


def ground_truth_depth(store: Path, frames: np.ndarray) -> np.ndarray:
    """GT depth (n, H, W) of the frames at the teacher's input (``pipeline.data.api.ground_truth``)."""
    from pipeline.data import api

    ds = api.open_store("", "", path=store)
    gt = api.ground_truth(ds.isel(frame=frames.tolist()))
    if "depth" not in gt:
        raise ValidationError(str(store), "its frames have no GT depth; the study needs it")
    return gt["depth"]


def mean_abs_rel(pred: np.ndarray, ref: np.ndarray, align: str) -> float:
    """Mean over frames of the AbsRel of ``pred`` against ``ref`` (frames without valid pixels left out)."""
    from fr3d_core import metrics as M

    vals = [M.depth_errors(p, r, align=align) for p, r in zip(pred, ref)]
    vals = [v["abs_rel"] for v in vals if v["n"]]
    return float(np.mean(vals)) if vals else float("nan")


def train_codec_student(cfg: CacheStudyConfig, train_store: Path, out: Path, progress: bool, log) -> str:
    """FR3D (``cfg.variant``) trained on one store with the demo schedule, ``cfg.student_steps`` steps; its
    weights. Every codec gets its own ``out``: the run key holds no codec, so one folder would be reused."""
    from pipeline.stages.train_student import train_student
    from pipeline.training.student_runs import schedule_config

    scfg = schedule_config(cfg.variant, "demo", train=(str(train_store),), teacher_weights=cfg.teacher_weights,
                           steps=cfg.student_steps, batch=cfg.student_batch, seed=cfg.seed, device=cfg.device,
                           warmup_steps=min(20, max(cfg.student_steps // 10, 0)), out=str(out),
                           **cfg.student_fields)
    return train_student(scfg, progress=progress, log=log)["weights"]


def forecast_abs_rel(cfg: CacheStudyConfig, store: Path, student: str, log) -> float:
    """The student's forecast AbsRel (scale & shift, all pixels) at ``cfg.horizon_s`` on ``store``, by the
    evaluation's own :func:`pipeline.stages.evaluate.evaluate_split` (no baselines)."""
    from pipeline.stages.evaluate import EvalConfig, aggregate, evaluate_split, load_students

    attrs = TS.validate_token_store(store)
    ecfg = EvalConfig(dataset=attrs["dataset"], splits=(attrs["split"],), students={cfg.variant: student},
                      teacher_weights=cfg.teacher_weights, horizons=(cfg.horizon_s,), baselines=(),
                      max_windows=cfg.max_windows, shape_instances=False, pictures=False, runtime=False,
                      device=cfg.device)
    res = evaluate_split(ecfg, attrs["split"], load_students(ecfg), log=log, store=store)
    table = aggregate(res.records)
    if table.empty:
        raise ValidationError(str(store), f"no evaluation window fits a {cfg.horizon_s} s horizon")
    sel = table[(table["method"] == cfg.variant) & (table["metric"] == "abs_rel_ss") & (table["region"] == "all")
                & np.isclose(table["seconds"].astype(float), cfg.horizon_s)]
    if sel.empty:
        raise ValidationError(str(store), f"no forecast AbsRel at {cfg.horizon_s} s")
    return float(sel["value"].iloc[0])


# ---------------------------------------------------------------------------------------------- study


def _rel_change(value: float | None, ref: float | None) -> float | None:
    if value is None or ref is None or not np.isfinite(ref) or ref == 0:
        return None
    return (value - ref) / ref


def run_study(cfg: CacheStudyConfig, log=print, progress: bool = False) -> dict:
    """Measure every codec of ``cfg``; write ``study.md`` and ``study.json``. Returns the rows, the table
    and the smallest codec within bounds."""
    from pipeline.stages.extract import CODECS, LOSSY_CODECS

    store = Path(cfg.store)
    if not (store / "zarr.json").exists():
        raise ValidationError(str(store), "no token store here")
    unknown = [c for c in cfg.codecs if c not in CODECS]
    if not cfg.codecs or unknown:
        raise ValidationError(f"codecs {unknown}", f"unknown; use any of {', '.join(sorted(CODECS))}")
    train = Path(cfg.train) if cfg.train else None
    attrs = TS.validate_token_store(store)
    for path, a in ((store, attrs), (train, TS.validate_token_store(train) if train else None)):
        if a is not None and a["codec"] in LOSSY_CODECS:  # else every error is measured from rounded tokens
            raise ValidationError(str(path), f"its codec {a['codec']} is lossy; study a lossless store (extract "
                                             "one with --codec blosc-zstd3-bitshuffle)")
    groups = attrs["channel_groups"]
    frames = depth_frames(zarr.open_group(str(store), mode="r")[TS.SPATIAL].shape[0], cfg.depth_frames)
    work = Path(cfg.workdir) if cfg.workdir else Path(tempfile.mkdtemp(prefix="fr3d-cache-study-"))
    work.mkdir(parents=True, exist_ok=True)
    t_all = time.perf_counter()
    try:
        log(f"cache study of {store}: {len(cfg.codecs)} codecs, depth on {len(frames)} frames"
            + (f", students of {cfg.student_steps} steps on {train}" if train else ""))
        gt = ground_truth_depth(store, frames)
        ref_depth = decoded_depth(store, frames, cfg.teacher_weights, cfg.device)
        ref = {"depth_gt": mean_abs_rel(ref_depth, gt, "scale_shift"), "forecast": None, "student": None}
        if train is not None:
            log("reference: training the student on the given train store")
            ref["student"] = train_codec_student(cfg, train, work / "students" / "reference", progress, log)
            ref["forecast"] = forecast_abs_rel(cfg, store, ref["student"], log)
        log(f"reference ({attrs['codec']}): depth AbsRel vs GT {ref['depth_gt']:.4f}"
            + (f", forecast AbsRel @{cfg.horizon_s:g}s {ref['forecast']:.4f}" if ref["forecast"] is not None else ""))
        rows: list[CodecRow] = []
        for codec in cfg.codecs:  # the tables are rewritten after each codec: a stopped study keeps its rows
            rows.append(_measure(cfg, codec, store, train, work, groups, frames, gt, ref_depth, ref, progress, log))
            summary = write_study(cfg, rows, ref, attrs, train, time.perf_counter() - t_all)
    finally:
        if not cfg.keep_stores:
            shutil.rmtree(work / "stores", ignore_errors=True)
            if not cfg.workdir:
                shutil.rmtree(work, ignore_errors=True)
    return summary


def write_study(cfg: CacheStudyConfig, rows: list[CodecRow], ref: dict, attrs: dict, train: Path | None,
                seconds: float) -> dict:
    """Write ``study.json`` and ``study.md`` of the rows so far; returns the summary with the table."""
    from pipeline.infra.atomic import atomic_path

    within = [r for r in rows if r.within]
    best = min(within, key=lambda r: r.bytes_per_frame).codec if within else None
    table = study_table(rows, cfg, best)
    summary = {"config": asdict(cfg), "store": str(cfg.store), "train": str(train) if train else None,
               "store_codec": attrs["codec"], "reference": ref, "rows": [asdict(r) for r in rows],
               "smallest_within_bounds": best, "seconds": seconds,
               "complete": len(rows) == len(cfg.codecs)}
    out = cfg.out_dir()
    out.mkdir(parents=True, exist_ok=True)
    with atomic_path(out / "study.json") as tmp:
        tmp.write_text(json.dumps(summary, indent=2, default=str))
    with atomic_path(out / "study.md") as tmp:
        tmp.write_text(table + "\n")
    return {**summary, "table": table, "out": str(out)}


def _measure(cfg: CacheStudyConfig, codec: str, store: Path, train: Path | None, work: Path, groups: dict,
             frames: np.ndarray, gt: np.ndarray, ref_depth: np.ndarray, ref: dict, progress: bool, log) -> CodecRow:
    """One codec's row: re-encode, time, compare tokens and depth, train and score its student."""
    log(f"{codec}: re-encoding {store}")
    # apart by role: a train and a val store of one teacher and size have the same folder and file names
    dst = work / "stores" / codec / "eval" / store.name
    if dst.exists():
        shutil.rmtree(dst)
    w = reencode_store(store, dst, codec)
    size = spatial_bytes(dst)
    errs, lossless = token_errors(store, dst, groups)
    depth = decoded_depth(dst, frames, cfg.teacher_weights, cfg.device)
    row = CodecRow(codec=codec, bytes_per_frame=size / w["frames"], ratio=w["raw_bytes"] / size,
                   write_mb_s=w["raw_bytes"] / max(w["write_s"], 1e-9) / 1e6,
                   read_mb_s=w["raw_bytes"] / max(read_seconds(dst), 1e-9) / 1e6, token_rel_rms=errs,
                   depth_abs_rel_gt=mean_abs_rel(depth, gt, "scale_shift"),
                   depth_abs_rel_vs_ref=mean_abs_rel(depth, ref_depth, "none"), lossless=lossless)
    if train is not None:
        if lossless and _train_lossless(train, codec):
            row.forecast_abs_rel, row.student = ref["forecast"], ref["student"]
            row.notes.append("tokens bit-identical to the reference: its student and forecast")
        else:
            log(f"{codec}: re-encoding {train} and training the student")
            tdst = work / "stores" / codec / "train" / train.name
            if tdst.exists():
                shutil.rmtree(tdst)
            reencode_store(train, tdst, codec)
            row.student = train_codec_student(cfg, tdst, work / "students" / codec, progress, log)
            row.forecast_abs_rel = forecast_abs_rel(cfg, dst, row.student, log)
    row.depth_change = _rel_change(row.depth_abs_rel_gt, ref["depth_gt"]) or 0.0
    row.forecast_change = _rel_change(row.forecast_abs_rel, ref["forecast"])
    row.within = abs(row.depth_change) <= cfg.tolerance and (
        train is None or (row.forecast_change is not None and abs(row.forecast_change) <= cfg.tolerance))
    log(f"{codec}: {row.bytes_per_frame:.0f} B/frame ({row.ratio:.2f}x), token rel. RMS {errs['all']:.4f}, "
        f"depth AbsRel {row.depth_abs_rel_gt:.4f} ({100 * row.depth_change:+.2f} %)"
        + (f", forecast {row.forecast_abs_rel:.4f} ({100 * (row.forecast_change or 0):+.2f} %)"
           if row.forecast_abs_rel is not None else ""))
    return row


def _train_lossless(train: Path, codec: str) -> bool:
    """Whether ``codec`` is lossless, so the train store re-encoded would be bit-identical too."""
    from pipeline.stages.extract import LOSSY_CODECS

    return codec not in LOSSY_CODECS


def study_table(rows: list[CodecRow], cfg: CacheStudyConfig, best: str | None) -> str:
    """Markdown table of the rows, the bounds and the smallest codec within them."""
    groups = list(rows[0].token_rel_rms) if rows else []
    pct = lambda v: "-" if v is None else f"{100 * v:+.2f} %"  # noqa: E731
    head = ["codec", "bytes/frame", "ratio", "write MB/s", "read MB/s",
            *[f"rel. RMS {g}" for g in groups], "depth AbsRel vs GT", "change", "depth AbsRel vs original",
            f"FR3D AbsRel @{cfg.horizon_s:g}s", "change", f"within {100 * cfg.tolerance:g} %"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [r.codec + (" (smallest within)" if r.codec == best else ""), f"{r.bytes_per_frame:.0f}",
                 f"{r.ratio:.2f}x", f"{r.write_mb_s:.0f}", f"{r.read_mb_s:.0f}",
                 *[f"{r.token_rel_rms[g]:.4f}" for g in groups], f"{r.depth_abs_rel_gt:.4f}", pct(r.depth_change),
                 f"{r.depth_abs_rel_vs_ref:.4f}",
                 "-" if r.forecast_abs_rel is None else f"{r.forecast_abs_rel:.4f}", pct(r.forecast_change),
                 "yes" if r.within else "no"]
        lines.append("| " + " | ".join(cells) + " |")
    note = (f"\nRatio: raw float16 spatial tokens / encoded. Changes relative to the given stores' own tokens. "
            f"Students: {cfg.variant}, demo schedule, {cfg.student_steps} steps, batch {cfg.student_batch}, seed "
            f"{cfg.seed}. Smallest codec within {100 * cfg.tolerance:g} %: {best or 'none'}.")
    return "\n".join(lines) + "\n" + note
