"""A small Python API over the caches, for notebooks: a token store as an xarray Dataset, decoded by its own
teacher, and joined to the manifest rows (RGB, ground truth) its frames came from.

    from pipeline.data import api
    ds = api.open_store("synthetic", "val")              # lazy; coords sequence_id, frame_index, timestamp_ns, ...
    seq = api.sequence(ds, "seq_0000")                   # the frames of one sequence
    out = api.decode(seq.isel(frame=[5, 9]))             # depth, points, conf, c2w, intrinsics (numpy)
    gt = api.ground_truth(seq.isel(frame=[5, 9]))        # rgb, depth, motion, K, c2w at the teacher's input size
    api.manifest_rows(seq)                               # the manifest rows of those frames (pandas)

A store is found by dataset and split, never by globbing its ``<preset>-<sha12>/<H>x<W>-<codec>.zarr`` path, and its
teacher by the hash of its weights (:func:`pipeline.data.stores.store_teacher`), so a moved cache still decodes.
xarray is the ``notebook`` extra's; nothing else in the pipeline imports this module.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

import cache_schema.token_store as TS
from cache_schema import constants as C
from cache_schema.errors import ValidationError
from pipeline.infra import paths

# Dask chunks of the spatial tokens: frames per chunk so that one chunk holds about this many float32 bytes.
# The store's one-frame chunks (safe for concurrent writers) would be one Dask task per frame.
CHUNK_BYTES = 64 * 2**20

FRAME_COORDS = (TS.SEQUENCE_ID, TS.FRAME_INDEX, TS.TIMESTAMP, TS.MANIFEST_ROW)
SEQUENCE_COORDS = (TS.SEQ_OFFSET, TS.SEQ_LENGTH, TS.SEQ_COMPLETE)


def find_store(dataset: str, split: str, teacher: str | os.PathLike | None = None) -> Path:
    """The token store of a split: the one made by ``teacher`` (weights; None: the shipped teacher, else
    the split's only store). A ValidationError names what is missing or ambiguous."""
    from pipeline.data.stores import resolve_stores

    spec = f"{dataset}/{split}"
    if teacher is not None:
        return resolve_stores((spec,), str(teacher))[0]
    try:
        return resolve_stores((spec,))[0]
    except ValidationError:
        split_dir = paths.tokens_dir() / dataset / split
        found = sorted(p for p in split_dir.glob("*/*.zarr") if (p / "zarr.json").exists())
        if len(found) == 1:
            return found[0]
        if not found:
            raise ValidationError(str(split_dir), f"no token store for {spec}; run `fr3d extract` first") from None
        names = ", ".join(str(p.relative_to(split_dir)) for p in found)
        raise ValidationError(str(split_dir), f"{len(found)} token stores ({names}); pass teacher=WEIGHTS") from None


def open_store(dataset: str, split: str, teacher: str | os.PathLike | None = None, path: str | os.PathLike | None = None):
    """A token store as a lazy ``xarray.Dataset``.

    ``pose`` (frame, pose_dim) and ``spatial`` (frame, h, w, channel) are float32 Dask arrays (float16
    reductions overflow), spatial in chunks of about 64 MB; ``frame`` is the store row and ``sequence_id``,
    ``frame_index``, ``timestamp_ns``, ``manifest_row`` are its coordinates (``sequence`` is the sequence id,
    with ``seq_offset``, ``seq_length``, ``seq_complete``). Attributes: the store's, plus ``store`` (its path).
    ``path`` opens an explicit ``.zarr`` store instead of the split's.
    """
    import xarray as xr

    store = Path(path) if path is not None else find_store(dataset, split, teacher)
    attrs = TS.validate_token_store(store)
    raw = xr.open_zarr(str(store), chunks={}, consolidated=None)
    frame_bytes = 4 * int(np.prod(raw[TS.SPATIAL].shape[1:]))
    per_chunk = max(1, min(raw.sizes["frame"], CHUNK_BYTES // frame_bytes))
    ds = xr.Dataset(
        {TS.POSE: raw[TS.POSE].astype(np.float32),
         TS.SPATIAL: raw[TS.SPATIAL].chunk({"frame": per_chunk}).astype(np.float32)},
        coords={"frame": np.arange(raw.sizes["frame"]), "sequence": _plain(raw[TS.SEQ_ID].values),
                **{k: ("frame", _plain(raw[k].values)) for k in FRAME_COORDS},
                **{k: ("sequence", raw[k].values) for k in SEQUENCE_COORDS}},
        attrs={**attrs, "store": str(store)},
    )
    return ds


def _plain(values: np.ndarray) -> np.ndarray:
    """Zarr's variable-width strings as fixed-width numpy strings (what pandas and ``==`` handle everywhere)."""
    return np.array(values.tolist()) if values.dtype.kind == "T" else values


def sequence(ds, sequence_id: str):
    """The frames of one sequence of an opened store (``frame`` keeps the store rows)."""
    if sequence_id not in set(ds["sequence"].values.tolist()):
        raise ValidationError(ds.attrs["store"], f"no sequence {sequence_id!r}; it has {ds['sequence'].values.tolist()}")
    return ds.isel(frame=np.flatnonzero(ds[TS.SEQUENCE_ID].values == sequence_id))


def store_teacher_model(ds, teacher: str | os.PathLike | None = None, device: str = "cpu"):
    """The frozen teacher that made a store's tokens, found by its weights hash (``teacher``: a weights
    file to try first)."""
    from pipeline.data.stores import frozen_teacher, store_teacher

    return frozen_teacher(store_teacher(ds.attrs, teacher, ds.attrs["store"]), device)


def decode(ds, teacher: str | os.PathLike | None = None, device: str = "cpu", batch: int = 16) -> dict[str, np.ndarray]:
    """The store teacher's heads on every frame of ``ds`` (select frames first: ``ds.isel(frame=[...])``).

    Returns numpy arrays over those frames: ``depth`` (n, H, W) z-depth, ``points`` (n, H, W, 3) in each
    frame's camera, ``conf`` (n, H, W), ``c2w`` (n, 4, 4) camera-to-world in the sequence's first camera
    (OpenCV axes), ``intrinsics`` (n, 3, 3) estimated from the pointmap; all at the teacher's input size.
    """
    from fr3d_core.teacher.tokens import FrameTokens

    model = store_teacher_model(ds, teacher, device)
    keys = {"depth": "depth", "points": "pts3d_self", "conf": "conf_self", "c2w": "camera_pose",
            "intrinsics": "intrinsics"}
    parts: dict[str, list[np.ndarray]] = {k: [] for k in keys}
    n = ds.sizes["frame"]
    for s in range(0, n, batch):
        part = ds.isel(frame=slice(s, s + batch))
        tokens = FrameTokens(torch.from_numpy(part[TS.POSE].values).to(device),
                             torch.from_numpy(part[TS.SPATIAL].values).to(device))
        with torch.no_grad():
            out = model.decode_geometry(tokens, with_intrinsics=True)
        for k, src in keys.items():
            parts[k].append(out[src].float().cpu().numpy())
    return {k: np.concatenate(v) if v else np.zeros((0,)) for k, v in parts.items()}


def manifest_rows(ds):
    """The manifest rows of the frames of ``ds``, in frame order (pandas DataFrame, index = store frame)."""
    from pipeline.data.manifests import load_manifest

    table = load_manifest(ds.attrs["dataset"], ds.attrs["split"])
    df = table.take(ds[TS.MANIFEST_ROW].values).to_pandas()
    df.index = ds["frame"].values
    return df


def ground_truth(ds) -> dict[str, np.ndarray]:
    """RGB and ground truth of the frames of ``ds`` as the teacher saw them (resized and cropped like its
    input): ``rgb`` (n, H, W, 3) uint8, ``depth`` (n, H, W) metres (0 = none), ``motion`` (n, H, W) bool where
    the dataset has masks, ``K`` (n, 3, 3), ``c2w`` (n, 4, 4) GT camera-to-world."""
    from pipeline.data.frames import load_sequences, prepare_for_teacher, store_crop
    from pipeline.data.manifests import dataset_root_of, load_manifest

    table = load_manifest(ds.attrs["dataset"], ds.attrs["split"])
    sub = table.take(ds[TS.MANIFEST_ROW].values)
    crop = store_crop(ds.attrs)
    names = ("rgb", "depth", "motion", "K", "c2w")
    by_key: dict[tuple[str, int], dict] = {}
    for s in load_sequences(sub, dataset_root_of(table), motion=True,
                            derived_root=paths.cache_root() / C.DERIVED_DIR / ds.attrs["dataset"]):
        g = prepare_for_teacher(s, 0, crop)
        g["rgb"] = g["rgb"].transpose(0, 2, 3, 1)
        frames = sorted(f for q, f in zip(sub[C.COL_SEQUENCE].to_pylist(), sub[C.COL_FRAME].to_pylist())
                        if q == s.sequence_id)  # load_sequences returns a sequence's frames in this order
        for i, f in enumerate(frames):
            by_key[(s.sequence_id, f)] = {k: None if g.get(k) is None else g[k][i] for k in names}
    keys = list(zip(ds[TS.SEQUENCE_ID].values.tolist(), ds[TS.FRAME_INDEX].values.tolist()))
    out = {}
    for name in names:
        vals = [by_key[k][name] for k in keys]
        if vals and all(v is not None for v in vals):
            out[name] = np.stack(vals)
    return out


def pca_rgb(spatial: np.ndarray, groups: dict[str, list[int]] | None = None) -> dict[str, np.ndarray]:
    """Spatial tokens (n, h, w, C) as pictures: per channel group (``attrs["channel_groups"]``; None: all
    channels), the first three principal components over all given tokens as RGB in [0, 1] (1st-99th
    percentile stretched), (n, h, w, 3). One fit per group, so frames of one call share their colours."""
    x = np.asarray(spatial, dtype=np.float64)
    groups = groups or {"all": [0, x.shape[-1]]}
    out = {}
    for name, (a, b) in groups.items():
        flat = x[..., a:b].reshape(-1, b - a)
        flat = flat - flat.mean(0)
        _, _, vt = np.linalg.svd(flat, full_matrices=False)
        proj = flat @ vt[:3].T
        lo, hi = np.percentile(proj, 1, axis=0), np.percentile(proj, 99, axis=0)
        rgb = np.clip((proj - lo) / np.maximum(hi - lo, 1e-12), 0.0, 1.0)
        out[name] = rgb.reshape(*x.shape[:-1], rgb.shape[-1])
    return out
