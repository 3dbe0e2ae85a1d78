"""``downstream_head``: pose head, pose-modulated ``final_transform``, and the self / world / rgb maps, with
the output activations of CUT3R's ``pts3d+pose`` mode.

Two kinds, as upstream's ``head_type``: :class:`DownstreamHead` (``dpt``, the 512 release) runs three DPTs on
the four hooks; :class:`LinearHead` (``linear``, the 224 release) turns each token of the last decoder block
into patch x patch pixels with an MLP. Both read only the pose token and the spatial tokens, so both decode
forecasts, and both offer ``forward``, ``self_pointmap`` and ``pose``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from fr3d_core.teacher.blocks import Mlp, ModulatedBlock
from fr3d_core.teacher.config import TeacherConfig
from fr3d_core.teacher.dpt import DPT
from fr3d_core.teacher.encoder import grid_positions
from fr3d_core.teacher.rope import RoPE2D


def pointmap_activation(v: Tensor, pos_z: bool = False) -> Tensor:
    """'exp' mode: keep the direction, map the norm d to exp(d) - 1.  (..., 3) -> (..., 3).

    ``pos_z``: first multiply each point by the sign of its z, so that every point lies in front of the camera
    (upstream's linear head does so for its self pointmap; its DPT head does not).
    """
    if pos_z:
        v = v * torch.sign(v[..., 2:])
    d = v.norm(dim=-1, keepdim=True)
    return v / d.clamp(min=1e-8) * torch.expm1(d)


def conf_activation(c: Tensor) -> Tensor:
    """Confidence 1 + exp(c), in [1, inf)."""
    return 1 + c.exp()


def rgb_activation(c: Tensor) -> Tensor:
    """Sigmoid squeezed into the open interval (-1, 1)."""
    return 2 * (torch.sigmoid(c) * (1 - 2e-6) + 1e-6 - 0.5)


def pose_activation(raw: Tensor) -> Tensor:
    """Raw pose-head output (..., 7) = [t_raw (3), q_raw (4)] -> [t (3), q (4)].

    t = t_raw * (exp(|t_raw|) - 1) / |t_raw| (metric translation); q = unit quaternion (w, x, y, z)
    with w >= 0.
    """
    t, q = raw[..., :3], raw[..., 3:]
    d = t.norm(dim=-1, keepdim=True)
    t = t * torch.expm1(d) / d.clamp(min=1e-8)
    q = q / q.norm(dim=-1, keepdim=True).clamp(min=1e-8)
    q = torch.where(q[..., :1] < 0, -q, q)
    return torch.cat([t, q], dim=-1)


def quaternion_to_matrix(q: Tensor) -> Tensor:
    """Unit quaternion (..., 4) real first (w, x, y, z) -> rotation matrix (..., 3, 3)."""
    w, x, y, z = q.unbind(-1)
    rows = [
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    ]  # fmt: skip
    return torch.stack(rows, dim=-1).reshape(*q.shape[:-1], 3, 3)


def pose_to_matrix(pose: Tensor) -> Tensor:
    """[t (3), q (4)] (..., 7) -> homogeneous (..., 4, 4) [[R, t], [0, 1]]."""
    T = torch.zeros(*pose.shape[:-1], 4, 4, dtype=pose.dtype, device=pose.device)
    T[..., :3, :3] = quaternion_to_matrix(pose[..., 3:])
    T[..., :3, 3] = pose[..., :3]
    T[..., 3, 3] = 1
    return T


class PoseHead(nn.Module):
    """MLP(D -> mlp_ratio * D -> 7) on the output pose token."""

    def __init__(self, dim: int, mlp_ratio: float):
        super().__init__()
        self.mlp = Mlp(dim, int(dim * mlp_ratio), 7)

    def forward(self, pose_token: Tensor) -> Tensor:
        """(B, D) -> raw (B, 7) [t_raw, q_raw]."""
        return self.mlp(pose_token)


class _PoseAndWorld(nn.Module):
    """What both heads share: the pose head, and the pose-modulated blocks that turn the last block's tokens
    into the tokens the world pointmap is read from."""

    def __init__(self, config: TeacherConfig, rope: RoPE2D):
        super().__init__()
        c = config
        self.enc_dim, self.dec_dim = c.enc_dim, c.dec_dim
        self.pose_head = PoseHead(c.dec_dim, c.mlp_ratio)
        self.final_transform = nn.ModuleList(
            ModulatedBlock(c.dec_dim, c.dec_heads, c.mlp_ratio, rope, c.norm_eps)
            for _ in range(c.final_transform_depth)
        )

    def pose(self, pose_token: Tensor) -> Tensor:
        """pose_enc (B, 7) [t, q (w, x, y, z)] camera-to-world, from the pose token alone."""
        return pose_activation(self.pose_head(pose_token).float())

    def _hooks(self, spatial: Tensor) -> list[Tensor]:
        """(B, h, w, C_enc + 3 D_dec) -> [encoder (B, N, C_enc), hook 1, hook 2, last block (B, N, D_dec)]."""
        B, h, w, _ = spatial.shape
        return list(spatial.reshape(B, h * w, -1).split([self.enc_dim] + [self.dec_dim] * 3, dim=-1))

    def _world_tokens(self, last: Tensor, pose_token: Tensor, grid: tuple[int, int]) -> Tensor:
        """The last block's tokens (B, N, D_dec) through ``final_transform``, modulated by the pose token."""
        pos = grid_positions(*grid, last.device)
        for blk in self.final_transform:
            last = blk(last, pose_token, pos)
        return last


class DownstreamHead(_PoseAndWorld):
    """The DPT heads (``head_type`` 'dpt')."""

    def __init__(self, config: TeacherConfig, rope: RoPE2D):
        super().__init__(config, rope)
        c = config
        in_dims = (c.enc_dim, c.dec_dim, c.dec_dim, c.dec_dim)
        self.dpt_self = DPT(in_dims, c.dpt_dims, c.dpt_features, c.dpt_head_dim, 4)
        self.dpt_cross = DPT(in_dims, c.dpt_dims, c.dpt_features, c.dpt_head_dim, 4)
        self.dpt_rgb = DPT(in_dims, c.dpt_dims, c.dpt_features, c.dpt_head_dim, 3)

    def self_pointmap(self, spatial: Tensor) -> tuple[Tensor, Tensor]:
        """Only the self-view DPT (what depth needs): pts3d_self (B, H, W, 3), conf_self (B, H, W)."""
        h, w = spatial.shape[1:3]
        m = self.dpt_self(self._hooks(spatial), (h, w)).float().permute(0, 2, 3, 1)
        return pointmap_activation(m[..., :3]), conf_activation(m[..., 3])

    def forward(self, pose_token: Tensor, spatial: Tensor) -> dict[str, Tensor]:
        """Decode one frame's tokens.

        Args:
            pose_token: (B, D_dec) normalised output pose token.
            spatial: (B, h, w, C_enc + 3 * D_dec) spatial tokens.

        Returns:
            pts3d_self (B, H, W, 3) current camera frame; conf_self (B, H, W) >= 1;
            pts3d_world (B, H, W, 3) first frame's camera frame; conf_world (B, H, W) >= 1;
            rgb (B, H, W, 3) in (-1, 1); pose_enc (B, 7) [t, q (w, x, y, z)] camera-to-world.
            Activations run in float32 (exp of low-precision values is too coarse).
        """
        h, w = spatial.shape[1:3]
        hooks = self._hooks(spatial)
        world = self._world_tokens(hooks[3], pose_token, (h, w))
        maps = {
            "self": self.dpt_self(hooks, (h, w)),
            "world": self.dpt_cross(hooks[:3] + [world], (h, w)),
            "rgb": self.dpt_rgb(hooks, (h, w)),
        }
        maps = {k: v.float().permute(0, 2, 3, 1) for k, v in maps.items()}  # (B, H, W, C)
        return {
            "pts3d_self": pointmap_activation(maps["self"][..., :3]),
            "conf_self": conf_activation(maps["self"][..., 3]),
            "pts3d_world": pointmap_activation(maps["world"][..., :3]),
            "conf_world": conf_activation(maps["world"][..., 3]),
            "rgb": rgb_activation(maps["rgb"]),
            "pose_enc": self.pose(pose_token),
        }


class LinearHead(_PoseAndWorld):
    """The linear heads (``head_type`` 'linear'): ``proj`` (self pointmap + confidence), ``rgb_proj`` and
    ``cross_proj`` (world pointmap + confidence, on the ``final_transform`` tokens), each an MLP
    D_dec -> mlp_ratio * D_dec -> C * patch^2 applied to every token of the last decoder block.

    Only the last D_dec spatial channels are read; the encoder and hook channels pass through unused.
    """

    def __init__(self, config: TeacherConfig, rope: RoPE2D):
        super().__init__(config, rope)
        c = config
        self.patch_size = c.patch_size
        hidden, pixels = int(c.mlp_ratio * c.dec_dim), c.patch_size**2
        self.proj = Mlp(c.dec_dim, hidden, 4 * pixels)
        self.rgb_proj = Mlp(c.dec_dim, hidden, 3 * pixels)
        self.cross_proj = Mlp(c.dec_dim, hidden, 4 * pixels)

    def _pixels(self, mlp: Mlp, tokens: Tensor, grid: tuple[int, int]) -> Tensor:
        """(B, N, D_dec) -> (B, H, W, C) float32: each token's C * p * p outputs become its p x p pixels."""
        h, w = grid
        x = mlp(tokens).transpose(1, 2).reshape(tokens.shape[0], -1, h, w)  # (B, C * p * p, h, w)
        return F.pixel_shuffle(x, self.patch_size).float().permute(0, 2, 3, 1)

    def self_pointmap(self, spatial: Tensor) -> tuple[Tensor, Tensor]:
        """Only ``proj`` (what depth needs): pts3d_self (B, H, W, 3) with z >= 0, conf_self (B, H, W)."""
        grid = spatial.shape[1:3]
        m = self._pixels(self.proj, self._hooks(spatial)[3], grid)
        return pointmap_activation(m[..., :3], pos_z=True), conf_activation(m[..., 3])

    def forward(self, pose_token: Tensor, spatial: Tensor) -> dict[str, Tensor]:
        """Decode one frame's tokens: the same inputs and outputs as :meth:`DownstreamHead.forward`."""
        grid = spatial.shape[1:3]
        last = self._hooks(spatial)[3]
        pts_self, conf_self = self.self_pointmap(spatial)
        world = self._pixels(self.cross_proj, self._world_tokens(last, pose_token, grid), grid)
        return {
            "pts3d_self": pts_self,
            "conf_self": conf_self,
            "pts3d_world": pointmap_activation(world[..., :3]),
            "conf_world": conf_activation(world[..., 3]),
            "rgb": rgb_activation(self._pixels(self.rgb_proj, last, grid)),
            "pose_enc": self.pose(pose_token),
        }


def build_downstream_head(config: TeacherConfig, rope: RoPE2D) -> DownstreamHead | LinearHead:
    """The head ``config.head_type`` names."""
    return LinearHead(config, rope) if config.head_type == "linear" else DownstreamHead(config, rope)
