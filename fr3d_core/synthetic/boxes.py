"""Oriented boxes (rotated about the vertical axis): the only solid primitive of the synthetic world."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Box kinds (the ground plane and the sky are not boxes).
BUILDING, CAR, POLE, TRUNK, CANOPY, PED_LEGS, PED_TORSO, TRUCK = range(1, 9)
KIND_NAMES = {
    BUILDING: "building",
    CAR: "car",
    POLE: "pole",
    TRUNK: "trunk",
    CANOPY: "canopy",
    PED_LEGS: "pedestrian",
    PED_TORSO: "pedestrian",
    TRUCK: "truck",
}


@dataclass
class BoxSet:
    """N boxes in world coordinates (x, y on the ground, z up).

    Attributes:
        center: (N, 3) box centres, m.
        half: (N, 3) half extents along the box's local x (length), y (width), z (height), m.
        yaw: (N,) rotation about +z, rad.
        kind: (N,) int, one of the kind constants above.
        colour: (N, 3) base RGB in [0, 1].
        instance: (N,) int, 0 for static structure; agents and parked cars have ids >= 1
            (a pedestrian's two boxes share one id).
        velocity: (N, 3) m/s in world coordinates.
    """

    center: np.ndarray
    half: np.ndarray
    yaw: np.ndarray
    kind: np.ndarray
    colour: np.ndarray
    instance: np.ndarray
    velocity: np.ndarray

    @staticmethod
    def empty() -> "BoxSet":
        return BoxSet(
            np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0, int), np.zeros((0, 3)),
            np.zeros(0, int), np.zeros((0, 3)),
        )

    def __len__(self) -> int:
        return len(self.yaw)

    @staticmethod
    def concat(sets: list["BoxSet"]) -> "BoxSet":
        sets = [s for s in sets if len(s)]
        if not sets:
            return BoxSet.empty()
        return BoxSet(*(np.concatenate([getattr(s, f) for s in sets]) for f in BoxSet.__dataclass_fields__))


class BoxBuilder:
    """Accumulates boxes one by one (generation code reads better that way), then freezes a BoxSet."""

    def __init__(self):
        self.rows: list[tuple] = []

    def add(self, center, size, yaw, kind, colour, instance=0, velocity=(0.0, 0.0, 0.0)):
        """Add a box from its centre and full size (length, width, height)."""
        self.rows.append((center, np.asarray(size) / 2.0, yaw, kind, colour, instance, velocity))

    def add_on_ground(self, x, y, size, yaw, kind, colour, instance=0, z0=0.0, velocity=(0.0, 0.0, 0.0)):
        """Add a box whose bottom face sits at height z0."""
        self.add((x, y, z0 + size[2] / 2.0), size, yaw, kind, colour, instance, velocity)

    def build(self) -> BoxSet:
        if not self.rows:
            return BoxSet.empty()
        cols = list(zip(*self.rows))
        return BoxSet(
            center=np.asarray(cols[0], dtype=np.float64).reshape(-1, 3),
            half=np.asarray(cols[1], dtype=np.float64).reshape(-1, 3),
            yaw=np.asarray(cols[2], dtype=np.float64),
            kind=np.asarray(cols[3], dtype=np.int64),
            colour=np.asarray(cols[4], dtype=np.float64).reshape(-1, 3),
            instance=np.asarray(cols[5], dtype=np.int64),
            velocity=np.asarray(cols[6], dtype=np.float64).reshape(-1, 3),
        )
