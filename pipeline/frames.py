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
from cache_schema.manifest import resolve_path
from fr3d_core.teacher.preprocess import CropRecord, apply_crop, plan_crop, transform_intrinsics
from pipeline import images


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

    PNG/JPEG decoding releases the GIL, so a small thread pool keeps both cores busy.
    """
    wanted = sequences or sequence_ids(table)
    rows = table.to_pylist()
    by_seq: dict[str, list[dict]] = {s: [] for s in wanted}
    for r in rows:
        if r[C.COL_SEQUENCE] in by_seq:
            by_seq[r[C.COL_SEQUENCE]].append(r)

    def path(p):
        return resolve_path(p, dataset_root, derived_root)

    out = []
    with ThreadPoolExecutor(threads) as pool:
        for seq in wanted:
            rs = sorted(by_seq[seq], key=lambda r: r[C.COL_FRAME])
            if not rs:
                raise KeyError(f"sequence {seq!r} is not in the manifest")
            rgb = np.stack(list(pool.map(lambda r: images.read_rgb(path(r[C.COL_IMAGE])), rs)))
            d = m = ins = None
            if depth and rs[0][C.COL_DEPTH] is not None:
                d = np.stack(list(pool.map(lambda r: images.read_depth(path(r[C.COL_DEPTH])), rs)))
            if motion and rs[0][C.COL_MOTION] is not None:
                m = np.stack(list(pool.map(lambda r: images.read_mask(path(r[C.COL_MOTION])), rs)))
            if instance and rs[0][C.COL_INSTANCE] is not None:
                ins = np.stack(list(pool.map(lambda r: images.read_instances(path(r[C.COL_INSTANCE])), rs)))
            out.append(
                SequenceFrames(
                    dataset=rs[0][C.COL_DATASET],
                    split=rs[0][C.COL_SPLIT],
                    sequence_id=seq,
                    rgb=rgb,
                    K=np.stack([[[r["fx"], 0, r["cx"]], [0, r["fy"], r["cy"]], [0, 0, 1]] for r in rs]).astype(float),
                    c2w=np.stack([np.asarray(r[C.COL_C2W]).reshape(4, 4) for r in rs]),
                    timestamps_ns=np.asarray([r[C.COL_TIMESTAMP] for r in rs], dtype=np.int64),
                    depth=d,
                    motion=m,
                    instance=ins,
                    extras=[json.loads(r[C.COL_EXTRAS]) for r in rs],
                )
            )
    return out


def store_crop(attrs: dict) -> CropRecord:
    """The preprocessing record of a token store (its ``crop`` attribute)."""
    return CropRecord(**{k: tuple(v) if isinstance(v, list) else v for k, v in attrs["crop"].items()})


def teacher_images(rgb: np.ndarray, crop: CropRecord) -> torch.Tensor:
    """(T, H, W, 3) uint8 frames -> (T, 3, H', W') float in [-1, 1], resized and cropped as ``crop`` says."""
    x = torch.from_numpy(np.ascontiguousarray(rgb)).permute(0, 3, 1, 2).float()
    if crop.out_size != crop.in_size or crop.resized != crop.in_size:
        x = apply_crop(x, crop).clamp(0, 255)
    return x / 127.5 - 1.0


def prepare_for_teacher(s: SequenceFrames, long_side: int, crop: CropRecord | None = None) -> dict:
    """A sequence resized and cropped as the teacher expects, with depth, masks and intrinsics to match.

    Args:
        crop: the record to apply (a token store's); default: planned for ``long_side``.

    Returns numpy arrays: rgb (T, 3, H, W) uint8, depth (T, H, W) (nearest resampling), K (T, 3, 3), c2w,
    and motion (T, H, W) bool / instance (T, H, W) int where the sequence has them.
    """
    H, W = s.rgb.shape[1:3]
    rec = crop or plan_crop((H, W), long_side)
    rgb = torch.from_numpy(s.rgb).permute(0, 3, 1, 2)
    same = rec.out_size == (H, W) and rec.resized == (H, W)

    def nearest(m):
        if m is None or same:
            return m
        t = torch.from_numpy(np.ascontiguousarray(m).astype(np.float32))[:, None]
        return apply_crop(t, rec, mode="nearest-exact")[:, 0].numpy().astype(m.dtype)

    if not same:
        rgb = apply_crop(rgb.float(), rec).round().clamp(0, 255).to(torch.uint8)
    K = transform_intrinsics(torch.from_numpy(s.K), rec).numpy()
    out = {"id": f"{s.split}/{s.sequence_id}", "rgb": rgb.numpy(), "depth": nearest(s.depth), "K": K, "c2w": s.c2w}
    if s.motion is not None:
        out["motion"] = nearest(s.motion)
    if s.instance is not None:
        out["instance"] = nearest(s.instance)
    return out
