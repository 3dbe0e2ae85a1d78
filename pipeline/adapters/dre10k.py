"""Dynamic-RE10K (WildRayZer, CVPR 2026) adapter: per-clip JSON metadata, frames, test motion masks.

Layout read (``root`` = the ``dynamic_re10k`` folder, as downloaded from ``uva-cv-lab/Dynamic-RE10K``)::

    <root>/<split>/full_list.txt                 optional: one metadata JSON path per line
    <root>/<split>/metadata/<clip>.json          used when there is no full_list.txt
    <root>/<split>/images/...                    frames, referenced from the JSON
    <root>/test/binary_masks/<clip>/<NNNNN>.npy  0/1 motion masks (numbered from 00000 or 00001)
    <root>/test/<name>_view_idx.json             optional: {clip: {"context": [..], "target": [..]}}

Per-clip JSON (as read by the reference loader ``data/dataset_scene_official.py``): ``scene_name`` and
``frames[]`` with ``image_path`` (relative to the metadata folder), ``fxfycxcy`` (pixels of the stored
image) and ``w2c`` (4x4 world-to-camera, OpenCV), or ``transform_matrix`` (camera-to-world) instead.

Manifest: ``c2w = inv(w2c)`` in the clip's own world (arbitrary scale, ``extras.scale``); no depth; motion
masks from ``binary_masks`` (converted to 8-bit PNG, nearest-resized to the image when the sizes differ)
where a clip has them. The metadata carries no timestamps: ``timestamp_ns`` is the frame index
(``extras.timestamp_source``) unless every frame has a numeric ``timestamp`` (read as microseconds).
Context/target roles from any ``*_view_idx.json`` of the split go to ``extras.views``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from cache_schema.errors import ValidationError
from cache_schema.manifest import FrameRecord
from fr3d_core import rigid
from pipeline.adapters.base import AdapterResult, DatasetAdapter, SkipRecord
from pipeline.adapters.common import (
    as_matrix,
    check_rigid,
    frame_record,
    image_size,
    load_json,
    relpath,
    split_folders,
    write_derived_mask,
)

FULL_LIST = "full_list.txt"
METADATA_DIR = "metadata"
MASKS_DIR = "binary_masks"
VIEW_IDX_GLOB = "*_view_idx.json"


@dataclass
class _Clip:
    """What every frame of a clip needs from its metadata file and the split's mask and view files."""

    split: str
    meta: Path
    name: str  # scene_name (or the metadata file's stem): the sequence id
    where: str
    frames: list
    mask_dir: Path | None
    mask_offset: int  # 1 where the clip's masks are numbered from 00001
    use_ts: bool  # every frame has a numeric timestamp
    views: dict[str, dict[int, str]]


class DynamicRE10KAdapter(DatasetAdapter):
    name = "dre10k"
    version = "1"

    def splits(self) -> list[str]:
        return split_folders(self.root, lambda p: (p / FULL_LIST).is_file() or (p / METADATA_DIR).is_dir())

    def metadata_files(self, split: str) -> list[Path]:
        """The clips' JSON files: from full_list.txt if present, else every metadata/*.json."""
        lst = self.root / split / FULL_LIST
        if not lst.is_file():
            return sorted((self.root / split / METADATA_DIR).glob("*.json"))
        out = []
        for n, line in enumerate(lst.read_text().splitlines(), start=1):
            line = line.strip()
            if not line:
                continue
            p = Path(line)
            # Lines are written relative to the folder above dynamic_re10k/ ("dynamic_re10k/test/..."),
            # to the root, or to the split folder; accept each, but the file must live under root.
            candidates = (
                [p] if p.is_absolute() else [self.root.parent / p, self.root / p, self.root / split / p]
            )
            if not p.is_absolute() and len(p.parts) > 1:
                candidates.append(self.root / Path(*p.parts[1:]))  # root folder renamed
            hit = next((c for c in candidates if c.is_file()), None)
            if hit is None:
                raise ValidationError(f"{lst}:{n}", f"metadata file {line!r} not found")
            try:
                hit.resolve().relative_to(self.root.resolve())
            except ValueError:
                raise ValidationError(
                    f"{lst}:{n}", f"metadata file {line!r} is outside the dataset root"
                ) from None
            out.append(hit)
        return out

    def input_files(self, split: str) -> list[Path]:
        files = self.metadata_files(split)
        lst = self.root / split / FULL_LIST
        files += [lst] if lst.is_file() else []
        files += sorted((self.root / split).glob(VIEW_IDX_GLOB))
        masks = self.root / split / MASKS_DIR
        if masks.is_dir():
            files += sorted(masks.rglob("*.npy"))
        return files

    def _views(self, split: str) -> dict[str, dict[str, dict[int, str]]]:
        """clip -> {view file name: {frame index: "context" | "target"}}."""
        out: dict[str, dict[str, dict[int, str]]] = {}
        for path in sorted((self.root / split).glob(VIEW_IDX_GLOB)):
            data = load_json(path)
            if not isinstance(data, dict):
                raise ValidationError(str(path), "expected an object {clip: {context: [...], target: [...]}}")
            key = path.name.removesuffix("_view_idx.json")
            for clip, v in data.items():
                if v is None:
                    continue
                try:
                    roles = {int(i): "context" for i in v["context"]}
                    roles.update({int(i): "target" for i in v["target"]})
                except (KeyError, TypeError, ValueError):
                    raise ValidationError(
                        str(path), f"{clip}: needs integer lists 'context' and 'target'"
                    ) from None
                out.setdefault(clip, {})[key] = roles
        return out

    def scan(self, split: str) -> AdapterResult:
        result = AdapterResult()
        views = self._views(split)
        for meta in self.metadata_files(split):
            self._scan_clip(split, meta, views, result)
        return result

    def _mask_dir(self, split: str, clip: str) -> tuple[Path | None, int]:
        """The clip's mask folder and its numbering offset (0 or 1), as the reference loader detects it."""
        d = self.root / split / MASKS_DIR / clip
        if not d.is_dir():
            return None, 0
        one_based = (d / "00001.npy").is_file() and not (d / "00000.npy").is_file()
        return d, 1 if one_based else 0

    def _open_clip(self, split: str, meta: Path, views, skipped: list[SkipRecord]) -> _Clip:
        """A clip's metadata JSON, its mask folder and view roles; a test clip without masks is reported."""
        data = load_json(meta)
        if not isinstance(data, dict) or not isinstance(data.get("frames"), list):
            raise ValidationError(str(meta), "expected an object with a 'frames' list")
        frames = data["frames"]
        name = str(data.get("scene_name") or meta.stem)
        base = name.split("_context_")[0]  # the loader's rule for the mask folder name
        where = f"dre10k/{split}/{name}"
        mask_dir, offset = self._mask_dir(split, base)
        if split == "test" and mask_dir is None:
            skipped.append(SkipRecord(where, "no binary_masks folder for this clip: no motion masks"))
        use_ts = bool(frames) and all(
            isinstance(f, dict) and isinstance(f.get("timestamp"), (int, float)) for f in frames
        )
        clip_views = views.get(name) or views.get(base) or {}
        return _Clip(split, meta, name, where, frames, mask_dir, offset, use_ts, clip_views)

    def _scan_clip(self, split: str, meta: Path, views, result: AdapterResult) -> None:
        clip = self._open_clip(split, meta, views, result.skipped)
        k = 0
        for i, f in enumerate(clip.frames):
            record = self._frame_record(clip, i, f, k, result.skipped)
            if record is not None:
                result.records.append(record)
                k += 1

    def _frame_record(self, clip: _Clip, i: int, f, k: int, skipped: list[SkipRecord]) -> FrameRecord | None:
        """Frame ``i`` of the metadata as manifest row ``k``, or None (reported) when its image is missing."""
        fwhere = f"{clip.meta}: frames[{i}]"
        intrinsics, c2w = _frame_camera(f, fwhere)
        # Lexical, not resolved: the manifest path must stay under root.
        img = _normalise(clip.meta.parent / f["image_path"])
        try:
            rel_img = relpath(img, self.root)
        except ValueError:
            raise ValidationError(fwhere, f"image_path {f['image_path']!r} leaves the dataset root") from None
        if not img.is_file():
            skipped.append(SkipRecord(f"{clip.where} frame {i}", f"image {f['image_path']} missing"))
            return None
        w, h = image_size(img)
        mask_path = self._frame_mask(clip, i, w, h, skipped)
        return frame_record(
            self,
            clip.split,
            clip.name,
            k,
            timestamp_ns=int(np.round(f["timestamp"] * 1000)) if clip.use_ts else i,
            image_path=rel_img,
            size=(w, h),
            intrinsics=intrinsics,
            cam_to_world=c2w,
            motion_mask_path=mask_path,
            extras={
                "scale": "arbitrary",
                "source_frame": i,
                "timestamp_source": "frame timestamp (us)"
                if clip.use_ts
                else "frame index (no time in the metadata)",
                "motion_mask_source": "binary_masks" if mask_path else "none",
                "views": {name: roles.get(i) for name, roles in clip.views.items()},
                "clean_image_path": f.get("gt_image_path"),
                "world_frame": "the clip's own world (arbitrary scale, not re-centred)",
                "distortion": None,
            },
        )

    def _frame_mask(self, clip: _Clip, i: int, w: int, h: int, skipped: list[SkipRecord]) -> str | None:
        """The derived motion mask of frame ``i`` where the clip has masks (a missing one is reported)."""
        if clip.mask_dir is None:
            return None
        npy = clip.mask_dir / f"{i + clip.mask_offset:05d}.npy"
        if not npy.is_file():
            skipped.append(SkipRecord(f"{clip.where} frame {i}", f"mask {npy.name} missing: no motion mask"))
            return None
        return self._convert_mask(clip.split, clip.name, i, npy, w, h)

    def _convert_mask(self, split, clip, i, npy: Path, w: int, h: int) -> str:
        try:
            m = np.load(npy, allow_pickle=False)
        except (ValueError, OSError) as e:
            raise ValidationError(str(npy), f"not a .npy array ({e})") from None
        if m.ndim == 3 and m.shape[-1] == 1:
            m = m[..., 0]
        if m.ndim != 2:
            raise ValidationError(str(npy), f"motion mask must be 2-D, got shape {m.shape}")
        m = (m > 0).astype(np.uint8)
        if m.shape != (h, w):
            m = cv2.resize(m, (w, h), interpolation=cv2.INTER_NEAREST)
        return write_derived_mask(self, f"{split}/{clip}/motion/{i:05d}.png", m > 0)


def _frame_camera(f, fwhere: str) -> tuple[np.ndarray, np.ndarray]:
    """(fx, fy, cx, cy) and camera-to-world of one metadata frame, from ``w2c`` or ``transform_matrix``."""
    if not isinstance(f, dict) or "image_path" not in f:
        raise ValidationError(fwhere, "missing field 'image_path'")
    if "fxfycxcy" not in f:
        raise ValidationError(fwhere, "missing field 'fxfycxcy'")
    intrinsics = as_matrix(f["fxfycxcy"], (4,), fwhere, "fxfycxcy")
    if "w2c" in f:
        c2w = rigid.invert(check_rigid(as_matrix(f["w2c"], (4, 4), fwhere, "w2c"), fwhere, "w2c"))
    elif "transform_matrix" in f:
        c2w = check_rigid(
            as_matrix(f["transform_matrix"], (4, 4), fwhere, "transform_matrix"), fwhere, "transform_matrix"
        )
    else:
        raise ValidationError(fwhere, "missing field 'w2c' (or 'transform_matrix')")
    return intrinsics, c2w


def _normalise(p: Path) -> Path:
    """Collapse ``..`` lexically (image paths are written relative to the metadata folder)."""
    parts: list[str] = []
    for part in p.parts:
        if part == ".." and parts and parts[-1] not in ("..", p.anchor):
            parts.pop()
        elif part != ".":
            parts.append(part)
    return Path(*parts)
