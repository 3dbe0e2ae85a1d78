"""The rollout protocol's clock: horizons in seconds -> rollout steps, frames per step, evaluation window starts.

Horizons are given in seconds and mapped to frames by each sequence's own timestamps, so one spec serves
10 Hz and 12 Hz data; indoor data without meaningful timing uses frame counts (``"frames:1,3,5"``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# The paper's horizons: 10 Hz driving (Waymo / KITTI), 12 Hz (nuScenes-style), indoor frames.
HORIZONS_10HZ = (0.2, 0.6, 1.0, 2.0)
HORIZONS_12HZ = (0.75, 1.25, 2.5)
HORIZONS_INDOOR = "frames:1,3,5"


@dataclass(frozen=True)
class Horizon:
    label: str  # "1.0s" or "t+3"
    steps: int  # forecast steps after the last context frame
    seconds: float | None  # nominal seconds (None for frame horizons)


def frame_interval_s(timestamps_ns: np.ndarray) -> float:
    """Median spacing of a sequence's timestamps, seconds."""
    ts = np.asarray(timestamps_ns, dtype=np.int64)
    if len(ts) < 2:
        raise ValueError("need two timestamps to know the frame rate")
    dt = float(np.median(np.diff(ts))) / 1e9
    if dt <= 0:
        raise ValueError(f"timestamps do not increase (median step {dt} s)")
    return dt


def horizon_steps(spec, timestamps_ns: np.ndarray, stride: int = 1) -> list[Horizon]:
    """Map a horizon spec to rollout steps for a sequence.

    Args:
        spec: seconds (a sequence of floats, e.g. (0.2, 1.0)) or ``"frames:1,3,5"`` (steps).
        timestamps_ns: the sequence's timestamps (its frame rate decides seconds -> steps).
        stride: frames per rollout step.

    Returns:
        Horizons in the given order; seconds become round(seconds / (stride x frame interval)) steps (>= 1).
    """
    if isinstance(spec, str):
        if not spec.startswith("frames:"):
            raise ValueError(f"horizon spec {spec!r}: use seconds or 'frames:1,3,5'")
        return [Horizon(f"t+{int(k)}", int(k), None) for k in spec.split(":", 1)[1].split(",")]
    step = frame_interval_s(timestamps_ns) * stride
    # int(): a numpy horizon value rounds to a numpy float, not an int
    return [Horizon(f"{s:g}s", max(1, int(round(s / step))), float(s)) for s in spec]  # noqa: RUF046


def choose_stride(step_s: float | None, timestamps_ns: np.ndarray, spec=None, max_stride: int = 8) -> int:
    """Frames per rollout step for a sequence: the stride whose step is closest to the student's trained
    step ``step_s``, preferring strides on which every horizon in seconds is a whole number of steps.

    This is the paper's protocol: trained at 0.2 s per step (Waymo 10 Hz, stride 2), evaluated on KITTI at
    stride 2 and on nuScenes (12 Hz) at stride 3 (0.25 s: 0.75 / 1.25 / 2.5 s = 3 / 5 / 10 steps).
    """
    if not step_s or isinstance(spec, str):
        return 1
    dt = frame_interval_s(timestamps_ns)
    spec = spec or default_horizons(timestamps_ns)

    def whole(s: int) -> bool:
        return all(abs(h / (s * dt) - round(h / (s * dt))) < 1e-3 for h in spec)

    candidates = range(1, max_stride + 1)
    return min(candidates, key=lambda s: (not whole(s), abs(s * dt - step_s)))


def default_horizons(timestamps_ns: np.ndarray):
    """The paper's horizons for a sequence's frame rate: 12 Hz-like -> 0.75/1.25/2.5 s, else 0.2/0.6/1.0/2.0 s."""
    hz = 1.0 / frame_interval_s(timestamps_ns)
    return HORIZONS_12HZ if abs(hz - 12.0) < 1.5 else HORIZONS_10HZ



def eval_window_starts(length: int, context: int, max_steps: int, every: int, stride: int = 1) -> list[int]:
    """First context frames of the evaluation windows of a sequence of ``length`` frames: every
    ``every``-th start whose context and longest horizon fit, ``stride`` frames per step."""
    last = length - ((context - 1 + max_steps) * stride + 1)
    return list(range(0, last + 1, max(1, every))) if last >= 0 else []
