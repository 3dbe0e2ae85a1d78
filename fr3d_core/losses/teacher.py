"""Supervised loss of the teacher on ground-truth geometry, in the spirit of CUT3R's training.

Confidence-aware regression of the self-view and world-view pointmaps (DUSt3R/CUT3R: conf * error -
alpha * log conf), a log-depth L1 term that speeds up metric depth on small models, a pose loss on the
7-number pose encoding, and a light RGB term for the RGB head. Pointmap errors are divided by the mean
ground-truth distance of the window, so near and far scenes weigh alike while predictions stay metric
(the same factor divides prediction and ground truth, as CUT3R does for metric data).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from fr3d_core.teacher.heads import pose_to_matrix


@dataclass(frozen=True)
class TeacherLossWeights:
    conf_alpha: float = 0.2
    self_points: float = 1.0
    world_points: float = 1.0
    log_depth: float = 1.0
    pose_t: float = 1.0
    pose_q: float = 1.0
    rgb: float = 0.05
    # Frame-to-frame motion (metres and rotation-matrix L1): the absolute pose terms above can be met by the
    # average trajectory of the training windows (the shipped teacher decodes 10-11 m over every 40-frame
    # sequence, whatever the car did); these only by telling the sequences' motions apart.
    pose_rel_t: float = 0.0
    pose_rel_r: float = 0.0


def unproject_depth(depth: Tensor, K: Tensor) -> Tensor:
    """Camera-frame points (..., H, W, 3) from z-depth (..., H, W) and intrinsics (..., 3, 3)."""
    H, W = depth.shape[-2:]
    v, u = torch.meshgrid(torch.arange(H, dtype=depth.dtype, device=depth.device),
                          torch.arange(W, dtype=depth.dtype, device=depth.device), indexing="ij")
    fx, fy = K[..., 0, 0, None, None], K[..., 1, 1, None, None]
    cx, cy = K[..., 0, 2, None, None], K[..., 1, 2, None, None]
    return torch.stack([(u - cx) / fx * depth, (v - cy) / fy * depth, depth], dim=-1)


def matrix_to_quaternion(R: Tensor) -> Tensor:
    """Unit quaternions (..., 4) as (w, x, y, z) with w >= 0 from rotation matrices (..., 3, 3)."""
    m = R
    w = torch.sqrt(torch.clamp(1 + m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2], min=1e-12)) / 2
    x = torch.sqrt(torch.clamp(1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2], min=1e-12)) / 2
    y = torch.sqrt(torch.clamp(1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2], min=1e-12)) / 2
    z = torch.sqrt(torch.clamp(1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2], min=1e-12)) / 2
    x = torch.copysign(x, m[..., 2, 1] - m[..., 1, 2])
    y = torch.copysign(y, m[..., 0, 2] - m[..., 2, 0])
    z = torch.copysign(z, m[..., 1, 0] - m[..., 0, 1])
    q = torch.stack([w, x, y, z], dim=-1)
    return q / q.norm(dim=-1, keepdim=True)


def relative_motion_errors(pred_c2w: Tensor, gt_c2w: Tensor) -> tuple[Tensor, Tensor]:
    """Mean frame-to-frame motion errors of camera-to-first poses (B, T, 4, 4): translation L1 (metres) and
    the L1 of the relative rotation matrices. Zero for single frames."""
    if pred_c2w.shape[1] < 2:
        return pred_c2w.new_zeros(()), pred_c2w.new_zeros(())

    def steps(c2w):
        R, t = c2w[..., :3, :3], c2w[..., :3, 3]
        R0, t0, R1, t1 = R[:, :-1], t[:, :-1], R[:, 1:], t[:, 1:]
        R0t = R0.transpose(-1, -2)
        return R0t @ R1, torch.einsum("btij,btj->bti", R0t, t1 - t0)

    R_p, t_p = steps(pred_c2w)
    R_g, t_g = steps(gt_c2w)
    return (t_p - t_g).abs().sum(-1).mean(), (R_p - R_g).abs().sum((-1, -2)).mean()


def teacher_loss(out: dict[str, Tensor], gt: dict[str, Tensor], w: TeacherLossWeights = TeacherLossWeights()):
    """Loss of one batch of windows.

    Args:
        out: the teacher's forward dict with a time axis: pts3d_self, pts3d_world (B, T, H, W, 3),
            conf_self, conf_world, depth (B, T, H, W), pose_enc (B, T, 7), rgb (B, T, H, W, 3).
        gt: depth (B, T, H, W) metres (0 = invalid), K (B, T, 3, 3), rel_c2w (B, T, 4, 4) camera-to-first
            camera, rgb (B, T, H, W, 3) in [-1, 1].

    Returns:
        (total loss, dict of float parts for logging).
    """
    depth = gt["depth"]
    valid = depth > 0
    n_valid = valid.sum().clamp(min=1)
    pts_self = unproject_depth(depth, gt["K"])
    R, t = gt["rel_c2w"][..., :3, :3], gt["rel_c2w"][..., :3, 3]
    pts_world = torch.einsum("btij,bthwj->bthwi", R, pts_self) + t[:, :, None, None, :]
    # per-window scale: mean distance of valid world points
    dist = pts_world.norm(dim=-1)
    norm = (dist * valid).flatten(1).sum(1) / valid.flatten(1).sum(1).clamp(min=1)  # (B,)
    norm = norm.clamp(min=1e-3)[:, None, None, None]

    def conf_reg(pred, target, conf):
        err = (pred - target).norm(dim=-1) / norm
        term = conf * err - w.conf_alpha * torch.log(conf)
        return (term * valid).sum() / n_valid, (err * valid).sum() / n_valid

    l_self, e_self = conf_reg(out["pts3d_self"], pts_self, out["conf_self"])
    l_world, e_world = conf_reg(out["pts3d_world"], pts_world, out["conf_world"])
    pz = out["pts3d_self"][..., 2].clamp(min=1e-3)
    l_logd = ((torch.log(pz) - torch.log(depth.clamp(min=1e-3))).abs() * valid).sum() / n_valid

    pose = out["pose_enc"]
    l_t = ((pose[..., :3] - t).abs().sum(-1) / norm[:, :, 0, 0]).mean()
    q_gt = matrix_to_quaternion(R)
    q = pose[..., 3:]
    l_q = torch.minimum((q - q_gt).abs().sum(-1), (q + q_gt).abs().sum(-1)).mean()
    l_rgb = (out["rgb"] - gt["rgb"]).abs().mean()
    l_rel_t, l_rel_r = relative_motion_errors(pose_to_matrix(pose), gt["rel_c2w"])

    total = (w.self_points * l_self + w.world_points * l_world + w.log_depth * l_logd + w.pose_t * l_t
             + w.pose_q * l_q + w.rgb * l_rgb + w.pose_rel_t * l_rel_t + w.pose_rel_r * l_rel_r)
    parts = {"loss": total, "conf_self": l_self, "conf_world": l_world, "err_self": e_self, "err_world": e_world,
             "log_depth": l_logd, "pose_t": l_t, "pose_q": l_q, "rgb": l_rgb, "rel_t": l_rel_t, "rel_r": l_rel_r}
    return total, {k: float(v.detach()) for k, v in parts.items()}


def pair_pose_loss(pose_enc: Tensor, rel_c2w: Tensor, rotation_weight: float = 1.0):
    """Loss of decoded relative poses (B, 7) [t, q] against GT camera-to-reference poses (B, 4, 4): translation
    L1 in metres (not divided by a scene scale: the pair task is the metric step itself) plus
    ``rotation_weight`` x quaternion L1 (sign-aligned). Returns (total, float parts: loss, pose_t, pose_q,
    step_err, the mean |decoded - true| step length in metres)."""
    t_gt = rel_c2w[..., :3, 3]
    l_t = (pose_enc[..., :3] - t_gt).abs().sum(-1).mean()
    q_gt, q = matrix_to_quaternion(rel_c2w[..., :3, :3]), pose_enc[..., 3:]
    l_q = torch.minimum((q - q_gt).abs().sum(-1), (q + q_gt).abs().sum(-1)).mean()
    step_err = (pose_enc[..., :3].norm(dim=-1) - t_gt.norm(dim=-1)).abs().mean()
    total = l_t + rotation_weight * l_q
    parts = {"loss": total, "pose_t": l_t, "pose_q": l_q, "step_err": step_err}
    return total, {k: float(v.detach()) for k, v in parts.items()}
