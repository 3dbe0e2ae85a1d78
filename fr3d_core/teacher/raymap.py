"""Ray maps: the 6-channel per-pixel camera input of the state-readout path.

Channels 0-2 are the query camera centre (constant over the image), channels 3-5 a unit direction
normalize(R K^-1 [u, v, 1]^T + t) in the first frame's camera coordinates, integer pixel coordinates.
The "+ t" is an upstream mistake (CUT3R issue #90) that the checkpoint was trained with, so it is kept.
"""

from __future__ import annotations

import torch
from torch import Tensor


def relative_pose(c2w_first: Tensor, c2w: Tensor) -> Tensor:
    """Camera-to-world (..., 4, 4) expressed in the first frame's camera: inv(c2w_first) @ c2w."""
    return torch.linalg.inv(c2w_first) @ c2w


def build_raymap(c2w_rel: Tensor, K: Tensor, height: int, width: int) -> Tensor:
    """Ray map of a query camera.

    Args:
        c2w_rel: (B, 4, 4) query camera-to-world relative to the first frame (see :func:`relative_pose`).
        K: (B, 3, 3) query intrinsics in pixels of the (height, width) image.
        height, width: image size, multiples of the patch size for the encoder.

    Returns:
        (B, 6, H, W) float32 ray map [centre (3) ; direction (3)].
    """
    c2w_rel, K = c2w_rel.float(), K.float()
    B = c2w_rel.shape[0]
    v, u = torch.meshgrid(
        torch.arange(height, device=K.device, dtype=torch.float32),
        torch.arange(width, device=K.device, dtype=torch.float32),
        indexing="ij",
    )
    pix = torch.stack([u, v, torch.ones_like(u)], dim=-1).reshape(1, -1, 3)  # (1, HW, 3)
    R, t = c2w_rel[:, :3, :3], c2w_rel[:, :3, 3]
    cam = pix @ torch.linalg.inv(K).transpose(1, 2)  # (B, HW, 3) K^-1 [u, v, 1]
    dirs = cam @ R.transpose(1, 2) + t[:, None]  # the upstream "+ t" (see module docstring)
    dirs = dirs / dirs.norm(dim=-1, keepdim=True)
    centre = t[:, None].expand(-1, dirs.shape[1], -1)
    return torch.cat([centre, dirs], dim=-1).reshape(B, height, width, 6).permute(0, 3, 1, 2)
