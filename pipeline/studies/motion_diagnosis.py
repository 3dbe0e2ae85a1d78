"""``fr3d diagnose motion``: does a teacher see the camera move, and where is the motion lost?

Three places, each a number, so that every stage of the teacher's curriculum is judged alike:

1. **Encoder** (``probe``): a small conv probe (two 3x3 layers, mean-pool, linear) on the full-grid encoder
   tokens of frames t and t + k stacked on channels, trained on pairs of the ``probe_train`` split, predicts
   the translation length on the scored split; its R^2 says whether the motion is in the encoder's tokens.
2. **Decoders, pair readout** (``pair``): the two frames read DUSt3R-style
   (:func:`fr3d_core.teacher.pair.pair_pose_token`); the correlation of decoded and true step length.
3. **Recurrent path, fresh pairs** (``fresh``): two-frame windows [t, t + k] through the teacher's own step
   (state and pose memory from their initial values), frame t + k's decoded pose; the same correlation. This is
   what a student's context frames go through.

and, with ``sequences``, the whole-sequence figures of ``fr3d eval-teacher`` (step-length correlation, motion
ratio before and after frame 16, ATE, depth). k is 1 and 3 (``offsets``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from fr3d_core.metrics import step_correlation
from fr3d_core.teacher.checkpoint import load_teacher
from pipeline.infra import paths
from pipeline.infra.atomic import write_json
from pipeline.stages.teacher_motion import TokenGroup, encoder_bank, fresh_pair_steps, score_pairs, val_pairs


@dataclass
class MotionDiagnosisConfig:
    """Settings of ``fr3d diagnose motion``."""

    weights: str  # teacher weights (our safetensors)
    split: str = "synthetic/val"  # dataset/split scored
    offsets: tuple[int, ...] = (1, 3)  # frames between the two of a pair (k)
    probe_train: str = "synthetic/train"  # dataset/split the encoder probe is fitted on
    probe_pairs: int = 48_000  # pairs the probe is trained on (0: no probe); R^2 0.70 at 48k, 0.87 at 450k
    sequences: bool = True  # also the whole-sequence figures of eval-teacher on the scored split
    seed: int = 0  # seed of the probe's initialisation and pairs
    out: str | None = None  # results JSON (None: $FR3D_CACHE/results/teacher/<weights stem>-motion.json)

    def out_path(self) -> Path:
        default = paths.artefact("teacher-scores") / f"{Path(self.weights).stem}-motion.json"
        return Path(self.out) if self.out else default


class ConvProbe(nn.Module):
    """Two 3x3 conv layers over the stacked token grids of two frames, mean-pooled, then linear."""

    def __init__(self, channels: int, hidden: int = 64):
        super().__init__()
        self.net = nn.Sequential(nn.Conv2d(2 * channels, hidden, 3, padding=1), nn.GELU(),
                                 nn.Conv2d(hidden, hidden, 3, padding=1), nn.GELU())
        self.out = nn.Linear(hidden, 1)

    def forward(self, a: torch.Tensor, b: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
        """a, b (B, N, C) -> (B,) predicted translation length."""
        x = torch.cat([a, b], dim=-1).transpose(1, 2).unflatten(-1, grid)
        return self.out(self.net(x).mean(dim=(-1, -2)))[:, 0]


def encoder_probe(train: TokenGroup, test: TokenGroup, offsets: tuple[int, ...], pairs: int, seed: int,
                  batch: int = 128, log=print) -> dict[str, float]:
    """R^2 and L1 (m) on ``test``'s pairs of a :class:`ConvProbe` trained on ``pairs`` random pairs of ``train``
    (k drawn from ``offsets``, a quarter played backwards), against the mean predictor's L1."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    probe = ConvProbe(train.tokens.shape[-1])
    opt = torch.optim.AdamW(probe.parameters(), lr=1e-3, weight_decay=0.01)
    steps = max(1, pairs // batch)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=1e-3, total_steps=steps, pct_start=0.05)
    lengths = train.lengths
    t0 = time.perf_counter()
    for step in range(steps):
        k = rng.choice(offsets, size=batch)
        seq = rng.choice(len(lengths), size=batch, p=lengths / lengths.sum())
        k = np.minimum(k, lengths[seq] - 1)
        a = train.starts[seq] + (rng.random(batch) * (lengths[seq] - k)).astype(np.int64)
        b = a + k
        back = rng.random(batch) < 0.25
        a, b = np.where(back, b, a), np.where(back, a, b)
        true = np.linalg.norm(train.c2w[b, :3, 3] - train.c2w[a, :3, 3], axis=-1)
        pred = probe(torch.from_numpy(np.asarray(train.tokens[a, 0], np.float32)),
                     torch.from_numpy(np.asarray(train.tokens[b, 0], np.float32)), train.grid)
        loss = (pred - torch.from_numpy(true).float()).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if (step + 1) % max(1, steps // 5) == 0:
            log(f"probe: {(step + 1) * batch} pairs, L1 {loss.detach().item():.3f} m ({time.perf_counter() - t0:.0f} s)")
    preds, trues = [], []
    with torch.no_grad():
        for k in offsets:
            p = val_pairs(test, k)
            preds.append(probe(p["ref"], p["view"], test.grid).double().numpy())
            trues.append(p["rel_c2w"][:, :3, 3].norm(dim=-1).double().numpy())
    # per k as the decoders are scored, so the probe bounds what a frozen encoder gives each offset
    corr = {f"k{k}": step_correlation(p, t) for k, p, t in zip(offsets, preds, trues)}
    pred, true = np.concatenate(preds), np.concatenate(trues)
    r2 = 1 - ((pred - true) ** 2).sum() / ((true - true.mean()) ** 2).sum()
    return {"r2": float(r2), "corr": corr, "l1": float(np.abs(pred - true).mean()),
            "l1_mean": float(np.abs(true - true.mean()).mean()), "pairs": steps * batch}


def diagnose_motion(cfg: MotionDiagnosisConfig, log=print) -> dict:
    """The figures of the module docstring, also written as JSON to ``cfg.out_path()``."""
    model = load_teacher(cfg.weights)
    (group,) = encoder_bank(model, (cfg.split,), log).values()
    out: dict = {"weights": str(cfg.weights), "split": cfg.split, "fresh": {}, "pair": {}}
    for k in cfg.offsets:
        pred, true = fresh_pair_steps(model, group, k)
        out["fresh"][f"k{k}"] = {"corr": step_correlation(pred, true), "pred_range": [float(pred.min()), float(pred.max())],
                                 "true_range": [float(true.min()), float(true.max())], "pairs": len(true)}
        out["pair"][f"k{k}"] = score_pairs(model, val_pairs(group, k), torch.device("cpu"))
        log(f"k = {k}: fresh-pair corr {out['fresh'][f'k{k}']['corr']:.3f} (decoded {pred.min():.2f}-{pred.max():.2f} m "
            f"for true {true.min():.2f}-{true.max():.2f} m), pair-readout corr {out['pair'][f'k{k}']['corr']:.3f}")
    if cfg.probe_pairs:
        (train,) = (g for g in encoder_bank(model, (cfg.probe_train,), log).values() if g.grid == group.grid)
        out["probe"] = encoder_probe(train, group, cfg.offsets, cfg.probe_pairs, cfg.seed, log=log)
        log(f"encoder probe: R^2 {out['probe']['r2']:.3f}, corr "
            + " / ".join(f"{k} {v:.3f}" for k, v in out["probe"]["corr"].items())
            + f", L1 {out['probe']['l1']:.3f} m (mean predictor {out['probe']['l1_mean']:.3f} m)")
    if cfg.sequences:
        from pipeline.stages.eval_teacher import EvalTeacherConfig, evaluate_teacher

        dataset, split = cfg.split.split("/", 1)
        out["sequences"] = evaluate_teacher(EvalTeacherConfig(weights=cfg.weights, dataset=dataset, splits=(split,),
                                                              out=str(cfg.out_path().with_name(
                                                                  cfg.out_path().stem + "-sequences.json"))),
                                            log=log)[split]
    write_json(cfg.out_path(), out)
    return out


def motion_markdown(results: dict, *others: tuple[str, dict], label: str | None = None) -> str:
    """The motion diagnosis' figures as a Markdown table row (for cards and docs); with ``others`` ((label,
    results) pairs), a row each below (old and new teacher). A row is named ``label``, else its weights' file."""

    def fmt(v, d=2):
        return "-" if v is None or (isinstance(v, float) and np.isnan(v)) else f"{v:.{d}f}"

    def row(name: str | None, r: dict) -> str:
        f, p, seq = r["fresh"], r["pair"], r.get("sequences", {})
        ratio = seq.get("motion_ratio", {})
        probe = r.get("probe", {})
        probe_corr = f" ({' / '.join(fmt(v) for v in probe['corr'].values())})" if "corr" in probe else ""
        return (f"| {name or Path(r['weights']).name} | {fmt(probe.get('r2'))}{probe_corr} | "
                f"{' / '.join(fmt(v['corr']) for v in f.values())} | {' / '.join(fmt(v['corr']) for v in p.values())} | "
                f"{fmt(seq.get('motion_corr'))} | {fmt(ratio.get('early'))} / {fmt(ratio.get('late'))} | "
                f"{fmt(seq.get('pose', {}).get('ate'))} | "
                f"{fmt(seq.get('depth', {}).get('scale_shift', {}).get('abs_rel'), 3)} |")

    ks = " / ".join(f"k={k[1:]}" for k in results["fresh"])
    head = (f"| weights | encoder probe R^2 (corr {ks}) | fresh-pair corr {ks} | pair-readout corr {ks} | "
            "sequence step corr | motion ratio early / late | ATE m | AbsRel s+s |\n|---|---|---|---|---|---|---|---|")
    return "\n".join([head, row(label, results), *(row(name, r) for name, r in others)])
