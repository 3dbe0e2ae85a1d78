"""Load a manifest's frames (images, depth, masks, cameras) into memory, one sequence at a time."""

from __future__ import annotations

import json
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import torch

from cache_schema import constants as C
from cache_schema.errors import ValidationError
from cache_schema.manifest import resolve_path
from fr3d_core.teacher.preprocess import CropRecord, apply_crop, plan_crop, transform_intrinsics
from pipeline.data import images
from pipeline.infra import paths


@dataclass
class SequenceFrames:
    """One sequence in memory. T frames of one size (H, W)."""

    dataset: str
    split: str
    sequence_id: str
    rgb: np.ndarray  # (T, H, W, 3) uint8
    K: np.ndarray  # (T, 3, 3) float64
    c2w: np.ndarray  # (T, 4, 4) float64
    timestamps_ns: np.ndarray  # (T,) int64
    depth: np.ndarray | None = None  # (T, H, W) float32, 0 = invalid
    motion: np.ndarray | None = None  # (T, H, W) bool
    instance: np.ndarray | None = None  # (T, H, W) uint16
    extras: list[dict] | None = None

    def __len__(self) -> int:
        return len(self.rgb)


def sequence_ids(table: pa.Table) -> list[str]:
    """Sequence ids in manifest order."""
    seen = {}
    for s in table.column(C.COL_SEQUENCE).to_pylist():
        seen.setdefault(s, None)
    return list(seen)


def load_sequences(
    table: pa.Table,
    dataset_root: Path,
    sequences: list[str] | None = None,
    depth: bool = True,
    motion: bool = False,
    instance: bool = False,
    derived_root: Path | None = None,
    threads: int = 2,
) -> list[SequenceFrames]:
    """Decode the frames of ``sequences`` (default all) of a manifest table.

    Every decoded image must have the manifest's size and every depth map or mask its image's: a file
    replaced after ingest is a ValidationError naming it, not a silently resampled or mis-stacked frame.
    PNG/JPEG decoding releases the GIL, so a small thread pool keeps both cores busy.
    """
    if not str(dataset_root) or not Path(dataset_root).is_absolute():
        # A relative root would resolve against whatever folder the reader runs in.
        raise ValidationError(f"manifest of {_datasets(table)}",
                              f"dataset root {str(dataset_root)!r} is not an absolute path; ingest again")
    wanted = sequences or sequence_ids(table)
    by_seq: dict[str, list[dict]] = {s: [] for s in wanted}
    for r in table.to_pylist():
        if r[C.COL_SEQUENCE] in by_seq:
            by_seq[r[C.COL_SEQUENCE]].append(r)
    out = []
    with ThreadPoolExecutor(threads) as pool:
        for seq in wanted:
            rs = sorted(by_seq[seq], key=lambda r: r[C.COL_FRAME])
            if not rs:
                raise KeyError(f"sequence {seq!r} is not in the manifest")
            # derived:// files (projected LiDAR depth, masks, Waymo's extracted JPEGs) default to the cache's
            # derived folder of the dataset, where ingest wrote them and load_manifest checks them
            derived = derived_root or paths.cache_root() / C.DERIVED_DIR / rs[0][C.COL_DATASET]
            files = _Files(pool, rs, Path(dataset_root), derived)
            rgb = files.read(C.COL_IMAGE, images.read_rgb)
            out.append(
                SequenceFrames(
                    dataset=rs[0][C.COL_DATASET],
                    split=rs[0][C.COL_SPLIT],
                    sequence_id=seq,
                    rgb=rgb,
                    K=np.stack([[[r["fx"], 0, r["cx"]], [0, r["fy"], r["cy"]], [0, 0, 1]] for r in rs]).astype(float),
                    c2w=np.stack([np.asarray(r[C.COL_C2W]).reshape(4, 4) for r in rs]),
                    timestamps_ns=np.asarray([r[C.COL_TIMESTAMP] for r in rs], dtype=np.int64),
                    depth=files.read(C.COL_DEPTH, images.read_depth, missing=0.0) if depth else None,
                    motion=files.read(C.COL_MOTION, images.read_mask) if motion else None,
                    instance=files.read(C.COL_INSTANCE, images.read_instances) if instance else None,
                    extras=[json.loads(r[C.COL_EXTRAS]) for r in rs],
                )
            )
    return out


def _datasets(table: pa.Table) -> str:
    pairs = {(r[C.COL_DATASET], r[C.COL_SPLIT]) for r in table.select([C.COL_DATASET, C.COL_SPLIT]).to_pylist()}
    return ", ".join(f"{d}/{s}" for d, s in sorted(pairs)) or "an empty table"


@dataclass
class _Files:
    """The files of one sequence's manifest rows, decoded in parallel and checked against the manifest."""

    pool: ThreadPoolExecutor
    rows: list[dict]
    dataset_root: Path
    derived_root: Path | None

    def _where(self, r: dict, rel: str) -> str:
        return f"{r[C.COL_DATASET]}/{r[C.COL_SPLIT]}/{r[C.COL_SEQUENCE]}/frame {r[C.COL_FRAME]}: {rel}"

    def _read_one(self, r: dict, column: str, reader) -> np.ndarray:
        rel = r[column]
        where = self._where(r, rel)
        img = reader(resolve_path(rel, self.dataset_root, self.derived_root, where=where))
        size = (int(r[C.COL_WIDTH]), int(r[C.COL_HEIGHT]))
        if (img.shape[1], img.shape[0]) != size:
            what = "image" if column == C.COL_IMAGE else f"{column} file"
            raise ValidationError(where, f"{what} is {img.shape[1]}x{img.shape[0]} but the manifest says "
                                         f"{size[0]}x{size[1]} (file replaced after ingest?)")
        return img

    def read(self, column: str, reader, missing: float | None = None) -> np.ndarray | None:
        """(T, H, W, ...) of ``column``'s files; None where no frame has one. Frames without one are
        ``missing`` (depth: 0 = invalid) or, where there is no neutral value (a mask), an error."""
        have = [r for r in self.rows if r[column] is not None]
        if not have:
            return None
        if len(have) < len(self.rows) and missing is None:
            gap = next(r for r in self.rows if r[column] is None)
            raise ValidationError(self._where(gap, f"no {column}"),
                                  f"{len(have)} of the sequence's {len(self.rows)} frames have a {column}; "
                                  f"a sequence needs one on every frame or on none")
        decoded = iter(self.pool.map(lambda r: self._read_one(r, column, reader), have))
        frames = [next(decoded) if r[column] is not None else None for r in self.rows]
        like = next(f for f in frames if f is not None)
        return np.stack([f if f is not None else np.full_like(like, missing) for f in frames])


def store_crop(attrs: dict) -> CropRecord:
    """The preprocessing record of a token store (its ``crop`` attribute)."""
    return CropRecord(**{k: tuple(v) if isinstance(v, list) else v for k, v in attrs["crop"].items()})


def teacher_images(rgb: np.ndarray, crop: CropRecord) -> torch.Tensor:
    """(T, H, W, 3) uint8 frames -> (T, 3, H', W') float in [-1, 1], resized and cropped as ``crop`` says."""
    x = torch.from_numpy(np.ascontiguousarray(rgb)).permute(0, 3, 1, 2).float()
    if crop.out_size != crop.in_size or crop.resized != crop.in_size:
        x = apply_crop(x, crop).clamp(0, 255)
    return x / 127.5 - 1.0


def crop_rgb(rgb: np.ndarray, crop: CropRecord) -> np.ndarray:
    """(T, H, W, 3) uint8 frames -> (T, 3, H', W') uint8, resized and cropped as ``crop`` says and rounded: the
    pictures of what the teacher saw (its input itself stays float: :func:`teacher_images`)."""
    x = torch.from_numpy(np.ascontiguousarray(rgb)).permute(0, 3, 1, 2)
    if crop.out_size != crop.in_size or crop.resized != crop.in_size:
        x = apply_crop(x.float(), crop).round().clamp(0, 255).to(torch.uint8)
    return x.numpy()


def prepare_for_teacher(s: SequenceFrames, long_side: int, crop: CropRecord | None = None) -> dict:
    """A sequence resized and cropped as the teacher expects, with depth, masks and intrinsics to match.

    Args:
        crop: the record to apply (a token store's); default: planned for ``long_side``.

    Returns numpy arrays: rgb (T, 3, H, W) uint8, depth (T, H, W) (nearest resampling), K (T, 3, 3), c2w,
    and motion (T, H, W) bool / instance (T, H, W) int where the sequence has them.
    """
    H, W = s.rgb.shape[1:3]
    rec = crop or plan_crop((H, W), long_side)
    same = rec.out_size == (H, W) and rec.resized == (H, W)

    def nearest(m):
        if m is None or same:
            return m
        t = torch.from_numpy(np.ascontiguousarray(m).astype(np.float32))[:, None]
        return apply_crop(t, rec, mode="nearest-exact")[:, 0].numpy().astype(m.dtype)

    K = transform_intrinsics(torch.from_numpy(s.K), rec).numpy()
    out = {"id": f"{s.split}/{s.sequence_id}", "rgb": crop_rgb(s.rgb, rec), "depth": nearest(s.depth), "K": K,
           "c2w": s.c2w}
    if s.motion is not None:
        out["motion"] = nearest(s.motion)
    if s.instance is not None:
        out["instance"] = nearest(s.instance)
    return out
