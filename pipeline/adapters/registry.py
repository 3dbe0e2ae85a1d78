"""Imports every adapter module so that each registers itself. Add new adapters here."""

from pipeline.adapters import synthetic  # noqa: F401
from pipeline.adapters import kitti  # noqa: F401
from pipeline.adapters import nuscenes  # noqa: F401
from pipeline.adapters import waymo  # noqa: F401
from pipeline.adapters import re10k  # noqa: F401
from pipeline.adapters import dre10k  # noqa: F401
