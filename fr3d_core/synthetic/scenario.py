"""One sequence of the synthetic world: a town, an ego trajectory, moving agents, sampled at frame times.

Everything is drawn from one ``numpy.random.Generator`` so a (world seed, split, index) triple fixes the
sequence exactly.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fr3d_core.synthetic import boxes as B
from fr3d_core.synthetic.config import EGO_BEHAVIOURS, SplitSpec
from fr3d_core.synthetic.paths import Path, Segment, integrate_speed, speed_profile
from fr3d_core.synthetic.town import RoadGrid, make_town

# Speeds below this are "not moving" for motion masks (issue: pixels of agents faster than 0.2 m/s).
MOVING_SPEED_MPS = 0.2
_SUBSTEPS = 20  # speed integration steps per frame interval


@dataclass
class Agent:
    """A moving object: boxes that follow a path at arc length s(t)."""

    instance: int
    kind_name: str  # "car", "truck" or "pedestrian"
    path: Path
    s: np.ndarray  # (T,) arc length at each frame
    speed: np.ndarray  # (T,) m/s at each frame
    parts: list[tuple]  # (local offset (3,), size (3,), kind, colour) for each box of the agent
    lateral: float = 0.0  # offset to the right of the path, m


@dataclass
class Scenario:
    split: str
    index: int
    behaviour: str
    fps: float
    n_frames: int
    grid: RoadGrid
    static: B.BoxSet
    agents: list[Agent]
    c2w: np.ndarray  # (T, 4, 4) camera-to-world, OpenCV camera axes
    ego_speed: np.ndarray  # (T,)
    meta: dict = field(default_factory=dict)

    @property
    def timestamps_ns(self) -> np.ndarray:
        return np.round(np.arange(self.n_frames) / self.fps * 1e9).astype(np.int64)

    def agent_boxes(self, frame: int) -> B.BoxSet:
        """Boxes of all agents at ``frame``, with their world velocities."""
        out = B.BoxBuilder()
        for ag in self.agents:
            pos, head = ag.path.at(ag.s[frame : frame + 1])
            h = head[0]
            fwd = np.array([np.cos(h), np.sin(h)])
            right = np.array([np.sin(h), -np.cos(h)])
            base = pos[0] + ag.lateral * right
            vel = np.array([*(ag.speed[frame] * fwd), 0.0])
            for off, size, kind, colour in ag.parts:
                xy = base + off[0] * fwd - off[1] * right
                out.add((xy[0], xy[1], off[2] + size[2] / 2), size, h, kind, colour, ag.instance, vel)
        return out.build()

    def boxes(self, frame: int) -> B.BoxSet:
        return B.BoxSet.concat([self.static, self.agent_boxes(frame)])

    def agent_states(self, frame: int) -> list[dict]:
        """Per agent: 3D box (centre, size, yaw) and velocity at ``frame``, for the sequence metadata."""
        states = []
        boxes = self.agent_boxes(frame)
        for ag in self.agents:
            m = boxes.instance == ag.instance
            lo = (boxes.center[m] - boxes.half[m]).min(axis=0)
            hi = (boxes.center[m] + boxes.half[m]).max(axis=0)
            # The agent's parts share its yaw; its extent along its own axes is the union of the parts.
            yaw = float(boxes.yaw[m][0])
            length = max(2 * boxes.half[m][:, 0].max(), 0.0)
            width = 2 * boxes.half[m][:, 1].max()
            states.append(
                {
                    "instance": ag.instance,
                    "class": ag.kind_name,
                    "center": ((lo + hi) / 2).round(4).tolist(),
                    "size": [round(length, 4), round(width, 4), round(float(hi[2] - lo[2]), 4)],
                    "yaw": round(yaw, 6),
                    "velocity": boxes.velocity[m][0].round(4).tolist(),
                    "speed": round(float(ag.speed[frame]), 4),
                    "moving": bool(ag.speed[frame] > MOVING_SPEED_MPS),
                }
            )
        return states


def _camera_c2w(xy: np.ndarray, heading: np.ndarray, z: np.ndarray, pitch: np.ndarray,
                roll: np.ndarray) -> np.ndarray:
    """Camera-to-world (T, 4, 4) in OpenCV camera axes from ground position, heading, pitch and roll."""
    T = len(heading)
    c2w = np.tile(np.eye(4), (T, 1, 1))
    for i in range(T):
        h, p, r = heading[i], pitch[i], roll[i]
        f = np.array([np.cos(h) * np.cos(p), np.sin(h) * np.cos(p), np.sin(p)])
        right = np.array([np.sin(h), -np.cos(h), 0.0])
        down = np.cross(f, right)
        # roll about the forward axis
        right_r = np.cos(r) * right + np.sin(r) * down
        down_r = np.cross(f, right_r)
        c2w[i, :3, 0], c2w[i, :3, 1], c2w[i, :3, 2] = right_r, down_r, f
        c2w[i, :3, 3] = [xy[i, 0], xy[i, 1], z[i]]
    return c2w


def _car_parts(rng, colours, truck=False):
    if truck:
        size = (rng.uniform(7.5, 11.0), rng.uniform(2.3, 2.55), rng.uniform(2.8, 3.4))
        kind = B.TRUCK
    else:
        size = (rng.uniform(3.9, 4.9), rng.uniform(1.7, 1.95), rng.uniform(1.4, 1.7))
        kind = B.CAR
    colour = np.asarray(colours[rng.integers(len(colours))])
    return [(np.zeros(3), np.asarray(size), kind, colour)]


def _pedestrian_parts(rng):
    h = rng.uniform(1.55, 1.9)
    w, d = rng.uniform(0.45, 0.6), rng.uniform(0.3, 0.4)
    legs = h * 0.48
    shirt = rng.uniform(0.1, 0.95, 3)
    trousers = rng.uniform(0.05, 0.35, 3)
    return [
        (np.zeros(3), np.array([d, w * 0.85, legs]), B.PED_LEGS, trousers),
        (np.array([0.0, 0.0, legs]), np.array([d, w, h - legs]), B.PED_TORSO, shirt),
    ]


def split_key(name: str) -> int:
    """The part of a split's name that enters its towns' seed.

    Only the low 31 bits of the little-endian name bytes survive the modulo, i.e. the first four characters:
    splits whose names start alike share their towns index by index (the five ``mixed-*`` splits of the
    teacher-mixed world do). Kept as it is because every rendered world, and the shipped teacher's training
    data, depend on it; a new split needs a name whose first four characters are its own."""
    return int.from_bytes(name.encode()[:8].ljust(8, b"\0"), "little") % (2**31)


def make_scenario(spec: SplitSpec, index: int, seed: int) -> Scenario:
    """Draw sequence ``index`` of split ``spec`` from the world seed."""
    rng = np.random.default_rng([seed, split_key(spec.name), index])
    style = spec.town_style
    T = spec.n_frames
    dt = 1.0 / spec.fps
    t_fine = np.arange((T - 1) * _SUBSTEPS + 1) * (dt / _SUBSTEPS)
    t_frames = t_fine[::_SUBSTEPS]
    duration = t_frames[-1]

    w = np.asarray(spec.behaviour_weights, dtype=float)
    behaviour = EGO_BEHAVIOURS[rng.choice(len(w), p=w / w.sum())]
    block_x = rng.uniform(*style.block_m)
    block_y = rng.uniform(*style.block_m)
    lanes = style.lanes_per_direction
    # the grid is fixed below once the first intersection ahead is placed
    tmp = RoadGrid(block_x, block_y, 0.0, style)

    # --- ego speed and path ------------------------------------------------------------------------
    vmax = spec.max_speed_mps
    if behaviour == "cruise":
        v0 = rng.uniform(5.0, vmax)
        speed = speed_profile("cruise", t_fine, v0, rng)
    elif behaviour == "brake":
        v0 = rng.uniform(6.0, vmax)
        speed = speed_profile("brake", t_fine, v0, rng, t_event=rng.uniform(0.3, 0.5 * duration))
    elif behaviour == "static":
        speed = np.zeros_like(t_fine)
    else:
        v0 = rng.uniform(4.0, 7.5)
        speed = speed_profile("cruise", t_fine, v0, rng)
    speed = np.minimum(speed, vmax)  # the cruise oscillation must not exceed the split's top speed
    s_fine = integrate_speed(speed, dt / _SUBSTEPS)

    ego_lane = lanes - 1 if behaviour == "turn_right" else 0
    o = tmp.lane_offset(ego_lane)
    if behaviour in ("turn_left", "turn_right"):
        radius = rng.uniform(5.5, 8.0) if behaviour == "turn_right" else rng.uniform(9.0, 13.0)
        # Start the arc so that the turn happens inside the sequence.
        arc_start = s_fine[-1] * rng.uniform(0.15, 0.5)
        sign = 1.0 if behaviour == "turn_left" else -1.0
        segments = [Segment(arc_start, 0.0), Segment(radius * np.pi / 2, sign / radius)]
        # Cross road position so that the arc ends in the proper lane of the new road: a left turn ends
        # in the innermost lane of the road heading +y (x = x_cross + offset), a right turn in the
        # outermost lane of the road heading -y (x = x_cross - offset).
        if behaviour == "turn_left":
            x_cross = arc_start + radius - tmp.lane_offset(0)
        else:
            x_cross = arc_start + radius + tmp.lane_offset(lanes - 1)
    else:
        segments = [Segment(max(s_fine[-1], 1.0), 0.0)]
        x_cross = rng.uniform(15.0, 15.0 + block_x)
    grid = RoadGrid(block_x, block_y, x_cross % block_x, style)
    ego_path = Path((0.0, -o), 0.0, segments)

    xy, heading = ego_path.at(s_fine[::_SUBSTEPS])
    ego_speed = speed[::_SUBSTEPS]
    cam = spec.camera
    base_pitch = np.radians(cam.pitch_deg + rng.uniform(-cam.pitch_jitter_deg, cam.pitch_jitter_deg))
    # Small pitch/roll/bounce oscillations grow with speed, like a real suspension.
    sway = np.clip(ego_speed / 10.0, 0, 1)
    ph = rng.uniform(0, 2 * np.pi, 3)
    pitch = base_pitch + np.radians(0.25) * sway * np.sin(2 * np.pi * 0.9 * t_frames + ph[0])
    roll = np.radians(0.3) * sway * np.sin(2 * np.pi * 0.6 * t_frames + ph[1])
    z = cam.mount_height_m + 0.02 * sway * np.sin(2 * np.pi * 1.3 * t_frames + ph[2])
    c2w = _camera_c2w(xy, heading, z, pitch, roll)

    # --- the town around the trajectory ----------------------------------------------------------
    margin = 140.0
    region = (xy[:, 0].min() - 60.0, xy[:, 0].max() + margin, xy[:, 1].min() - margin, xy[:, 1].max() + margin)
    static, inst = make_town(grid, region, rng)

    # --- moving agents -----------------------------------------------------------------------------
    agents: list[Agent] = []
    n_agents = int(rng.integers(spec.n_agents[0], spec.n_agents[1] + 1))
    hr = grid.half_road
    x_int = grid.road_lines_x(8.0, 8.0 + 2 * block_x)[0]  # first intersection ahead of the start
    kinds = rng.choice(["lead", "oncoming", "crossing", "pedestrian", "ped_crossing"], size=n_agents,
                       p=[0.15, 0.3, 0.15, 0.28, 0.12])
    for kind in kinds:
        if kind == "lead":
            gap0, dv = rng.uniform(9.0, 30.0), rng.uniform(-0.4, 2.5)
            v_lead = np.maximum(0.0, speed + dv)
            s_lead = integrate_speed(v_lead, dt / _SUBSTEPS, gap0)
            parts = _car_parts(rng, style.car_colours, truck=rng.random() < 0.15)
            agents.append(Agent(inst, "car", ego_path, s_lead[::_SUBSTEPS], v_lead[::_SUBSTEPS], parts))
        elif kind in ("oncoming", "crossing"):
            prof = rng.choice(["cruise", "cruise", "brake", "start"])
            v0 = rng.uniform(4.0, 13.0)
            v = speed_profile(prof, t_fine, v0, rng)
            lane = int(rng.integers(lanes))
            if kind == "oncoming":
                path = Path((rng.uniform(25.0, 130.0), grid.lane_offset(lane)), np.pi, [])
            else:
                direction = rng.choice([-1.0, 1.0])  # +1: heading +y, coming from -y
                x_lane = x_int + direction * grid.lane_offset(lane)
                path = Path((x_lane, -direction * rng.uniform(15.0, 45.0)), direction * np.pi / 2, [])
            s = integrate_speed(v, dt / _SUBSTEPS)
            parts = _car_parts(rng, style.car_colours, truck=rng.random() < 0.1)
            agents.append(Agent(inst, "car", path, s[::_SUBSTEPS], v[::_SUBSTEPS], parts))
        elif kind == "pedestrian":
            side = rng.choice([-1.0, 1.0])
            y = side * (hr + style.sidewalk_m * rng.uniform(0.35, 0.75))
            head = rng.choice([0.0, np.pi])
            v = speed_profile("cruise", t_fine, rng.uniform(0.9, 1.8), rng)
            path = Path((rng.uniform(3.0, 60.0), y), head, [])
            s = integrate_speed(v, dt / _SUBSTEPS)
            agents.append(Agent(inst, "pedestrian", path, s[::_SUBSTEPS], v[::_SUBSTEPS], _pedestrian_parts(rng)))
        else:  # crossing the road on the crosswalk before the first intersection
            direction = rng.choice([-1.0, 1.0])
            x = x_int - hr - rng.uniform(1.0, 3.0)
            prof = rng.choice(["cruise", "start"])
            v = speed_profile(prof, t_fine, rng.uniform(0.9, 1.6), rng)
            start_y = -direction * (hr + rng.uniform(0.0, 2.0))
            path = Path((x, start_y), direction * np.pi / 2, [])
            s = integrate_speed(v, dt / _SUBSTEPS)
            agents.append(Agent(inst, "pedestrian", path, s[::_SUBSTEPS], v[::_SUBSTEPS], _pedestrian_parts(rng)))
        inst += 1

    return Scenario(
        split=spec.name,
        index=index,
        behaviour=behaviour,
        fps=spec.fps,
        n_frames=T,
        grid=grid,
        static=static,
        agents=agents,
        c2w=c2w,
        ego_speed=ego_speed,
        meta={"block_m": [block_x, block_y], "x_offset": grid.x_offset, "style": style.name},
    )
