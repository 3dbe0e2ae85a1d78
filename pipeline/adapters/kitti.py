"""KITTI raw (synced + rectified) adapter: the left colour camera ``image_02`` at 10 Hz.

Layout read (``root`` = the KITTI raw folder)::

    <root>/<date>/calib_cam_to_cam.txt, calib_velo_to_cam.txt, calib_imu_to_velo.txt
    <root>/<date>/<date>_drive_<NNNN>_sync/image_02/data/<10 digits>.png, image_02/timestamps.txt
    <root>/<date>/<date>_drive_<NNNN>_sync/oxts/data/<10 digits>.txt
    <root>/<date>/<date>_drive_<NNNN>_sync/velodyne_points/data/<10 digits>.bin      (optional)
    <root>/<date>/<date>_drive_<NNNN>_sync/tracklet_labels.xml                        (optional)
    <root>/data_depth_annotated/{train,val}/<date>_drive_<NNNN>_sync/proj_depth/groundtruth/image_02/<10 digits>.png
                                                                                      (optional)

Splits: ``eigen_test`` = the 28 drives of the Eigen test split with *every* frame (forecasting needs the
frames around each test frame); the 697 test frames carry ``extras.eigen_test_frame`` (and
``eigen_benchmark_frame`` for the 652 with annotated GT). ``train`` = every other synced drive found.

Per frame: intrinsics from ``P_rect_02`` / ``S_rect_02``; ``c2w = T_world_imu(i) @ inv(T_cam2_imu)`` with
the OXTS pose (Mercator, first-packet scale) re-centred on the drive's first IMU pose; depth GT = the
annotated PNG when present (``depth_priority="annotated"``, default), else the same-index Velodyne
sweep projected through ``P_rect_02 @ R_rect_00 @ T_cam0_velo`` (Eigen protocol: x_velo >= 0, z > 0,
nearest point per pixel); motion masks from tracklets when the drive has them (moving = world speed of
the box centre above ``speed_threshold``), else none.

Options: ``depth_priority`` ("annotated" | "velodyne"), ``pixel_offset`` (0 = manifest convention,
-1 = monodepth2's MATLAB-style indexing), ``speed_threshold`` (m/s), ``speed_window`` (frames either
side for the tracklet speed).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cache_schema.errors import ValidationError
from cache_schema.manifest import FrameRecord
from fr3d_core import rigid
from fr3d_core.sensors import lidar, oriented_box, oxts
from pipeline.adapters import kitti_files as kf
from pipeline.adapters.base import AdapterResult, DatasetAdapter, SkipRecord
from pipeline.adapters.common import (
    DEFAULT_SPEED_THRESHOLD_MPS,
    clock_gaps,
    frame_record,
    image_size,
    relpath,
    write_derived_depth,
    write_derived_mask,
)
from pipeline.adapters.kitti_eigen_split import eigen_test_frames

EIGEN_TEST = "eigen_test"
TRAIN = "train"
FRAME_PERIOD_S = 0.1
_DATE_RE = re.compile(r"^\d{4}_\d{2}_\d{2}$")
_DRIVE_RE = re.compile(r"^(\d{4}_\d{2}_\d{2})_drive_(\d{4})_sync$")
ANNOTATED_DIR = "data_depth_annotated"


@dataclass
class _Frame:
    index: int  # KITTI's own frame number (file name)
    timestamp_ns: int
    image: Path
    T_map_imu: np.ndarray


class KittiAdapter(DatasetAdapter):
    name = "kitti"
    version = "1"

    def __init__(self, root: Path, derived_root: Path | None = None, **options):
        super().__init__(root, derived_root, **options)
        self.depth_priority = options.get("depth_priority", "annotated")
        if self.depth_priority not in ("annotated", "velodyne"):
            raise ValueError(f"depth_priority must be 'annotated' or 'velodyne', got {self.depth_priority!r}")
        self.pixel_offset = int(options.get("pixel_offset", 0))
        self.speed_threshold = float(options.get("speed_threshold", DEFAULT_SPEED_THRESHOLD_MPS))
        self.speed_window = int(options.get("speed_window", 5))
        self._calib: dict[str, kf.KittiCalib] = {}

    # --- discovery ------------------------------------------------------------------------------

    def _drives(self) -> list[str]:
        """Every ``<date>/<date>_drive_<NNNN>_sync`` folder under root, sorted."""
        out = []
        if not self.root.is_dir():
            return out
        for date_dir in sorted(p for p in self.root.iterdir() if p.is_dir() and _DATE_RE.match(p.name)):
            for d in sorted(date_dir.iterdir()):
                m = _DRIVE_RE.match(d.name)
                if d.is_dir() and m and m.group(1) == date_dir.name:
                    out.append(f"{date_dir.name}/{d.name}")
        return out

    def _split_drives(self, split: str) -> list[str]:
        eigen = list(dict.fromkeys(d for d, _, _ in eigen_test_frames()))
        if split == EIGEN_TEST:
            return eigen
        if split == TRAIN:
            return [d for d in self._drives() if d not in set(eigen)]
        raise KeyError(f"unknown KITTI split {split!r}; known: {[EIGEN_TEST, TRAIN]}")

    def splits(self) -> list[str]:
        present = set(self._drives())
        out = []
        if any(d in present for d in self._split_drives(EIGEN_TEST)):
            out.append(EIGEN_TEST)
        if self._split_drives(TRAIN):
            out.append(TRAIN)
        return out

    def input_files(self, split: str) -> list[Path]:
        files: list[Path] = []
        dates = set()
        for drive in self._split_drives(split):
            d = self.root / drive
            if not d.is_dir():
                continue
            dates.add(drive.split("/")[0])
            files.append(d / "image_02" / "timestamps.txt")
            for sub, pattern in (("image_02", "*.png"), ("oxts", "*.txt"), ("velodyne_points", "*.bin")):
                files.extend(sorted((d / sub / "data").glob(pattern)))
            if (d / "tracklet_labels.xml").is_file():
                files.append(d / "tracklet_labels.xml")
            ann = self._annotated_dir(drive)
            if ann is not None:
                files.extend(sorted(ann.glob("*.png")))
        for date in sorted(dates):
            files.extend(self.root / date / f for f in kf.CALIB_FILES)
        return [f for f in files if f.is_file()]

    def _annotated_dir(self, drive: str) -> Path | None:
        name = drive.split("/")[1]
        for sub in ("train", "val"):
            d = self.root / ANNOTATED_DIR / sub / name / "proj_depth" / "groundtruth" / "image_02"
            if d.is_dir():
                return d
        return None

    def calib(self, date: str) -> kf.KittiCalib:
        if date not in self._calib:
            self._calib[date] = kf.load_calib(self.root / date)
        return self._calib[date]

    # --- scanning -------------------------------------------------------------------------------

    def scan(self, split: str) -> AdapterResult:
        result = AdapterResult()
        eigen_flags: dict[tuple[str, int], bool] = {}
        if split == EIGEN_TEST:
            eigen_flags = {(d, i): bench for d, i, bench in eigen_test_frames()}
        for drive in self._split_drives(split):
            if not (self.root / drive).is_dir():
                result.skipped.append(SkipRecord(f"kitti/{split}/{drive}", "drive not found under the root"))
                continue
            self._scan_drive(split, drive, eigen_flags, result)
        return result

    def _load_frames(self, drive: str, where: str, skipped: list[SkipRecord]) -> list[_Frame]:
        d = self.root / drive
        ts_path = d / "image_02" / "timestamps.txt"
        stamps = kf.read_timestamps(ts_path)
        images = {int(p.stem): p for p in (d / "image_02" / "data").glob("*.png") if p.stem.isdigit()}
        for extra in sorted(set(images) - set(range(len(stamps)))):
            skipped.append(
                SkipRecord(
                    f"{where}/image_02/data/{extra:010d}.png", "image without a line in timestamps.txt"
                )
            )
        kept: list[tuple[int, int, Path, np.ndarray]] = []
        for i, ts in enumerate(stamps):
            if i not in images:
                skipped.append(SkipRecord(f"{where} frame {i}", "image_02 PNG missing"))
                continue
            oxts_path = d / "oxts" / "data" / f"{i:010d}.txt"
            if not oxts_path.is_file():
                skipped.append(SkipRecord(f"{where} frame {i}", "OXTS packet missing (no pose)"))
                continue
            if kept and ts <= kept[-1][1]:
                skipped.append(
                    SkipRecord(f"{where} frame {i}", f"timestamp {ts} not after the previous frame's")
                )
                continue
            kept.append((i, int(ts), images[i], kf.read_oxts_packet(oxts_path)))
        if not kept:
            return []
        # pykitti: one Mercator scale per drive, from its first packet.
        packets = np.stack([k[3] for k in kept])
        poses = oxts.packets_to_poses(packets, oxts.mercator_scale(packets[0, oxts.LAT]))
        return [_Frame(i, ts, img, T) for (i, ts, img, _), T in zip(kept, poses)]

    def _scan_drive(self, split: str, drive: str, eigen_flags: dict, result: AdapterResult) -> None:
        date = drive.split("/")[0]
        where = f"kitti/{split}/{_sequence_id(drive)}"
        calib = self.calib(date)
        frames = self._load_frames(drive, where, result.skipped)
        if not frames:
            result.skipped.append(SkipRecord(where, "no usable frame (images, timestamps, OXTS)"))
            return
        result.skipped.extend(clock_gaps([f.timestamp_ns for f in frames], FRAME_PERIOD_S, where))
        ann_dir = self._annotated_dir(drive)
        masks = self._motion_masks(drive, calib, frames, where, result.skipped)
        for k, f in enumerate(frames):
            _check_image_size(f.image, calib, date)
            extras = self._frame_extras(drive, date, f, eigen_flags)
            depth_path, depth_source = self._depth(drive, calib, f, ann_dir, extras, where, result.skipped)
            extras["depth_source"] = depth_source
            mask_path = self._frame_mask(drive, f, masks[k] if masks is not None else None, extras)
            result.records.append(
                self._record(split, drive, calib, k, f, frames[0], extras, depth_path, mask_path)
            )
        if eigen_flags:
            _report_missing_eigen_frames(drive, frames, where, result.skipped)

    def _frame_extras(self, drive: str, date: str, f: _Frame, eigen_flags: dict) -> dict:
        """The extras every frame of a drive has, with the Eigen flags in the eigen_test split."""
        extras = {
            "camera": "image_02",
            "kitti_frame": f.index,
            "calib_date": date,
            "distortion": None,
            "world_frame": "first IMU pose of the drive (x forward, y left, z up)",
            "timestamp_clock": "local time read as UTC",
            "pixel_offset": self.pixel_offset,
        }
        if eigen_flags:
            key = (drive, f.index)
            extras["eigen_test_frame"] = key in eigen_flags
            extras["eigen_benchmark_frame"] = bool(eigen_flags.get(key, False))
        return extras

    def _record(
        self, split, drive, calib, k: int, f: _Frame, first: _Frame, extras, depth_path, mask_path
    ) -> FrameRecord:
        """Frame ``f`` as manifest row ``k``: ``c2w = T_world_imu(f) @ inv(T_cam2_imu)``, with the world
        the drive's first IMU pose."""
        K = calib.K
        c2w = rigid.relative_to(first.T_map_imu, f.T_map_imu) @ rigid.invert(calib.T_cam2_imu)
        return frame_record(
            self,
            split,
            _sequence_id(drive),
            k,
            timestamp_ns=f.timestamp_ns,
            image_path=relpath(f.image, self.root),
            size=calib.size,
            intrinsics=(K[0, 0], K[1, 1], K[0, 2], K[1, 2]),
            cam_to_world=c2w,
            extras=extras,
            depth_path=depth_path,
            motion_mask_path=mask_path,
        )

    # --- depth ----------------------------------------------------------------------------------

    def velodyne_depth(self, calib: kf.KittiCalib, points: np.ndarray) -> np.ndarray:
        """Sparse depth of one sweep in image_02 (Eigen protocol; see the module docstring)."""
        pts = points[points[:, 0] >= 0, :3]
        p_cam = rigid.apply(calib.T_cam2_velo, pts)
        K = calib.K
        w, h = calib.size
        # Eigen keeps every point with z > 0; lidar.depth_image's default 1 m floor would differ.
        return lidar.depth_image(
            p_cam, K[0, 0], K[1, 1], K[0, 2], K[1, 2], w, h, min_depth=1e-6, pixel_offset=self.pixel_offset
        )

    def _depth(self, drive, calib, f: _Frame, ann_dir, extras, where, skipped):
        velo = self.root / drive / "velodyne_points" / "data" / f"{f.index:010d}.bin"
        velo_path = None
        if velo.is_file():
            rel = f"{_sequence_id(drive)}/depth_velodyne/{f.index:010d}.png"
            velo_path = write_derived_depth(self, rel, self.velodyne_depth(calib, kf.read_velodyne(velo)))
        ann_path = None
        if ann_dir is not None and (ann_dir / f"{f.index:010d}.png").is_file():
            ann = ann_dir / f"{f.index:010d}.png"
            if image_size(ann) != calib.size:
                raise ValidationError(
                    str(ann), f"annotated depth is {image_size(ann)}, image_02 is {calib.size}"
                )
            ann_path = relpath(ann, self.root)
        extras["depth_velodyne_path"] = velo_path
        extras["depth_annotated_path"] = ann_path
        if velo_path is None and ann_path is None:
            skipped.append(
                SkipRecord(f"{where} frame {f.index}", "no Velodyne sweep and no annotated depth: depth none")
            )
            return None, "none"
        if ann_path is not None and (self.depth_priority == "annotated" or velo_path is None):
            return ann_path, "kitti_depth_annotated"
        return velo_path, "velodyne_eigen"

    # --- motion masks ---------------------------------------------------------------------------

    def _motion_masks(self, drive, calib, frames: list[_Frame], where, skipped) -> list[np.ndarray] | None:
        """One boolean mask per frame from the drive's tracklets, or None without tracklets."""
        xml = self.root / drive / "tracklet_labels.xml"
        if not xml.is_file():
            return None
        tracklets = kf.read_tracklets(xml)
        by_index = {f.index: k for k, f in enumerate(frames)}
        T_imu_velo = rigid.invert(calib.T_velo_imu)
        w, h = calib.size
        K = calib.K
        rays = oriented_box.pixel_rays(w, h, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
        masks = [np.zeros((h, w), dtype=bool) for _ in frames]
        times = np.array([f.timestamp_ns for f in frames], dtype=np.float64) / 1e9
        for n, t in enumerate(tracklets):
            # Box centres in the world, for the frames we kept, to difference them over time.
            ks, centres = [], []
            for j in range(len(t.poses)):
                k = by_index.get(t.first_frame + j)
                if k is None:
                    continue
                T_world_velo = frames[k].T_map_imu @ T_imu_velo
                ks.append(k)
                centres.append(rigid.apply(T_world_velo, t.T_velo_box(j)[:3, 3]))
            if len(ks) < 2:
                skipped.append(
                    SkipRecord(
                        f"{where} tracklet {n} ({t.object_type})",
                        "fewer than 2 frames: speed unknown, not masked",
                    )
                )
                continue
            centres = np.asarray(centres)
            for a, k in enumerate(ks):
                lo, hi = max(0, a - self.speed_window), min(len(ks) - 1, a + self.speed_window)
                dt = times[ks[hi]] - times[ks[lo]]
                speed = np.linalg.norm(centres[hi, :2] - centres[lo, :2]) / dt if dt > 0 else 0.0
                if speed <= self.speed_threshold:
                    continue
                j = frames[k].index - t.first_frame
                T_cam_box = calib.T_cam2_velo @ t.T_velo_box(j)
                masks[k] |= oriented_box.footprint(rays, T_cam_box, (t.l, t.w, t.h))
        return masks

    def _frame_mask(self, drive: str, f: _Frame, mask: np.ndarray | None, extras: dict) -> str | None:
        """Write frame ``f``'s tracklet mask (None: the drive has no tracklets) and say so in extras."""
        if mask is None:
            extras["motion_mask_source"] = "none"
            return None
        rel = f"{_sequence_id(drive)}/motion/{f.index:010d}.png"
        path = write_derived_mask(self, rel, mask)
        extras["motion_mask_source"] = "tracklets"
        extras["speed_threshold_mps"] = self.speed_threshold
        return path


def _sequence_id(drive: str) -> str:
    """``<date>_drive_<NNNN>`` of a ``<date>/<date>_drive_<NNNN>_sync`` drive folder."""
    return drive.split("/")[1].removesuffix("_sync")


def _check_image_size(image: Path, calib: kf.KittiCalib, date: str) -> None:
    """The intrinsics belong to S_rect_02's size: an image of another size is not this calibration's."""
    w, h = image_size(image)
    width, height = calib.size
    if (w, h) != (width, height):
        raise ValidationError(str(image), f"image is {w}x{h} but S_rect_02 of {date} says {width}x{height}")


def _report_missing_eigen_frames(drive: str, frames: list[_Frame], where: str, skipped) -> None:
    present = {f.index for f in frames}
    for d, i, _ in eigen_test_frames():
        if d == drive and i not in present:
            skipped.append(SkipRecord(f"{where} frame {i}", "Eigen test frame not available"))
