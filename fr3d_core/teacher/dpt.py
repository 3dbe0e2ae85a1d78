"""DPT head: four token maps at 1/16 resolution -> one dense prediction at full resolution.

Topology (CUT3R's ``dpt_self`` / ``dpt_cross`` / ``dpt_rgb``): each hook's tokens become a (C, h, w)
map; ``act_postprocess`` projects them (1x1) and resamples them to 4x, 2x, 1x and 1/2x of the grid;
``scratch`` maps each to the fusion width (3x3, no bias) and fuses them coarse to fine with residual conv
units and bilinear x2 upsampling; ``head`` upsamples to full resolution and predicts the channels.
"""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor, nn


class ResidualConvUnit(nn.Module):
    """x + conv2(ReLU(conv1(ReLU(x)))), 3x3 convolutions with bias."""

    def __init__(self, features: int):
        super().__init__()
        self.conv1 = nn.Conv2d(features, features, 3, padding=1)
        self.conv2 = nn.Conv2d(features, features, 3, padding=1)

    def forward(self, x: Tensor) -> Tensor:
        return x + self.conv2(F.relu(self.conv1(F.relu(x))))


class FeatureFusionBlock(nn.Module):
    """fuse(a, b) = out_conv(up2(RCU2(a + RCU1(b)))); with one input, out_conv(up2(RCU2(a)))."""

    def __init__(self, features: int):
        super().__init__()
        self.resConfUnit1 = ResidualConvUnit(features)
        self.resConfUnit2 = ResidualConvUnit(features)
        self.out_conv = nn.Conv2d(features, features, 1)

    def forward(self, a: Tensor, b: Tensor | None = None) -> Tensor:
        """a (B, F, h, w) coarser path, b (B, F, h, w) lateral map -> (B, F, 2h, 2w)."""
        if b is not None:
            a = a + self.resConfUnit1(b)
        a = F.interpolate(self.resConfUnit2(a), scale_factor=2, mode="bilinear", align_corners=True)
        return self.out_conv(a)


class DPTScratch(nn.Module):
    """Projects the four resampled maps to the fusion width and fuses them coarse to fine."""

    def __init__(self, dims: tuple[int, int, int, int], features: int):
        super().__init__()
        self.layer1_rn = nn.Conv2d(dims[0], features, 3, padding=1, bias=False)
        self.layer2_rn = nn.Conv2d(dims[1], features, 3, padding=1, bias=False)
        self.layer3_rn = nn.Conv2d(dims[2], features, 3, padding=1, bias=False)
        self.layer4_rn = nn.Conv2d(dims[3], features, 3, padding=1, bias=False)
        self.refinenet1 = FeatureFusionBlock(features)
        self.refinenet2 = FeatureFusionBlock(features)
        self.refinenet3 = FeatureFusionBlock(features)
        self.refinenet4 = FeatureFusionBlock(features)

    def forward(self, maps: list[Tensor]) -> Tensor:
        """maps at 4x, 2x, 1x, ceil(1/2)x the patch grid -> (B, F, 8h, 8w), i.e. half the image size."""
        l1, l2, l3, l4 = (
            self.layer1_rn(maps[0]),
            self.layer2_rn(maps[1]),
            self.layer3_rn(maps[2]),
            self.layer4_rn(maps[3]),
        )
        # The 1/2x map is ceil(h/2) high, so its upsampled path can overshoot the 1x map by a row/column.
        path = self.refinenet4(l4)[:, :, : l3.shape[2], : l3.shape[3]]
        path = self.refinenet3(path, l3)
        path = self.refinenet2(path, l2)
        return self.refinenet1(path, l1)


class DPT(nn.Module):
    """Dense prediction from four token hooks.

    Args:
        in_dims: channel width of each hook's tokens.
        dims: per-hook projection widths (``act_postprocess``).
        features: fusion width.
        head_dim: hidden width of the output head.
        out_channels: predicted channels.
    """

    def __init__(
        self,
        in_dims: tuple[int, int, int, int],
        dims: tuple[int, int, int, int],
        features: int,
        head_dim: int,
        out_channels: int,
    ):
        super().__init__()
        self.act_postprocess = nn.ModuleList(
            [
                nn.Sequential(
                    nn.Conv2d(in_dims[0], dims[0], 1), nn.ConvTranspose2d(dims[0], dims[0], 4, stride=4)
                ),
                nn.Sequential(
                    nn.Conv2d(in_dims[1], dims[1], 1), nn.ConvTranspose2d(dims[1], dims[1], 2, stride=2)
                ),
                nn.Sequential(nn.Conv2d(in_dims[2], dims[2], 1)),
                nn.Sequential(
                    nn.Conv2d(in_dims[3], dims[3], 1), nn.Conv2d(dims[3], dims[3], 3, stride=2, padding=1)
                ),
            ]
        )
        self.scratch = DPTScratch(dims, features)
        self.head = nn.Sequential(
            nn.Conv2d(features, head_dim, 3, padding=1),
            nn.Upsample(scale_factor=2, mode="bilinear", align_corners=True),
            nn.Conv2d(head_dim, head_dim, 3, padding=1),
            nn.ReLU(),
            nn.Conv2d(head_dim, out_channels, 1),
        )

    def forward(self, hooks: list[Tensor], grid: tuple[int, int]) -> Tensor:
        """hooks: four (B, h*w, in_dims[i]) row-major token maps, grid (h, w) -> (B, C_out, 16h, 16w)."""
        h, w = grid
        maps = [
            post(x.transpose(1, 2).reshape(x.shape[0], x.shape[2], h, w))  # (B, C, h, w)
            for post, x in zip(self.act_postprocess, hooks, strict=True)
        ]
        return self.head(self.scratch(maps))
