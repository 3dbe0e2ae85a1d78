"""The OpenCV radial-tangential lens model (k1, k2, p1, p2, k3) on normalised image coordinates.

Waymo images are stored distorted; the adapters keep them so (no resampling of JPEGs) and apply this
model when they project LiDAR points or boxes into the image. Normalised coordinates are
``(x / z, y / z)`` in OpenCV camera axes; pixel = ``f * distorted + c``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Waymo's camera model rejects points whose radial factor leaves [0.8, 1.2]: beyond that the polynomial
# is no longer trustworthy (it can fold back and land far-away points inside the image).
MIN_RADIAL_FACTOR = 0.8
MAX_RADIAL_FACTOR = 1.2


@dataclass(frozen=True)
class RadialTangential:
    """Distortion coefficients in OpenCV order."""

    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    k3: float = 0.0

    def is_zero(self) -> bool:
        return not any((self.k1, self.k2, self.p1, self.p2, self.k3))

    def as_dict(self) -> dict:
        return {
            "model": "opencv_radtan5",
            "k1": self.k1,
            "k2": self.k2,
            "p1": self.p1,
            "p2": self.p2,
            "k3": self.k3,
        }


def distort(x: np.ndarray, y: np.ndarray, d: RadialTangential) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Distorted normalised coordinates of undistorted ones, plus a validity mask.

    Returns:
        (xd, yd, valid): arrays shaped like ``x``; ``valid`` is False where the radial factor is outside
        [MIN_RADIAL_FACTOR, MAX_RADIAL_FACTOR].
    """
    r2 = x * x + y * y
    radial = 1.0 + r2 * (d.k1 + r2 * (d.k2 + r2 * d.k3))
    xd = x * radial + 2.0 * d.p1 * x * y + d.p2 * (r2 + 2.0 * x * x)
    yd = y * radial + d.p1 * (r2 + 2.0 * y * y) + 2.0 * d.p2 * x * y
    valid = (radial >= MIN_RADIAL_FACTOR) & (radial <= MAX_RADIAL_FACTOR)
    return xd, yd, valid


def undistort(xd: np.ndarray, yd: np.ndarray, d: RadialTangential, iterations: int = 20):
    """Undistorted normalised coordinates of distorted ones by fixed-point iteration (as OpenCV and the
    Waymo camera model do); accurate to far below a pixel inside the image for real lenses."""
    x, y = np.array(xd, dtype=np.float64), np.array(yd, dtype=np.float64)
    for _ in range(iterations):
        r2 = x * x + y * y
        radial = 1.0 + r2 * (d.k1 + r2 * (d.k2 + r2 * d.k3))
        dx = 2.0 * d.p1 * x * y + d.p2 * (r2 + 2.0 * x * x)
        dy = d.p1 * (r2 + 2.0 * y * y) + 2.0 * d.p2 * x * y
        x = (xd - dx) / radial
        y = (yd - dy) / radial
    return x, y
