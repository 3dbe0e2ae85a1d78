"""Teacher quality on ground truth: per-frame depth (three alignments) and Sim(3)-aligned pose errors."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from fr3d_core.geometry import relative_to_first
from fr3d_core.metrics import depth_errors, pose_errors
from fr3d_core.teacher.checkpoint import load_teacher
from pipeline import images, paths
from pipeline.atomic import write_json
from pipeline.frames import load_sequences, prepare_for_teacher, sequence_ids
from pipeline.ingest import dataset_root_of, load_manifest

DEPTH_ALIGNMENTS = ("scale_shift", "median", "none")


@torch.no_grad()
def evaluate_teacher(
    weights: Path,
    dataset: str = "synthetic",
    splits: tuple[str, ...] = ("val", "zs-wide", "zs-12hz"),
    max_sequences: int | None = None,
    max_depth: float = 80.0,
    out: Path | None = None,
    log=print,
) -> dict:
    """Run the teacher over whole sequences (state carried) and score depth and poses.

    Returns ``{split: {"depth": {align: {abs_rel, delta1}}, "pose": {ate, rpe_t, rpe_r}, "frames", ...}}``
    (means over frames for depth, over sequences for pose), also written as JSON to ``out``
    (default ``$FR3D_CACHE/results/teacher/<weights stem>.json``), with a PNG per split beside it
    (rows: RGB, GT depth, predicted depth for four frames of the first sequence).
    """
    model = load_teacher(weights).freeze()
    long_side = model.config.long_side
    results = {}
    for split in splits:
        t0 = time.perf_counter()
        table = load_manifest(dataset, split)
        ids = sequence_ids(table)[: max_sequences or None]
        per_align = {a: {"abs_rel": [], "delta1": []} for a in DEPTH_ALIGNMENTS}
        poses = {"ate": [], "rpe_t": [], "rpe_r": []}
        frames = 0
        panel = None
        for seq in load_sequences(table, dataset_root_of(table), sequences=ids):
            s = prepare_for_teacher(seq, long_side)
            x = torch.from_numpy(s["rgb"]).float()[None] / 127.5 - 1.0  # (1, T, 3, H, W)
            pred = model(x)
            depth = pred["depth"][0].numpy()
            for t in range(len(depth)):
                for a in DEPTH_ALIGNMENTS:
                    e = depth_errors(depth[t], s["depth"][t], align=a, max_depth=max_depth)
                    if e["n"]:
                        per_align[a]["abs_rel"].append(e["abs_rel"])
                        per_align[a]["delta1"].append(e["delta1"])
            p = pose_errors(pred["camera_pose"][0].numpy().astype(np.float64), relative_to_first(s["c2w"]))
            for k in poses:
                poses[k].append(p[k])
            frames += len(depth)
            if panel is None:  # quick-look figure of the first sequence: RGB, GT depth, predicted depth
                ts = np.linspace(0, len(depth) - 1, 4).astype(int)
                rgb = s["rgb"].transpose(0, 2, 3, 1)
                panel = [[rgb[t] for t in ts], [images.colourise_depth(s["depth"][t]) for t in ts],
                         [images.colourise_depth(depth[t]) for t in ts]]
        results[split] = {
            "depth": {a: {k: float(np.mean(v)) for k, v in m.items()} for a, m in per_align.items()},
            "pose": {k: float(np.mean(v)) for k, v in poses.items()},
            "frames": frames,
            "sequences": len(ids),
            "input_size": list(s["rgb"].shape[-2:]),
        }
        stem = Path(out).stem if out else Path(weights).stem
        fig_dir = Path(out).parent if out else paths.results_dir() / "teacher"
        images.write_panel(fig_dir / f"{stem}_{split}.png", panel)
        r = results[split]
        log(f"teacher on {dataset}/{split}: AbsRel {r['depth']['scale_shift']['abs_rel']:.3f} / "
            f"d1 {r['depth']['scale_shift']['delta1']:.3f} (scale+shift), metric AbsRel "
            f"{r['depth']['none']['abs_rel']:.3f}, ATE {r['pose']['ate']:.3f} m "
            f"({frames} frames, {time.perf_counter() - t0:.1f} s)")
    target = out or paths.results_dir() / "teacher" / f"{Path(weights).stem}.json"
    write_json(target, {"weights": str(weights), "dataset": dataset, "max_depth": max_depth, "splits": results})
    return results


def results_markdown(results: dict) -> str:
    """A Markdown table of :func:`evaluate_teacher`'s output."""
    lines = ["| split | AbsRel (s+s) | d1 (s+s) | AbsRel (median) | d1 (median) | AbsRel (metric) | d1 (metric) "
             "| ATE m | RPE_t m | RPE_R deg | frames |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for split, r in results.items():
        d = r["depth"]
        lines.append(
            f"| {split} | {d['scale_shift']['abs_rel']:.3f} | {d['scale_shift']['delta1']:.3f} | "
            f"{d['median']['abs_rel']:.3f} | {d['median']['delta1']:.3f} | {d['none']['abs_rel']:.3f} | "
            f"{d['none']['delta1']:.3f} | {r['pose']['ate']:.3f} | {r['pose']['rpe_t']:.3f} | "
            f"{r['pose']['rpe_r']:.2f} | {r['frames']} |"
        )
    return "\n".join(lines)
