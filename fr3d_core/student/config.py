"""Typed configuration of the FR3D student (the forecaster), its presets and the paper's ablation variants.

The token dimensions (pose width, spatial channels, patch grid) are not part of a preset: they are read
from a token store's attributes by :func:`for_tokens`, so a preset fits any teacher.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from fr3d_core.config_io import config_from_dict, config_to_dict


@dataclass(frozen=True)
class Variant:
    """One row of the paper's ablation (Table 3): which parts of FR3D are switched on.

    Attributes:
        pose_stream: forecast the pose token with the pose masked transformer M_z (else the last context
            pose token is reused, as CUT3R-Foresight does).
        share: bidirectional cross-attention between the two streams (needs ``pose_stream``).
        autoregressive: training windows whose context holds the student's own earlier predictions.
    """

    name: str
    pose_stream: bool
    share: bool
    autoregressive: bool
    label: str = ""

    def __post_init__(self) -> None:
        if self.share and not self.pose_stream:
            raise ValueError(f"variant {self.name}: information sharing needs the pose stream")


VARIANTS: dict[str, Variant] = {v.name: v for v in (
    Variant("A2", pose_stream=False, share=False, autoregressive=False, label="CUT3R-Foresight"),
    Variant("A3", pose_stream=True, share=False, autoregressive=False, label="A2 + pose model M_z"),
    Variant("A4", pose_stream=True, share=False, autoregressive=True, label="A3 + autoregressive"),
    Variant("A5", pose_stream=True, share=True, autoregressive=False, label="A3 + info share"),
    Variant("A6", pose_stream=True, share=True, autoregressive=True, label="FR3D"),
)}
VARIANT_ALIASES = {"fr3d": "A6", "cut3r-foresight": "A2", "foresight": "A2"}


def get_variant(name: str) -> Variant:
    key = VARIANT_ALIASES.get(name.lower(), name.upper())
    if key not in VARIANTS:
        raise ValueError(f"unknown student variant {name!r}; known: {', '.join(VARIANTS)} "
                         f"(aliases {', '.join(VARIANT_ALIASES)})")
    return VARIANTS[key]


@dataclass(frozen=True)
class StudentConfig:
    """Every dimension of the forecaster.

    Token sizes (``pose_dim``, ``spatial_dim``, ``grid``) come from the teacher's token store; the rest is
    the preset. ``grid`` is the patch grid the spatial positional table is learned at; other grids (a
    zero-shot resolution) interpolate it bilinearly, as DINO-Foresight does when it changes resolution.
    """

    name: str = "custom"
    pose_dim: int = 768  # teacher pose-token width (D_dec)
    spatial_dim: int = 3328  # spatial-token channels (C_enc + 3 D_dec)
    grid: tuple[int, int] = (21, 32)  # (h, w) patch grid of the training resolution
    context: int = 4  # N context frames; the model sees N + 1 frames, the last one masked
    spatial_hidden: int = 1152
    spatial_layers: int = 12
    spatial_heads: int = 8
    pose_hidden: int = 1152
    pose_layers: int = 4
    pose_heads: int = 4
    cross_layers: int = 4  # information-sharing blocks, evenly spaced over the depth
    mlp_ratio: float = 4.0
    dropout: float = 0.1
    # Predict the change from the last context frame instead of the frame itself: the network starts at
    # Copy Last, which matters when training has minutes, not days (see docs/student.md).
    residual: bool = True
    pose_stream: bool = True
    share: bool = True

    def __post_init__(self) -> None:
        for hidden, heads, what in ((self.spatial_hidden, self.spatial_heads, "spatial"),
                                    (self.pose_hidden, self.pose_heads, "pose")):
            if hidden % heads:
                raise ValueError(f"{self.name}: {what} hidden {hidden} not divisible by {heads} heads")
        if self.share and not self.pose_stream:
            raise ValueError(f"{self.name}: information sharing needs the pose stream")
        if self.share and not (1 <= self.cross_layers <= min(self.spatial_layers, self.pose_layers)):
            raise ValueError(f"{self.name}: {self.cross_layers} cross-attention blocks need 1..min(spatial "
                             f"{self.spatial_layers}, pose {self.pose_layers}) layers")

    @property
    def frames(self) -> int:
        """Frames per forward pass: the context plus the masked one."""
        return self.context + 1

    def with_variant(self, variant: Variant) -> StudentConfig:
        return dataclasses.replace(self, pose_stream=variant.pose_stream, share=variant.share)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (tuples become lists)."""
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> StudentConfig:
        """Inverse of :meth:`to_dict`; unknown keys are an error (a checkpoint from a different model)."""
        return config_from_dict(cls, d)


# The paper's sizes (Sec. 5, implementation details), for CUT3R's 512x336 tokens.
FR3D_PAPER = StudentConfig(name="fr3d-paper")

# For the small teacher's tokens (96-d pose, 9x14x416 spatial at 224x144), sized to train in minutes on 2
# CPU cores: at width 192 / MLP ratio 4 a step cost twice as much for the same loss after 100 steps
# (spatial SmoothL1 0.105 at step 80 either way), so the demo uses width 128 / ratio 2.
FR3D_TINY = StudentConfig(
    name="fr3d-tiny", pose_dim=96, spatial_dim=416, grid=(9, 14), spatial_hidden=128, spatial_layers=4,
    spatial_heads=4, pose_hidden=128, pose_layers=2, pose_heads=4, cross_layers=2, mlp_ratio=2.0, dropout=0.0,
)

# Twice fr3d-tiny's widths, for the question whether the tiny student's 128-wide bottleneck under 416-channel tokens
# is what holds it near Copy Last (docs/lab/2026-12-21-wider-student.md).
FR3D_SMALL = dataclasses.replace(FR3D_TINY, name="fr3d-small", spatial_hidden=256, pose_hidden=256)

PRESETS: dict[str, StudentConfig] = {c.name: c for c in (FR3D_PAPER, FR3D_TINY, FR3D_SMALL)}


def get_preset(name: str) -> StudentConfig:
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown student preset {name!r}; known: {', '.join(sorted(PRESETS))}") from None


def for_tokens(preset: str | StudentConfig, store_attrs: dict, variant: Variant | None = None,
               **overrides: Any) -> StudentConfig:
    """A preset sized to a token store: pose width, spatial channels and grid from the store's attributes."""
    base = get_preset(preset) if isinstance(preset, str) else preset
    tc = store_attrs["teacher_config"]
    H, W = store_attrs["input_size"]
    p = tc["patch_size"]
    cfg = dataclasses.replace(base, pose_dim=tc["dec_dim"], spatial_dim=tc["enc_dim"] + 3 * tc["dec_dim"],
                              grid=(H // p, W // p), **overrides)
    return cfg.with_variant(variant) if variant is not None else cfg
