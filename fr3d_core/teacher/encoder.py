"""Patch embedding and the ViT encoder pass shared by the image and ray-map encoders.

The encoder's modules (``patch_embed``, ``enc_blocks``, ``enc_norm`` and their ``_ray_map`` twins) are
attributes of :class:`~fr3d_core.teacher.model.Teacher` itself, because the official state-dict keys
put them at the top level; this module holds the pieces and the pass over them.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from fr3d_core.teacher.blocks import Block
from fr3d_core.teacher.tokens import EncodedFrame


class PatchEmbed(nn.Module):
    """Non-overlapping patchify by a strided convolution; no norm, no absolute position embedding."""

    def __init__(self, in_chans: int, dim: int, patch_size: int):
        super().__init__()
        self.patch_size = patch_size
        self.proj = nn.Conv2d(in_chans, dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: Tensor) -> tuple[Tensor, tuple[int, int]]:
        """x (B, C_in, H, W), sides multiples of the patch -> tokens (B, h*w, dim) row-major, and (h, w)."""
        H, W = x.shape[-2:]
        p = self.patch_size
        if H % p or W % p:
            raise ValueError(f"image size {H}x{W} (HxW) is not a multiple of the patch size {p}")
        x = self.proj(x)  # (B, dim, h, w)
        h, w = x.shape[-2:]
        return x.flatten(2).transpose(1, 2), (int(h), int(w))


def grid_positions(h: int, w: int, device: torch.device | str | None = None) -> Tensor:
    """(h * w, 2) int64 (row, col) positions of a row-major patch grid."""
    rows = torch.arange(h, device=device).repeat_interleave(w)
    cols = torch.arange(w, device=device).repeat(h)
    return torch.stack([rows, cols], dim=-1)


def run_encoder(
    x: Tensor, patch_embed: PatchEmbed, blocks: nn.ModuleList, norm: nn.LayerNorm
) -> EncodedFrame:
    """Patchify, run the blocks with RoPE over the grid, normalise.

    Args:
        x: (B, C_in, H, W) image in [-1, 1] (C_in = 3) or ray map (C_in = 6).

    Returns:
        EncodedFrame with tokens (B, N, C_enc).
    """
    tokens, (h, w) = patch_embed(x)
    pos = grid_positions(h, w, tokens.device)
    for blk in blocks:
        tokens = blk(tokens, pos)
    return EncodedFrame(tokens=norm(tokens), pos=pos, grid=(h, w))


def build_encoder_blocks(
    depth: int, dim: int, heads: int, mlp_ratio: float, rope, eps: float, rope_fp16: bool = False
) -> nn.ModuleList:
    """``depth`` encoder blocks sharing one RoPE."""
    return nn.ModuleList(Block(dim, heads, mlp_ratio, rope, eps, rope_fp16) for _ in range(depth))
