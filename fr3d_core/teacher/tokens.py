"""The token records passed between the teacher's stages (and to and from a student)."""

from __future__ import annotations

from dataclasses import dataclass

from torch import Tensor


@dataclass
class EncodedFrame:
    """One frame after the image (or ray-map) encoder.

    Attributes:
        tokens: (B, N, C_enc) encoder output after its final LayerNorm (F_t), N = h * w, row-major.
        pos: (N, 2) int64 (row, col) patch positions, shared by the batch.
        grid: (h, w) patch grid.
    """

    tokens: Tensor
    pos: Tensor
    grid: tuple[int, int]


@dataclass
class FrameTokens:
    """What the heads decode: the tokens FR3D caches and forecasts.

    Attributes:
        pose: (B, D_dec) normalised output pose token, dec[final][0].
        spatial: (B, h, w, C_spatial) with C_spatial = C_enc + 3 * D_dec, channels
            [encoder output | decoder hook 1 | decoder hook 2 | final normalised block], pose token removed.
            The image size is (h * patch, w * patch).
    """

    pose: Tensor
    spatial: Tensor

    @property
    def grid(self) -> tuple[int, int]:
        """(h, w) patch grid."""
        return int(self.spatial.shape[1]), int(self.spatial.shape[2])
