"""Reading Waymo Open Dataset v2 Parquet components with pyarrow (no TensorFlow, no devkit).

Layout: ``<root>/<split>/<component>/<segment_context_name>.parquet``. Columns are the devkit's flattened
dataclass paths (``key.*`` and ``[Component].field.subfield``). The release stores transforms as 16
float64 and camera names as int8; the devkit's own test files use float32 and strings; both are read.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from types import MappingProxyType

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from cache_schema.errors import ValidationError

KEY_SEGMENT = "key.segment_context_name"
KEY_TS = "key.frame_timestamp_micros"
KEY_CAMERA = "key.camera_name"
KEY_LASER = "key.laser_name"
KEY_OBJECT = "key.laser_object_id"

CAMERA_IMAGE = "camera_image"
CAMERA_CALIBRATION = "camera_calibration"
VEHICLE_POSE = "vehicle_pose"
LIDAR = "lidar"
LIDAR_CALIBRATION = "lidar_calibration"
LIDAR_POSE = "lidar_pose"
LIDAR_BOX = "lidar_box"

_IMG = "[CameraImageComponent]"
IMG_JPEG = f"{_IMG}.image"
IMG_POSE = f"{_IMG}.pose.transform"
IMG_POSE_TS = f"{_IMG}.pose_timestamp"

_CAL = "[CameraCalibrationComponent]"
CAL_INTRINSIC = tuple(
    f"{_CAL}.intrinsic.{k}" for k in ("f_u", "f_v", "c_u", "c_v", "k1", "k2", "p1", "p2", "k3")
)
CAL_EXTRINSIC = f"{_CAL}.extrinsic.transform"
CAL_WIDTH = f"{_CAL}.width"
CAL_HEIGHT = f"{_CAL}.height"
CAL_SHUTTER = f"{_CAL}.rolling_shutter_direction"

VP_TRANSFORM = "[VehiclePoseComponent].world_from_vehicle.transform"

LIDAR_RANGE = "[LiDARComponent].range_image_return1.values"
LIDAR_SHAPE = "[LiDARComponent].range_image_return1.shape"
_LCAL = "[LiDARCalibrationComponent]"
LCAL_EXTRINSIC = f"{_LCAL}.extrinsic.transform"
LCAL_INC_MIN = f"{_LCAL}.beam_inclination.min"
LCAL_INC_MAX = f"{_LCAL}.beam_inclination.max"
LCAL_INC_VALUES = f"{_LCAL}.beam_inclination.values"
LPOSE_VALUES = "[LiDARPoseComponent].range_image_return1.values"
LPOSE_SHAPE = "[LiDARPoseComponent].range_image_return1.shape"

_BOX = "[LiDARBoxComponent]"
BOX_CENTER = tuple(f"{_BOX}.box.center.{a}" for a in "xyz")
BOX_SIZE = tuple(f"{_BOX}.box.size.{a}" for a in "xyz")
BOX_HEADING = f"{_BOX}.box.heading"
BOX_TYPE = f"{_BOX}.type"
BOX_SPEED = tuple(f"{_BOX}.speed.{a}" for a in "xy")

CAMERA_NAMES = MappingProxyType({"FRONT": 1, "FRONT_LEFT": 2, "FRONT_RIGHT": 3, "SIDE_LEFT": 4, "SIDE_RIGHT": 5})
LASER_NAMES = MappingProxyType({"TOP": 1, "FRONT": 2, "SIDE_LEFT": 3, "SIDE_RIGHT": 4, "REAR": 5})
TOP_LASER = 1


def component_path(root: Path, split: str, component: str, segment: str) -> Path:
    return Path(root) / split / component / f"{segment}.parquet"


def open_component(path: Path, columns: Iterable[str], what: str) -> pq.ParquetFile:
    """Open a component file and check that it has ``columns``."""
    if not path.is_file():
        raise ValidationError(str(path), f"missing {what} component")
    try:
        pf = pq.ParquetFile(path)
    except (pa.ArrowInvalid, OSError) as e:
        raise ValidationError(str(path), f"not a readable Parquet file ({e})") from None
    names = set(pf.schema_arrow.names)
    for c in columns:
        if c not in names:
            raise ValidationError(str(path), f"missing column {c!r}")
    return pf


def read_columns(path: Path, columns: list[str], what: str) -> pa.Table:
    return open_component(path, columns, what).read(columns=columns)


def enum_values(col: pa.ChunkedArray | pa.Array, names: dict[str, int], where: str, field: str) -> np.ndarray:
    """Camera or laser names as ints, whether stored as int8 or as strings ("FRONT", "1")."""
    values = col.to_pylist()
    out = np.empty(len(values), dtype=np.int64)
    for i, v in enumerate(values):
        if isinstance(v, (int, np.integer)) or isinstance(v, str) and v.strip().isdigit():
            out[i] = int(v)
        elif isinstance(v, str) and v.strip().upper() in names:
            out[i] = names[v.strip().upper()]
        else:
            raise ValidationError(where, f"{field}: unknown value {v!r}")
    return out


def parse_enum(value, names: dict[str, int], field: str) -> int:
    """One camera or laser name given by a user (int, "1" or "FRONT")."""
    if isinstance(value, (int, np.integer)):
        return int(value)
    s = str(value).strip().upper()
    if s.isdigit():
        return int(s)
    if s in names:
        return names[s]
    raise ValueError(f"unknown {field} {value!r}; known: {sorted(names)}")


def transforms(col: pa.ChunkedArray | pa.Array, where: str, field: str) -> np.ndarray:
    """A column of 4x4 row-major transforms (16 float32 or float64 each) as (N, 4, 4) float64."""
    if isinstance(col, pa.ChunkedArray):
        col = col.combine_chunks()
    if col.null_count:
        raise ValidationError(where, f"{field}: null transform")
    if not (
        pa.types.is_list(col.type)
        or pa.types.is_fixed_size_list(col.type)
        or pa.types.is_large_list(col.type)
    ):
        raise ValidationError(where, f"{field}: expected a list of 16 numbers, got {col.type}")
    if not pa.types.is_fixed_size_list(col.type):
        lengths = col.value_lengths().to_numpy(zero_copy_only=False)
        if np.any(lengths != 16):
            raise ValidationError(
                where, f"{field}: a transform has {int(lengths[lengths != 16][0])} numbers, not 16"
            )
    elif col.type.list_size != 16:
        raise ValidationError(where, f"{field}: transforms of {col.type.list_size} numbers, not 16")
    flat = col.flatten().to_numpy(zero_copy_only=False).astype(np.float64)
    T = flat.reshape(-1, 4, 4)
    if not np.all(np.isfinite(T)):
        raise ValidationError(where, f"{field}: non-finite values")
    return T


def floats(col, where: str, field: str, allow_null: bool = False) -> np.ndarray:
    """A numeric column as float64 (nulls -> NaN when allowed)."""
    if isinstance(col, pa.ChunkedArray):
        col = col.combine_chunks()
    if col.null_count and not allow_null:
        raise ValidationError(where, f"{field}: null values")
    return col.to_numpy(zero_copy_only=False).astype(np.float64)


class RowLookup:
    """Random access to rows of a big component by key, decoding one row group at a time.

    LiDAR components hold ~1 GB per segment; reading them whole is out of the question. The keys are
    read once; a row is fetched by decoding (and caching) its row group, which is cheap when rows are
    requested in file order, as they are when two components share their writer's ordering.
    """

    def __init__(self, path: Path, key_columns: list[str], value_columns: list[str], what: str):
        self.path = path
        self.pf = open_component(path, key_columns + value_columns, what)
        self.value_columns = value_columns
        self.index: dict[tuple, tuple[int, int]] = {}
        for rg in range(self.pf.num_row_groups):
            keys = self.pf.read_row_group(rg, columns=key_columns)
            cols = [keys.column(c).to_pylist() for c in key_columns]
            for i, key in enumerate(zip(*cols)):
                self.index[key] = (rg, i)
        self._cached: tuple[int, pa.Table] | None = None

    def __contains__(self, key) -> bool:
        return key in self.index

    def row(self, key) -> dict:
        rg, i = self.index[key]
        if self._cached is None or self._cached[0] != rg:
            self._cached = (rg, self.pf.read_row_group(rg, columns=self.value_columns))
        table = self._cached[1]
        return {c: table.column(c)[i] for c in self.value_columns}


def list_values(scalar, where: str, field: str) -> np.ndarray:
    """The numbers of one list cell as float32/float64 numpy."""
    if scalar is None or not scalar.is_valid:
        raise ValidationError(where, f"{field}: null")
    return scalar.values.to_numpy(zero_copy_only=False)
