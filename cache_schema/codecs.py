"""Lossy Zarr v3 codecs for the teacher token store (float16 spatial tokens).

* :class:`Float16BitRound` (``fr3d_bitround_f16``, an array -> array filter): rounds each float16 to its
  ``keepbits`` most significant mantissa bits (0..10; 10 keeps everything), round to nearest, ties to even,
  on the uint16 view. The dtype is unchanged: the zeroed low bits make the bytes far more compressible for a
  compressor after it (blosc zstd with bitshuffle). Like ``numcodecs.BitRound``, which takes float32/64 only.
* :class:`Uint8Quantize` (``fr3d_quantize_u8``, the array -> bytes serializer in place of ``bytes``): per
  chunk and per channel (last axis), or per channel group, an affine 8-bit code; see its docstring.

Both implement zarr's async codec API and the sync protocol (``_encode_sync`` / ``_decode_sync``), and
round-trip through ``to_dict`` / ``from_dict``. They are registered with zarr when this module is imported
(``cache_schema`` imports it) and through the ``zarr.codecs`` entry points in pyproject.toml, so that plain
``zarr.open_group`` or ``xarray.open_zarr`` in a process that never imported fr3d decodes such a store.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from zarr.abc.codec import ArrayArrayCodec, ArrayBytesCodec
from zarr.core.buffer import Buffer, NDBuffer
from zarr.core.common import JSON, parse_named_configuration
from zarr.registry import register_codec

if TYPE_CHECKING:
    from typing import Self

    from zarr.core.array_spec import ArraySpec
    from zarr.core.chunk_grids import ChunkGrid
    from zarr.core.dtype.wrapper import TBaseDType, TBaseScalar, ZDType

BITROUND = "fr3d_bitround_f16"
QUANTIZE_U8 = "fr3d_quantize_u8"

_F16_MANTISSA = 10
_F16_EXP_MASK = np.uint16(0x7C00)


def _check_float16(name: str, dtype) -> None:
    native = dtype.to_native_dtype() if hasattr(dtype, "to_native_dtype") else np.dtype(dtype)
    if np.dtype(native) != np.float16:
        raise ValueError(f"codec {name} encodes float16 arrays only, not {native}")


def bitround_float16(a: np.ndarray, keepbits: int) -> np.ndarray:
    """``a`` (float16) with each value rounded to ``keepbits`` mantissa bits (nearest, ties to even).

    NaN and inf come back unchanged (their bits untouched, so a NaN never becomes inf); a finite value that
    rounding would carry to inf (only within 2^-(keepbits+1) of 65504) is truncated instead, so it stays
    finite. Relative error of a normal value: at most 2^-(keepbits+1)."""
    if not 0 <= keepbits <= _F16_MANTISSA:
        raise ValueError(f"keepbits must be in 0..{_F16_MANTISSA}, got {keepbits}")
    a = np.ascontiguousarray(a, dtype=np.float16)
    drop = _F16_MANTISSA - keepbits
    if drop == 0:
        return a.copy()
    u = a.view(np.uint16)
    mask = np.uint16((0xFFFF >> drop) << drop)
    half = np.uint16((1 << (drop - 1)) - 1)
    # uint32 so that the carry of the largest magnitudes cannot wrap around
    r = ((u.astype(np.uint32) + ((u >> drop) & 1) + half) & mask).astype(np.uint16)
    special = (u & _F16_EXP_MASK) == _F16_EXP_MASK  # NaN or inf: kept
    overflow = ~special & ((r & _F16_EXP_MASK) == _F16_EXP_MASK)  # finite rounded to inf: truncate
    r = np.where(special, u, np.where(overflow, u & mask, r))
    return r.view(np.float16)


@dataclass(frozen=True)
class Float16BitRound(ArrayArrayCodec):
    """Keep ``keepbits`` (0..10) mantissa bits of every float16; lossy, dtype and shape unchanged.

    Decoding is the identity (the rounding cannot be undone); follow it with a compressor."""

    is_fixed_size = True

    keepbits: int

    def __init__(self, *, keepbits: int = 7) -> None:
        keepbits = int(keepbits)
        if not 0 <= keepbits <= _F16_MANTISSA:
            raise ValueError(f"keepbits must be in 0..{_F16_MANTISSA}, got {keepbits}")
        object.__setattr__(self, "keepbits", keepbits)

    @classmethod
    def from_dict(cls, data: dict[str, JSON]) -> Self:
        _, configuration = parse_named_configuration(data, BITROUND)
        return cls(**configuration)  # type: ignore[arg-type]

    def to_dict(self) -> dict[str, JSON]:
        return {"name": BITROUND, "configuration": {"keepbits": self.keepbits}}

    def validate(self, *, shape: tuple[int, ...], dtype: ZDType[TBaseDType, TBaseScalar],
                 chunk_grid: ChunkGrid) -> None:
        _check_float16(BITROUND, dtype)

    def resolve_metadata(self, chunk_spec: ArraySpec) -> ArraySpec:
        return chunk_spec  # same shape and dtype

    def _encode_sync(self, chunk_array: NDBuffer, chunk_spec: ArraySpec) -> NDBuffer | None:
        out = bitround_float16(chunk_array.as_numpy_array(), self.keepbits)
        return chunk_spec.prototype.nd_buffer.from_numpy_array(out)

    async def _encode_single(self, chunk_array: NDBuffer, chunk_spec: ArraySpec) -> NDBuffer | None:
        return self._encode_sync(chunk_array, chunk_spec)

    def _decode_sync(self, chunk_array: NDBuffer, chunk_spec: ArraySpec) -> NDBuffer:
        return chunk_array

    async def _decode_single(self, chunk_array: NDBuffer, chunk_spec: ArraySpec) -> NDBuffer:
        return self._decode_sync(chunk_array, chunk_spec)

    def compute_encoded_size(self, input_byte_length: int, _chunk_spec: ArraySpec) -> int:
        return input_byte_length


def _group_bounds(C: int, groups) -> list[tuple[int, int]]:
    """The channel ranges fitted together: ``groups`` ([start, stop) pairs tiling 0..C), None: one per channel."""
    if groups is None:
        return [(c, c + 1) for c in range(C)]
    bounds = sorted((int(a), int(b)) for a, b in groups)
    if not bounds or bounds[0][0] != 0 or bounds[-1][1] != C or any(
            b0 >= b1 for b0, b1 in bounds) or any(p[1] != q[0] for p, q in zip(bounds, bounds[1:])):
        raise ValueError(f"codec {QUANTIZE_U8}: channel groups {groups} do not tile the {C} channels")
    return bounds


def quantize_u8(a: np.ndarray, groups=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(offset (G,) float32, scale (G,) float32, codes ``a.shape`` uint8) of ``a`` (..., C): per channel
    (``groups`` None, G = C) or per channel group ([start, stop) pairs tiling the channels), offset = min,
    scale = (max - min) / 255 (0 for a constant one), code = round((x - offset) / scale)."""
    x = np.asarray(a, dtype=np.float32)
    C = x.shape[-1]
    flat = x.reshape(-1, C)
    if not np.isfinite(flat).all():
        raise ValueError(f"codec {QUANTIZE_U8} cannot encode NaN or inf (8-bit codes have no room for them)")
    bounds = _group_bounds(C, groups)
    if flat.shape[0] == 0:
        return np.zeros(len(bounds), np.float32), np.zeros(len(bounds), np.float32), np.zeros(x.shape, np.uint8)
    if groups is None:
        lo, hi = flat.min(0), flat.max(0)
    else:
        lo = np.array([flat[:, a:b].min() for a, b in bounds], np.float32)
        hi = np.array([flat[:, a:b].max() for a, b in bounds], np.float32)
    scale = ((hi - lo) / np.float32(255)).astype(np.float32)
    inv = np.where(scale > 0, 1 / np.where(scale > 0, scale, 1), 0).astype(np.float32)
    width = np.array([b - a for a, b in bounds])
    lo_c, inv_c = np.repeat(lo, width), np.repeat(inv, width)
    q = np.clip(np.rint((flat - lo_c) * inv_c), 0, 255).astype(np.uint8)
    return lo.astype(np.float32), scale, q.reshape(x.shape)


def dequantize_u8(offset: np.ndarray, scale: np.ndarray, q: np.ndarray, groups=None) -> np.ndarray:
    """The float16 values of :func:`quantize_u8`'s codes (computed in float32, rounded once to float16)."""
    width = np.array([b - a for a, b in _group_bounds(q.shape[-1], groups)])
    return (q.astype(np.float32) * np.repeat(scale, width) + np.repeat(offset, width)).astype(np.float16)


@dataclass(frozen=True)
class Uint8Quantize(ArrayBytesCodec):
    """Float16 chunk -> 8-bit codes, fitted per chunk and per channel (the last axis) or per channel group;
    lossy.

    Encoded chunk: a header of G float32 offsets (the minima) then G float32 scales ((max - min) / 255),
    little-endian, then one uint8 code per value in C order; a value decodes as code * scale + offset,
    rounded to float16, so its error is at most scale / 2 (plus float16 rounding of the result). G is the
    number of channels, or with ``channel_groups`` ([start, stop) pairs tiling the channels, e.g. the
    store's ``channel_groups`` attribute: encoder and decoder hooks) the number of groups, fitted as one.

    The token store chunks its spatial tokens one frame per chunk, so the fit is per frame. Fitted per frame,
    it needs no calibration pass over a dataset before extraction, never clips (every value lies in its own
    chunk's [min, max]), and concurrent writers of different sequences share no state (nothing is fitted
    across chunks). Per channel costs 8 bytes per channel per chunk (3.3 kB for a 9 x 14 x 416 frame of
    52 kB of codes) and leaves codes that fill their 8 bits (a compressor after it gains nothing); per group
    the codes of a channel use part of the group's range, which a compressor after it (zstd) turns into
    size, at a larger error. NaN or inf cannot be encoded (a ValueError), where float16 storage keeps them.
    """

    is_fixed_size = True

    channel_groups: tuple[tuple[int, int], ...] | None

    def __init__(self, *, channel_groups=None) -> None:
        groups = None if channel_groups is None else tuple((int(a), int(b)) for a, b in channel_groups)
        object.__setattr__(self, "channel_groups", groups)

    @classmethod
    def from_dict(cls, data: dict[str, JSON]) -> Self:
        _, configuration = parse_named_configuration(data, QUANTIZE_U8, require_configuration=False)
        return cls(**(configuration or {}))  # type: ignore[arg-type]

    def to_dict(self) -> dict[str, JSON]:
        if self.channel_groups is None:
            return {"name": QUANTIZE_U8}
        return {"name": QUANTIZE_U8, "configuration": {"channel_groups": [list(g) for g in self.channel_groups]}}

    def validate(self, *, shape: tuple[int, ...], dtype: ZDType[TBaseDType, TBaseScalar],
                 chunk_grid: ChunkGrid) -> None:
        _check_float16(QUANTIZE_U8, dtype)
        if len(shape) < 1:
            raise ValueError(f"codec {QUANTIZE_U8} needs at least one axis (the channels)")
        if self.channel_groups is not None:
            _group_bounds(shape[-1], self.channel_groups)

    def resolve_metadata(self, chunk_spec: ArraySpec) -> ArraySpec:
        return chunk_spec

    def _header_count(self, C: int) -> int:
        return C if self.channel_groups is None else len(self.channel_groups)

    def _encode_sync(self, chunk_array: NDBuffer, chunk_spec: ArraySpec) -> Buffer | None:
        offset, scale, q = quantize_u8(chunk_array.as_numpy_array(), self.channel_groups)
        header = np.concatenate([offset, scale]).astype("<f4").view(np.uint8)
        return chunk_spec.prototype.buffer.from_array_like(np.concatenate([header, q.ravel()]))

    async def _encode_single(self, chunk_array: NDBuffer, chunk_spec: ArraySpec) -> Buffer | None:
        return self._encode_sync(chunk_array, chunk_spec)

    def _decode_sync(self, chunk_bytes: Buffer, chunk_spec: ArraySpec) -> NDBuffer:
        raw = chunk_bytes.as_numpy_array().view(np.uint8)
        G = self._header_count(chunk_spec.shape[-1])
        n = int(np.prod(chunk_spec.shape))
        if raw.size != 8 * G + n:
            raise ValueError(f"codec {QUANTIZE_U8}: chunk of {raw.size} bytes, expected {8 * G + n} "
                             f"for shape {chunk_spec.shape}")
        head = raw[: 8 * G].copy().view("<f4").astype(np.float32)
        q = raw[8 * G :].reshape(chunk_spec.shape)
        out = dequantize_u8(head[:G], head[G:], q, self.channel_groups)
        return chunk_spec.prototype.nd_buffer.from_numpy_array(out)

    async def _decode_single(self, chunk_bytes: Buffer, chunk_spec: ArraySpec) -> NDBuffer:
        return self._decode_sync(chunk_bytes, chunk_spec)

    def compute_encoded_size(self, input_byte_length: int, chunk_spec: ArraySpec) -> int:
        return input_byte_length // 2 + 8 * self._header_count(chunk_spec.shape[-1])


CODEC_CLASSES = {BITROUND: Float16BitRound, QUANTIZE_U8: Uint8Quantize}

for _name, _cls in CODEC_CLASSES.items():
    register_codec(_name, _cls)
