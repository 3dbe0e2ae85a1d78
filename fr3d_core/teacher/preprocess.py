"""CUT3R input preprocessing on tensors: resize the long side to L, centre-crop to multiples of 16,
normalise to [-1, 1]. The returned :class:`CropRecord` transforms intrinsics and dense ground truth the
same way, so that the teacher's predictions and the targets stay pixel-aligned.

Differences from upstream, on purpose: resampling is torch's antialiased bicubic instead of PIL's
LANCZOS/BICUBIC (sub-percent pixel differences), and a square input is cropped to 4:3 with the height
rounded down to a multiple of 16 (upstream's 3/4 rule only yields one at L = 512).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor


@dataclass(frozen=True)
class CropRecord:
    """How an image of ``in_size`` became the model input of ``out_size``. Sizes are (H, W).

    Pixels are first resized to ``resized`` (independent x/y scales, because of rounding), then the
    window starting at (``top``, ``left``) of size ``out_size`` is kept.
    """

    in_size: tuple[int, int]
    resized: tuple[int, int]
    top: int
    left: int
    out_size: tuple[int, int]

    @property
    def scale(self) -> tuple[float, float]:
        """(sy, sx) resize factors."""
        return self.resized[0] / self.in_size[0], self.resized[1] / self.in_size[1]


def plan_crop(in_size: tuple[int, int], long_side: int, multiple: int = 16) -> CropRecord:
    """The resize-and-crop that brings an (H, W) image to the model's input size.

    The long side becomes ``long_side`` (the short side is rounded); then each side is centre-cropped to
    a multiple of ``multiple``. A square result is cropped to 4:3 landscape.
    """
    H, W = in_size
    s = long_side / max(H, W)
    rh, rw = round(H * s), round(W * s)
    cy, cx = rh // 2, rw // 2
    half = multiple // 2
    half_h, half_w = (2 * cy) // multiple * half, (2 * cx) // multiple * half
    if rh == rw:
        half_h = (3 * half_w // 4) // half * half
    return CropRecord(
        in_size=(H, W), resized=(rh, rw), top=cy - half_h, left=cx - half_w, out_size=(2 * half_h, 2 * half_w)
    )


def apply_crop(x: Tensor, record: CropRecord, mode: str = "bicubic") -> Tensor:
    """Resize and crop a map as the record says.

    Args:
        x: (..., C, H, W) float map of size ``record.in_size``.
        mode: ``bicubic`` or ``bilinear`` (antialiased) for images; ``nearest-exact`` for depth, masks and
            other maps that must not blend across edges.

    Returns:
        (..., C, H', W') with (H', W') = ``record.out_size``.
    """
    if tuple(x.shape[-2:]) != record.in_size:
        raise ValueError(f"map is {tuple(x.shape[-2:])} (HxW), the record expects {record.in_size}")
    lead = x.shape[:-3]
    x = x.reshape(-1, *x.shape[-3:])
    smooth = mode in ("bicubic", "bilinear")
    x = F.interpolate(
        x, size=record.resized, mode=mode, antialias=smooth, align_corners=False if smooth else None
    )
    (oh, ow), t, l = record.out_size, record.top, record.left
    x = x[..., t : t + oh, l : l + ow]
    return x.reshape(*lead, *x.shape[-3:])


def preprocess_images(images: Tensor, long_side: int, multiple: int = 16) -> tuple[Tensor, CropRecord]:
    """Images as the teacher expects them.

    Args:
        images: (..., 3, H, W) uint8 in [0, 255] or float in [0, 1]; all of one size.
        long_side: target long side (``TeacherConfig.long_side``).

    Returns:
        (..., 3, H', W') float32 in [-1, 1], and the record (apply it to K with
        :func:`transform_intrinsics` and to dense targets with :func:`apply_crop`).
    """
    x = images.float() / 255 if images.dtype == torch.uint8 else images.float()
    record = plan_crop(tuple(x.shape[-2:]), long_side, multiple)
    x = apply_crop(x, record).clamp(0, 1)  # bicubic overshoots
    return x * 2 - 1, record


def transform_intrinsics(K: Tensor, record: CropRecord) -> Tensor:
    """Intrinsics (..., 3, 3) of the input image -> intrinsics of the preprocessed image.

    Pixel centres sit at integer coordinates (OpenCV), so a resize by s maps u to s * (u + 0.5) - 0.5;
    the crop then shifts the origin.
    """
    sy, sx = record.scale
    A = torch.tensor(
        [[sx, 0.0, 0.5 * sx - 0.5 - record.left], [0.0, sy, 0.5 * sy - 0.5 - record.top], [0.0, 0.0, 1.0]],
        dtype=K.dtype,
        device=K.device,
    )
    return A @ K
