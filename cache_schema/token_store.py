"""The teacher token store: one Zarr v3 group per (dataset, split, teacher, input resolution).

Arrays (every one with dimension names, so ``xarray.open_zarr`` works):

==============  =========================  =========  ==================================================
array           shape                      dtype      chunks / meaning
==============  =========================  =========  ==================================================
pose            (frame, pose_dim)          float16    1024 frames per chunk; dec[final][0] per frame
spatial         (frame, h, w, channel)     float16    1 frame per chunk (safe for concurrent writers);
                                                      channels [encoder | hook 1 | hook 2 | final block]
sequence_id     (frame,)                   string     sequence of each frame
frame_index     (frame,)                   int32      index within its sequence
timestamp_ns    (frame,)                   int64
manifest_row    (frame,)                   int64      row of the frame in the split's manifest
seq_id          (sequence,)                string     sequences in store order
seq_offset      (sequence,)                int64      first frame of each sequence
seq_length      (sequence,)                int32      frames of each sequence
seq_complete    (sequence,)                uint8      1 once every frame of the sequence is written;
                                                      1 chunk per sequence, written last by its writer
==============  =========================  =========  ==================================================

Group attributes (``STORE_KEY_ATTRS`` decide whether an existing store may be reused):
schema_version, dataset, split, teacher_preset, teacher_config, weights_sha256, input_size (H, W),
crop (the preprocessing record), normalisation, manifest_fingerprint, codec, created, code_version.
"""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np

from cache_schema.errors import ValidationError

TOKEN_STORE_SCHEMA_VERSION = "1.0"

POSE, SPATIAL = "pose", "spatial"
SEQUENCE_ID, FRAME_INDEX, TIMESTAMP, MANIFEST_ROW = "sequence_id", "frame_index", "timestamp_ns", "manifest_row"
SEQ_ID, SEQ_OFFSET, SEQ_LENGTH, SEQ_COMPLETE = "seq_id", "seq_offset", "seq_length", "seq_complete"

DIMS = {
    POSE: ("frame", "pose_dim"),
    SPATIAL: ("frame", "h", "w", "channel"),
    SEQUENCE_ID: ("frame",),
    FRAME_INDEX: ("frame",),
    TIMESTAMP: ("frame",),
    MANIFEST_ROW: ("frame",),
    SEQ_ID: ("sequence",),
    SEQ_OFFSET: ("sequence",),
    SEQ_LENGTH: ("sequence",),
    SEQ_COMPLETE: ("sequence",),
}
POSE_CHUNK = 1024

# What makes two stores interchangeable: a difference in any of these means the store is stale.
STORE_KEY_ATTRS = (
    "schema_version", "dataset", "split", "teacher_preset", "teacher_config", "weights_sha256", "input_size",
    "crop", "normalisation", "manifest_fingerprint", "codec",
)
REQUIRED_ATTRS = STORE_KEY_ATTRS + ("created", "code_version", "channel_groups")


def store_mismatch(existing: dict, wanted: dict) -> list[str]:
    """Names of the key attributes in which an existing store differs from the wanted one."""
    return [k for k in STORE_KEY_ATTRS if existing.get(k) != wanted.get(k)]


def validate_token_store(path: Path, require_complete: bool = True) -> dict:
    """Check a token store's layout, attributes, frame index and that no written token chunk is missing
    (zarr would read it as zeros); return its attributes.

    Raises ValidationError naming the store and the rule broken.
    """
    import zarr

    where = str(path)
    try:
        g = zarr.open_group(str(path), mode="r")
    except Exception as e:  # noqa: BLE001 - any failure to open is a broken store
        raise ValidationError(where, f"not a readable Zarr group ({e})") from None
    attrs = dict(g.attrs)
    missing = [k for k in REQUIRED_ATTRS if k not in attrs]
    if missing:
        raise ValidationError(where, f"missing attributes {missing}")
    if attrs["schema_version"].split(".")[0] != TOKEN_STORE_SCHEMA_VERSION.split(".")[0]:
        raise ValidationError(where, f"token store schema {attrs['schema_version']} is incompatible "
                                     f"with this code ({TOKEN_STORE_SCHEMA_VERSION})")
    arrays = {name: g[name] for name in DIMS if name in g}
    absent = sorted(set(DIMS) - set(arrays))
    if absent:
        raise ValidationError(where, f"missing arrays {absent}")
    for name, arr in arrays.items():
        if tuple(arr.metadata.dimension_names or ()) != DIMS[name]:
            raise ValidationError(f"{where}/{name}", f"dimension names {arr.metadata.dimension_names}, "
                                                     f"expected {DIMS[name]}")
    n = arrays[POSE].shape[0]
    for name in (SPATIAL, SEQUENCE_ID, FRAME_INDEX, TIMESTAMP, MANIFEST_ROW):
        if arrays[name].shape[0] != n:
            raise ValidationError(f"{where}/{name}", f"{arrays[name].shape[0]} frames, pose has {n}")
    if arrays[SPATIAL].chunks[0] != 1:
        raise ValidationError(f"{where}/{SPATIAL}", "must be chunked one frame per chunk")
    h, w = arrays[SPATIAL].shape[1:3]
    H, W = attrs["input_size"]
    patch = attrs["teacher_config"]["patch_size"]
    if (h * patch, w * patch) != (H, W):
        raise ValidationError(where, f"spatial grid {h}x{w} does not match input size {H}x{W}")
    offs, lens = arrays[SEQ_OFFSET][:], arrays[SEQ_LENGTH][:]
    if len(offs) and (offs[0] != 0 or np.any(offs[1:] != offs[:-1] + lens[:-1]) or offs[-1] + lens[-1] != n):
        raise ValidationError(where, "sequence offsets/lengths do not tile the frame axis")
    fi = arrays[FRAME_INDEX][:]
    for o, L in zip(offs, lens):
        if not np.array_equal(fi[o : o + L], np.arange(L)):
            raise ValidationError(where, f"frame_index of the sequence at offset {o} is not 0..{L - 1}")
    done = arrays[SEQ_COMPLETE][:]
    if require_complete and not done.all():
        todo = [str(s) for s in arrays[SEQ_ID][:][done == 0][:5]]
        raise ValidationError(where, f"{int((done == 0).sum())} sequences not complete (e.g. {todo})")
    written = [f for o, L, d in zip(offs, lens, done) if d for f in range(int(o), int(o + L))]
    _check_chunks(Path(path), SPATIAL, arrays[SPATIAL], written)
    if attrs.get("complete"):  # the poses move from staging into their big chunks when the store is finalised
        _check_chunks(Path(path), POSE, arrays[POSE], range(n))
    return attrs


def _check_chunks(path: Path, name: str, arr, frames) -> None:
    """Every chunk of ``arr`` holding ``frames`` must be in the store.

    Zarr reads a missing chunk as its fill value, so a deleted chunk file would come back as zero tokens
    without an error. Token chunks are never all zero (the teacher's tokens are normalised), so zarr
    never leaves one out as empty: a missing one is damage.
    """
    grid = arr.cdata_shape
    for c0 in sorted({int(f) // arr.chunks[0] for f in frames}):
        for rest in itertools.product(*map(range, grid[1:])):
            key = arr.metadata.encode_chunk_key((c0, *rest))
            if not (path / name / key).is_file():
                first = c0 * arr.chunks[0]
                last = min(first + arr.chunks[0], arr.shape[0]) - 1
                raise ValidationError(
                    f"{path}/{name}", f"chunk {key} (frames {first}..{last}) is missing; "
                                      "the store is damaged, rebuild it with `fr3d extract --overwrite`")
