"""The adapter interface that every dataset implements (synthetic, KITTI, nuScenes, Waymo, RE10K, ...).

An adapter knows one dataset's on-disk layout. It lists its splits, lists the input files that
determine its output (for the ingest fingerprint), and scans a split into :class:`FrameRecord` rows
with paths relative to its root. It reports what it skipped and why; it never drops data silently.
Errors in the data raise :class:`cache_schema.ValidationError` naming the file and the field.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from pathlib import Path

from cache_schema.manifest import FrameRecord


@dataclass
class SkipRecord:
    """Something an adapter did not turn into a frame, and why (shown in the ingest summary)."""

    where: str
    reason: str


@dataclass
class AdapterResult:
    records: list[FrameRecord] = field(default_factory=list)
    skipped: list[SkipRecord] = field(default_factory=list)


class DatasetAdapter(ABC):
    """Base class of dataset adapters.

    Args:
        root: the dataset's root folder; manifest paths are relative to it.
        derived_root: a folder (``$FR3D_CACHE/derived/<dataset>``) where the adapter may write files it
            derives (projected LiDAR depth, rasterised motion masks); the manifest refers to them as
            ``derived://<path relative to derived_root>``. Write them atomically.
        options: adapter-specific options (e.g. ``camera`` for Waymo); they enter the fingerprint.
    """

    #: registry name, also the manifest's ``dataset`` column
    name: str = ""
    #: bump when the adapter's output for the same files changes, so old manifests are rebuilt
    version: str = "1"

    def __init__(self, root: Path, derived_root: Path | None = None, **options):
        self.root = Path(root)
        self.derived_root = Path(derived_root) if derived_root is not None else None
        self.options = options

    @abstractmethod
    def splits(self) -> list[str]:
        """Splits available under ``root``."""

    @abstractmethod
    def input_files(self, split: str) -> list[Path]:
        """Every file whose content determines the split's manifest (for the change fingerprint)."""

    @abstractmethod
    def scan(self, split: str) -> AdapterResult:
        """Read the split's metadata into manifest records (paths relative to ``root``)."""
