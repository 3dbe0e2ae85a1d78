"""Typed configuration of the CUT3R-style teacher, and the named presets.

``cut3r-512-dpt`` and ``cut3r-224-linear`` reproduce the two official releases, ``cut3r_512_dpt_4_64.pth``
and ``cut3r_224_linear_4.pth`` (their state dicts map onto this model strictly; an official checkpoint's own
sizes are read from it by :mod:`fr3d_core.teacher.official`); ``cut3r-tiny`` keeps the 512 release's
structure and hook pattern at widths that train on a 2-core CPU.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from fr3d_core.config_io import config_from_dict, config_to_dict


HEAD_TYPES = ("dpt", "linear")

# Fields added after teachers were saved without them -> the default that reproduces those teachers.
SAME_AS_ABSENT: dict[str, Any] = {"ray_enc_heads": None, "head_type": "dpt"}


@dataclass(frozen=True)
class TeacherConfig:
    """Every dimension of the teacher. Derived sizes are properties, so a config cannot contradict itself."""

    name: str = "custom"  # preset name, recorded in checkpoints
    patch_size: int = 16  # square patches of the image and ray-map encoders
    long_side: int = 512  # preprocessing resizes the longer image side to this many pixels
    enc_dim: int = 1024  # image encoder width (C_enc)
    enc_depth: int = 24  # image encoder blocks
    enc_heads: int = 16  # image encoder attention heads
    # The official encoder rounds q and k to float16 around RoPE even in fp32 inference (~5e-4 relative);
    # reproduce it only for parity with the official checkpoint.
    enc_rope_fp16: bool = False
    ray_enc_depth: int = 2  # blocks of the ray-map encoder (same width as the image encoder)
    # Heads of the ray-map encoder. Upstream builds it with 16 whatever the image encoder has (the official
    # presets say so); None means as many as the image encoder, which is how this project's own teachers
    # were trained (their files carry no such field).
    ray_enc_heads: int | None = None
    dec_dim: int = 768  # width of both decoders (D_dec); also the pose-token width
    dec_depth: int = 12  # blocks in each of the two interleaved decoders
    dec_heads: int = 12  # heads of the image decoder and of the pose-modulated final_transform
    state_size: int = 768  # number of state tokens
    state_dec_heads: int = 16  # heads of the state decoder
    mem_size: int = 256  # pose-memory tokens (each 2 * dec_dim wide)
    mem_heads: int = 12  # heads of the pose-memory read/write blocks
    mem_read_depth: int = 2  # pose-memory read blocks
    mem_write_depth: int = 2  # pose-memory write blocks
    mlp_ratio: float = 4.0  # MLP hidden width / block width, everywhere (also the pose head)
    final_transform_depth: int = 2  # pose-modulated blocks in front of the world-pointmap head
    # "dpt": self / world / rgb DPTs on the four hooks; "linear": per-token MLPs on the last block only, each
    # token giving patch x patch pixels (the 224 release)
    head_type: str = "dpt"
    dpt_dims: tuple[int, int, int, int] = (96, 192, 384, 768)  # DPT per-hook projection widths (dpt head)
    dpt_features: int = 256  # DPT fusion width (dpt head)
    dpt_head_dim: int = 128  # DPT output-head hidden width (dpt head)
    rope_base: float = 100.0  # RoPE-2D frequency base
    norm_eps: float = 1e-6  # LayerNorm epsilon, everywhere

    def __post_init__(self) -> None:
        if self.head_type not in HEAD_TYPES:
            raise ValueError(f"{self.name}: head_type {self.head_type!r} is not one of {', '.join(HEAD_TYPES)}")
        if self.ray_enc_heads is not None and (isinstance(self.ray_enc_heads, bool) or self.ray_enc_heads <= 0):
            raise ValueError(f"{self.name}: ray_enc_heads must be a positive int or None, got {self.ray_enc_heads!r}")
        for heads, dim, what in (
            (self.enc_heads, self.enc_dim, "encoder"),
            (self.ray_heads, self.enc_dim, "ray-map encoder"),
            (self.dec_heads, self.dec_dim, "image decoder"),
            (self.state_dec_heads, self.dec_dim, "state decoder"),
        ):
            if dim % heads or (dim // heads) % 4:
                # RoPE-2D splits each head into two axes and rotates pairs within each half.
                raise ValueError(
                    f"{self.name}: {what} head dim {dim}/{heads} must be an integer multiple of 4"
                )
        if self.mem_dim % self.mem_heads:
            raise ValueError(
                f"{self.name}: pose-memory width {self.mem_dim} not divisible by {self.mem_heads} heads"
            )
        if self.dec_depth < 2:
            raise ValueError(f"{self.name}: dec_depth must be at least 2, got {self.dec_depth}")
        if len(self.dpt_dims) != 4:
            raise ValueError(f"{self.name}: dpt_dims needs 4 entries (one per hook), got {self.dpt_dims}")
        if self.long_side % self.patch_size:
            raise ValueError(
                f"{self.name}: long_side {self.long_side} is not a multiple of {self.patch_size}"
            )
        positive = {
            f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.type in ("int", "float")
        }
        bad = {k: v for k, v in positive.items() if v <= 0}
        if bad:
            raise ValueError(f"{self.name}: sizes must be positive, got {bad}")

    @property
    def ray_heads(self) -> int:
        """Attention heads of the ray-map encoder (``ray_enc_heads``, else the image encoder's)."""
        return self.enc_heads if self.ray_enc_heads is None else self.ray_enc_heads

    @property
    def mem_dim(self) -> int:
        """Pose-memory token width: [projected frame summary | pose token]."""
        return 2 * self.dec_dim

    @property
    def hooks(self) -> tuple[int, int, int, int]:
        """Indices into the decoder output list read by the heads (0 = encoder output)."""
        d = self.dec_depth
        return (0, d * 2 // 4, d * 3 // 4, d)

    @property
    def spatial_dim(self) -> int:
        """Channels of the spatial tokens: [encoder | hook 1 | hook 2 | final normalised block]."""
        return self.enc_dim + 3 * self.dec_dim

    @property
    def state_grid_width(self) -> int:
        """Columns of the 2-D grid that positions the state tokens (bumped to even, as upstream)."""
        w = int(math.sqrt(self.state_size))
        return w + 1 if w % 2 else w

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (tuples become lists).

        A field of :data:`SAME_AS_ABSENT` at its default is left out: the default is what a config written
        without the field means, and leaving it out keeps the dict of such a config as it was where it is a
        key (token stores are keyed by it, and a store whose key differs is refused).
        """
        d = config_to_dict(self)
        for name, default in SAME_AS_ABSENT.items():
            if d[name] == default:
                del d[name]
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TeacherConfig:
        """Inverse of :meth:`to_dict`; unknown keys are an error (a checkpoint from a different model)."""
        return config_from_dict(cls, d)


CUT3R_512_DPT = TeacherConfig(name="cut3r-512-dpt", enc_rope_fp16=True, ray_enc_heads=16)

# The 224 release (upstream ``config/linear_224_fixed_16.yaml``): the 512 release's trunk with linear heads.
CUT3R_224_LINEAR = dataclasses.replace(CUT3R_512_DPT, name="cut3r-224-linear", long_side=224, head_type="linear")

# Same structure and hook pattern (hooks 0, 3, 4, 6), sized to train on 2 CPU cores at 224x144 (9x14
# patches): ~5.9 M parameters, ~0.70 GFLOP for encode + step and ~0.97 GFLOP for the three DPT heads per
# frame. The DPTs dominate because they run at full resolution, so they get the narrowest widths. One
# read and one write block keep the pose memory (2 * dec_dim wide, the largest blocks) at 1.2 M parameters.
# The state outnumbers the patches, as the official 768 state tokens do its 672: 196 on a 14-wide grid put its
# first 126 tokens at the 9 x 14 patch positions (the motion curriculum's stage 2 grew it from 64; issue 33).
CUT3R_TINY = TeacherConfig(
    name="cut3r-tiny",
    long_side=224,
    enc_dim=128,
    enc_depth=6,
    enc_heads=2,
    ray_enc_depth=1,
    dec_dim=96,
    dec_depth=6,
    dec_heads=3,
    state_size=196,
    state_dec_heads=3,
    mem_size=32,
    mem_heads=3,
    mem_read_depth=1,
    mem_write_depth=1,
    dpt_dims=(24, 48, 72, 96),
    dpt_features=24,
    dpt_head_dim=12,
)

PRESETS: dict[str, TeacherConfig] = {c.name: c for c in (CUT3R_512_DPT, CUT3R_224_LINEAR, CUT3R_TINY)}


def get_preset(name: str) -> TeacherConfig:
    """The preset called ``name``; a ValueError lists the known names otherwise."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown teacher preset {name!r}; known: {', '.join(sorted(PRESETS))}") from None
