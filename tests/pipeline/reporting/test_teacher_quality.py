"""The whole-sequence motion figures: the step-length correlation over a split, and before and from ``late_from``."""

from __future__ import annotations

import numpy as np
import pytest

from fr3d_core.metrics import step_correlation
from pipeline.reporting.teacher_quality import SequenceScores


def _path(steps: np.ndarray) -> np.ndarray:
    """Camera-to-world poses of a camera moving forward by ``steps`` metres, one step per frame."""
    c2w = np.repeat(np.eye(4)[None], len(steps) + 1, axis=0)
    c2w[1:, 2, 3] = np.cumsum(steps)
    return c2w


def test_the_correlation_splits_at_late_from_as_the_motion_ratio_does():
    rng = np.random.default_rng(0)
    scores, pred_all, true_all = SequenceScores(), [], []
    for _ in range(4):
        true = rng.uniform(0.2, 2.0, 24)
        # the steps into frames 1..7 follow the truth; from frame 8 on they are noise around the mean
        pred = np.concatenate([true[:7] * 1.1, rng.uniform(0.9, 1.1, 17)])
        s = {"depth": np.ones((25, 4, 4)), "c2w": _path(true)}
        scores.add(np.ones((25, 4, 4)), s, _path(pred), max_depth=80.0, late_from=8)
        pred_all.append(pred), true_all.append(true)
    m = scores.means()
    pred, true = np.concatenate(pred_all), np.concatenate(true_all)
    assert m["motion_corr"] == pytest.approx(step_correlation(pred, true))
    early = np.concatenate([p[:7] for p in pred_all]), np.concatenate([t[:7] for t in true_all])
    late = np.concatenate([p[7:] for p in pred_all]), np.concatenate([t[7:] for t in true_all])
    assert m["motion_corr_parts"]["early"] == pytest.approx(step_correlation(*early)) == pytest.approx(1.0)
    assert m["motion_corr_parts"]["late"] == pytest.approx(step_correlation(*late))
    assert abs(m["motion_corr_parts"]["late"]) < 0.5


def test_sequences_shorter_than_late_from_have_no_late_correlation():
    scores = SequenceScores()
    steps = np.array([0.5, 1.0, 1.5])
    scores.add(np.ones((4, 4, 4)), {"depth": np.ones((4, 4, 4)), "c2w": _path(steps)}, _path(steps), 80.0, 16)
    assert scores.means()["motion_corr_parts"] == {"early": pytest.approx(1.0), "late": None}


def test_the_readout_is_cut3r_prompt_as_the_rollout_evaluation_scores_it():
    """readout_errors' CUT3R-Prompt at frame e + gap is CutPrompt's forecast from the window ending at e, and its
    Copy Last is frame e's own depth, both against frame e + gap's GT depth, at every gap-th frame from the 4th."""
    import torch

    from fr3d_core.metrics import depth_errors
    from fr3d_core.rollout.methods import CutPrompt, Windows
    from fr3d_core.teacher.model import Teacher
    from pipeline.reporting.teacher_quality import readout_errors
    from tests.factories import micro_config

    torch.manual_seed(0)
    model = Teacher(micro_config()).eval()
    T, H, W, gap = 11, 32, 48, 3
    rng = np.random.default_rng(0)
    x = torch.from_numpy(rng.uniform(-1, 1, (1, T, 3, H, W))).float()
    K = np.array([[40.0, 0, W / 2], [0, 40.0, H / 2], [0, 0, 1]])
    s = {"c2w": _path(rng.uniform(0.2, 1.0, T - 1)), "K": np.repeat(K[None], T, 0),
         "depth": rng.uniform(2.0, 30.0, (T, H, W)).astype(np.float32)}
    depth = rng.uniform(1.0, 20.0, (T, H, W)).astype(np.float32)  # stands for the decoded depth Copy Last keeps
    with torch.no_grad():
        got = readout_errors(model, x, s, depth, gap, max_depth=80.0)
        assert len(got) == 2  # ends 3 and 6 (frames 6 and 9); 9 would read frame 12, past the sequence
        for (prompt, copy_last), e in zip(got, (3, 6)):
            w = Windows("s", [e - 3], [e], [gap], 1, *[torch.zeros(1)] * 4, np.eye(4)[None], np.eye(4)[None],
                        s["K"], s["c2w"], images=lambda n: x[0, :n])
            want = CutPrompt().forecast(model, w)[0].depth[gap]
            assert prompt == pytest.approx(depth_errors(want, s["depth"][e + gap])["abs_rel"], rel=1e-5)
            assert copy_last == pytest.approx(depth_errors(depth[e], s["depth"][e + gap])["abs_rel"])
