"""Town layout: a grid of roads with lanes, kerbside parking and sidewalks, and the static boxes on it.

Roads run along x at y = j * block_y and along y at x = x_offset + i * block_x. Blocks between them hold
buildings on their perimeter; sidewalks carry trees and street-light poles; parking strips parked cars.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fr3d_core.synthetic import boxes as B
from fr3d_core.synthetic.config import TownStyle


@dataclass(frozen=True)
class RoadGrid:
    block_x: float
    block_y: float
    x_offset: float
    style: TownStyle

    @property
    def half_road(self) -> float:
        """Half width of a road, kerb to kerb."""
        s = self.style
        return s.lanes_per_direction * s.lane_m + s.parking_m

    @property
    def kerb_to_building(self) -> float:
        return self.half_road + self.style.sidewalk_m

    def lane_offset(self, lane: int) -> float:
        """Lateral offset (to the right of the driving direction) of lane ``lane`` (0 = next to centre)."""
        return (lane + 0.5) * self.style.lane_m

    def road_lines_x(self, lo: float, hi: float) -> np.ndarray:
        """x of the roads running along y, within [lo, hi]."""
        i0 = np.floor((lo - self.x_offset) / self.block_x)
        i1 = np.ceil((hi - self.x_offset) / self.block_x)
        return self.x_offset + np.arange(i0, i1 + 1) * self.block_x

    def road_lines_y(self, lo: float, hi: float) -> np.ndarray:
        j0 = np.floor(lo / self.block_y)
        j1 = np.ceil(hi / self.block_y)
        return np.arange(j0, j1 + 1) * self.block_y

    def lateral(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Signed distance to the nearest road centre line along x (ry) and along y (rx)."""
        ry = y - self.block_y * np.round(y / self.block_y)
        rx = (x - self.x_offset) - self.block_x * np.round((x - self.x_offset) / self.block_x)
        return rx, ry


def make_town(grid: RoadGrid, region: tuple[float, float, float, float], rng: np.random.Generator,
              first_instance: int = 1) -> tuple[B.BoxSet, int]:
    """Static boxes of the town inside ``region`` = (xmin, xmax, ymin, ymax).

    Returns the boxes and the next free instance id (parked cars get instance ids).
    """
    s = grid.style
    out = B.BoxBuilder()
    inst = first_instance
    xmin, xmax, ymin, ymax = region
    xs = grid.road_lines_x(xmin, xmax)
    ys = grid.road_lines_y(ymin, ymax)
    k = grid.kerb_to_building
    hr = grid.half_road

    # --- buildings on the perimeter of each block -------------------------------------------------
    for x0, x1 in zip(xs[:-1], xs[1:]):
        for y0, y1 in zip(ys[:-1], ys[1:]):
            bx0, bx1, by0, by1 = x0 + k, x1 - k, y0 + k, y1 - k
            if bx1 - bx0 < 6 or by1 - by0 < 6:
                continue
            # Four sides: walk along each, placing buildings with random widths, setbacks and gaps.
            for side in range(4):
                if side in (0, 1):  # along x, facing -y (side 0) or +y (side 1)
                    a0, a1 = bx0, bx1
                else:
                    a0, a1 = by0, by1
                a = a0 + rng.uniform(0, 3)
                while a < a1 - 4:
                    w = min(rng.uniform(*s.building_width_m), a1 - a)
                    d = min(rng.uniform(*s.building_depth_m), (by1 - by0 if side < 2 else bx1 - bx0) / 2)
                    h = rng.uniform(*s.building_height_m)
                    setback = rng.uniform(0.0, 2.5)
                    colour = np.asarray(s.facades[rng.integers(len(s.facades))]) * rng.uniform(0.85, 1.1)
                    colour = np.clip(colour, 0, 1)
                    c = a + w / 2
                    if side == 0:
                        out.add_on_ground(c, by0 + setback + d / 2, (w, d, h), 0.0, B.BUILDING, colour)
                    elif side == 1:
                        out.add_on_ground(c, by1 - setback - d / 2, (w, d, h), 0.0, B.BUILDING, colour)
                    elif side == 2:
                        out.add_on_ground(bx0 + setback + d / 2, c, (d, w, h), 0.0, B.BUILDING, colour)
                    else:
                        out.add_on_ground(bx1 - setback - d / 2, c, (d, w, h), 0.0, B.BUILDING, colour)
                    a += w + rng.uniform(0.0, 4.0)

    # --- along every road: sidewalk furniture and parked cars ------------------------------------
    def along_roads():
        """(fixed coordinate, axis, lo, hi) for each road inside the region; axis 0 = road along x."""
        for y in ys:
            yield y, 0, xmin, xmax
        for x in xs:
            yield x, 1, ymin, ymax

    cross = {0: xs, 1: ys}
    for fixed, axis, lo, hi in along_roads():
        crossings = cross[axis]
        for side in (-1.0, 1.0):
            # Both helpers are called only within this iteration, so the loop variables they read are current.

            def place(a, lat):
                return (a, fixed + side * lat) if axis == 0 else (fixed + side * lat, a)  # noqa: B023

            def near_crossing(a, margin):
                return np.min(np.abs(crossings - a)) < k + margin  # noqa: B023

            yaw_road = 0.0 if axis == 0 else np.pi / 2
            # trees
            if s.tree_every_m > 0:
                a = lo + rng.uniform(0, s.tree_every_m)
                while a < hi:
                    if not near_crossing(a, 2.0):
                        x, y = place(a, hr + 0.9)
                        th = rng.uniform(2.0, 3.2)
                        out.add_on_ground(x, y, (0.35, 0.35, th), 0.0, B.TRUNK, (0.36, 0.25, 0.15))
                        cs = rng.uniform(2.2, 3.6)
                        fol = np.clip(np.asarray(s.foliage) * rng.uniform(0.8, 1.2), 0, 1)
                        out.add_on_ground(x, y, (cs, cs, rng.uniform(2.0, 3.5)), rng.uniform(0, np.pi / 2),
                                          B.CANOPY, fol, z0=th)
                    a += s.tree_every_m * rng.uniform(0.6, 1.4)
            # street lights
            if s.pole_every_m > 0:
                a = lo + rng.uniform(0, s.pole_every_m)
                while a < hi:
                    if not near_crossing(a, 0.5):
                        x, y = place(a, hr + 0.4)
                        out.add_on_ground(x, y, (0.22, 0.22, rng.uniform(5.5, 7.5)), 0.0, B.POLE, (0.45, 0.45, 0.48))
                    a += s.pole_every_m * rng.uniform(0.8, 1.2)
            # parked cars in the parking strip, facing the direction of traffic on that side
            a = lo
            while a < hi:
                slot = rng.uniform(5.8, 7.0)
                if rng.random() < s.parked_car_prob and not near_crossing(a + slot / 2, 4.0):
                    length, width, height = rng.uniform(3.9, 4.8), rng.uniform(1.7, 1.95), rng.uniform(1.4, 1.65)
                    x, y = place(a + slot / 2, hr - s.parking_m / 2)
                    colour = np.asarray(s.car_colours[rng.integers(len(s.car_colours))])
                    # Right-hand traffic: on a road along x the -y side drives +x; along y the +x side drives +y.
                    with_traffic = (side < 0) if axis == 0 else (side > 0)
                    yaw = yaw_road + (0.0 if with_traffic else np.pi) + rng.normal(0, 0.03)
                    out.add_on_ground(x, y, (length, width, height), yaw, B.CAR, colour, instance=inst)
                    inst += 1
                a += slot
    return out.build(), inst
