"""Typed settings of the synthetic driving world and its split presets."""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass, field


@dataclass(frozen=True)
class CameraSpec:
    """Pinhole camera on the ego vehicle, looking forward."""

    width: int = 224  # 512x336 aspect at reduced size; 14x9 patches of 16 px
    height: int = 144
    hfov_deg: float = 70.0  # horizontal field of view
    mount_height_m: float = 1.5
    pitch_deg: float = 0.0  # mean pitch (positive looks up); per sequence jittered by +-pitch_jitter_deg
    pitch_jitter_deg: float = 1.5

    def __post_init__(self):
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"camera size must be positive, got {self.width}x{self.height}")
        if not 10.0 < self.hfov_deg < 170.0:
            raise ValueError(f"hfov_deg must be in (10, 170), got {self.hfov_deg}")

    @property
    def focal(self) -> float:
        return (self.width / 2.0) / math.tan(math.radians(self.hfov_deg) / 2.0)

    def intrinsics(self) -> tuple[float, float, float, float]:
        """(fx, fy, cx, cy) with square pixels and the principal point at the image centre."""
        return self.focal, self.focal, (self.width - 1) / 2.0, (self.height - 1) / 2.0


@dataclass(frozen=True)
class TownStyle:
    """Look and layout of a town. Colours are RGB in [0, 1]."""

    name: str = "suburb"
    block_m: tuple[float, float] = (60.0, 90.0)  # distance between road centre lines
    lanes_per_direction: int = 1
    lane_m: float = 3.5
    parking_m: float = 2.4  # parking strip between the outer lane and the kerb
    sidewalk_m: float = 3.0
    building_height_m: tuple[float, float] = (5.0, 22.0)
    building_width_m: tuple[float, float] = (8.0, 24.0)
    building_depth_m: tuple[float, float] = (8.0, 18.0)
    tree_every_m: float = 18.0  # mean spacing along sidewalks (0 = none)
    pole_every_m: float = 25.0
    parked_car_prob: float = 0.45  # per parking slot
    sky_top: tuple[float, float, float] = (0.35, 0.55, 0.85)
    sky_horizon: tuple[float, float, float] = (0.75, 0.82, 0.92)
    asphalt: tuple[float, float, float] = (0.30, 0.30, 0.32)
    sidewalk: tuple[float, float, float] = (0.62, 0.60, 0.57)
    verge: tuple[float, float, float] = (0.33, 0.45, 0.22)
    marking: tuple[float, float, float] = (0.92, 0.92, 0.88)
    centre_marking: tuple[float, float, float] = (0.90, 0.75, 0.20)
    facades: tuple[tuple[float, float, float], ...] = (
        (0.72, 0.62, 0.52),
        (0.80, 0.78, 0.72),
        (0.55, 0.35, 0.28),
        (0.60, 0.64, 0.68),
        (0.85, 0.80, 0.60),
    )
    car_colours: tuple[tuple[float, float, float], ...] = (
        (0.75, 0.10, 0.10),
        (0.10, 0.25, 0.65),
        (0.90, 0.90, 0.90),
        (0.15, 0.15, 0.15),
        (0.55, 0.57, 0.60),
        (0.20, 0.50, 0.25),
    )
    foliage: tuple[float, float, float] = (0.20, 0.42, 0.15)


# A second style for the zero-shot 12 Hz split: denser, taller downtown, wider roads, other palette.
DOWNTOWN = TownStyle(
    name="downtown",
    block_m=(80.0, 110.0),
    lanes_per_direction=2,
    building_height_m=(12.0, 45.0),
    building_width_m=(12.0, 30.0),
    tree_every_m=30.0,
    pole_every_m=18.0,
    parked_car_prob=0.6,
    sky_top=(0.50, 0.55, 0.62),
    sky_horizon=(0.80, 0.80, 0.80),
    asphalt=(0.22, 0.22, 0.23),
    sidewalk=(0.50, 0.50, 0.52),
    verge=(0.40, 0.40, 0.38),
    facades=((0.45, 0.50, 0.58), (0.70, 0.70, 0.72), (0.35, 0.35, 0.38), (0.62, 0.55, 0.45)),
    car_colours=((0.95, 0.80, 0.10), (0.10, 0.10, 0.10), (0.85, 0.85, 0.88), (0.45, 0.10, 0.45)),
    foliage=(0.25, 0.35, 0.20),
)

# A third palette for the zero-shot wide split: warm evening light, same layout rules as the suburb.
EVENING = TownStyle(
    name="evening",
    sky_top=(0.30, 0.30, 0.55),
    sky_horizon=(0.95, 0.65, 0.45),
    asphalt=(0.35, 0.30, 0.30),
    sidewalk=(0.70, 0.58, 0.50),
    verge=(0.45, 0.40, 0.20),
    facades=((0.85, 0.55, 0.40), (0.70, 0.60, 0.70), (0.90, 0.75, 0.55), (0.50, 0.45, 0.50)),
    car_colours=((0.20, 0.60, 0.70), (0.80, 0.40, 0.10), (0.95, 0.95, 0.85), (0.30, 0.20, 0.20)),
    foliage=(0.35, 0.40, 0.12),
)

STYLES = {s.name: s for s in (TownStyle(), DOWNTOWN, EVENING)}

# Ego behaviours and their default mix; "static" sequences have a fixed camera (disentanglement analysis).
EGO_BEHAVIOURS = ("cruise", "turn_left", "turn_right", "brake", "static")


@dataclass(frozen=True)
class SplitSpec:
    """One split of the synthetic world."""

    name: str
    n_sequences: int
    n_frames: int = 40
    fps: float = 10.0
    style: str = "suburb"
    camera: CameraSpec = field(default_factory=CameraSpec)
    # relative weights of EGO_BEHAVIOURS
    behaviour_weights: tuple[float, ...] = (0.35, 0.15, 0.15, 0.2, 0.15)
    max_speed_mps: float = 15.0
    n_agents: tuple[int, int] = (6, 12)  # moving agents per sequence (cars and pedestrians)

    def __post_init__(self):
        if self.style not in STYLES:
            raise ValueError(f"unknown style {self.style!r}; known: {sorted(STYLES)}")
        if len(self.behaviour_weights) != len(EGO_BEHAVIOURS):
            raise ValueError(f"behaviour_weights needs {len(EGO_BEHAVIOURS)} entries")
        if self.n_sequences < 0 or self.n_frames < 2 or self.fps <= 0:
            raise ValueError(f"bad split sizes for {self.name}: {self.n_sequences} x {self.n_frames} @ {self.fps}")

    @property
    def town_style(self) -> TownStyle:
        return STYLES[self.style]


@dataclass(frozen=True)
class WorldConfig:
    """The whole synthetic dataset: a seed and its splits."""

    seed: int = 0
    splits: tuple[SplitSpec, ...] = ()

    def split(self, name: str) -> SplitSpec:
        for s in self.splits:
            if s.name == name:
                return s
        raise KeyError(f"no split {name!r}; have {[s.name for s in self.splits]}")

    def to_dict(self) -> dict:
        return asdict(self)

    def split_hash(self, name: str) -> str:
        """Content hash of what determines one split's files (seed + split settings)."""
        blob = json.dumps({"seed": self.seed, "split": asdict(self.split(name))}, sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]


def default_world(scale: float = 1.0, seed: int = 0) -> WorldConfig:
    """The embedded default: train / val and two zero-shot splits with a deliberate domain shift.

    ``scale`` multiplies the number of sequences (``make demo`` uses 1.0; tests use tiny values).
    """

    def n(k: int) -> int:
        return max(1, round(k * scale))

    wide = CameraSpec(width=320, height=96, hfov_deg=85.0, pitch_deg=0.5)
    return WorldConfig(
        seed=seed,
        splits=(
            SplitSpec("train", n(32), n_frames=40),
            SplitSpec("val", n(8), n_frames=40),
            SplitSpec("zs-wide", n(8), n_frames=40, style="evening", camera=wide),
            SplitSpec("zs-12hz", n(8), n_frames=48, fps=12.0, style="downtown"),
        ),
    )


def full_world(scale: float = 1.0, seed: int = 0) -> WorldConfig:
    """The reproduction-scale world: the default world's splits exactly (same seed, same settings, so every
    number stays comparable with the demo's and a render into the same folder keeps them), plus ``extra-train``,
    224 more training sequences of 40 frames at 10 Hz in towns of their own: 256 training sequences with
    ``train``, 8x the default's. Students train on both (``--train synthetic/train synthetic/extra-train``)."""
    extra = SplitSpec("extra-train", max(1, round(224 * scale)), n_frames=40)
    return WorldConfig(seed=seed, splits=(*default_world(scale, seed).splits, extra))


def teacher_world(scale: float = 1.0, seed: int = 1000) -> WorldConfig:
    """Many short sequences in many towns, for training the small teacher (towns matter more than frames)."""
    return WorldConfig(seed=seed, splits=(SplitSpec("teacher-train", max(1, round(240 * scale)), n_frames=16),))


def teacher_mixed_world(scale: float = 1.0, seed: int = 2000) -> WorldConfig:
    """Towns seen through other cameras, palettes and a 12 Hz clock, for fine-tuning the small teacher towards
    CUT3R's premise: a reconstruction model trained on many cameras. Students still train on the default
    camera only (``train``), so ``zs-wide`` and ``zs-12hz`` stay zero-shot for them; their towns are never
    drawn here (splits seed their towns by name)."""

    def n(k: int) -> int:
        return max(1, round(k * scale))

    wide = CameraSpec(width=320, height=96, hfov_deg=85.0, pitch_deg=0.5)
    mid = CameraSpec(width=256, height=128, hfov_deg=78.0)
    narrow = CameraSpec(width=224, height=144, hfov_deg=60.0)
    return WorldConfig(
        seed=seed,
        splits=(
            SplitSpec("mixed-wide-evening", n(40), n_frames=16, style="evening", camera=wide),
            SplitSpec("mixed-wide-downtown", n(40), n_frames=16, style="downtown", camera=wide),
            SplitSpec("mixed-mid-suburb", n(40), n_frames=16, camera=mid),
            SplitSpec("mixed-evening", n(40), n_frames=16, style="evening"),
            SplitSpec("mixed-downtown-12hz", n(40), n_frames=16, fps=12.0, style="downtown", camera=narrow),
        ),
    )


def teacher_motion_world(scale: float = 1.0, seed: int = 3000) -> WorldConfig:
    """Pose supervision in volume for the teacher's motion curriculum (``pipeline.stages.teacher_motion``): many towns
    of 40-frame sequences, long enough for the recurrent stage's windows and for strides up to 4, mostly through
    the default camera, a share through the wide one and at 12 Hz, so the frame index and one camera's optics
    cannot stand in for the motion. Its towns are its own (splits seed their towns by name)."""

    def n(k: int) -> int:
        return max(1, round(k * scale))

    wide = CameraSpec(width=320, height=96, hfov_deg=85.0, pitch_deg=0.5)
    narrow = CameraSpec(width=224, height=144, hfov_deg=60.0)
    return WorldConfig(
        seed=seed,
        splits=(
            SplitSpec("motion-train", n(400), n_frames=40),
            SplitSpec("motion-wide", n(48), n_frames=40, style="evening", camera=wide),
            SplitSpec("motion-12hz", n(48), n_frames=48, fps=12.0, style="downtown", camera=narrow),
        ),
    )


def tiny_world(scale: float = 1.0, seed: int = 7) -> WorldConfig:
    """A few short sequences of every split, for tests and smoke runs (seconds to render)."""
    n = max(1, round(2 * scale))
    wide = CameraSpec(width=320, height=96, hfov_deg=85.0, pitch_deg=0.5)
    return WorldConfig(
        seed=seed,
        splits=(
            SplitSpec("train", n, n_frames=12),
            SplitSpec("val", 1, n_frames=12),
            SplitSpec("zs-wide", 1, n_frames=12, style="evening", camera=wide),
            SplitSpec("zs-12hz", 1, n_frames=14, fps=12.0, style="downtown"),
        ),
    )
