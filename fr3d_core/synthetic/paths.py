"""Smooth planar paths (lines and circular arcs) with arc-length parametrisation, and speed profiles.

A path is driven by s(t), the distance travelled at time t; position and heading follow from s.
Headings are angles in the ground plane measured from +x towards +y (world: x, y ground, z up).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Segment:
    length: float
    curvature: float  # 1/m, positive turns left; 0 = straight


class Path:
    """A chain of segments starting at ``start`` (x, y) with ``heading``; extended straight past its end."""

    def __init__(self, start: tuple[float, float], heading: float, segments: list[Segment]):
        self.start = np.asarray(start, dtype=np.float64)
        self.heading0 = float(heading)
        self.segments = list(segments)
        # State at the start of every segment, so evaluation is closed-form per segment.
        self._s0, self._p0, self._h0 = [], [], []
        s, p, h = 0.0, self.start.copy(), self.heading0
        for seg in self.segments:
            self._s0.append(s)
            self._p0.append(p.copy())
            self._h0.append(h)
            p, h = self._advance(p, h, seg.curvature, seg.length)
            s += seg.length
        self.length = s
        self._end = (p, h)

    @staticmethod
    def _advance(p, h, k, ds):
        ds = np.asarray(ds, dtype=np.float64)
        if abs(k) < 1e-12:
            x = p[0] + ds * np.cos(h)
            y = p[1] + ds * np.sin(h)
            return np.stack([x, y], axis=-1), h + 0.0 * ds
        x = p[0] + (np.sin(h + k * ds) - np.sin(h)) / k
        y = p[1] + (np.cos(h) - np.cos(h + k * ds)) / k
        return np.stack([x, y], axis=-1), h + k * ds

    def at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions (N, 2) and headings (N,) at arc lengths s (N,); beyond the ends the path runs straight."""
        s = np.atleast_1d(np.asarray(s, dtype=np.float64))
        pos = np.zeros((len(s), 2))
        head = np.zeros(len(s))
        done = np.zeros(len(s), dtype=bool)
        before = s < 0
        if before.any():
            p, h = self._advance(self.start, self.heading0, 0.0, s[before])
            pos[before], head[before] = p, h
            done |= before
        for seg, s0, p0, h0 in zip(self.segments, self._s0, self._p0, self._h0):
            m = ~done & (s <= s0 + seg.length)
            if m.any():
                p, h = self._advance(p0, h0, seg.curvature, s[m] - s0)
                pos[m], head[m] = p, h
                done |= m
        if (~done).any():
            p_end, h_end = self._end
            p, h = self._advance(p_end, h_end, 0.0, s[~done] - self.length)
            pos[~done], head[~done] = p, h
        return pos, head


def integrate_speed(speed: np.ndarray, dt: float, s0: float = 0.0) -> np.ndarray:
    """Distance travelled at each sample of a speed profile sampled every ``dt`` (trapezoid rule)."""
    inc = 0.5 * (speed[1:] + speed[:-1]) * dt
    return s0 + np.concatenate([[0.0], np.cumsum(inc)])


def smooth_step(x: np.ndarray) -> np.ndarray:
    """C1 ramp from 0 (x<=0) to 1 (x>=1)."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def speed_profile(
    kind: str, t: np.ndarray, v0: float, rng: np.random.Generator, t_event: float | None = None
) -> np.ndarray:
    """Smooth speed curves (m/s) over times t.

    kinds: ``cruise`` (gentle oscillation around v0), ``brake`` (v0, then a smooth stop at ``t_event``),
    ``start`` (stopped, then accelerate from ``t_event``), ``static`` (0).
    """
    if kind == "static":
        return np.zeros_like(t)
    if kind == "cruise":
        amp = rng.uniform(0.0, 0.15) * v0
        period = rng.uniform(3.0, 8.0)
        phase = rng.uniform(0, 2 * np.pi)
        return np.maximum(0.0, v0 + amp * np.sin(2 * np.pi * t / period + phase))
    if kind == "brake":
        te = t_event if t_event is not None else rng.uniform(0.5, 2.0)
        dur = max(1.0, v0 / rng.uniform(2.5, 4.5))  # comfortable to firm deceleration
        return v0 * (1.0 - smooth_step((t - te) / dur))
    if kind == "start":
        te = t_event if t_event is not None else rng.uniform(0.5, 2.0)
        dur = max(1.0, v0 / rng.uniform(1.5, 3.0))
        return v0 * smooth_step((t - te) / dur)
    raise ValueError(f"unknown speed profile {kind!r}")
