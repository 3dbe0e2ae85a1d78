"""RoPE-2D: rotary position embedding over (row, col) token positions.

The head dimension d is split in two halves: the first half is rotated by the row index, the second by
the column index. Within a half of size d/2, element j is paired with element j + d/4 ("rotate half") and
rotated by the angle ``position * base**(-j / (d/4))``, j = 0 .. d/4 - 1.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


class RoPE2D(nn.Module):
    """Applies the 2-D rotation to queries or keys. No parameters and no buffers.

    Angles are computed directly from the integer positions, so any position works, negative ones
    included (the pose token sits at (-1, -1)).

    Args:
        base: frequency base (100 for CUT3R's ``RoPE100``).
    """

    def __init__(self, base: float = 100.0):
        super().__init__()
        self.base = float(base)

    def forward(self, x: Tensor, pos: Tensor) -> Tensor:
        """Rotate ``x`` by its positions.

        Args:
            x: (B, heads, N, d) queries or keys; d must be a multiple of 4.
            pos: (N, 2) or (B, N, 2) integer (row, col) positions.

        Returns:
            (B, heads, N, d), same dtype as ``x``. The rotation itself runs in float32.
        """
        d = x.shape[-1]
        if d % 4:
            raise ValueError(f"RoPE2D needs a head dim divisible by 4, got {d}")
        quarter = d // 4
        inv_freq = self.base ** (-torch.arange(quarter, device=x.device, dtype=torch.float32) / quarter)
        if pos.dim() == 3:
            pos = pos[:, None]  # (B, 1, N, 2): broadcast over heads
        rows, cols = x.float().chunk(2, dim=-1)
        out = torch.cat(
            [self._rotate(rows, pos[..., 0], inv_freq), self._rotate(cols, pos[..., 1], inv_freq)], dim=-1
        )
        return out.to(x.dtype)

    @staticmethod
    def _rotate(t: Tensor, p: Tensor, inv_freq: Tensor) -> Tensor:
        """Rotate one half: t (..., N, d/2) by positions p (..., N)."""
        angle = p.to(torch.float32)[..., None] * inv_freq  # (..., N, d/4)
        angle = torch.cat([angle, angle], dim=-1)  # (..., N, d/2): both members of a pair share it
        t1, t2 = t.chunk(2, dim=-1)
        return t * angle.cos() + torch.cat([-t2, t1], dim=-1) * angle.sin()

    def extra_repr(self) -> str:
        return f"base={self.base:g}"
