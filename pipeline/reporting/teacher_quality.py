"""A teacher scored on ground truth over whole sequences (state carried): per-frame depth under three alignments,
Sim(3)-aligned pose errors, and whether its camera moves as the true one does (step-length correlation, motion
ratio before and from frame ``late_from``) and, where asked, CUT3R-Prompt's readout a horizon ahead against Copy
Last. ``fr3d eval-teacher`` reports it; teacher training scores its held-out split with it at every checkpoint."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from fr3d_core.geometry import relative_to_first
from fr3d_core.metrics import depth_errors, length_ratio, pose_errors, step_correlation, step_lengths
from fr3d_core.rollout.methods import prompt_readout
from fr3d_core.teacher.stream import stream
from pipeline.data import images
from pipeline.data.frames import load_sequences, prepare_for_teacher, sequence_ids
from pipeline.data.manifests import dataset_root_of, load_manifest

DEPTH_ALIGNMENTS = ("scale_shift", "median", "none")
READOUT_S = 1.0  # CUT3R-Prompt's readout is scored this far ahead (the check: below Copy Last at 1 s)


@dataclass
class SequenceScores:
    """Per-frame depth errors (by alignment) and per-sequence pose errors of one split, before averaging."""

    depth: dict[str, dict[str, list[float]]] = field(
        default_factory=lambda: {a: {"abs_rel": [], "delta1": []} for a in DEPTH_ALIGNMENTS})
    pose: dict[str, list[float]] = field(default_factory=lambda: {"ate": [], "rpe_t": [], "rpe_r": []})
    motion: dict[str, list[float]] = field(default_factory=lambda: {"early": [], "late": []})
    steps: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)  # (predicted, true) step lengths
    # per readout (:func:`readout_errors`): AbsRel s+s of CUT3R-Prompt's readout and of Copy Last
    readout: dict[str, list[float]] = field(default_factory=lambda: {"prompt": [], "copy_last": []})
    frames: int = 0
    late_from: int = 16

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
        self.late_from = late_from

    def means(self) -> dict:
        def median(v):  # None where the split has no such step (sequences shorter than late_from)
            v = np.asarray(v, dtype=float)
            return float(np.nanmedian(v)) if np.isfinite(v).any() else None

        return {"depth": {a: {k: float(np.mean(v)) for k, v in m.items()} for a, m in self.depth.items()},
                "pose": {k: float(np.mean(v)) for k, v in self.pose.items()},
                "motion_ratio": {k: median(v) for k, v in self.motion.items()},
                "motion_corr": self._corr(slice(None)),
                # before and from frame late_from: a pose memory trained on shorter windows loses the motion past them
                "motion_corr_parts": {"early": self._corr(slice(None, self.late_from - 1)),
                                      "late": self._corr(slice(self.late_from - 1, None))},
                "frames": self.frames,
                **({"readout": {k: float(np.mean(v)) for k, v in self.readout.items()}} if self.readout["prompt"]
                   else {})}

    def _corr(self, steps: slice) -> float | None:
        """Correlation of predicted and true step lengths over the split's steps ``steps`` of each sequence."""
        pred, true = (np.concatenate([x[steps] for x in part]) for part in zip(*self.steps))
        return _or_none(step_correlation(pred, true)) if len(pred) > 1 else None


def _or_none(v: float) -> float | None:
    return None if np.isnan(v) else v  # JSON has no NaN


def _panel(s: dict, depth: np.ndarray) -> list[list[np.ndarray]]:
    """Quick-look figure of a sequence: rows RGB, GT depth, predicted depth at four frames."""
    ts = np.linspace(0, len(depth) - 1, 4).astype(int)
    rgb = s["rgb"].transpose(0, 2, 3, 1)
    return [[rgb[t] for t in ts], [images.colourise_depth(s["depth"][t]) for t in ts],
            [images.colourise_depth(depth[t]) for t in ts]]


def readout_errors(model, x: torch.Tensor, s: dict, depth: np.ndarray, gap: int, max_depth: float,
                   context: int = 4) -> list[tuple[float, float]]:
    """CUT3R-Prompt against Copy Last ``gap`` frames ahead, as the rollout evaluation scores them, at every
    ``gap``-th frame e from the ``context``-th on: the state after frame e queried with frame e + gap's GT camera
    (relative to the first frame, nothing written back), and frame e's own decoded ``depth``, each scored by
    AbsRel (scale & shift) against frame e + gap's GT depth. ``x``: the sequence's (1, T, 3, H, W) input."""
    T, (H, W) = x.shape[1], x.shape[-2:]
    ends = set(range(context - 1, T - gap, gap))
    out = []
    for st in stream(model, (model.encode(x[:, t]) for t in range(max(ends, default=-1) + 1))):
        if st.t not in ends:
            continue
        t = st.t + gap
        prompt = prompt_readout(model, st.state, st.memory, s["c2w"], s["K"], [t], H, W)[0][..., 2]
        p, c = (depth_errors(d, s["depth"][t], align="scale_shift", max_depth=max_depth) for d in (prompt, depth[st.t]))
        if p["n"] and c["n"]:
            out.append((p["abs_rel"], c["abs_rel"]))
    return out


def frames_ahead(timestamps_ns: np.ndarray, seconds: float) -> int:
    """Frames spanning ``seconds`` at a sequence's median frame interval (at least 1)."""
    dt = float(np.median(np.diff(timestamps_ns))) / 1e9 if len(timestamps_ns) > 1 else 0.0
    return max(1, round(seconds / dt)) if dt > 0 else 1


@torch.no_grad()
def score_split(model, dataset: str, split: str, device: torch.device, max_depth: float = 80.0, late_from: int = 16,
                max_sequences: int | None = None, cache: Path | None = None,
                readout_s: float | None = None) -> tuple[dict, list]:
    """One split's scores (the teacher run over each whole sequence, state carried) and its picture
    (:func:`_panel` of the first sequence). ``cache``: the cache root of the manifest (None: $FR3D_CACHE).
    ``readout_s``: also score CUT3R-Prompt against Copy Last this many seconds ahead (:func:`readout_errors`;
    ``readout`` in the result)."""
    table = load_manifest(dataset, split, cache)
    ids = sequence_ids(table)[: max_sequences or None]
    scores, panel = SequenceScores(), None
    was = model.training
    model.eval()
    for seq in load_sequences(table, dataset_root_of(table), sequences=ids):
        s = prepare_for_teacher(seq, model.config.long_side)
        x = torch.from_numpy(s["rgb"]).float()[None].to(device) / 127.5 - 1.0  # (1, T, 3, H, W)
        pred = model(x)
        depth = pred["depth"][0].cpu().numpy()
        scores.add(depth, s, pred["camera_pose"][0].cpu().numpy(), max_depth, late_from)
        if readout_s:
            for p, c in readout_errors(model, x, s, depth, frames_ahead(seq.timestamps_ns, readout_s), max_depth):
                scores.readout["prompt"].append(p)
                scores.readout["copy_last"].append(c)
        if panel is None:
            panel = _panel(s, depth)
    model.train(was)
    result = {**scores.means(), "sequences": len(ids), "input_size": list(s["rgb"].shape[-2:]), "late_from": late_from}
    if "readout" in result:
        result["readout"]["seconds"] = readout_s
    return result, panel
