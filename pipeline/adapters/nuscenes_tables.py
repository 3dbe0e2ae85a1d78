"""The nuScenes v1.0 relational JSON tables, loaded without the devkit.

Only the tables and fields the adapter needs are checked; a missing table or field raises a
ValidationError naming the JSON file and the field. Records are kept as the plain dicts of the JSON.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType

import numpy as np

from cache_schema.errors import ValidationError
from fr3d_core import rigid
from fr3d_core.sensors import quaternion
from pipeline.adapters.common import as_matrix, load_json

# table -> fields every record must have
REQUIRED = MappingProxyType({
    "scene": ("token", "name", "log_token"),
    "sample": ("token", "timestamp", "scene_token"),
    "sample_data": (
        "token",
        "sample_token",
        "ego_pose_token",
        "calibrated_sensor_token",
        "filename",
        "width",
        "height",
        "timestamp",
        "is_key_frame",
    ),
    "sensor": ("token", "channel", "modality"),
    "calibrated_sensor": ("token", "sensor_token", "translation", "rotation", "camera_intrinsic"),
    "ego_pose": ("token", "translation", "rotation", "timestamp"),
})
# Needed for motion masks only; without them the adapter writes no masks and says so.
OPTIONAL = MappingProxyType({
    "sample_annotation": (
        "token",
        "sample_token",
        "instance_token",
        "attribute_tokens",
        "translation",
        "size",
        "rotation",
        "prev",
        "next",
    ),
    "attribute": ("token", "name"),
    "log": ("token", "location"),
})


@dataclass
class Tables:
    """Tables of one release folder (``v1.0-trainval``, ``v1.0-mini``, ``v1.0-test``), indexed by token."""

    folder: Path
    rows: dict[str, dict[str, dict]] = field(default_factory=dict)

    def path(self, table: str) -> Path:
        return self.folder / f"{table}.json"

    def has(self, table: str) -> bool:
        return table in self.rows

    def get(self, table: str, token: str, wanted_by: str = "") -> dict:
        try:
            return self.rows[table][token]
        except KeyError:
            raise ValidationError(
                str(self.path(table)), f"no record with token {token!r}{wanted_by}"
            ) from None

    def transform(self, table: str, rec: dict) -> np.ndarray:
        """``[R(q) | t]`` (4, 4) of an ego_pose / calibrated_sensor / sample_annotation record."""
        where = f"{self.path(table)}: token {rec['token']}"
        t = as_matrix(rec["translation"], (3,), where, "translation")
        q = as_matrix(rec["rotation"], (4,), where, "rotation")
        if abs(np.linalg.norm(q) - 1.0) > 1e-3:
            raise ValidationError(
                where, f"rotation: quaternion [w, x, y, z] of norm {np.linalg.norm(q):.4f}, not 1"
            )
        return rigid.make(quaternion.wxyz_to_matrix(q), t)


def load_tables(folder: Path) -> Tables:
    """Read the required tables (all must exist) and the optional ones (where present)."""
    tables = Tables(Path(folder))
    for name, fields_ in {**REQUIRED, **OPTIONAL}.items():
        path = tables.path(name)
        if not path.is_file():
            if name in REQUIRED:
                raise ValidationError(str(path), f"missing table {name}.json")
            continue
        data = load_json(path)
        if not isinstance(data, list):
            raise ValidationError(str(path), "a table must be a JSON list of records")
        index = {}
        for i, rec in enumerate(data):
            missing = [f for f in fields_ if not isinstance(rec, dict) or f not in rec]
            if missing:
                raise ValidationError(str(path), f"record {i}: missing field {missing[0]!r}")
            index[rec["token"]] = rec
        tables.rows[name] = index
    return tables
