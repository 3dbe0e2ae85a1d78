"""Pose memory ("pose_retriever"): a learned token memory that supplies the pose token of frames t > 0.

Read: q = [proj_q(mean F_t) ; masked_token] cross-attends to the memory through the read blocks; the
pose token is the last D_dec channels. Write (after every frame): the memory tokens self-attend and
cross-attend to u = [proj_q(mean F_t) ; output pose token] through the write blocks.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from fr3d_core.teacher.blocks import DecoderBlock


@dataclass
class PoseMemory:
    """The pose memory carried between frames.

    Attributes:
        tokens: (B, M, 2 * D_dec) memory tokens.
        primed: False until a frame has been stepped; the first frame of a sequence takes the learned
            ``pose_token`` instead of reading the memory (as upstream: frame index 0, whatever its mask).
    """

    tokens: Tensor
    primed: bool = False


class PoseRetriever(nn.Module):
    """Holds ``mem``, ``masked_token``, ``proj_q`` and the read/write blocks (no RoPE)."""

    def __init__(
        self,
        enc_dim: int,
        dec_dim: int,
        mem_size: int,
        heads: int,
        read_depth: int,
        write_depth: int,
        mlp_ratio: float,
        eps: float,
    ):
        super().__init__()
        mem_dim = 2 * dec_dim
        self.dec_dim = dec_dim
        self.mem = nn.Parameter(torch.zeros(1, mem_size, mem_dim))
        self.masked_token = nn.Parameter(torch.zeros(1, 1, dec_dim))
        self.proj_q = nn.Linear(enc_dim, dec_dim)
        self.read_blocks = nn.ModuleList(
            DecoderBlock(mem_dim, heads, mlp_ratio, None, eps) for _ in range(read_depth)
        )
        self.write_blocks = nn.ModuleList(
            DecoderBlock(mem_dim, heads, mlp_ratio, None, eps) for _ in range(write_depth)
        )

    def initial(self, batch: int) -> Tensor:
        """(B, M, 2 * D_dec) initial memory (the learned ``mem``)."""
        return self.mem.expand(batch, -1, -1)

    def read(self, memory: Tensor, summary: Tensor) -> Tensor:
        """Pose token for the current frame.

        Args:
            memory: (B, M, 2 * D_dec).
            summary: (B, C_enc) mean of the frame's encoder tokens.

        Returns:
            (B, D_dec).
        """
        B = summary.shape[0]
        q = torch.cat([self.proj_q(summary), self.masked_token[:, 0].expand(B, -1)], dim=-1)[:, None]
        for blk in self.read_blocks:
            q = blk(q, memory, None, None)
        return q[:, 0, self.dec_dim :]

    def write(self, memory: Tensor, summary: Tensor, pose: Tensor) -> Tensor:
        """Memory after seeing a frame.

        Args:
            memory: (B, M, 2 * D_dec).
            summary: (B, C_enc) mean of the frame's encoder tokens.
            pose: (B, D_dec) normalised output pose token of the frame.

        Returns:
            (B, M, 2 * D_dec).
        """
        u = torch.cat([self.proj_q(summary), pose], dim=-1)[:, None]  # (B, 1, 2 * D_dec)
        for blk in self.write_blocks:
            memory = blk(memory, u, None, None)
        return memory
