"""Teacher quality on ground truth: per-frame depth (three alignments) and Sim(3)-aligned pose errors."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from fr3d_core.geometry import relative_to_first
from fr3d_core.metrics import depth_errors, length_ratio, pose_errors, step_correlation, step_lengths
from fr3d_core.teacher.checkpoint import load_teacher
from pipeline.data import images
from pipeline.infra import paths
from pipeline.infra.atomic import write_json
from pipeline.infra.devices import resolve_device
from pipeline.data.frames import load_sequences, prepare_for_teacher, sequence_ids
from pipeline.data.manifests import dataset_root_of, load_manifest

DEPTH_ALIGNMENTS = ("scale_shift", "median", "none")


@dataclass
class EvalTeacherConfig:
    """Settings of one teacher scoring; ``fr3d eval-teacher``'s arguments are these fields (same names, same
    defaults; tests/test_stage_settings.py walks them)."""

    weights: str | Path  # teacher weights (our safetensors)
    dataset: str = "synthetic"  # dataset of the manifests
    splits: tuple[str, ...] = ("val", "zs-wide", "zs-12hz")  # splits to score
    max_sequences: int | None = None  # only the first N sequences of each split (None: all)
    max_depth: float = 80.0  # metres: pixels with ground truth beyond it are not scored
    device: str = "cpu"  # where the teacher runs: cpu, cuda or cuda:N (fp32 on both)
    # the per-step motion ratio (predicted over true translation per frame) is reported as medians over the
    # steps into frames 1..late_from-1 and late_from..; 16: the longest window the shipped teacher's first
    # 1,700 steps trained on, past which its poses stalled (weights/cut3r-tiny-synthetic.md)
    late_from: int = 16
    # results JSON, with a PNG per split beside it (None: $FR3D_CACHE/results/teacher/<weights stem>.json)
    out: str | None = None

    def out_path(self) -> Path:
        default = paths.artefact("teacher-scores") / f"{Path(self.weights).stem}.json"
        return Path(self.out) if self.out else default


@dataclass
class _Scores:
    """Per-frame depth errors (by alignment) and per-sequence pose errors of one split, before averaging."""

    depth: dict[str, dict[str, list[float]]] = field(
        default_factory=lambda: {a: {"abs_rel": [], "delta1": []} for a in DEPTH_ALIGNMENTS})
    pose: dict[str, list[float]] = field(default_factory=lambda: {"ate": [], "rpe_t": [], "rpe_r": []})
    motion: dict[str, list[float]] = field(default_factory=lambda: {"early": [], "late": []})
    steps: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)  # (predicted, true) step lengths
    frames: int = 0

    def add(self, depth: np.ndarray, s: dict, camera_pose: np.ndarray, max_depth: float, late_from: int) -> None:
        """Score one sequence's predicted depth (T, H, W) and poses against its ground truth ``s``."""
        for t in range(len(depth)):
            for a in DEPTH_ALIGNMENTS:
                e = depth_errors(depth[t], s["depth"][t], align=a, max_depth=max_depth)
                if e["n"]:  # frames with no valid ground-truth pixel do not count
                    self.depth[a]["abs_rel"].append(e["abs_rel"])
                    self.depth[a]["delta1"].append(e["delta1"])
        p = pose_errors(camera_pose.astype(np.float64), relative_to_first(s["c2w"]))
        for k in self.pose:
            self.pose[k].append(p[k])
        lengths = step_lengths(camera_pose), step_lengths(s["c2w"])
        ratio = length_ratio(*lengths)  # step i ends at frame i + 1
        self.motion["early"] += ratio[: late_from - 1].tolist()
        self.motion["late"] += ratio[late_from - 1:].tolist()
        self.steps.append(lengths)
        self.frames += len(depth)

    def means(self) -> dict:
        def median(v):  # None where the split has no such step (sequences shorter than late_from)
            v = np.asarray(v, dtype=float)
            return float(np.nanmedian(v)) if np.isfinite(v).any() else None

        return {"depth": {a: {k: float(np.mean(v)) for k, v in m.items()} for a, m in self.depth.items()},
                "pose": {k: float(np.mean(v)) for k, v in self.pose.items()},
                "motion_ratio": {k: median(v) for k, v in self.motion.items()},
                "motion_corr": _or_none(step_correlation(*(np.concatenate(x) for x in zip(*self.steps)))),
                "frames": self.frames}


def _or_none(v: float) -> float | None:
    return None if np.isnan(v) else v  # JSON has no NaN


def _panel(s: dict, depth: np.ndarray) -> list[list[np.ndarray]]:
    """Quick-look figure of a sequence: rows RGB, GT depth, predicted depth at four frames."""
    ts = np.linspace(0, len(depth) - 1, 4).astype(int)
    rgb = s["rgb"].transpose(0, 2, 3, 1)
    return [[rgb[t] for t in ts], [images.colourise_depth(s["depth"][t]) for t in ts],
            [images.colourise_depth(depth[t]) for t in ts]]


def _score_split(model, cfg: EvalTeacherConfig, split: str, device: torch.device,
                 cache: Path | None = None) -> tuple[dict, list]:
    """One split's scores (the teacher run over each whole sequence, state carried) and its picture."""
    table = load_manifest(cfg.dataset, split, cache)
    ids = sequence_ids(table)[: cfg.max_sequences or None]
    scores, panel = _Scores(), None
    for seq in load_sequences(table, dataset_root_of(table), sequences=ids):
        s = prepare_for_teacher(seq, model.config.long_side)
        x = torch.from_numpy(s["rgb"]).float()[None].to(device) / 127.5 - 1.0  # (1, T, 3, H, W)
        pred = model(x)
        depth = pred["depth"][0].cpu().numpy()
        scores.add(depth, s, pred["camera_pose"][0].cpu().numpy(), cfg.max_depth, cfg.late_from)
        if panel is None:
            panel = _panel(s, depth)
    return {**scores.means(), "sequences": len(ids), "input_size": list(s["rgb"].shape[-2:]),
            "late_from": cfg.late_from}, panel


@torch.no_grad()
def evaluate_teacher(cfg: EvalTeacherConfig | str | Path, log=print, *, cache: Path | None = None, **settings) -> dict:
    """Run the teacher over whole sequences (state carried) and score depth and poses.

    ``cfg`` is an :class:`EvalTeacherConfig`, or the weights with the other fields as keywords
    (``evaluate_teacher(weights, splits=("val",))``). ``cache``: the cache root holding the manifests (default
    ``$FR3D_CACHE``; a world rendered and ingested apart, as ``fr3d ship-teacher``'s other world seed).

    Returns ``{split: {"depth": {align: {abs_rel, delta1}}, "pose": {ate, rpe_t, rpe_r}, "motion_ratio":
    {early, late}, "motion_corr", "frames", ...}}`` (means over frames for depth, over sequences for pose; the
    motion ratio's medians over the steps before and from frame ``late_from``; the correlation of predicted and
    true step lengths over the split), also written as JSON to ``cfg.out_path()``, with a
    PNG per split beside it (rows: RGB, GT depth, predicted depth for four frames of the first sequence).
    """
    if not isinstance(cfg, EvalTeacherConfig):
        cfg = EvalTeacherConfig(weights=cfg, **settings)
    elif settings:
        raise TypeError(f"evaluate_teacher: settings {sorted(settings)} given beside a config")
    device = resolve_device(cfg.device)
    model = load_teacher(cfg.weights).freeze().to(device)
    target = cfg.out_path()
    results = {}
    for split in cfg.splits:
        t0 = time.perf_counter()
        results[split], panel = _score_split(model, cfg, split, device, cache)
        images.write_panel(target.parent / f"{target.stem}_{split}.png", panel)
        r = results[split]
        log(f"teacher on {cfg.dataset}/{split}: AbsRel {r['depth']['scale_shift']['abs_rel']:.3f} / "
            f"d1 {r['depth']['scale_shift']['delta1']:.3f} (scale+shift), metric AbsRel "
            f"{r['depth']['none']['abs_rel']:.3f}, ATE {r['pose']['ate']:.3f} m, motion ratio "
            f"{_fmt(r['motion_ratio']['early'])} before / {_fmt(r['motion_ratio']['late'])} from frame {cfg.late_from} "
            f"({r['frames']} frames, {time.perf_counter() - t0:.1f} s)")
    write_json(target, {"weights": str(cfg.weights), "dataset": cfg.dataset, "max_depth": cfg.max_depth,
                        "splits": results})
    return results


def _fmt(v: float | None) -> str:
    return "-" if v is None else f"{v:.2f}"


def results_markdown(results: dict, *others: tuple[str, dict], label: str | None = None) -> str:
    """A Markdown table of :func:`evaluate_teacher`'s output; with ``others`` ((label, results) pairs) and
    ``label``, a weights column and each split's rows side by side (old and new teacher)."""
    sets = [(label, results), *others]
    lead = "| split | weights " if others or label else "| split "
    lines = [lead + "| AbsRel (s+s) | d1 (s+s) | AbsRel (median) | d1 (median) | AbsRel (metric) | d1 (metric) "
             "| ATE m | RPE_t m | RPE_R deg | motion ratio (early / late) | motion corr. | frames |",
             "|---" * (lead.count("|") + 12) + "|"]
    for split in results:
        for name, res in sets:
            if split not in res:
                continue
            r, d = res[split], res[split]["depth"]
            ratio = " / ".join(_fmt(v) for v in r.get("motion_ratio", {}).values()) or "-"
            lines.append(
                f"| {split} | " + (f"{name} | " if others or label else "")
                + f"{d['scale_shift']['abs_rel']:.3f} | {d['scale_shift']['delta1']:.3f} | "
                f"{d['median']['abs_rel']:.3f} | {d['median']['delta1']:.3f} | {d['none']['abs_rel']:.3f} | "
                f"{d['none']['delta1']:.3f} | {r['pose']['ate']:.3f} | {r['pose']['rpe_t']:.3f} | "
                f"{r['pose']['rpe_r']:.2f} | {ratio} | {_fmt(r.get('motion_corr'))} | {r['frames']} |"
            )
    return "\n".join(lines)
