"""The student's distillation loss: SmoothL1 between forecast and teacher tokens (FR3D, Eq. 6-8)."""

from __future__ import annotations

from dataclasses import dataclass

import torch.nn.functional as F
from torch import Tensor


@dataclass(frozen=True)
class DistillLossWeights:
    beta: float = 0.1  # SmoothL1 transition point (in the space the tokens are compared in)
    pose_weight: float = 10.0  # lambda: total = L_spatial + lambda * L_pose


def distill_loss(pred_pose: Tensor | None, pred_spatial: Tensor, tgt_pose: Tensor, tgt_spatial: Tensor,
                 w: DistillLossWeights = DistillLossWeights()) -> tuple[Tensor, dict[str, float]]:
    """SmoothL1 on the spatial tokens (mean over locations and channels) + lambda * SmoothL1 on the pose token.

    Args:
        pred_pose, tgt_pose: (B, C_z); ``pred_pose=None`` (no pose stream) drops the pose term.
        pred_spatial, tgt_spatial: (B, h, w, C_s).

    Returns:
        the total and its parts as floats (spatial, pose, loss).
    """
    spatial = F.smooth_l1_loss(pred_spatial, tgt_spatial, beta=w.beta)
    if pred_pose is None:
        s = float(spatial.detach())
        return spatial, {"loss": s, "spatial": s, "pose": float("nan")}
    pose = F.smooth_l1_loss(pred_pose, tgt_pose, beta=w.beta)
    total = spatial + w.pose_weight * pose
    return total, {"loss": float(total.detach()), "spatial": float(spatial.detach()), "pose": float(pose.detach())}
