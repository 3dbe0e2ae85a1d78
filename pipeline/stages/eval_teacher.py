"""Teacher quality on ground truth: per-frame depth (three alignments) and Sim(3)-aligned pose errors."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import torch

from fr3d_core.teacher.checkpoint import load_teacher
from pipeline.data import images
from pipeline.infra import paths
from pipeline.infra.atomic import write_json
from pipeline.infra.devices import resolve_device
from pipeline.reporting.teacher_quality import READOUT_S, score_split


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
    # CUT3R-Prompt's readout this many seconds ahead against Copy Last, both AbsRel s+s, from the 4th frame on at
    # frames this far apart (pipeline.reporting.teacher_quality.readout_errors); 0 or None: not scored
    readout_s: float | None = READOUT_S
    # results JSON, with a PNG per split beside it (None: $FR3D_CACHE/results/teacher/<weights stem>.json)
    out: str | None = None

    def out_path(self) -> Path:
        default = paths.artefact("teacher-scores") / f"{Path(self.weights).stem}.json"
        return Path(self.out) if self.out else default


@torch.no_grad()
def evaluate_teacher(cfg: EvalTeacherConfig | str | Path, log=print, *, cache: Path | None = None, **settings) -> dict:
    """Run the teacher over whole sequences (state carried) and score depth and poses.

    ``cfg`` is an :class:`EvalTeacherConfig`, or the weights with the other fields as keywords
    (``evaluate_teacher(weights, splits=("val",))``). ``cache``: the cache root holding the manifests (default
    ``$FR3D_CACHE``; a world rendered and ingested apart, as ``fr3d ship-teacher``'s other world seed).

    Returns ``{split: {"depth": {align: {abs_rel, delta1}}, "pose": {ate, rpe_t, rpe_r}, "motion_ratio":
    {early, late}, "motion_corr", "motion_corr_parts": {early, late}, "frames", ...}}`` (means over frames for
    depth, over sequences for pose; the motion ratio's medians over the steps before and from frame ``late_from``;
    the correlation of predicted and true step lengths over the split, and over its steps before and from
    ``late_from``; with ``readout_s``, ``"readout": {prompt, copy_last, seconds}``), also written as JSON to
    ``cfg.out_path()``, with a PNG per split beside it (rows: RGB, GT depth, predicted depth for four frames of the
    first sequence).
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
        results[split], panel = score_split(model, cfg.dataset, split, device, max_depth=cfg.max_depth,
                                            late_from=cfg.late_from, max_sequences=cfg.max_sequences, cache=cache,
                                            readout_s=cfg.readout_s)
        images.write_panel(target.parent / f"{target.stem}_{split}.png", panel)
        r = results[split]
        log(f"teacher on {cfg.dataset}/{split}: AbsRel {r['depth']['scale_shift']['abs_rel']:.3f} / "
            f"d1 {r['depth']['scale_shift']['delta1']:.3f} (scale+shift), metric AbsRel "
            f"{r['depth']['none']['abs_rel']:.3f}, ATE {r['pose']['ate']:.3f} m, motion ratio "
            f"{_fmt(r['motion_ratio']['early'])} before / {_fmt(r['motion_ratio']['late'])} from frame {cfg.late_from}"
            + (f", CUT3R-Prompt {r['readout']['prompt']:.3f} / Copy Last {r['readout']['copy_last']:.3f} AbsRel "
               f"{r['readout']['seconds']:g} s ahead" if "readout" in r else "")
            + f" ({r['frames']} frames, {time.perf_counter() - t0:.1f} s)")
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
             "| ATE m | RPE_t m | RPE_R deg | motion ratio (early / late) | motion corr. (early / late) "
             "| CUT3R-Prompt / Copy Last AbsRel ahead | frames |",
             "|---" * (lead.count("|") + 13) + "|"]
    for split in results:
        for name, res in sets:
            if split not in res:
                continue
            r, d = res[split], res[split]["depth"]
            ratio = " / ".join(_fmt(v) for v in r.get("motion_ratio", {}).values()) or "-"
            parts = r.get("motion_corr_parts")  # absent from scores written before it
            corr = _fmt(r.get("motion_corr")) + (f" ({' / '.join(_fmt(v) for v in parts.values())})" if parts else "")
            ro = r.get("readout")  # absent where not scored, and from scores written before it
            ahead = f"{ro['prompt']:.3f} / {ro['copy_last']:.3f} ({ro['seconds']:g} s)" if ro else "-"
            lines.append(
                f"| {split} | " + (f"{name} | " if others or label else "")
                + f"{d['scale_shift']['abs_rel']:.3f} | {d['scale_shift']['delta1']:.3f} | "
                f"{d['median']['abs_rel']:.3f} | {d['median']['delta1']:.3f} | {d['none']['abs_rel']:.3f} | "
                f"{d['none']['delta1']:.3f} | {r['pose']['ate']:.3f} | {r['pose']['rpe_t']:.3f} | "
                f"{r['pose']['rpe_r']:.2f} | {ratio} | {corr} | {ahead} | {r['frames']} |"
            )
    return "\n".join(lines)
