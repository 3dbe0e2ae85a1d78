"""Windows of consecutive frames from teacher token stores, read lazily through Dask.

    windows = TokenWindows([store_a, store_b])            # validated, nothing loaded yet
    pose, spatial = windows.read([3, 17, 250], length=6)  # (3, 6, C_z), (3, 6, h, w, C_s) float32

A window never crosses a sequence boundary: window ``i`` is a start frame from :attr:`starts`, which lists
every frame that has ``max_length - 1`` more window frames (``stride`` apart) after it in its own sequence. Only the frames of
the requested windows are read (the spatial array is chunked one frame per chunk), so memory is bounded
by the batch, not the number of sequences. :meth:`TokenWindows.lazy` gives a window as lazy Dask arrays
(for notebooks). :meth:`TokenWindows.read` reads a batch with :class:`ChunkReader`: the frames' chunk files
straight from the store folder, decoded by the array's own codec chain on a small thread pool into one
preallocated float32 batch (zarr's per-chunk async overhead is ~8x the decode); stores that only zarr can read
exactly (not a local folder, sharded, a codec without a synchronous decode) fall back to one Dask task per
window.
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import dask
import dask.array as da
import numpy as np
import zarr

import cache_schema.token_store as TS
from cache_schema.errors import ValidationError


class TokenWindows:
    """All windows of up to ``max_length`` consecutive frames over one or more token stores.

    Args:
        stores: token store paths; they must share the teacher (pose width, channels) and the patch grid.
        max_length: the longest window that will be read (context + the longest training horizon).
        stride: frames between consecutive window frames (2 at 10 Hz: the paper's 0.2 s per step); several
            (a tuple) make every start frame a window at each of them (:attr:`strides` says which).
        fast: read batches with :class:`ChunkReader` where the stores allow it (False: always through Dask).
        threads: decoding threads of the fast path (default: up to 4, at most the CPU count).
    """

    def __init__(self, stores: list[str | Path], max_length: int, stride: int | tuple[int, ...] = 1, fast: bool = True,
                 threads: int | None = None):
        if not stores:
            raise ValueError("no token stores given")
        self.stores = [Path(s) for s in stores]
        self.max_length = max_length
        strides = (stride,) if isinstance(stride, int) else tuple(stride)
        self.attrs = []
        self._pose, self._spatial = [], []
        self._zarr: list[tuple[zarr.Array, zarr.Array]] = []
        self._fast: list[tuple[ChunkReader | None, ChunkReader | None]] = []
        self.threads = max(1, threads if threads is not None else min(4, os.cpu_count() or 1))
        self._pool: ThreadPoolExecutor | None = None
        self._pool_lock = threading.Lock()
        starts, window_strides = [], []
        for si, path in enumerate(self.stores):
            attrs = TS.validate_token_store(path)
            self.attrs.append(attrs)
            g = zarr.open_group(str(path), mode="r")
            self._zarr.append((g[TS.POSE], g[TS.SPATIAL]))
            self._fast.append(tuple(ChunkReader.of(g[name], f"{path}/{name}") if fast else None
                                    for name in (TS.POSE, TS.SPATIAL)))
            self._pose.append(da.from_zarr(g[TS.POSE]))
            self._spatial.append(da.from_zarr(g[TS.SPATIAL]))
            offs, lens = g[TS.SEQ_OFFSET][:], g[TS.SEQ_LENGTH][:]
            for st in strides:
                span = (max_length - 1) * st + 1
                for o, L in zip(offs.tolist(), lens.tolist()):
                    for t in range(L - span + 1):
                        starts.append((si, o + t))
                        window_strides.append(st)
        first = self.attrs[0]
        for path, a in zip(self.stores[1:], self.attrs[1:]):
            # the codec too: tokens rounded by one codec and not by another are not one training set
            for key in ("teacher_config", "weights_sha256", "input_size", "codec"):
                if a[key] != first[key]:
                    raise ValidationError(str(path), f"{key} differs from {self.stores[0]}; one training run "
                                                     "needs one teacher, one resolution and one codec")
        if not starts:
            raise ValidationError(str(self.stores[0]), f"no sequence has {(max_length - 1) * min(strides) + 1} "
                                                        f"frames ({max_length} at stride {min(strides)})")
        self.starts = np.array(starts, dtype=np.int64)  # (n, 2): store index, global start frame
        self.strides = np.array(window_strides, dtype=np.int64)  # (n,) frames between the window's frames

    def __len__(self) -> int:
        return len(self.starts)

    def frame_interval_s(self) -> float:
        """Median frame spacing of the first store's first sequence, seconds."""
        from fr3d_core.horizons import frame_interval_s

        g = zarr.open_group(str(self.stores[0]), mode="r")
        return frame_interval_s(g[TS.TIMESTAMP][: int(g[TS.SEQ_LENGTH][0])])

    @property
    def token_attrs(self) -> dict:
        """Attributes of the first store (teacher, channel groups, input size)."""
        return self.attrs[0]

    def lazy(self, i: int, length: int) -> tuple[da.Array, da.Array]:
        """Window ``i``'s frames as lazy Dask arrays: pose (L, C_z), spatial (L, h, w, C_s)."""
        si, o = self.starts[i]
        sl = self._frames(int(o), length, int(self.strides[i]))
        return self._pose[si][sl], self._spatial[si][sl]

    def _frames(self, start: int, length: int, stride: int) -> slice:
        """The store rows of a window of ``length`` frames from ``start``, ``stride`` apart."""
        if length > self.max_length:
            raise ValueError(f"window length {length} > max_length {self.max_length}")
        return slice(start, start + (length - 1) * stride + 1, stride)

    @property
    def fast(self) -> bool:
        """Whether :meth:`read` takes the direct chunk path (every store's pose and spatial arrays allow it)."""
        return all(p is not None and s is not None for p, s in self._fast)

    def _executor(self) -> ThreadPoolExecutor | None:
        if self.threads < 2:
            return None
        with self._pool_lock:
            if self._pool is None:
                self._pool = ThreadPoolExecutor(self.threads, thread_name_prefix="fr3d-chunks")
            return self._pool

    def read(self, indices, length: int) -> tuple[np.ndarray, np.ndarray]:
        """Windows ``indices`` of ``length`` frames: (B, L, C_z), (B, L, h, w, C_s) float32.

        The fast path decodes each needed chunk once, straight into the batch; otherwise :meth:`read_dask`.
        """
        if not self.fast:
            return self.read_dask(indices, length)
        self._frames(0, length, 1)  # checks length
        which = np.asarray(indices, dtype=np.int64).reshape(-1)
        idx = self.starts[which]
        B = len(idx)
        rows = idx[:, 1, None] + np.arange(length) * self.strides[which, None]  # (B, L) store frames
        pose = np.empty((B, length, *self._zarr[0][0].shape[1:]), np.float32)
        spatial = np.empty((B, length, *self._zarr[0][1].shape[1:]), np.float32)
        pose_flat, spatial_flat = pose.reshape(B * length, -1), spatial.reshape(B * length, *spatial.shape[2:])
        pool = self._executor()
        for si in np.unique(idx[:, 0]).tolist():
            sel = np.nonzero(idx[:, 0] == si)[0]
            dest = (sel[:, None] * length + np.arange(length)).reshape(-1)
            frames = rows[sel].reshape(-1)
            pr, sr = self._fast[si]
            pr.gather(frames, pose_flat, None, 1, dest)  # a few rows of one or two chunks
            sr.gather(frames, spatial_flat, pool, 2 * self.threads, dest)
        return pose, spatial

    def read_dask(self, indices, length: int) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`read` through zarr, in parallel as one Dask task per window.

        One task per window rather than one per frame chunk: slicing and stacking the lazy arrays cost
        2.2x the read itself in graph overhead (0.39 vs 0.18 s for 16 windows of 9 frames).
        """
        which = np.asarray(indices)
        tasks = [dask.delayed(_read_window)(self._zarr[si], self._frames(int(o), length, int(st)))
                 for (si, o), st in zip(self.starts[which], self.strides[which])]
        parts = dask.compute(*tasks, scheduler="threads")
        return (np.stack([p for p, _ in parts]).astype(np.float32, copy=False),
                np.stack([s for _, s in parts]).astype(np.float32, copy=False))


def _read_window(arrays: tuple[zarr.Array, zarr.Array], rows: slice) -> tuple[np.ndarray, np.ndarray]:
    pose, spatial = arrays
    return pose[rows], spatial[rows]


class ChunkReader:
    """Reads whole frame chunks of one Zarr v3 array straight from its folder and decodes them with the array's
    own codec chain through zarr's synchronous codec protocol (``_decode_sync``), skipping zarr's async
    machinery (about 1.15 ms per one-frame chunk, against 0.11-0.14 ms for blosc on the same bytes).

    :meth:`ChunkReader.of` returns None where this cannot be done exactly like zarr: a store that is not a local
    folder, a sharded array, chunks that split a frame, or a codec without ``_decode_sync``; the caller then
    reads through zarr. A missing chunk file is an error naming the store and the frames, never fill values.
    """

    def __init__(self, arr: zarr.Array, folder: Path, where: str):
        from zarr.core.buffer import default_buffer_prototype
        from zarr.core.codec_pipeline import codecs_from_list

        meta = arr.metadata
        self.folder, self.where = folder, where
        self.rows = int(meta.chunk_grid.chunk_shape[0])  # frames per chunk
        self.n_frames = int(meta.shape[0])
        self._key = meta.encode_chunk_key
        self._rest = (0,) * (len(meta.shape) - 1)
        aa, ab, bb = codecs_from_list(meta.codecs)
        spec = meta.get_chunk_spec((0, *self._rest), arr._async_array.config, prototype=default_buffer_prototype())
        self._buffer = spec.prototype.buffer
        self._aa = []
        for c in aa:  # the spec each codec sees, as zarr's pipeline resolves it
            self._aa.append((c, spec))
            spec = c.resolve_metadata(spec)
        self._ab = (ab, spec)
        spec = ab.resolve_metadata(spec)
        self._bb = []
        for c in bb:
            self._bb.append((c, spec))
            spec = c.resolve_metadata(spec)

    @classmethod
    def of(cls, arr: zarr.Array, where: str) -> ChunkReader | None:
        """A reader for ``arr``, or None where only zarr itself can read it exactly."""
        from zarr.codecs.sharding import ShardingCodec
        from zarr.core.chunk_grids import RegularChunkGrid
        from zarr.core.metadata.v3 import ArrayV3Metadata
        from zarr.storage import LocalStore

        meta = arr.metadata
        if not isinstance(meta, ArrayV3Metadata) or not isinstance(arr.store, LocalStore):
            return None
        if not isinstance(meta.chunk_grid, RegularChunkGrid) or meta.storage_transformers:
            return None
        if tuple(meta.chunk_grid.chunk_shape[1:]) != tuple(meta.shape[1:]):
            return None  # a frame split over several chunks
        if any(isinstance(c, ShardingCodec) or not callable(getattr(c, "_decode_sync", None))
               for c in meta.codecs):
            return None
        return cls(arr, Path(arr.store.root) / arr.path, where)

    def chunk(self, c: int) -> np.ndarray:
        """Chunk ``c`` decoded: (rows, *frame shape) in the array's dtype."""
        key = self._key((c, *self._rest))
        try:
            fd = os.open(self.folder / key, os.O_RDONLY)
        except FileNotFoundError:
            first = c * self.rows
            last = min(first + self.rows, self.n_frames) - 1
            raise ValidationError(self.where, f"chunk {key} (frames {first}..{last}) is missing; the store is "
                                              "damaged, rebuild it with `fr3d extract --overwrite`") from None
        try:  # os.read: a quarter of Path.read_bytes' overhead on a ~90 kB chunk
            data = os.read(fd, os.fstat(fd).st_size)
        finally:
            os.close(fd)
        try:
            x = self._buffer.from_bytes(data)
            for codec, spec in reversed(self._bb):
                x = codec._decode_sync(x, spec)
            x = self._ab[0]._decode_sync(x, self._ab[1])
            for codec, spec in reversed(self._aa):
                x = codec._decode_sync(x, spec)
            return x.as_numpy_array()
        except Exception as e:  # a truncated or overwritten chunk: name it, like a missing one
            first = c * self.rows
            last = min(first + self.rows, self.n_frames) - 1
            raise ValidationError(self.where, f"chunk {key} (frames {first}..{last}) cannot be decoded "
                                              f"({type(e).__name__}: {e}); the store is damaged, rebuild it "
                                              "with `fr3d extract --overwrite`") from e

    def gather(self, frames: np.ndarray, out: np.ndarray, pool: ThreadPoolExecutor | None = None,
               tasks: int = 1, dest: np.ndarray | None = None) -> None:
        """``out[dest[i]] = array[frames[i]]`` (cast to ``out``'s dtype; ``dest`` defaults to ``arange``),
        decoding each needed chunk once, in up to ``tasks`` groups of chunks on ``pool``."""
        frames = np.asarray(frames, dtype=np.int64)
        dest = np.arange(len(frames)) if dest is None else np.asarray(dest, dtype=np.int64)
        if len(frames) and (frames.min() < 0 or frames.max() >= self.n_frames):
            raise IndexError(f"{self.where}: frame out of range 0..{self.n_frames - 1}")
        cid = frames // self.rows
        order = np.argsort(cid, kind="stable")
        uniq, first = np.unique(cid[order], return_index=True)
        groups = np.split(order, first[1:])  # positions in ``frames`` of each chunk

        def run(sel: range) -> None:
            for j in sel:
                data = self.chunk(int(uniq[j]))
                pos = groups[j]
                if len(pos) == 1:
                    out[dest[pos[0]]] = data[frames[pos[0]] - int(uniq[j]) * self.rows]
                else:
                    out[dest[pos]] = data[frames[pos] - int(uniq[j]) * self.rows]

        n = len(uniq)
        if pool is None or n < 2 or tasks < 2:
            run(range(n))
            return
        step = -(-n // min(tasks, n))
        for f in [pool.submit(run, range(a, min(a + step, n))) for a in range(0, n, step)]:
            f.result()


def token_statistics(windows: TokenWindows, max_frames: int = 512, seed: int = 0) -> dict[str, np.ndarray]:
    """Per-channel mean and std of the pose and spatial tokens over up to ``max_frames`` frames spread over
    the stores (float64 accumulation; std floored at 1e-3 of the mean std so dead channels stay finite)."""
    rng = np.random.default_rng(seed)
    n_total = sum(p.shape[0] for p in windows._pose)
    take = np.sort(rng.choice(n_total, size=min(max_frames, n_total), replace=False))
    bounds = np.cumsum([0] + [p.shape[0] for p in windows._pose])
    pose, spatial = [], []
    for si in range(len(windows.stores)):
        idx = take[(take >= bounds[si]) & (take < bounds[si + 1])] - bounds[si]
        if len(idx):
            p, s = dask.compute(windows._pose[si][idx], windows._spatial[si][idx], scheduler="threads")
            pose.append(p.astype(np.float64))
            spatial.append(s.reshape(-1, s.shape[-1]).astype(np.float64))
    out = {}
    for name, x in (("pose", np.concatenate(pose)), ("spatial", np.concatenate(spatial))):
        std = x.std(0)
        out[f"{name}_mean"] = x.mean(0).astype(np.float32)
        out[f"{name}_std"] = np.maximum(std, 1e-3 * std.mean()).astype(np.float32)
    return out


def batch_indices(n_windows: int, batch: int, seed: int, step: int) -> np.ndarray:
    """The global batch of ``step``: ``batch`` distinct windows, deterministic in (seed, step), so a resumed
    run and every data-parallel rank see the same batches as an uninterrupted single process."""
    rng = np.random.default_rng([seed, step])
    return rng.choice(n_windows, size=batch, replace=batch > n_windows)
