"""Windows of consecutive frames from teacher token stores, read lazily through Dask.

    windows = TokenWindows([store_a, store_b])            # validated, nothing loaded yet
    pose, spatial = windows.read([3, 17, 250], length=6)  # (3, 6, C_z), (3, 6, h, w, C_s) float32

A window never crosses a sequence boundary: window ``i`` is a start frame from :attr:`starts`, which lists
every frame that has ``max_length - 1`` more window frames (``stride`` apart) after it in its own sequence. Only the frames of
the requested windows are read (the spatial array is chunked one frame per chunk), so memory is bounded
by the batch, not the number of sequences. :meth:`TokenWindows.lazy` gives a window as lazy Dask arrays
(for notebooks); :meth:`TokenWindows.read` computes a batch as Dask tasks. :class:`Prefetcher` reads the
next batches on a background thread while the current step trains.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable, Iterator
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
        stride: frames between consecutive window frames (2 at 10 Hz: the paper's 0.2 s per step).
    """

    def __init__(self, stores: list[str | Path], max_length: int, stride: int = 1):
        if not stores:
            raise ValueError("no token stores given")
        self.stores = [Path(s) for s in stores]
        self.max_length = max_length
        self.stride = stride
        span = (max_length - 1) * stride + 1
        self.attrs = []
        self._pose, self._spatial = [], []
        self._zarr: list[tuple[zarr.Array, zarr.Array]] = []
        starts = []
        for si, path in enumerate(self.stores):
            attrs = TS.validate_token_store(path)
            self.attrs.append(attrs)
            g = zarr.open_group(str(path), mode="r")
            self._zarr.append((g[TS.POSE], g[TS.SPATIAL]))
            self._pose.append(da.from_zarr(g[TS.POSE]))
            self._spatial.append(da.from_zarr(g[TS.SPATIAL]))
            offs, lens = g[TS.SEQ_OFFSET][:], g[TS.SEQ_LENGTH][:]
            for o, L in zip(offs.tolist(), lens.tolist()):
                for t in range(L - span + 1):
                    starts.append((si, o + t))
        first = self.attrs[0]
        for path, a in zip(self.stores[1:], self.attrs[1:]):
            for key in ("teacher_config", "weights_sha256", "input_size"):
                if a[key] != first[key]:
                    raise ValidationError(str(path), f"{key} differs from {self.stores[0]}; one training run "
                                                     "needs one teacher and one resolution")
        if not starts:
            raise ValidationError(str(self.stores[0]), f"no sequence has {span} frames "
                                                        f"({max_length} at stride {stride})")
        self.starts = np.array(starts, dtype=np.int64)  # (n, 2): store index, global start frame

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
        sl = self._frames(int(o), length)
        return self._pose[si][sl], self._spatial[si][sl]

    def _frames(self, start: int, length: int) -> slice:
        """The store rows of a window of ``length`` frames from ``start``."""
        if length > self.max_length:
            raise ValueError(f"window length {length} > max_length {self.max_length}")
        return slice(start, start + (length - 1) * self.stride + 1, self.stride)

    def read(self, indices, length: int) -> tuple[np.ndarray, np.ndarray]:
        """Windows ``indices`` of ``length`` frames, read in parallel as one Dask task per window:
        (B, L, C_z), (B, L, h, w, C_s) float32.

        One task per window rather than one per frame chunk: slicing and stacking the lazy arrays cost
        2.2x the read itself in graph overhead (0.39 vs 0.18 s for 16 windows of 9 frames).
        """
        tasks = [dask.delayed(_read_window)(self._zarr[si], self._frames(int(o), length))
                 for si, o in self.starts[np.asarray(indices)]]
        parts = dask.compute(*tasks, scheduler="threads")
        return (np.stack([p for p, _ in parts]).astype(np.float32, copy=False),
                np.stack([s for _, s in parts]).astype(np.float32, copy=False))


def _read_window(arrays: tuple[zarr.Array, zarr.Array], rows: slice) -> tuple[np.ndarray, np.ndarray]:
    pose, spatial = arrays
    return pose[rows], spatial[rows]


class Prefetcher:
    """Runs ``make(step)`` for ``steps`` in order on a background thread, ``depth`` batches ahead.

    Iterate it to get ``(step, batch)``; an exception in the reader is raised in the consumer.
    """

    def __init__(self, make: Callable[[int], object], steps: range, depth: int = 2):
        self._q: queue.Queue = queue.Queue(maxsize=depth)
        self._steps = steps
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, args=(make,), daemon=True)
        self._t.start()

    def _run(self, make) -> None:
        try:
            for s in self._steps:
                if self._stop.is_set():
                    return
                self._q.put((s, make(s)))
        except BaseException as e:  # noqa: BLE001 - handed to the consumer
            self._q.put((None, e))

    def __iter__(self) -> Iterator[tuple[int, object]]:
        for _ in self._steps:
            s, item = self._q.get()
            if s is None:
                raise item
            yield s, item

    def close(self) -> None:
        self._stop.set()
        while not self._q.empty():
            self._q.get_nowait()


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
