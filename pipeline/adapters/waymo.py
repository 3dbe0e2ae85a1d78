"""Waymo Open Dataset (Perception v2, Parquet) adapter, read with pyarrow (no TensorFlow).

Layout read (``root`` = the folder holding the split folders)::

    <root>/<split>/camera_image/<segment>.parquet         JPEG bytes, per-image vehicle pose   (required)
    <root>/<split>/camera_calibration/<segment>.parquet   intrinsics, distortion, extrinsic    (required)
    <root>/<split>/vehicle_pose/<segment>.parquet         frame pose (boxes, LiDAR points)     (required)
    <root>/<split>/lidar/<segment>.parquet                range images                         (for depth)
    <root>/<split>/lidar_calibration/<segment>.parquet    LiDAR extrinsics, beam inclinations  (with lidar)
    <root>/<split>/lidar_pose/<segment>.parquet           TOP per-pixel poses                  (with lidar)
    <root>/<split>/lidar_box/<segment>.parquet            3D boxes with speed                  (for masks)

Splits are the folder names (``training``, ``validation``, ``testing``). One sequence per segment and
camera: ``<segment>_<CAMERA>``; option ``cameras`` (default ``FRONT``; names or numbers, a list or a
comma-separated string).

Decisions:

* Images: the JPEG bytes are extracted verbatim to ``derived://<split>/<segment>/<CAMERA>/<ts>.jpg``
  (no re-encoding, so no quality loss; the manifest needs a file path and Parquet rows have none).
* Distortion: images stay distorted. The manifest's fx, fy, cx, cy are the pinhole part of the lens and
  ``extras.distortion`` holds the OpenCV k1 k2 p1 p2 k3; depth and masks are projected *with* the
  distortion, so they align with the stored pixels. Waymo puts pixel 0's left edge at 0 (the camera
  model's ``InImage`` is ``0 <= u < width``), the manifest puts pixel 0's centre at 0: cx = c_u - 0.5,
  cy = c_v - 0.5 (raw values in ``extras.waymo_intrinsic``).
* Poses: ``c2w = T_world_vehicle(image pose) @ T_vehicle_cam @ M`` with M the Waymo-camera (x forward,
  y left, z up) to OpenCV axis change, re-centred on the segment's first ``vehicle_pose``.
* Depth: return 1 of every LiDAR; TOP points are motion-compensated with the per-pixel poses and
  taken into the frame's vehicle frame, then through the image pose into the camera (rolling shutter is
  not modelled: one pose per image). Nearest point per pixel, x_cam > 1 m.
* Motion masks: boxes with horizontal ``speed`` above ``speed_threshold`` (m/s), moved by speed x
  (pose_timestamp - frame time) to the exposure, footprint of rays through pixel centres (occlusion
  not modelled). Boxes without a speed count as static (their count is in ``extras``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType

import numpy as np
import pyarrow as pa

from cache_schema.errors import ValidationError
from cache_schema.manifest import FrameRecord
from fr3d_core import rigid
from fr3d_core.sensors import lidar, oriented_box, range_image
from fr3d_core.sensors.distortion import RadialTangential, undistort
from pipeline.adapters import waymo_parquet as wp
from pipeline.adapters.base import AdapterResult, DatasetAdapter, SkipRecord
from pipeline.adapters.common import (
    DEFAULT_SPEED_THRESHOLD_MPS,
    check_jpeg_bytes,
    clock_gaps,
    derived_file,
    derived_uri,
    frame_record,
    jpeg_size,
    require_derived_root,
    split_folders,
    write_bytes,
    write_derived_depth,
    write_derived_mask,
)

FRAME_PERIOD_S = 0.1
MIN_DEPTH_M = 1.0
COMPONENTS = (
    wp.CAMERA_IMAGE,
    wp.CAMERA_CALIBRATION,
    wp.VEHICLE_POSE,
    wp.LIDAR,
    wp.LIDAR_CALIBRATION,
    wp.LIDAR_POSE,
    wp.LIDAR_BOX,
)
_NAME_OF = MappingProxyType({v: k for k, v in wp.CAMERA_NAMES.items()})


@dataclass
class _Camera:
    name: int
    fx: float
    fy: float
    cx: float  # manifest convention (pixel centres at integers)
    cy: float
    dist: RadialTangential
    T_vehicle_cam: np.ndarray  # Waymo camera axes
    width: int
    height: int
    raw: dict
    shutter: int
    rays: np.ndarray | None = None

    @property
    def T_vehicle_cv(self) -> np.ndarray:
        return self.T_vehicle_cam @ rigid.T_FLU_CV

    def pixel_rays(self) -> np.ndarray:
        if self.rays is None:
            self.rays = oriented_box.pixel_rays(
                self.width,
                self.height,
                self.fx,
                self.fy,
                self.cx,
                self.cy,
                undistort_fn=None if self.dist.is_zero() else (lambda x, y: undistort(x, y, self.dist)),
            )
        return self.rays


@dataclass
class _Image:
    ts: int  # frame key, microseconds
    T_world_vehicle: np.ndarray  # image pose
    pose_ts: float  # seconds
    rel: str = ""  # derived path of the extracted JPEG
    depth: str | None = None
    mask: str | None = None
    extras: dict = field(default_factory=dict)


@dataclass
class _LidarSource:
    """A segment's LiDAR inputs beside the range images: laser calibrations and TOP's per-pixel poses."""

    path: Path  # the lidar component (range images)
    calib_path: Path
    calib: dict  # laser -> (T_vehicle_laser, inclination min, max, values or None)
    pixel_poses: wp.RowLookup


class WaymoAdapter(DatasetAdapter):
    name = "waymo"
    version = "1"

    def __init__(self, root: Path, derived_root: Path | None = None, **options):
        super().__init__(root, derived_root, **options)
        cams = options.get("cameras", options.get("camera", "FRONT"))
        if isinstance(cams, (str, int)):
            cams = [c for c in str(cams).split(",") if c.strip()]
        self.cameras = sorted({wp.parse_enum(c, wp.CAMERA_NAMES, "camera") for c in cams})
        self.speed_threshold = float(options.get("speed_threshold", DEFAULT_SPEED_THRESHOLD_MPS))

    # --- discovery ------------------------------------------------------------------------------

    def splits(self) -> list[str]:
        return split_folders(self.root, lambda p: (p / wp.CAMERA_IMAGE).is_dir())

    def segments(self, split: str) -> list[str]:
        return sorted(p.stem for p in (self.root / split / wp.CAMERA_IMAGE).glob("*.parquet"))

    def input_files(self, split: str) -> list[Path]:
        out = []
        for seg in self.segments(split):
            for comp in COMPONENTS:
                p = wp.component_path(self.root, split, comp, seg)
                if p.is_file():
                    out.append(p)
        return out

    def scan(self, split: str) -> AdapterResult:
        result = AdapterResult()
        for seg in self.segments(split):
            self._scan_segment(split, seg, result)
        return result

    # --- one segment ----------------------------------------------------------------------------

    def _path(self, split, comp, seg) -> Path:
        return wp.component_path(self.root, split, comp, seg)

    def _calibrations(self, path: Path) -> dict[int, _Camera]:
        cols = [wp.KEY_CAMERA, *wp.CAL_INTRINSIC, wp.CAL_EXTRINSIC, wp.CAL_WIDTH, wp.CAL_HEIGHT]
        pf = wp.open_component(path, cols, "camera_calibration")
        t = pf.read(columns=cols + ([wp.CAL_SHUTTER] if wp.CAL_SHUTTER in pf.schema_arrow.names else []))
        names = wp.enum_values(t.column(wp.KEY_CAMERA), wp.CAMERA_NAMES, str(path), wp.KEY_CAMERA)
        intr = np.stack([wp.floats(t.column(c), str(path), c) for c in wp.CAL_INTRINSIC], axis=1)
        extr = wp.transforms(t.column(wp.CAL_EXTRINSIC), str(path), wp.CAL_EXTRINSIC)
        widths = t.column(wp.CAL_WIDTH).to_pylist()
        heights = t.column(wp.CAL_HEIGHT).to_pylist()
        shutter = (
            t.column(wp.CAL_SHUTTER).to_pylist() if wp.CAL_SHUTTER in t.column_names else [None] * t.num_rows
        )
        out = {}
        for i, n in enumerate(names):
            f_u, f_v, c_u, c_v, k1, k2, p1, p2, k3 = (float(x) for x in intr[i])
            if f_u <= 0 or f_v <= 0:
                raise ValidationError(
                    str(path), f"{wp.CAL_INTRINSIC[0]}: non-positive focal length for camera {n}"
                )
            out[int(n)] = _Camera(
                int(n),
                f_u,
                f_v,
                c_u - 0.5,
                c_v - 0.5,
                RadialTangential(k1, k2, p1, p2, k3),
                extr[i],
                int(widths[i]),
                int(heights[i]),
                {"f_u": f_u, "f_v": f_v, "c_u": c_u, "c_v": c_v},
                shutter[i],
            )
        return out

    def _vehicle_poses(self, path: Path) -> dict[int, np.ndarray]:
        t = wp.read_columns(path, [wp.KEY_TS, wp.VP_TRANSFORM], "vehicle_pose")
        T = wp.transforms(t.column(wp.VP_TRANSFORM), str(path), wp.VP_TRANSFORM)
        return dict(zip(t.column(wp.KEY_TS).to_pylist(), T))

    def _scan_segment(self, split: str, seg: str, result: AdapterResult) -> None:
        where = f"waymo/{split}/{seg}"
        cams = self._calibrations(self._path(split, wp.CAMERA_CALIBRATION, seg))
        vposes = self._vehicle_poses(self._path(split, wp.VEHICLE_POSE, seg))
        if not vposes:
            raise ValidationError(str(self._path(split, wp.VEHICLE_POSE, seg)), "no rows")
        T_world_ref = vposes[min(vposes)]
        for c in self.cameras:
            if c not in cams:
                raise ValidationError(
                    str(self._path(split, wp.CAMERA_CALIBRATION, seg)),
                    f"{wp.KEY_CAMERA}: no calibration for camera {_NAME_OF.get(c, c)}",
                )
        images = self._extract_images(split, seg, cams)
        _report_frames(images, vposes, where, result.skipped)
        self._depth(split, seg, cams, images, vposes, where, result.skipped)
        self._masks(split, seg, cams, images, vposes, where, result.skipped)
        for c, imgs in images.items():
            for k, ts in enumerate(sorted(imgs)):
                result.records.append(self._record(split, seg, cams[c], k, imgs[ts], T_world_ref))

    def _record(self, split, seg, cam: _Camera, k: int, img: _Image, T_world_ref) -> FrameRecord:
        """Image ``img`` as manifest row ``k`` of the camera's sequence, re-centred on ``T_world_ref``."""
        cname = _NAME_OF.get(cam.name, str(cam.name))
        extras = {
            "camera": cname,
            "segment": seg,
            "frame_timestamp_us": img.ts,
            "pose_timestamp_s": img.pose_ts,
            "distortion": cam.dist.as_dict(),
            "waymo_intrinsic": cam.raw,
            "principal_point_shift_px": -0.5,
            "rolling_shutter_direction": cam.shutter,
            "world_frame": "vehicle_pose of the segment's first frame (x forward, y left, z up)",
            **img.extras,
        }
        return frame_record(
            self,
            split,
            f"{seg}_{cname}",
            k,
            timestamp_ns=int(img.ts) * 1000,
            image_path=derived_uri(img.rel),
            size=(cam.width, cam.height),
            intrinsics=(cam.fx, cam.fy, cam.cx, cam.cy),
            cam_to_world=rigid.relative_to(T_world_ref, img.T_world_vehicle) @ cam.T_vehicle_cv,
            extras=extras,
            depth_path=img.depth,
            motion_mask_path=img.mask,
        )

    # --- images ---------------------------------------------------------------------------------

    def _extract_images(self, split, seg, cams) -> dict[int, dict[int, _Image]]:
        """Write the selected cameras' JPEGs to the derived root; return their metadata by camera, ts."""
        path = self._path(split, wp.CAMERA_IMAGE, seg)
        cols = [wp.KEY_TS, wp.KEY_CAMERA, wp.IMG_POSE, wp.IMG_POSE_TS, wp.IMG_JPEG]
        pf = wp.open_component(path, cols, "camera_image")
        require_derived_root(self)
        out: dict[int, dict[int, _Image]] = {c: {} for c in self.cameras}
        # Small batches: a segment's camera_image file is ~1 GB of JPEGs.
        for batch in pf.iter_batches(columns=cols, batch_size=16):
            names = wp.enum_values(batch.column(wp.KEY_CAMERA), wp.CAMERA_NAMES, str(path), wp.KEY_CAMERA)
            keep = np.flatnonzero(np.isin(names, self.cameras))
            if keep.size == 0:
                continue
            sub = batch.take(pa.array(keep))
            poses = wp.transforms(sub.column(wp.IMG_POSE), str(path), wp.IMG_POSE)
            pose_ts = wp.floats(sub.column(wp.IMG_POSE_TS), str(path), wp.IMG_POSE_TS)
            for j, (c, ts, jpeg) in enumerate(
                zip(names[keep], sub.column(wp.KEY_TS).to_pylist(), sub.column(wp.IMG_JPEG).to_pylist())
            ):
                c = int(c)
                cname = _NAME_OF.get(c, str(c))
                here = f"{path}: camera {cname}, frame {ts}: {wp.IMG_JPEG}"
                if ts in out[c]:
                    raise ValidationError(here, "two images with the same frame timestamp")
                check_jpeg_bytes(jpeg or b"", here)
                if jpeg_size(jpeg, here) != (cams[c].width, cams[c].height):
                    raise ValidationError(
                        here,
                        f"JPEG is {jpeg_size(jpeg, here)}, calibration says {(cams[c].width, cams[c].height)}",
                    )
                rel = f"{_camera_dir(split, seg, c)}/{ts}.jpg"
                target = derived_file(self, rel)
                if not (target.is_file() and target.stat().st_size == len(jpeg)):
                    write_bytes(target, jpeg)
                out[c][ts] = _Image(ts, poses[j], float(pose_ts[j]), rel)
        return out

    # --- depth ----------------------------------------------------------------------------------

    def _depth(self, split, seg, cams, images, vposes, where, skipped) -> None:
        """Project each wanted frame's LiDAR returns into every selected camera that has an image of it;
        a frame's depth images are written once all its lasers have been read."""
        lidar_path = self._path(split, wp.LIDAR, seg)
        if not lidar_path.is_file():
            skipped.append(SkipRecord(where, "no lidar component: no depth for this segment"))
            _mark_all(images, "depth_source", "none")
            return
        src = self._lidar_source(split, seg)
        cols = [wp.KEY_TS, wp.KEY_LASER, wp.LIDAR_RANGE, wp.LIDAR_SHAPE]
        pf = wp.open_component(lidar_path, cols, "lidar")
        lasers_per_ts = _lasers_per_frame(pf)

        # Wanted frames: an image of a selected camera and a frame pose.
        wanted = {ts for imgs in images.values() for ts in imgs if ts in vposes}
        # Per frame and camera, the projected points so far (frames finish when all their lasers came).
        pending: dict[int, dict[int, list[np.ndarray]]] = {}
        seen: dict[int, int] = {}
        used_lasers: dict[int, list[str]] = {}
        for batch in pf.iter_batches(columns=cols, batch_size=4):
            lasers = wp.enum_values(batch.column(wp.KEY_LASER), wp.LASER_NAMES, str(lidar_path), wp.KEY_LASER)
            for j, ts in enumerate(batch.column(wp.KEY_TS).to_pylist()):
                if ts not in wanted:
                    continue
                laser = int(lasers[j])
                pts = _laser_points(src, batch, j, ts, laser, vposes[ts])
                used_lasers.setdefault(ts, []).append(
                    next((k for k, v in wp.LASER_NAMES.items() if v == laser), str(laser))
                )
                for c, imgs in images.items():
                    if ts in imgs:
                        pending.setdefault(ts, {}).setdefault(c, []).append(
                            self._to_camera(pts, cams[c], imgs[ts], vposes[ts])
                        )
                seen[ts] = seen.get(ts, 0) + 1
                if seen[ts] == lasers_per_ts[ts]:
                    self._finish_depth(split, seg, cams, images, ts, pending.pop(ts, {}), used_lasers.pop(ts))
        _report_missing_depth(images, vposes, where, skipped)

    def _lidar_source(self, split, seg) -> _LidarSource:
        lidar_path = self._path(split, wp.LIDAR, seg)
        calib_path = self._path(split, wp.LIDAR_CALIBRATION, seg)
        calib = self._lidar_calibrations(calib_path)
        pixel_poses = wp.RowLookup(
            self._path(split, wp.LIDAR_POSE, seg),
            [wp.KEY_TS, wp.KEY_LASER],
            [wp.LPOSE_VALUES, wp.LPOSE_SHAPE],
            "lidar_pose",
        )
        return _LidarSource(lidar_path, calib_path, calib, pixel_poses)

    def _lidar_calibrations(self, path: Path) -> dict:
        cols = [wp.KEY_LASER, wp.LCAL_EXTRINSIC, wp.LCAL_INC_MIN, wp.LCAL_INC_MAX]
        pf = wp.open_component(path, cols, "lidar_calibration")
        has_values = wp.LCAL_INC_VALUES in pf.schema_arrow.names
        t = pf.read(columns=cols + ([wp.LCAL_INC_VALUES] if has_values else []))
        lasers = wp.enum_values(t.column(wp.KEY_LASER), wp.LASER_NAMES, str(path), wp.KEY_LASER)
        extr = wp.transforms(t.column(wp.LCAL_EXTRINSIC), str(path), wp.LCAL_EXTRINSIC)
        lo = wp.floats(t.column(wp.LCAL_INC_MIN), str(path), wp.LCAL_INC_MIN)
        hi = wp.floats(t.column(wp.LCAL_INC_MAX), str(path), wp.LCAL_INC_MAX)
        vals = t.column(wp.LCAL_INC_VALUES).to_pylist() if has_values else [None] * t.num_rows
        return {int(n): (extr[i], lo[i], hi[i], vals[i]) for i, n in enumerate(lasers)}

    @staticmethod
    def _to_camera(pts_vehicle_frame, cam: _Camera, img: _Image, T_world_vehicle_frame) -> np.ndarray:
        """(u, v, z) of frame-vehicle points in the image: via the world, from the frame pose to the
        image pose (the car moves ~1 m/s x 50 ms between the two), then the lens with its distortion."""
        T_cv_vf = rigid.invert(img.T_world_vehicle @ cam.T_vehicle_cv) @ T_world_vehicle_frame
        u, v, z = lidar.project_points(
            rigid.apply(T_cv_vf, pts_vehicle_frame), cam.fx, cam.fy, cam.cx, cam.cy, cam.dist, MIN_DEPTH_M
        )
        return np.stack([u, v, z], axis=1)

    def _finish_depth(self, split, seg, cams, images, ts, per_cam, lasers) -> None:
        for c, parts in per_cam.items():
            cam = cams[c]
            uvz = np.concatenate(parts) if parts else np.zeros((0, 3))
            depth = lidar.rasterize_nearest(
                np.floor(uvz[:, 0] + 0.5), np.floor(uvz[:, 1] + 0.5), uvz[:, 2], cam.width, cam.height
            )
            img = images[c][ts]
            img.depth = write_derived_depth(self, f"{_camera_dir(split, seg, c)}/depth/{ts}.png", depth)
            img.extras["depth_source"] = "lidar return 1 (" + ", ".join(sorted(lasers)) + ")"

    # --- motion masks ---------------------------------------------------------------------------

    def _masks(self, split, seg, cams, images, vposes, where, skipped) -> None:
        path = self._path(split, wp.LIDAR_BOX, seg)
        if not path.is_file():
            skipped.append(
                SkipRecord(where, "no lidar_box component (e.g. the testing split): no motion masks")
            )
            _mark_all(images, "motion_mask_source", "none")
            return
        cols = [wp.KEY_TS, *wp.BOX_CENTER, *wp.BOX_SIZE, wp.BOX_HEADING]
        pf = wp.open_component(path, cols, "lidar_box")
        has_speed = all(c in pf.schema_arrow.names for c in wp.BOX_SPEED)
        t = pf.read(columns=cols + (list(wp.BOX_SPEED) if has_speed else []))
        ts_col = np.asarray(t.column(wp.KEY_TS).to_pylist(), dtype=np.int64)
        centre = np.stack([wp.floats(t.column(c), str(path), c) for c in wp.BOX_CENTER], axis=1)
        size = np.stack([wp.floats(t.column(c), str(path), c) for c in wp.BOX_SIZE], axis=1)
        heading = wp.floats(t.column(wp.BOX_HEADING), str(path), wp.BOX_HEADING)
        if has_speed:
            speed = np.stack(
                [wp.floats(t.column(c), str(path), c, allow_null=True) for c in wp.BOX_SPEED], axis=1
            )
        else:
            speed = np.full((t.num_rows, 2), np.nan)
        for c, imgs in images.items():
            cam = cams[c]
            for ts, img in imgs.items():
                if ts not in vposes:
                    img.extras["motion_mask_source"] = "none"
                    continue
                rows = np.flatnonzero(ts_col == ts)
                no_speed = int(np.isnan(speed[rows]).any(axis=1).sum())
                moving = rows[np.nan_to_num(np.hypot(speed[rows, 0], speed[rows, 1])) > self.speed_threshold]
                dt = img.pose_ts - ts / 1e6  # boxes are labelled at the frame time; move them to the exposure
                T_cv_vf = rigid.invert(img.T_world_vehicle @ cam.T_vehicle_cv) @ vposes[ts]
                mask = np.zeros((cam.height, cam.width), dtype=bool)
                for r in moving:
                    ctr = centre[r] + np.array([speed[r, 0], speed[r, 1], 0.0]) * dt
                    T_cv_box = T_cv_vf @ oriented_box.box_pose(ctr, heading[r])
                    mask |= oriented_box.footprint(cam.pixel_rays(), T_cv_box, size[r])
                img.mask = write_derived_mask(self, f"{_camera_dir(split, seg, c)}/motion/{ts}.png", mask)
                img.extras.update(
                    {
                        "motion_mask_source": "lidar_box speed",
                        "speed_threshold_mps": self.speed_threshold,
                        "boxes": int(rows.size),
                        "moving_boxes": int(moving.size),
                        "boxes_without_speed": no_speed,
                    }
                )


# --- helpers ----------------------------------------------------------------------------------------


def _camera_dir(split: str, seg: str, c: int) -> str:
    """Where one camera's derived files of a segment go, under the derived root."""
    return f"{split}/{seg}/{_NAME_OF.get(c, str(c))}"


def _mark_all(images: dict[int, dict[int, _Image]], key: str, value) -> None:
    for imgs in images.values():
        for img in imgs.values():
            img.extras[key] = value


def _report_frames(images, vposes, where: str, skipped: list[SkipRecord]) -> None:
    """Clock gaps per camera sequence, and the images without a frame pose (kept, without depth or mask)."""
    for c, imgs in images.items():
        seq_where = f"{where}_{_NAME_OF.get(c, c)}"
        skipped.extend(clock_gaps([ts * 1000 for ts in sorted(imgs)], FRAME_PERIOD_S, seq_where))
        for ts in imgs:
            if ts not in vposes:
                skipped.append(
                    SkipRecord(f"{seq_where} frame {ts}", "no vehicle_pose for this frame: no depth, no mask")
                )


def _report_missing_depth(images, vposes, where: str, skipped: list[SkipRecord]) -> None:
    """Mark the images no range image reached; report those that had a frame pose (the others already are)."""
    for imgs in images.values():
        for ts, img in imgs.items():
            if img.depth is None:
                img.extras["depth_source"] = "none"
                if ts in vposes:
                    skipped.append(
                        SkipRecord(f"{where} frame {ts}", "no LiDAR range image for this frame: depth none")
                    )


def _lasers_per_frame(pf) -> dict[int, int]:
    """How many range images (one per laser) each frame has in the lidar component."""
    keys = pf.read(columns=[wp.KEY_TS, wp.KEY_LASER])
    out: dict[int, int] = {}
    for ts in keys.column(wp.KEY_TS).to_pylist():
        out[ts] = out.get(ts, 0) + 1
    return out


def _laser_points(src: _LidarSource, batch, j: int, ts: int, laser: int, T_world_vehicle) -> np.ndarray:
    """Return-1 points of row ``j`` of a lidar batch in the frame's vehicle frame; TOP's points are
    motion-compensated with their per-pixel poses."""
    here = f"{src.path}: laser {laser}, frame {ts}"
    if laser not in src.calib:
        raise ValidationError(str(src.calib_path), f"no calibration for laser {laser}")
    shape = wp.list_values(batch.column(wp.LIDAR_SHAPE)[j], here, wp.LIDAR_SHAPE).astype(int)
    values = wp.list_values(batch.column(wp.LIDAR_RANGE)[j], here, wp.LIDAR_RANGE)
    if shape.size != 3 or values.size != int(np.prod(shape)):
        raise ValidationError(here, f"{wp.LIDAR_RANGE}: {values.size} values for shape {shape.tolist()}")
    ranges = values.reshape(shape)[..., 0]
    T_vl, inc_min, inc_max, inc_values = src.calib[laser]
    inc = range_image.beam_inclinations(ranges.shape[0], inc_min, inc_max, inc_values)
    pixel_pose = _top_pixel_pose(src.pixel_poses, ts, ranges.shape, here) if laser == wp.TOP_LASER else None
    pts, _ = range_image.range_image_to_points(ranges, inc, T_vl, pixel_pose, T_world_vehicle)
    return pts


def _top_pixel_pose(pixel_poses: wp.RowLookup, ts: int, range_shape, here: str) -> np.ndarray:
    """TOP's per-pixel vehicle poses at frame ``ts``, shaped like its range image (H, W, 6)."""
    if (ts, wp.TOP_LASER) not in pixel_poses:
        raise ValidationError(str(pixel_poses.path), f"no lidar_pose row for TOP at frame {ts}")
    row = pixel_poses.row((ts, wp.TOP_LASER))
    pshape = wp.list_values(row[wp.LPOSE_SHAPE], here, wp.LPOSE_SHAPE).astype(int)
    pvals = wp.list_values(row[wp.LPOSE_VALUES], here, wp.LPOSE_VALUES)
    if pshape.tolist() != [*range_shape, 6] or pvals.size != int(np.prod(pshape)):
        raise ValidationError(
            str(pixel_poses.path),
            f"{wp.LPOSE_VALUES}: shape {pshape.tolist()} does not match the range image {list(range_shape)}",
        )
    return pvals.reshape(pshape)
