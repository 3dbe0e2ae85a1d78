"""nuScenes v1.0 adapter (JSON tables read directly, no devkit): one camera at ~12 Hz, sweeps included.

Layout read (``root`` = the nuScenes folder)::

    <root>/v1.0-{trainval,mini,test}/{scene,sample,sample_data,sensor,calibrated_sensor,ego_pose}.json
    <root>/v1.0-*/{sample_annotation,attribute,log}.json              (optional: motion masks, location)
    <root>/samples/<CHANNEL>/<log>__<CHANNEL>__<us>.jpg|.pcd.bin       (keyframes, 2 Hz)
    <root>/sweeps/<CHANNEL>/<log>__<CHANNEL>__<us>.jpg|.pcd.bin        (the frames in between)

Splits: the official scene lists (``nuscenes_splits``): ``train``/``val`` for v1.0-trainval,
``mini_train``/``mini_val`` for v1.0-mini, ``test`` for v1.0-test. Sequence = ``<scene name>_<channel>``.

Per frame: intrinsics from ``calibrated_sensor.camera_intrinsic`` (images are delivered undistorted);
``c2w = T_global_ego(this frame's ego_pose) @ T_ego_cam`` (quaternions are scalar-first), re-centred on
the ego pose of the scene's first frame. Depth GT: the LIDAR_TOP sweep nearest in time (samples or
sweeps; ``extras.lidar_time_offset_s`` = t_lidar - t_camera, frames beyond ``max_lidar_offset_s`` get no
depth), taken through the global frame with both ego poses, z > 1 m, nearest point per pixel.

Motion masks (policy): boxes exist on the 2 Hz keyframes only. For each camera frame, every instance
annotated at both keyframes bracketing the frame's time is interpolated to that time (linear
translation, slerp rotation); an instance annotated at only one of them is used as annotated when
that keyframe is the nearer one. A box is moving when its attributes say so (``*.moving``) and static
when they say so (``vehicle.stopped/parked``, ``pedestrian.standing/sitting_lying_down``); boxes without
a motion attribute (cycles, animals, objects) are moving when the devkit-style centred-difference speed
exceeds ``speed_threshold``. The mask is the footprint of the moving boxes (rays through pixel centres
meeting a box, occlusion not modelled). Without annotations (v1.0-test) there are no masks.

Options: ``camera`` (default CAM_FRONT), ``max_lidar_offset_s`` (0.05), ``speed_threshold`` (m/s).
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from cache_schema.errors import ValidationError
from cache_schema.manifest import FrameRecord
from fr3d_core import rigid
from fr3d_core.sensors import lidar, oriented_box, quaternion
from pipeline.adapters.base import AdapterResult, DatasetAdapter, SkipRecord
from pipeline.adapters.common import (
    DEFAULT_SPEED_THRESHOLD_MPS,
    as_matrix,
    clock_gaps,
    frame_record,
    image_size,
    write_derived_depth,
    write_derived_mask,
)
from pipeline.adapters.nuscenes_splits import VERSION_SPLITS, split_scenes
from pipeline.adapters.nuscenes_tables import Tables, load_tables

LIDAR_CHANNEL = "LIDAR_TOP"
CAMERA_PERIOD_S = 1 / 12
LIDAR_POINT_FLOATS = 5  # x, y, z, intensity, ring index
MIN_DEPTH_M = 1.0  # the devkit's map_pointcloud_to_image default
# devkit box_velocity: a neighbour further than this (s) gives no velocity (doubled when centred)
MAX_VELOCITY_GAP_S = 1.5
MOVING_ATTRIBUTES_SUFFIX = ".moving"
STATIC_ATTRIBUTES = frozenset({
    "vehicle.stopped",
    "vehicle.parked",
    "pedestrian.standing",
    "pedestrian.sitting_lying_down",
})


@dataclass
class _Box:
    T_global_box: np.ndarray
    size: tuple[float, float, float]  # length, width, height
    moving: bool


@dataclass
class _Scene:
    """What every camera frame of a scene needs: its sequence, LiDAR sweeps, boxes and world origin."""

    split: str
    seq: str
    where: str
    token: str
    location: str | None
    lidars: list[dict]  # LIDAR_TOP sample_data, sorted by time
    lidar_times: list[int]  # their timestamps (us), for bisection
    boxes_at: Callable[[int], list[_Box]] | None  # None: no annotations, no masks
    T_global_world: np.ndarray  # ego pose of the scene's first camera frame


class NuScenesAdapter(DatasetAdapter):
    name = "nuscenes"
    version = "1"

    def __init__(self, root: Path, derived_root: Path | None = None, **options):
        super().__init__(root, derived_root, **options)
        self.camera = options.get("camera", "CAM_FRONT")
        self.max_lidar_offset_s = float(options.get("max_lidar_offset_s", 0.05))
        self.speed_threshold = float(options.get("speed_threshold", DEFAULT_SPEED_THRESHOLD_MPS))
        self._tables: dict[str, Tables] = {}
        self._rays: dict[tuple, np.ndarray] = {}
        self._indexes: dict[str, dict] = {}

    # --- discovery ------------------------------------------------------------------------------

    def _version_of(self, split: str) -> str:
        for version, splits in VERSION_SPLITS.items():
            if split in splits:
                return version
        raise KeyError(
            f"unknown nuScenes split {split!r}; known: {[s for v in VERSION_SPLITS.values() for s in v]}"
        )

    def splits(self) -> list[str]:
        return [s for v, ss in VERSION_SPLITS.items() if (self.root / v).is_dir() for s in ss]

    def tables(self, version: str) -> Tables:
        if version not in self._tables:
            self._tables[version] = load_tables(self.root / version)
        return self._tables[version]

    def input_files(self, split: str) -> list[Path]:
        version = self._version_of(split)
        files = sorted((self.root / version).glob("*.json"))
        for sd, _ in self._scene_sample_data(self.tables(version), split).values():
            files.extend(self.root / rec["filename"] for rec in sd)
        return [f for f in files if f.is_file()]

    # --- table walking --------------------------------------------------------------------------

    def _channel(self, t: Tables, sd: dict) -> str:
        cs = t.get("calibrated_sensor", sd["calibrated_sensor_token"], f" (sample_data {sd['token']})")
        return t.get("sensor", cs["sensor_token"], f" (calibrated_sensor {cs['token']})")["channel"]

    def _index(self, t: Tables) -> dict:
        """Per-scene groupings of the big tables, built once per release folder (trainval holds ~2.6 M
        sample_data and ~1.2 M annotations, too many to walk once per scene)."""
        key = str(t.folder)
        if key in self._indexes:
            return self._indexes[key]
        sd_by_scene: dict[str, tuple[list[dict], list[dict]]] = {}
        for sd in t.rows["sample_data"].values():
            channel = self._channel(t, sd)
            if channel not in (self.camera, LIDAR_CHANNEL):
                continue
            scene = t.get("sample", sd["sample_token"], f" (sample_data {sd['token']})")["scene_token"]
            sd_by_scene.setdefault(scene, ([], []))[0 if channel == self.camera else 1].append(sd)
        for cams, lidars in sd_by_scene.values():
            cams.sort(key=lambda r: r["timestamp"])
            lidars.sort(key=lambda r: r["timestamp"])
        samples_by_scene: dict[str, list[dict]] = {}
        for smp in t.rows["sample"].values():
            samples_by_scene.setdefault(smp["scene_token"], []).append(smp)
        for rows in samples_by_scene.values():
            rows.sort(key=lambda r: r["timestamp"])
        anns_by_sample: dict[str, dict[str, dict]] = {}
        for a in t.rows.get("sample_annotation", {}).values():
            anns_by_sample.setdefault(a["sample_token"], {})[a["instance_token"]] = a
        self._indexes[key] = {"sd": sd_by_scene, "samples": samples_by_scene, "anns": anns_by_sample}
        return self._indexes[key]

    def _scene_sample_data(self, t: Tables, split: str) -> dict[str, tuple[list[dict], list[dict]]]:
        """scene token -> (camera sample_data, lidar sample_data), each sorted by time, for the split."""
        wanted = split_scenes(split)
        sd = self._index(t)["sd"]
        return {tok: sd.get(tok, ([], [])) for tok, s in t.rows["scene"].items() if s["name"] in wanted}

    # --- scanning -------------------------------------------------------------------------------

    def scan(self, split: str) -> AdapterResult:
        version = self._version_of(split)
        t = self.tables(version)
        result = AdapterResult()
        if split == VERSION_SPLITS[version][0]:  # report once per release folder, not per split
            known = set().union(*(split_scenes(s) for s in VERSION_SPLITS[version]))
            for s in sorted(t.rows["scene"].values(), key=lambda s: s["name"]):
                if s["name"] not in known:
                    result.skipped.append(
                        SkipRecord(
                            f"nuscenes/{version}/{s['name']}",
                            f"scene is in none of the official {version} splits",
                        )
                    )
        per_scene = self._scene_sample_data(t, split)
        for scene_tok, (cams, lidars) in sorted(
            per_scene.items(), key=lambda kv: t.rows["scene"][kv[0]]["name"]
        ):
            self._scan_scene(t, split, t.rows["scene"][scene_tok], cams, lidars, result)
        return result

    def _scan_scene(self, t: Tables, split, scene, cams, lidars, result: AdapterResult) -> None:
        seq = f"{scene['name']}_{self.camera}"
        where = f"nuscenes/{split}/{seq}"
        if not cams:
            result.skipped.append(SkipRecord(where, f"no {self.camera} sample_data in this scene"))
            return
        kept = self._usable_cameras(cams, where, result.skipped)
        if not kept:
            result.skipped.append(SkipRecord(where, "no usable camera frame"))
            return
        result.skipped.extend(clock_gaps([sd["timestamp"] * 1000 for sd in kept], CAMERA_PERIOD_S, where))
        self._check_image_size(kept[0])
        T_global_world = t.transform("ego_pose", t.get("ego_pose", kept[0]["ego_pose_token"]))
        lidar_times = [sd["timestamp"] for sd in lidars]
        boxes_at = self._box_interpolator(t, scene, where, result.skipped)
        log = t.rows.get("log", {}).get(scene["log_token"], {})
        ctx = _Scene(
            split=split,
            seq=seq,
            where=where,
            token=scene["token"],
            location=log.get("location"),
            lidars=lidars,
            lidar_times=lidar_times,
            boxes_at=boxes_at,
            T_global_world=T_global_world,
        )
        for k, sd in enumerate(kept):
            result.records.append(self._frame_record(t, ctx, k, sd, result.skipped))

    def _usable_cameras(self, cams: list[dict], where: str, skipped: list[SkipRecord]) -> list[dict]:
        """The camera sample_data with an image file and a strictly later timestamp; the others reported."""
        kept: list[dict] = []
        for sd in cams:
            img = self.root / sd["filename"]
            if not img.is_file():
                skipped.append(SkipRecord(f"{where}: {sd['filename']}", "image file missing"))
            elif kept and sd["timestamp"] <= kept[-1]["timestamp"]:
                skipped.append(
                    SkipRecord(f"{where}: {sd['filename']}", "timestamp not after the previous frame's")
                )
            else:
                kept.append(sd)
        return kept

    def _check_image_size(self, sd: dict) -> None:
        """The manifest takes the size from sample_data; one image read shows the table fits the files."""
        w0, h0 = image_size(self.root / sd["filename"])
        if (w0, h0) != (sd["width"], sd["height"]):
            raise ValidationError(
                f"{self.root / sd['filename']}",
                f"image is {w0}x{h0} but sample_data {sd['token']} says {sd['width']}x{sd['height']}",
            )

    def _frame_record(
        self, t: Tables, ctx: _Scene, k: int, sd: dict, skipped: list[SkipRecord]
    ) -> FrameRecord:
        """Camera sample_data ``sd`` as manifest row ``k``, with its LiDAR depth and motion mask."""
        K, T_global_cam = _camera(t, sd)
        extras = {
            "camera": self.camera,
            "sample_data_token": sd["token"],
            "is_key_frame": bool(sd["is_key_frame"]),
            "scene_token": ctx.token,
            "location": ctx.location,
            "distortion": None,
            "world_frame": "ego pose of the scene's first frame (x forward, y left, z up)",
        }
        depth_path = self._depth(t, ctx, sd, K, T_global_cam, extras, skipped)
        mask_path = None
        if ctx.boxes_at is not None:
            mask_path = self._mask(sd, K, T_global_cam, ctx.boxes_at(sd["timestamp"]), ctx.seq)
            extras["motion_mask_source"] = "keyframe boxes interpolated to the camera time"
            extras["speed_threshold_mps"] = self.speed_threshold
        else:
            extras["motion_mask_source"] = "none"
        return frame_record(
            self,
            ctx.split,
            ctx.seq,
            k,
            timestamp_ns=int(sd["timestamp"]) * 1000,
            image_path=sd["filename"],
            size=(int(sd["width"]), int(sd["height"])),
            intrinsics=(K[0, 0], K[1, 1], K[0, 2], K[1, 2]),
            cam_to_world=rigid.relative_to(ctx.T_global_world, T_global_cam),
            extras=extras,
            depth_path=depth_path,
            motion_mask_path=mask_path,
        )

    # --- depth ----------------------------------------------------------------------------------

    def _depth(self, t, ctx: _Scene, sd, K, T_global_cam, extras, skipped) -> str | None:
        """The derived depth of the LIDAR_TOP sweep nearest in time, or None (reported)."""
        where = ctx.where
        if not ctx.lidars:
            skipped.append(
                SkipRecord(f"{where}: {sd['filename']}", "no LIDAR_TOP sample_data in the scene: depth none")
            )
            return None
        lsd = _nearest_sweep(ctx, sd["timestamp"])
        dt = (lsd["timestamp"] - sd["timestamp"]) / 1e6
        extras["lidar_sample_data_token"] = lsd["token"]
        extras["lidar_time_offset_s"] = dt
        if abs(dt) > self.max_lidar_offset_s:
            skipped.append(
                SkipRecord(
                    f"{where}: {sd['filename']}", f"nearest LIDAR_TOP sweep is {dt:+.3f} s away: depth none"
                )
            )
            return None
        path = self.root / lsd["filename"]
        if not path.is_file():
            skipped.append(SkipRecord(f"{where}: {lsd['filename']}", "LIDAR_TOP file missing: depth none"))
            return None
        pts = _read_lidar(path)
        cs = t.get("calibrated_sensor", lsd["calibrated_sensor_token"])
        T_global_lidar = t.transform("ego_pose", t.get("ego_pose", lsd["ego_pose_token"])) @ t.transform(
            "calibrated_sensor", cs
        )
        # Through the global frame: the ego moves between the LiDAR sweep and the exposure.
        p_cam = rigid.apply(rigid.invert(T_global_cam) @ T_global_lidar, pts)
        depth = lidar.depth_image(
            p_cam,
            K[0, 0],
            K[1, 1],
            K[0, 2],
            K[1, 2],
            int(sd["width"]),
            int(sd["height"]),
            min_depth=MIN_DEPTH_M,
        )
        return write_derived_depth(self, f"{ctx.seq}/depth/{sd['timestamp']}.png", depth)

    # --- motion masks ---------------------------------------------------------------------------

    def _box_interpolator(self, t: Tables, scene, where, skipped):
        """A function camera time (us) -> boxes at that time, or None when there are no annotations."""
        if not t.has("sample_annotation") or not t.has("attribute"):
            skipped.append(SkipRecord(where, "no sample_annotation/attribute tables: no motion masks"))
            return None
        index = self._index(t)
        samples = index["samples"].get(scene["token"], [])
        anns = {s["token"]: index["anns"].get(s["token"], {}) for s in samples}
        if not any(anns.values()):
            skipped.append(SkipRecord(where, "scene has no box annotations: no motion masks"))
            return None
        times = [s["timestamp"] for s in samples]
        moving = {a["token"]: self._is_moving(t, a) for per in anns.values() for a in per.values()}

        def box(a: dict, T=None) -> _Box:
            w, l, h = as_matrix(a["size"], (3,), f"{t.path('sample_annotation')}: token {a['token']}", "size")
            return _Box(
                T if T is not None else t.transform("sample_annotation", a), (l, w, h), moving[a["token"]]
            )

        def boxes_at(ts: int) -> list[_Box]:
            i = bisect.bisect_right(times, ts)  # samples[i - 1] <= ts < samples[i]
            before = samples[i - 1] if i > 0 else None
            after = samples[i] if i < len(samples) else None
            if before is None or after is None or before["timestamp"] == ts:
                only = before or after
                return [box(a) for a in anns[only["token"]].values()]
            alpha = (ts - before["timestamp"]) / (after["timestamp"] - before["timestamp"])
            a_anns, b_anns = anns[before["token"]], anns[after["token"]]
            out = []
            for inst in set(a_anns) | set(b_anns):
                a, b = a_anns.get(inst), b_anns.get(inst)
                if a is not None and b is not None:
                    Ta, Tb = t.transform("sample_annotation", a), t.transform("sample_annotation", b)
                    q = quaternion.slerp_wxyz(
                        quaternion.matrix_to_wxyz(Ta[:3, :3]), quaternion.matrix_to_wxyz(Tb[:3, :3]), alpha
                    )
                    T = rigid.make(quaternion.wxyz_to_matrix(q), (1 - alpha) * Ta[:3, 3] + alpha * Tb[:3, 3])
                    bx = box(a, T)
                    bx.moving = moving[a["token"]] or moving[b["token"]]
                    out.append(bx)
                elif a is not None and alpha <= 0.5:
                    out.append(box(a))
                elif b is not None and alpha > 0.5:
                    out.append(box(b))
            return out

        return boxes_at

    def _is_moving(self, t: Tables, a: dict) -> bool:
        names = {
            t.get("attribute", tok, f" (sample_annotation {a['token']})")["name"]
            for tok in a["attribute_tokens"]
        }
        if any(n.endswith(MOVING_ATTRIBUTES_SUFFIX) for n in names):
            return True
        if names & STATIC_ATTRIBUTES:
            return False
        speed = self._speed(t, a)
        return bool(np.isfinite(speed) and speed > self.speed_threshold)

    def _speed(self, t: Tables, a: dict) -> float:
        """Horizontal speed from the neighbouring annotations, as the devkit's ``box_velocity``."""
        anns = t.rows["sample_annotation"]
        prev = anns.get(a["prev"]) if a["prev"] else None
        nxt = anns.get(a["next"]) if a["next"] else None
        first, last = prev or a, nxt or a
        if first is last:
            return float("nan")
        t0 = t.get("sample", first["sample_token"])["timestamp"] / 1e6
        t1 = t.get("sample", last["sample_token"])["timestamp"] / 1e6
        gap = t1 - t0
        limit = MAX_VELOCITY_GAP_S * (2 if prev is not None and nxt is not None else 1)
        if gap <= 0 or gap > limit:
            return float("nan")
        d = np.asarray(last["translation"], float)[:2] - np.asarray(first["translation"], float)[:2]
        return float(np.linalg.norm(d) / gap)

    def _mask(self, sd, K, T_global_cam, boxes: list[_Box], seq: str) -> str:
        w, h = int(sd["width"]), int(sd["height"])
        key = (w, h, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
        if key not in self._rays:  # the same few cameras for every frame: build the ray grid once
            self._rays = {key: oriented_box.pixel_rays(*key)}
        rays = self._rays[key]
        T_cam_global = rigid.invert(T_global_cam)
        mask = np.zeros((h, w), dtype=bool)
        for b in boxes:
            if b.moving:
                mask |= oriented_box.footprint(rays, T_cam_global @ b.T_global_box, b.size)
        return write_derived_mask(self, f"{seq}/motion/{sd['timestamp']}.png", mask)


def _camera(t: Tables, sd: dict) -> tuple[np.ndarray, np.ndarray]:
    """K and ``T_global_cam = T_global_ego(this frame's ego_pose) @ T_ego_cam`` of camera sample_data."""
    cs = t.get("calibrated_sensor", sd["calibrated_sensor_token"])
    K = as_matrix(
        cs["camera_intrinsic"],
        (3, 3),
        f"{t.path('calibrated_sensor')}: token {cs['token']}",
        "camera_intrinsic",
    )
    T_ego_cam = t.transform("calibrated_sensor", cs)
    return K, t.transform("ego_pose", t.get("ego_pose", sd["ego_pose_token"])) @ T_ego_cam


def _nearest_sweep(ctx: _Scene, ts: int) -> dict:
    """The scene's LIDAR_TOP sample_data nearest in time to ``ts`` (us); the earlier one on a tie."""
    i = bisect.bisect_left(ctx.lidar_times, ts)
    near = min(
        (j for j in (i - 1, i) if 0 <= j < len(ctx.lidars)),
        key=lambda j: abs(ctx.lidar_times[j] - ts),
    )
    return ctx.lidars[near]


def _read_lidar(path: Path) -> np.ndarray:
    """(N, 3) points of a ``.pcd.bin`` sweep (N x 5 float32: x, y, z, intensity, ring)."""
    data = path.read_bytes()
    if len(data) % (4 * LIDAR_POINT_FLOATS):
        raise ValidationError(
            str(path), f"LiDAR file of {len(data)} bytes is not N x {LIDAR_POINT_FLOATS} float32"
        )
    return np.frombuffer(data, dtype=np.float32).reshape(-1, LIDAR_POINT_FLOATS)[:, :3]
