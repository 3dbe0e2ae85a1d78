"""Readers for the files of KITTI raw: calibration trio, timestamps, OXTS packets, Velodyne sweeps,
tracklets. Each error names the file and the field or line that is wrong.
"""

from __future__ import annotations

import datetime as _dt
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cache_schema.errors import ValidationError
from fr3d_core import rigid
from fr3d_core.sensors.oxts import OXTS_FIELDS
from pipeline.adapters.common import as_matrix, check_rigid

CAM_TO_CAM = "calib_cam_to_cam.txt"
VELO_TO_CAM = "calib_velo_to_cam.txt"
IMU_TO_VELO = "calib_imu_to_velo.txt"
CALIB_FILES = (CAM_TO_CAM, VELO_TO_CAM, IMU_TO_VELO)
# Keys whose values are text, not numbers.
_TEXT_KEYS = frozenset({"calib_time"})


def read_calib_file(path: Path) -> dict[str, np.ndarray | str]:
    """``key: numbers`` lines of a KITTI calibration file as a dict of float64 arrays."""
    path = Path(path)
    if not path.is_file():
        raise ValidationError(str(path), "calibration file does not exist")
    out: dict[str, np.ndarray | str] = {}
    for n, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        key, sep, rest = line.partition(":")
        key = key.strip()
        if not sep or not key or " " in key:
            raise ValidationError(
                f"{path}:{n}", f"bad calibration line (expected 'key: values'): {line[:60]!r}"
            )
        if key in _TEXT_KEYS:
            out[key] = rest.strip()
            continue
        try:
            out[key] = np.array([float(x) for x in rest.split()], dtype=np.float64)
        except ValueError:
            raise ValidationError(
                f"{path}:{n}", f"{key}: non-numeric value in {rest.strip()[:60]!r}"
            ) from None
    return out


def _field(calib: dict, key: str, shape: tuple[int, ...], path: Path) -> np.ndarray:
    if key not in calib:
        raise ValidationError(str(path), f"missing calibration field {key}")
    return as_matrix(calib[key], shape, str(path), key)


@dataclass
class KittiCalib:
    """One date's calibration, as used for the left colour camera (image_02).

    Attributes:
        P_rect_02: (3, 4) projection of rectified camera-0 coordinates into image_02.
        size: (width, height) of the rectified image_02 (``S_rect_02``).
        R_rect_00: (3, 3) rectifying rotation of camera 0 (the reference of every P_rect_xx).
        T_cam0_velo: (4, 4) Velodyne -> unrectified camera 0.
        T_velo_imu: (4, 4) IMU -> Velodyne.
    """

    P_rect_02: np.ndarray
    size: tuple[int, int]
    R_rect_00: np.ndarray
    T_cam0_velo: np.ndarray
    T_velo_imu: np.ndarray
    files: list[Path] = field(default_factory=list)

    @property
    def K(self) -> np.ndarray:
        return self.P_rect_02[:, :3]

    @property
    def T_cam2_rect0(self) -> np.ndarray:
        """Pure translation inv(K) @ P_rect_02[:, 3] (~6 cm along x: camera 2 sits right of camera 0)."""
        return rigid.make(np.eye(3), np.linalg.solve(self.K, self.P_rect_02[:, 3]))

    @property
    def T_cam2_velo(self) -> np.ndarray:
        return self.T_cam2_rect0 @ rigid.make(self.R_rect_00, np.zeros(3)) @ self.T_cam0_velo

    @property
    def T_cam2_imu(self) -> np.ndarray:
        return self.T_cam2_velo @ self.T_velo_imu


def load_calib(date_dir: Path) -> KittiCalib:
    """Read and check the calibration trio of one date folder."""
    date_dir = Path(date_dir)
    c2c_path, v2c_path, i2v_path = (date_dir / f for f in CALIB_FILES)
    c2c = read_calib_file(c2c_path)
    v2c = read_calib_file(v2c_path)
    i2v = read_calib_file(i2v_path)
    P = _field(c2c, "P_rect_02", (3, 4), c2c_path)
    if P[0, 0] <= 0 or P[1, 1] <= 0 or P[0, 1] != 0 or P[1, 0] != 0 or not np.allclose(P[2, :3], [0, 0, 1]):
        raise ValidationError(str(c2c_path), "P_rect_02: not a rectified projection [K | K t]")
    S = _field(c2c, "S_rect_02", (2,), c2c_path)
    if np.any(S <= 0) or np.any(S != np.round(S)):
        raise ValidationError(str(c2c_path), f"S_rect_02: expected a positive integer size, got {S.tolist()}")
    R_rect = _field(c2c, "R_rect_00", (3, 3), c2c_path)
    check_rigid(rigid.make(R_rect, np.zeros(3)), str(c2c_path), "R_rect_00")
    T_cam0_velo = rigid.make(_field(v2c, "R", (3, 3), v2c_path), _field(v2c, "T", (3,), v2c_path))
    check_rigid(T_cam0_velo, str(v2c_path), "R")
    T_velo_imu = rigid.make(_field(i2v, "R", (3, 3), i2v_path), _field(i2v, "T", (3,), i2v_path))
    check_rigid(T_velo_imu, str(i2v_path), "R")
    return KittiCalib(
        P, (int(S[0]), int(S[1])), R_rect, T_cam0_velo, T_velo_imu, [c2c_path, v2c_path, i2v_path]
    )


_TS_RE = re.compile(r"^(\d{4})-(\d{2})-(\d{2}) (\d{2}):(\d{2}):(\d{2})(?:\.(\d{1,9}))?$")
_EPOCH = _dt.datetime(1970, 1, 1)


def parse_timestamp(text: str) -> int:
    """``2011-09-26 13:02:25.961661696`` to integer nanoseconds, the local clock read as if UTC.

    KITTI stores local time without a zone; only differences within a drive matter, and reading every
    drive the same way keeps them exact (datetime alone would drop the last three digits).
    """
    m = _TS_RE.match(text.strip())
    if not m:
        raise ValueError(text)
    y, mo, d, h, mi, s, frac = m.groups()
    t = _dt.datetime(int(y), int(mo), int(d), int(h), int(mi), int(s))
    whole = (t - _EPOCH) // _dt.timedelta(seconds=1)
    return int(whole) * 1_000_000_000 + int((frac or "0").ljust(9, "0"))


def read_timestamps(path: Path) -> np.ndarray:
    """All timestamps of a ``timestamps.txt`` (int64 ns), one per non-empty line."""
    path = Path(path)
    if not path.is_file():
        raise ValidationError(str(path), "timestamps file does not exist")
    out = []
    for n, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            out.append(parse_timestamp(line))
        except ValueError:
            raise ValidationError(
                f"{path}:{n}", f"not a timestamp 'YYYY-MM-DD HH:MM:SS.fffffffff': {line[:40]!r}"
            ) from None
    return np.asarray(out, dtype=np.int64)


def read_oxts_packet(path: Path) -> np.ndarray:
    """One OXTS packet (30,) float64."""
    text = Path(path).read_text().split()
    try:
        v = np.array([float(x) for x in text], dtype=np.float64)
    except ValueError:
        raise ValidationError(str(path), "OXTS packet: non-numeric value") from None
    if v.size != OXTS_FIELDS:
        raise ValidationError(str(path), f"OXTS packet: expected {OXTS_FIELDS} values, got {v.size}")
    if not np.all(np.isfinite(v[:6])):
        raise ValidationError(str(path), "OXTS packet: non-finite position or orientation")
    return v


def read_velodyne(path: Path) -> np.ndarray:
    """One Velodyne sweep (N, 4) float32: x, y, z (m, Velodyne frame: x forward, y left, z up), reflectance."""
    data = Path(path).read_bytes()
    if len(data) % 16:
        raise ValidationError(
            str(path), f"Velodyne sweep: {len(data)} bytes is not a multiple of 16 (4 float32 per point)"
        )
    return np.frombuffer(data, dtype=np.float32).reshape(-1, 4)


@dataclass
class Tracklet:
    """One annotated object of a drive: size and one pose per frame from ``first_frame`` on.

    Attributes:
        poses: (n, 6) tx, ty, tz (bottom centre, Velodyne frame), rx, ry, rz (rad).
    """

    object_type: str
    h: float
    w: float
    l: float
    first_frame: int
    poses: np.ndarray

    def T_velo_box(self, k: int) -> np.ndarray:
        """Pose of the box centre (not its bottom) at the tracklet's k-th frame."""
        tx, ty, tz, rx, ry, rz = self.poses[k]
        R = rigid.euler_zyx(rx, ry, rz)
        return rigid.make(R, np.array([tx, ty, tz]) + R @ np.array([0.0, 0.0, 0.5 * self.h]))


def read_tracklets(path: Path) -> list[Tracklet]:
    """Parse a ``tracklet_labels.xml`` (boost serialisation XML of the KITTI raw devkit)."""
    path = Path(path)
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as e:
        raise ValidationError(str(path), f"invalid XML ({e})") from None
    tracklets_el = root.find("tracklets")
    if tracklets_el is None:
        raise ValidationError(str(path), "no <tracklets> element")
    out = []
    for n, item in enumerate(tracklets_el.findall("item")):
        where = f"{path}: tracklet {n}"

        def num(el, tag, where=where):
            child = el.find(tag)
            try:
                return float(child.text)
            except (AttributeError, TypeError, ValueError):
                raise ValidationError(where, f"missing or non-numeric <{tag}>") from None

        poses_el = item.find("poses")
        if poses_el is None:
            raise ValidationError(where, "missing <poses>")
        poses = [
            [num(p, t, f"{where} pose {k}") for t in ("tx", "ty", "tz", "rx", "ry", "rz")]
            for k, p in enumerate(poses_el.findall("item"))
        ]
        type_el = item.find("objectType")
        out.append(
            Tracklet(
                object_type=(type_el.text or "").strip() if type_el is not None else "",
                h=num(item, "h"),
                w=num(item, "w"),
                l=num(item, "l"),
                first_frame=int(num(item, "first_frame")),
                poses=np.asarray(poses, dtype=np.float64).reshape(-1, 6),
            )
        )
    return out
