"""The student's distillation loss: SmoothL1 between forecast and teacher tokens (FR3D, Eq. 6-8), and an
optional output-space term: the frozen teacher's depth head decodes the forecast and the true tokens, and
their log depths are compared (still distillation: no ground truth enters)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor


@dataclass(frozen=True)
class DistillLossWeights:
    beta: float = 0.1  # SmoothL1 transition point (in the space the tokens are compared in)
    pose_weight: float = 10.0  # lambda: total = L_spatial + lambda * L_pose
    # mu: + mu * L1(log depth of the forecast, log depth of the true tokens) through the teacher's depth head;
    # 0 = off (the paper's loss). docs/lab/2026-12-15-diagnosis.md: 73-80 % of the students' depth error
    # comes from the encoder channels, a third of the spatial channels, which token-space SmoothL1 weighs
    # like the rest.
    depth_weight: float = 0.0
    # weight of the encoder's channels (the first enc_dim of the spatial tokens, what the depth head reads most)
    # against the decoder hooks' in the spatial SmoothL1; the weights are scaled to a mean of 1 over the
    # channels, so 1 (the paper's loss) is the plain mean
    encoder_weight: float = 1.0


def channel_weights(n_channels: int, enc_dim: int, encoder_weight: float) -> Tensor | None:
    """Per-channel weights of the spatial SmoothL1 (mean 1), None for the plain mean."""
    if encoder_weight == 1.0:
        return None
    if not 0 < enc_dim <= n_channels or encoder_weight < 0:
        raise ValueError(f"encoder weight {encoder_weight} over {enc_dim} of {n_channels} channels")
    w = torch.ones(n_channels)
    w[:enc_dim] = encoder_weight
    return w * (n_channels / w.sum())


def depth_term(depth_of: Callable[[Tensor], Tensor], pred_spatial: Tensor, tgt_spatial: Tensor) -> Tensor:
    """Mean |log d(pred) - log d(true)| of the teacher's self-view depth ``depth_of`` (B, h, w, C_s) -> (B, H, W);
    the true tokens' depth carries no gradient."""
    with torch.no_grad():
        tgt = depth_of(tgt_spatial).clamp_min(1e-3).log()
    return (depth_of(pred_spatial).clamp_min(1e-3).log() - tgt).abs().mean()


def distill_loss(pred_pose: Tensor | None, pred_spatial: Tensor, tgt_pose: Tensor, tgt_spatial: Tensor,
                 w: DistillLossWeights = DistillLossWeights(),
                 channels: Tensor | None = None) -> tuple[Tensor, dict[str, float]]:
    """SmoothL1 on the spatial tokens (mean over locations and channels) + lambda * SmoothL1 on the pose token.

    Args:
        pred_pose, tgt_pose: (B, C_z); ``pred_pose=None`` (no pose stream) drops the pose term.
        pred_spatial, tgt_spatial: (B, h, w, C_s).
        channels: (C_s,) weights of the spatial channels, mean 1 (:func:`channel_weights`); None: equal.

    Returns:
        the total and its parts as floats (spatial, pose, loss).
    """
    if channels is None:
        spatial = F.smooth_l1_loss(pred_spatial, tgt_spatial, beta=w.beta)
    else:
        spatial = (F.smooth_l1_loss(pred_spatial, tgt_spatial, beta=w.beta, reduction="none")
                   * channels.to(pred_spatial)).mean()
    if pred_pose is None:
        s = float(spatial.detach())
        return spatial, {"loss": s, "spatial": s, "pose": float("nan")}
    pose = F.smooth_l1_loss(pred_pose, tgt_pose, beta=w.beta)
    total = spatial + w.pose_weight * pose
    return total, {"loss": float(total.detach()), "spatial": float(spatial.detach()), "pose": float(pose.detach())}
