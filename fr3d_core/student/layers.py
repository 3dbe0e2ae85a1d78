"""Blocks of the forecaster: pre-norm self- and cross-attention, GELU MLP, and the two stream layers.

All blocks are pre-norm with residual connections (DINO-Foresight / MaskGIT v1 style) and return the
updated tokens.
"""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor, nn


class Mlp(nn.Module):
    """LayerNorm -> Linear -> GELU -> Dropout -> Linear -> Dropout, as a residual branch."""

    def __init__(self, dim: int, ratio: float, dropout: float):
        super().__init__()
        hidden = int(dim * ratio)
        self.norm = nn.LayerNorm(dim)
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: Tensor) -> Tensor:
        return x + self.drop(self.fc2(self.drop(F.gelu(self.fc1(self.norm(x))))))


class Attention(nn.Module):
    """Pre-norm multi-head attention of queries ``x`` (B, Nq, dim) over ``context`` (B, Nk, kv_dim).

    ``context=None`` is self-attention. No attention mask: every token sees every other one (the future
    frame is hidden by replacing its tokens with the mask token, not by masking attention).
    """

    def __init__(self, dim: int, heads: int, dropout: float, kv_dim: int | None = None):
        super().__init__()
        self.heads = heads
        self.dropout = dropout
        self.norm = nn.LayerNorm(dim)
        self.cross = kv_dim is not None
        if self.cross:
            self.norm_kv = nn.LayerNorm(kv_dim)
            self.q = nn.Linear(dim, dim)
            self.kv = nn.Linear(kv_dim, 2 * dim)
        else:
            self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: Tensor, context: Tensor | None = None) -> Tensor:
        B, N, C = x.shape
        h = self.norm(x)
        if self.cross:
            q = self.q(h)
            k, v = self.kv(self.norm_kv(context)).chunk(2, dim=-1)
        else:
            q, k, v = self.qkv(h).chunk(3, dim=-1)
        q, k, v = (t.unflatten(-1, (self.heads, -1)).transpose(1, 2) for t in (q, k, v))  # (B, heads, N, d)
        o = F.scaled_dot_product_attention(q, k, v, dropout_p=self.dropout if self.training else 0.0)
        return x + self.proj(o.transpose(1, 2).reshape(B, N, C))


class SpatialLayer(nn.Module):
    """One layer of M_F: temporal attention per location, spatial attention per frame, then the MLP.

    x: (B, T, N, D) with N = h * w locations.
    """

    def __init__(self, dim: int, heads: int, mlp_ratio: float, dropout: float):
        super().__init__()
        self.temporal = Attention(dim, heads, dropout)
        self.spatial = Attention(dim, heads, dropout)
        self.mlp = Mlp(dim, mlp_ratio, dropout)

    def forward(self, x: Tensor) -> Tensor:
        B, T, N, D = x.shape
        x = self.temporal(x.transpose(1, 2).reshape(B * N, T, D)).reshape(B, N, T, D).transpose(1, 2)
        x = self.spatial(x.reshape(B * T, N, D)).reshape(B, T, N, D)
        return self.mlp(x)


class PoseLayer(nn.Module):
    """One layer of M_z: temporal attention over the frames' pose tokens, then the MLP.  x: (B, T, D)."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float, dropout: float):
        super().__init__()
        self.temporal = Attention(dim, heads, dropout)
        self.mlp = Mlp(dim, mlp_ratio, dropout)

    def forward(self, x: Tensor) -> Tensor:
        return self.mlp(self.temporal(x))


class ShareBlock(nn.Module):
    """Bidirectional information sharing: pose tokens query all spatial tokens of the window, and every
    spatial token queries the window's pose tokens. Both directions read the inputs before either update.

    spatial (B, T, N, D_F), pose (B, T, D_z) -> same shapes.
    """

    def __init__(self, spatial_dim: int, pose_dim: int, spatial_heads: int, pose_heads: int, dropout: float):
        super().__init__()
        self.pose_from_spatial = Attention(pose_dim, pose_heads, dropout, kv_dim=spatial_dim)
        self.spatial_from_pose = Attention(spatial_dim, spatial_heads, dropout, kv_dim=pose_dim)

    def forward(self, spatial: Tensor, pose: Tensor) -> tuple[Tensor, Tensor]:
        B, T, N, D = spatial.shape
        flat = spatial.reshape(B, T * N, D)
        new_pose = self.pose_from_spatial(pose, flat)
        new_spatial = self.spatial_from_pose(flat, pose).reshape(B, T, N, D)
        return new_spatial, new_pose
