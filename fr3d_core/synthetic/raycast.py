"""Render one frame by casting a ray per pixel against the ground plane and the oriented boxes.

Depth is exact by construction: rays go through pixel centres (u, v integer) with direction
K^-1 [u, v, 1], so the ray parameter at a hit *is* the z-depth. Boxes are culled to the view and each
is tested only on the pixels inside its projected bounding rectangle, which keeps a frame at a few
tens of milliseconds on one core.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fr3d_core.synthetic import boxes as B
from fr3d_core.synthetic.config import CameraSpec, TownStyle
from fr3d_core.synthetic.scenario import MOVING_SPEED_MPS
from fr3d_core.synthetic.town import RoadGrid

MAX_DEPTH_M = 200.0  # beyond this a ray counts as sky (no depth)
_NEAR = 0.05
_LIGHT = np.array([0.45, 0.25, 0.86]) / np.linalg.norm([0.45, 0.25, 0.86])


@dataclass
class FrameRender:
    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32 z-depth in metres, 0 where no surface (sky, beyond MAX_DEPTH_M)
    instance: np.ndarray  # (H, W) uint16, 0 = static structure / ground / sky
    moving: np.ndarray  # (H, W) bool, pixels of agents moving faster than MOVING_SPEED_MPS


def _hash(ix: np.ndarray, iy: np.ndarray, salt: int = 0) -> np.ndarray:
    """Deterministic per-cell noise in [0, 1) from integer cell coordinates."""
    h = (ix.astype(np.int64) * 374761393 + iy.astype(np.int64) * 668265263 + salt * 2147483647) & 0xFFFFFFFF
    h = ((h ^ (h >> 13)) * 1274126177) & 0xFFFFFFFF
    h = h ^ (h >> 16)
    return (h & 0xFFFF).astype(np.float32) / 65536.0


def _cells(a: np.ndarray, size: float) -> np.ndarray:
    return np.floor(a / size).astype(np.int64)


def _ground_colour(x: np.ndarray, y: np.ndarray, grid: RoadGrid, style: TownStyle) -> np.ndarray:
    """Road surface, markings, crosswalks, sidewalks and verges as a function of ground position."""
    rx, ry = grid.lateral(x, y)
    hr, sw, lane, lanes = grid.half_road, style.sidewalk_m, style.lane_m, style.lanes_per_direction
    on_x, on_y = np.abs(ry) < hr, np.abs(rx) < hr
    road = on_x | on_y
    walk = ~road & ((np.abs(ry) < hr + sw) | (np.abs(rx) < hr + sw))
    col = np.empty(x.shape + (3,), np.float32)
    col[:] = style.verge
    n_fine = _hash(_cells(x, 0.35), _cells(y, 0.35), 1)
    n_coarse = _hash(_cells(x, 2.0), _cells(y, 2.0), 2)
    col[road] = np.asarray(style.asphalt, np.float32)
    col[walk] = np.asarray(style.sidewalk, np.float32)
    # sidewalk tiles: dark joints every 1.5 m
    joints = walk & ((np.abs(np.mod(x, 1.5)) < 0.06) | (np.abs(np.mod(y, 1.5)) < 0.06))
    col[joints] *= 0.8

    def markings(lat, along, on_this, on_other):
        m = on_this & ~on_other
        centre = m & (np.abs(np.abs(lat) - 0.12) < 0.06)
        edge = m & (np.abs(np.abs(lat) - lanes * lane) < 0.08)
        dash = np.zeros_like(m)
        for k in range(1, lanes):
            dash |= m & (np.abs(np.abs(lat) - k * lane) < 0.07) & (np.mod(along, 9.0) < 3.0)
        return centre, edge | dash

    for lat, along, on_this, on_other, cross_lat in ((ry, x, on_x, on_y, rx), (rx, y, on_y, on_x, ry)):
        centre, white = markings(lat, along, on_this, on_other)
        col[centre] = style.centre_marking
        col[white] = style.marking
        # zebra crossing just outside each intersection, stripes 0.5 m wide
        zebra = on_this & (np.abs(cross_lat) > hr + 0.5) & (np.abs(cross_lat) < hr + 3.5)
        zebra &= np.mod(lat, 1.0) < 0.5
        col[zebra] = style.marking
    shade = (0.82 + 0.22 * n_fine + 0.12 * (n_coarse - 0.5))[..., None]
    return col * shade


def _box_colour(kind, colour, local, half, face_axis, ids):
    """Surface texture of box hits. ``local`` (P, 3) hit points in box coordinates, ``face_axis`` (P,)."""
    col = colour.astype(np.float32).copy()
    height = local[:, 2] + half[:, 2]  # height above the box's bottom
    along = np.where(face_axis == 0, local[:, 1], local[:, 0])  # horizontal coordinate on a side face
    side = face_axis != 2
    n = _hash(_cells(along * 4, 1.0), _cells(height * 4, 1.0), 3) + 0.0 * ids

    bld = kind == B.BUILDING
    win = bld & side & (height > 1.2) & (height < 2 * half[:, 2] - 0.6)
    win &= (np.mod(along, 2.8) > 0.7) & (np.mod(along, 2.8) < 2.1) & (np.mod(height, 3.2) > 1.0)
    win &= np.mod(height, 3.2) < 2.4
    lit = _hash(_cells(along, 2.8) + 7 * ids, _cells(height, 3.2), 4) > 0.8
    col[win] = np.array([0.16, 0.2, 0.26], np.float32)
    col[win & lit] = np.array([0.85, 0.8, 0.55], np.float32)
    col[bld & ~side] *= 0.55  # roofs

    car = (kind == B.CAR) | (kind == B.TRUCK)
    rel = height / (2 * half[:, 2])
    glass = car & side & (rel > 0.55) & (rel < 0.88)
    col[glass] = np.array([0.1, 0.12, 0.15], np.float32)
    col[car & side & (rel < 0.22)] = np.array([0.06, 0.06, 0.06], np.float32)

    canopy = kind == B.CANOPY
    leaves = _hash(_cells(local[:, 0], 0.4) + _cells(local[:, 2], 0.4), _cells(local[:, 1], 0.4), 5)
    col[canopy] *= (0.65 + 0.6 * leaves[canopy])[:, None]
    return col * (0.9 + 0.2 * n)[:, None]


def render_frame(
    boxes: B.BoxSet, c2w: np.ndarray, camera: CameraSpec, grid: RoadGrid, style: TownStyle
) -> FrameRender:
    """Render RGB, z-depth, instance ids and the motion mask of one frame.

    Args:
        boxes: every box in the scene at this frame (static and agents).
        c2w: (4, 4) camera-to-world, OpenCV camera axes.
        camera: image size and intrinsics.
        grid, style: the town's road layout and palette (ground texture, sky).
    """
    H, W = camera.height, camera.width
    fx, fy, cx, cy = camera.intrinsics()
    R, o = c2w[:3, :3], c2w[:3, 3]
    v, u = np.mgrid[0:H, 0:W]
    d_cam = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones((H, W))], axis=-1)  # z = 1: t is z-depth
    d = d_cam @ R.T  # (H, W, 3) world directions

    t = np.full((H, W), np.inf)
    hit = np.full((H, W), -1, np.int64)  # box index, -1 = ground or sky
    face = np.zeros((H, W), np.int64)
    dz = d[..., 2]
    ground = dz < -1e-9
    t[ground] = -o[2] / dz[ground]

    # --- boxes: cull to the view, then slab-test the pixels of each projected rectangle ----------
    pc = (boxes.center - o) @ R  # centres in camera coordinates
    radius = np.linalg.norm(boxes.half, axis=1)
    tan_x, tan_y = (W / 2 + 1) / fx, (H / 2 + 1) / fy
    keep = (pc[:, 2] + radius > _NEAR) & (pc[:, 2] - radius < MAX_DEPTH_M)
    keep &= np.abs(pc[:, 0]) - radius < np.maximum(pc[:, 2], 0) * tan_x + radius
    keep &= np.abs(pc[:, 1]) - radius < np.maximum(pc[:, 2], 0) * tan_y + radius
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
    for i in np.flatnonzero(keep):
        c, h, yaw = boxes.center[i], boxes.half[i], boxes.yaw[i]
        cy_, sy_ = np.cos(yaw), np.sin(yaw)
        Rb = np.array([[cy_, -sy_, 0.0], [sy_, cy_, 0.0], [0.0, 0.0, 1.0]])  # box-to-world rotation
        corners = (c + (signs * h) @ Rb.T - o) @ R  # (8, 3) in camera coordinates
        if np.all(corners[:, 2] > _NEAR):
            us = fx * corners[:, 0] / corners[:, 2] + cx
            vs = fy * corners[:, 1] / corners[:, 2] + cy
            u0, u1 = max(int(np.floor(us.min())), 0), min(int(np.ceil(us.max())) + 1, W)
            v0, v1 = max(int(np.floor(vs.min())), 0), min(int(np.ceil(vs.max())) + 1, H)
            if u0 >= u1 or v0 >= v1:
                continue
        else:
            u0, u1, v0, v1 = 0, W, 0, H
        dl = d[v0:v1, u0:u1] @ Rb  # directions in box coordinates
        ol = (o - c) @ Rb
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / np.where(np.abs(dl) < 1e-12, 1e-12, dl)
            t1 = (-h - ol) * inv
            t2 = (h - ol) * inv
        tnear_axes = np.minimum(t1, t2)
        tmin = tnear_axes.max(axis=-1)
        tmax = np.maximum(t1, t2).min(axis=-1)
        sub_t = t[v0:v1, u0:u1]
        m = (tmax >= tmin) & (tmin > _NEAR) & (tmin < sub_t)
        if m.any():
            sub_t[m] = tmin[m]
            hit[v0:v1, u0:u1][m] = i
            face[v0:v1, u0:u1][m] = tnear_axes.argmax(axis=-1)[m]

    valid = np.isfinite(t) & (t < MAX_DEPTH_M)
    depth = np.where(valid, t, 0.0).astype(np.float32)

    # --- colour ----------------------------------------------------------------------------------
    rgb = np.empty((H, W, 3), np.float32)
    dn = d / np.linalg.norm(d, axis=-1, keepdims=True)
    elev = np.clip(dn[..., 2] / 0.45, 0.0, 1.0)[..., None]
    sky = (1 - elev) * np.asarray(style.sky_horizon, np.float32) + elev * np.asarray(style.sky_top, np.float32)
    rgb[:] = sky
    p = o + np.where(valid, t, 0.0)[..., None] * d  # world hit points
    g = valid & (hit < 0)
    rgb[g] = _ground_colour(p[g][:, 0], p[g][:, 1], grid, style)
    bm = valid & (hit >= 0)
    if bm.any():
        ids = hit[bm]
        yaw = boxes.yaw[ids]
        cyw, syw = np.cos(yaw), np.sin(yaw)
        rel = p[bm] - boxes.center[ids]
        local = np.stack([cyw * rel[:, 0] + syw * rel[:, 1], -syw * rel[:, 0] + cyw * rel[:, 1], rel[:, 2]], -1)
        fa = face[bm]
        base = _box_colour(boxes.kind[ids], boxes.colour[ids], local, boxes.half[ids], fa, ids)
        # Lambert shading with the face normal (in world coordinates) and ambient light.
        sign = np.sign(local[np.arange(len(fa)), fa])
        n_local = np.zeros((len(fa), 3))
        n_local[np.arange(len(fa)), fa] = sign
        n_world = np.stack([cyw * n_local[:, 0] - syw * n_local[:, 1], syw * n_local[:, 0] + cyw * n_local[:, 1],
                            n_local[:, 2]], -1)
        lam = np.clip(n_world @ _LIGHT, 0.0, 1.0)
        rgb[bm] = base * (0.5 + 0.55 * lam)[:, None]
    # Ground gets the same light model with normal +z.
    rgb[g] *= 0.5 + 0.55 * _LIGHT[2]
    # Aerial perspective: distant surfaces fade towards the horizon colour.
    fog = (1.0 - np.exp(-np.where(valid, t, 0.0) / 350.0))[..., None]
    rgb = np.where(valid[..., None], (1 - fog) * rgb + fog * np.asarray(style.sky_horizon, np.float32), rgb)

    instance = np.zeros((H, W), np.uint16)
    moving = np.zeros((H, W), bool)
    if bm.any():
        instance[bm] = boxes.instance[hit[bm]]
        speed = np.linalg.norm(boxes.velocity[hit[bm]], axis=1)
        moving[bm] = (boxes.instance[hit[bm]] > 0) & (speed > MOVING_SPEED_MPS)
    return FrameRender(
        rgb=np.clip(rgb * 255.0 + 0.5, 0, 255).astype(np.uint8), depth=depth, instance=instance, moving=moving
    )
