"""The synthetic world's ground truth is geometrically exact and its motion masks mean what they say."""

from __future__ import annotations

import numpy as np
import pytest

from fr3d_core import rigid
from fr3d_core.geometry import intrinsics_matrix, project, unproject
from fr3d_core.synthetic import make_scenario, render_frame
from fr3d_core.synthetic.config import tiny_world
from pipeline.data import images
from pipeline.infra.atomic import read_json


def _bilinear(img, uv):
    """Bilinear sample of img (H, W) at float pixel coordinates uv (N, 2)."""
    u, v = uv[:, 0], uv[:, 1]
    u0, v0 = np.floor(u).astype(int), np.floor(v).astype(int)
    a, b = u - u0, v - v0
    return ((1 - a) * (1 - b) * img[v0, u0] + a * (1 - b) * img[v0, u0 + 1]
            + (1 - a) * b * img[v0 + 1, u0] + a * b * img[v0 + 1, u0 + 1])


def _smooth_static_neighbourhood(depth, static, uv):
    """True where the 2x2 neighbourhood of uv is valid, static and free of depth edges."""
    H, W = depth.shape
    u0, v0 = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
    inside = (u0 >= 0) & (v0 >= 0) & (u0 < W - 1) & (v0 < H - 1)
    u0, v0 = np.where(inside, u0, 0), np.where(inside, v0, 0)
    corners = np.stack([depth[v0, u0], depth[v0, u0 + 1], depth[v0 + 1, u0], depth[v0 + 1, u0 + 1]])
    stat = np.stack([static[v0, u0], static[v0, u0 + 1], static[v0 + 1, u0], static[v0 + 1, u0 + 1]])
    ok = inside & (corners > 0).all(0) & stat.all(0)
    ok &= (corners.max(0) - corners.min(0)) < 0.03 * corners.min(0).clip(1e-6)
    return ok


@pytest.mark.parametrize("split", ["train", "zs-wide", "zs-12hz"])
def test_static_pixels_reproject_exactly(tiny_world_dir, split):
    """Unproject frame t, move with the poses into t+1: agrees with t+1's stored depth on static pixels."""
    world = tiny_world()
    seq_dir = tiny_world_dir / split / "seq_0000"
    meta = read_json(seq_dir / "meta.json")
    k = meta["intrinsics"]
    K = intrinsics_matrix(k["fx"], k["fy"], k["cx"], k["cy"])
    c2w = np.asarray(meta["cam_to_world"]).reshape(-1, 4, 4)
    checked = 0
    for t in range(0, len(c2w) - 1, 3):
        d0 = images.read_depth(seq_dir / "depth" / f"frame_{t:04d}.png").astype(np.float64)
        d1 = images.read_depth(seq_dir / "depth" / f"frame_{t + 1:04d}.png").astype(np.float64)
        s0 = ~images.read_mask(seq_dir / "motion" / f"frame_{t:04d}.png")
        s0 &= images.read_instances(seq_dir / "instance" / f"frame_{t:04d}.png") == 0
        s1 = images.read_instances(seq_dir / "instance" / f"frame_{t + 1:04d}.png") == 0
        pts = unproject(d0, K)[(d0 > 0) & (d0 < 80) & s0]
        world_pts = rigid.apply(c2w[t], pts)
        uv1, z1 = project(rigid.apply(rigid.invert(c2w[t + 1]), world_pts), K)
        ok = (z1 > 0.5) & _smooth_static_neighbourhood(d1, s1, uv1)
        # Inverse depth is linear in pixel coordinates on planar faces: interpolate it, not depth.
        d1_at = 1.0 / _bilinear(1.0 / np.where(d1 > 0, d1, 1.0), uv1[ok])
        # Points hidden in t+1 behind a nearer static surface (a pole the camera passes) are not errors,
        # but they must stay rare; errors in poses or intrinsics would also push depths the other way.
        occluded = d1_at < 0.97 * z1[ok]
        assert occluded.mean() < 0.05, f"{split} frame {t}: {occluded.mean():.3f} of points occluded"
        ok[np.flatnonzero(ok)[occluded]] = False
        d1_at = d1_at[~occluded]
        rel = np.abs(d1_at - z1[ok]) / z1[ok]
        assert ok.sum() > 500, f"{split} frame {t}: too few comparable pixels ({ok.sum()})"
        assert np.percentile(rel, 99) < 0.01, f"{split} frame {t}: depth error p99 {np.percentile(rel, 99):.4f}"
        assert np.median(rel) < 0.001
        # Round trip: unproject at the reprojected position with t+1's depth, back into frame t.
        back = unproject_at(uv1[ok], d1_at, K)
        uv0, _ = project(rigid.apply(rigid.invert(c2w[t]) @ c2w[t + 1], back), K)
        uv0_expected, _ = project(pts[ok], K)
        px = np.linalg.norm(uv0 - uv0_expected, axis=1)
        assert np.percentile(px, 99) < 0.5, f"{split} frame {t}: pixel error p99 {np.percentile(px, 99):.3f}"
        checked += int(ok.sum())
    assert checked > 2000
    # and the stored depth is the renderer's exact z-depth up to the PNG quantisation (1/256 m)
    spec = world.split(split)
    sc = make_scenario(spec, 0, world.seed)
    fr = render_frame(sc.boxes(0), sc.c2w[0], spec.camera, sc.grid, spec.town_style)
    stored = images.read_depth(seq_dir / "depth" / "frame_0000.png")
    valid = fr.depth > 0
    assert np.array_equal(valid, stored > 0)
    assert np.abs(stored[valid] - fr.depth[valid]).max() <= 0.5 / 256 + 1e-6


def unproject_at(uv, depth, K):
    x = (uv[:, 0] - K[0, 2]) / K[0, 0] * depth
    y = (uv[:, 1] - K[1, 2]) / K[1, 1] * depth
    return np.stack([x, y, depth], axis=-1)


def test_motion_masks_exactly_where_agents_move(tiny_world_dir):
    """Mask pixels are the pixels of agents faster than 0.2 m/s, and nothing else."""
    frames_with_motion = 0
    parked_seen = 0
    for seq_dir in sorted(tiny_world_dir.glob("*/seq_*")):
        meta = read_json(seq_dir / "meta.json")
        for t, agents in enumerate(meta["agents"]):
            mask = images.read_mask(seq_dir / "motion" / f"frame_{t:04d}.png")
            inst = images.read_instances(seq_dir / "instance" / f"frame_{t:04d}.png")
            moving_ids = [a["instance"] for a in agents if a["speed"] > 0.2]
            expected = np.isin(inst, moving_ids) & (inst > 0)
            assert np.array_equal(mask, expected), f"{seq_dir.name} frame {t}"
            frames_with_motion += bool(mask.any())
            agent_ids = {a["instance"] for a in agents}
            parked = (inst > 0) & ~np.isin(inst, list(agent_ids))
            parked_seen += int(parked.sum())
            assert not (mask & parked).any()  # parked cars have instance ids but never move
    assert frames_with_motion > 10
    assert parked_seen > 0


def test_instance_ids_consistent_over_time(tiny_world_dir):
    """An agent keeps its id from frame to frame, and ids do not jump between agents."""
    seq_dir = tiny_world_dir / "train" / "seq_0000"
    meta = read_json(seq_dir / "meta.json")
    ids = [set(np.unique(images.read_instances(seq_dir / "instance" / f"frame_{t:04d}.png"))) - {0}
           for t in range(len(meta["agents"]))]
    persistent = set.intersection(*ids)
    assert persistent, "no instance visible in every frame"
    agent_ids = {a["instance"] for a in meta["agents"][0]}
    assert all(a["instance"] in agent_ids for frame in meta["agents"] for a in frame)


def test_rendering_is_deterministic(tmp_path):
    """Same seed -> identical bytes; another seed -> other images."""
    from pipeline.stages.render import RenderConfig, render_world

    def render(out, seed):
        render_world(RenderConfig(world="tiny", splits=("val",), seed=seed, workers=1, out=out),
                     progress=False, log=lambda *_: None)
        return {p.relative_to(out): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}

    a = render(tmp_path / "a", 3)
    b = render(tmp_path / "b", 3)
    c = render(tmp_path / "c", 4)
    assert a.keys() == b.keys() and all(a[k] == b[k] for k in a)
    rgb = [k for k in a if "rgb" in str(k)]
    assert any(a[k] != c.get(k) for k in rgb)


def test_ego_behaviours_and_static_camera():
    """Every behaviour occurs; a static sequence's camera never moves; speeds stay within 0-15 m/s."""
    from fr3d_core.synthetic.config import EGO_BEHAVIOURS, SplitSpec

    spec = SplitSpec("probe", 40, n_frames=30)
    seen = {}
    for i in range(40):
        sc = make_scenario(spec, i, 0)
        seen.setdefault(sc.behaviour, sc)
        assert sc.ego_speed.min() >= 0 and sc.ego_speed.max() <= 15.0 + 1e-9
        R = sc.c2w[:, :3, :3]
        assert np.abs(np.swapaxes(R, 1, 2) @ R - np.eye(3)).max() < 1e-9
    assert set(seen) == set(EGO_BEHAVIOURS)
    st = seen["static"]
    assert np.allclose(st.c2w, st.c2w[0])
    turn = seen["turn_left"]
    yaw = np.arctan2(turn.c2w[:, 1, 2], turn.c2w[:, 0, 2])  # heading of the optical axis
    assert yaw[-1] - yaw[0] > np.radians(45)  # a left turn turns left (towards +y)
    brake = seen["brake"]
    assert brake.ego_speed[0] > 5 and brake.ego_speed[-1] < brake.ego_speed[0]


def test_full_world_keeps_the_default_splits_and_adds_new_towns():
    from fr3d_core.synthetic.config import default_world, full_world
    from fr3d_core.synthetic.config import teacher_mixed_world, teacher_world
    from fr3d_core.synthetic.scenario import make_scenario, split_key

    full, default = full_world(), default_world()
    for name in ("train", "val", "zs-wide", "zs-12hz"):  # the same files: numbers stay comparable with the demo's
        assert full.split_hash(name) == default.split_hash(name)
    xl = full.split("extra-train")
    assert xl.n_sequences + default.split("train").n_sequences >= 8 * default.split("train").n_sequences
    assert (xl.n_frames, xl.fps, xl.camera, xl.style) == (40, 10.0, default.split("train").camera, "suburb")
    others = [s.name for w in (full, teacher_world(), teacher_mixed_world()) for s in w.splits if s is not xl]
    assert split_key(xl.name) not in {split_key(n) for n in others}
    # towns of their own: the static scene of sequence i differs from sequence i of every default split
    for name in ("train", "val", "zs-wide", "zs-12hz"):
        for i in (0, 1):
            a, b = make_scenario(xl, i, full.seed), make_scenario(default.split(name), i, default.seed)
            assert a.static.center.shape != b.static.center.shape or not np.allclose(a.static.center, b.static.center)
