"""Every dataset adapter by its ``name`` (the manifest's ``dataset`` column). Add new adapters here."""

from __future__ import annotations

from pathlib import Path
from types import MappingProxyType

from pipeline.adapters.base import DatasetAdapter
from pipeline.adapters.dre10k import DynamicRE10KAdapter
from pipeline.adapters.kitti import KittiAdapter
from pipeline.adapters.nuscenes import NuScenesAdapter
from pipeline.adapters.re10k import RealEstate10KAdapter
from pipeline.adapters.synthetic import SyntheticAdapter
from pipeline.adapters.waymo import WaymoAdapter

ADAPTERS = MappingProxyType({cls.name: cls for cls in (
    SyntheticAdapter, KittiAdapter, NuScenesAdapter, WaymoAdapter, RealEstate10KAdapter, DynamicRE10KAdapter)})


def get_adapter(name: str, root: Path, derived_root: Path | None = None, **options) -> DatasetAdapter:
    """Instantiate the adapter registered as ``name``."""
    if name not in ADAPTERS:
        raise KeyError(f"unknown dataset {name!r}; known: {sorted(ADAPTERS)}")
    return ADAPTERS[name](root, derived_root=derived_root, **options)


def known_datasets() -> list[str]:
    return sorted(ADAPTERS)
