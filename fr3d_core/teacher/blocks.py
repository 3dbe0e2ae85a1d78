"""Transformer blocks of the teacher: encoder block, decoder block (self + cross attention), and the
pose-modulated block of ``final_transform``. Attribute names follow the official state-dict keys.

All blocks are pre-norm with residual connections, exact GELU MLPs and biased projections.
"""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor, nn

from fr3d_core.teacher.rope import RoPE2D


class Mlp(nn.Module):
    """fc1 -> exact GELU -> fc2.  (B, N, dim) -> (B, N, out_dim)."""

    def __init__(self, dim: int, hidden: int, out_dim: int | None = None):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, out_dim if out_dim is not None else dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(self.act(self.fc1(x)))


def _split_heads(x: Tensor, heads: int) -> Tensor:
    """(B, N, C) -> (B, heads, N, C // heads), heads contiguous along C."""
    B, N, C = x.shape
    return x.reshape(B, N, heads, C // heads).transpose(1, 2)


def _merge_heads(x: Tensor) -> Tensor:
    """(B, heads, N, d) -> (B, N, heads * d)."""
    B, H, N, d = x.shape
    return x.transpose(1, 2).reshape(B, N, H * d)


class Attention(nn.Module):
    """Multi-head self-attention with a fused qkv projection (rows ordered [q; k; v]) and optional RoPE.

    Args:
        dim: token width.
        heads: attention heads.
        rope: RoPE-2D applied to q and k, or None (pose-memory blocks use no positions).
        rope_fp16: round q and k to float16 around RoPE, as the official encoder does (parity only).
    """

    def __init__(self, dim: int, heads: int, rope: RoPE2D | None = None, rope_fp16: bool = False):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.rope = rope
        self.rope_fp16 = rope_fp16

    def forward(self, x: Tensor, pos: Tensor | None) -> Tensor:
        """x (B, N, dim), pos (N, 2) or (B, N, 2) integer positions (ignored without RoPE) -> (B, N, dim)."""
        B, N, C = x.shape
        q, k, v = self.qkv(x).reshape(B, N, 3, self.heads, C // self.heads).permute(2, 0, 3, 1, 4)
        if self.rope is not None:
            if self.rope_fp16:
                q, k = q.half(), k.half()
            q, k = self.rope(q, pos).to(v.dtype), self.rope(k, pos).to(v.dtype)
        return self.proj(_merge_heads(F.scaled_dot_product_attention(q, k, v)))


class CrossAttention(nn.Module):
    """Multi-head cross-attention with separate q/k/v projections; RoPE on q (pos_x) and on k (pos_y)."""

    def __init__(self, dim: int, heads: int, rope: RoPE2D | None = None):
        super().__init__()
        self.heads = heads
        self.projq = nn.Linear(dim, dim)
        self.projk = nn.Linear(dim, dim)
        self.projv = nn.Linear(dim, dim)
        self.proj = nn.Linear(dim, dim)
        self.rope = rope

    def forward(self, x: Tensor, y: Tensor, pos_x: Tensor | None, pos_y: Tensor | None) -> Tensor:
        """x (B, N, dim) queries, y (B, M, dim) keys/values; positions (N|M, 2) or batched -> (B, N, dim)."""
        q = _split_heads(self.projq(x), self.heads)
        k = _split_heads(self.projk(y), self.heads)
        v = _split_heads(self.projv(y), self.heads)
        if self.rope is not None:
            q, k = self.rope(q, pos_x), self.rope(k, pos_y)
        return self.proj(_merge_heads(F.scaled_dot_product_attention(q, k, v)))


class Block(nn.Module):
    """Encoder block: x += Attn(LN1(x)); x += MLP(LN2(x))."""

    def __init__(
        self,
        dim: int,
        heads: int,
        mlp_ratio: float,
        rope: RoPE2D | None,
        eps: float,
        rope_fp16: bool = False,
    ):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=eps)
        self.attn = Attention(dim, heads, rope, rope_fp16)
        self.norm2 = nn.LayerNorm(dim, eps=eps)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))

    def forward(self, x: Tensor, pos: Tensor | None) -> Tensor:
        """x (B, N, dim), pos (N, 2) -> (B, N, dim)."""
        x = x + self.attn(self.norm1(x), pos)
        return x + self.mlp(self.norm2(x))


class DecoderBlock(nn.Module):
    """Decoder block: self-attention, cross-attention to a normalised second stream, MLP.

    x += SelfAttn(LN1(x)); x += CrossAttn(LN2(x), LN_y(y)); x += MLP(LN3(x)).
    """

    def __init__(self, dim: int, heads: int, mlp_ratio: float, rope: RoPE2D | None, eps: float):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=eps)
        self.attn = Attention(dim, heads, rope)
        self.cross_attn = CrossAttention(dim, heads, rope)
        self.norm2 = nn.LayerNorm(dim, eps=eps)
        self.norm3 = nn.LayerNorm(dim, eps=eps)
        self.norm_y = nn.LayerNorm(dim, eps=eps)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))

    def forward(self, x: Tensor, y: Tensor, pos_x: Tensor | None, pos_y: Tensor | None) -> Tensor:
        """x (B, N, dim) updated stream, y (B, M, dim) attended stream -> (B, N, dim)."""
        x = x + self.attn(self.norm1(x), pos_x)
        x = x + self.cross_attn(self.norm2(x), self.norm_y(y), pos_x, pos_y)
        return x + self.mlp(self.norm3(x))


class ModulatedLayerNorm(nn.Module):
    """LN(x) * (1 + scale) + shift with [shift, scale] = Linear(SiLU(cond)), shift first."""

    def __init__(self, dim: int, cond_dim: int, eps: float):
        super().__init__()
        self.norm = nn.LayerNorm(dim, eps=eps)
        self.mlp = nn.Sequential(nn.SiLU(), nn.Linear(cond_dim, 2 * dim))  # keys norm.mlp.1.*

    def forward(self, x: Tensor, cond: Tensor) -> Tensor:
        """x (B, N, dim), cond (B, cond_dim) -> (B, N, dim)."""
        shift, scale = self.mlp(cond)[:, None].chunk(2, dim=-1)
        return self.norm(x) * (1 + scale) + shift


class ModulatedBlock(nn.Module):
    """final_transform block: x += Attn(ModLN1(x, z)); x += MLP(ModLN2(x, z)), z the pose token."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float, rope: RoPE2D | None, eps: float):
        super().__init__()
        self.norm1 = ModulatedLayerNorm(dim, dim, eps)
        self.attn = Attention(dim, heads, rope)
        self.norm2 = ModulatedLayerNorm(dim, dim, eps)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))

    def forward(self, x: Tensor, cond: Tensor, pos: Tensor) -> Tensor:
        """x (B, N, dim) spatial tokens, cond (B, dim) pose token, pos (N, 2) -> (B, N, dim)."""
        x = x + self.attn(self.norm1(x, cond), pos)
        return x + self.mlp(self.norm2(x, cond))
