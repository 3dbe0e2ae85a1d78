"""The ``extract-tokens`` stage: run the frozen teacher over a manifest split into a Zarr token store.

Store: ``$FR3D_CACHE/tokens/<dataset>/<split>/<teacher preset>-<weights sha[:12]>/<H>x<W>-<codec>.zarr`` (layout
in ``cache_schema.token_store``). One orchestration in three steps, which the ``fr3d extract`` command
(:func:`extract_tokens`) and the Prefect flow (``flows/tokens.py``) both call:

* :func:`plan_extraction` (a context manager: the store's lock is held for the block, so one run writes a
  store at a time): the store's path and attributes, the split's sequences, the store opened for resuming or
  created (built beside its path and renamed into place, so no half-made store is ever seen), and the
  sequences still to do;
* :func:`extract_sequence`: a worker's unit of work. The teacher steps through one sequence's frames (state
  and pose memory carried), the spatial tokens go to their one-frame chunks, the pose tokens to a staging
  array with one-frame chunks (so concurrent writers of different sequences never share a chunk), and the
  sequence's completion flag is written last. Where a core is free while the teacher runs (a GPU teacher,
  or fewer torch threads than cores: Dask workers), PNG decoding (a reader thread, a batch or two ahead,
  in process also the next sequence's) and the Zarr writes (a writer thread, a batch behind) overlap it
  instead of adding to its time, as both release the GIL for their heavy part. A CPU teacher on every core
  runs them in line: there the threads measured slower, taking CPU and the GIL from its step loop. The flag
  waits for the writer, so a flagged sequence is whole;
* :func:`finalize_extraction`: once every sequence is complete, :func:`finalize_store` (one writer) copies
  the poses into their 1024-frame chunks and consolidates the metadata; then the summary with sizes and
  the compression ratio. Finalising is safe to repeat after a kill at any point of it.

A rerun skips complete sequences; a killed run resumes and ends with the same store (``tests/faults``
kills it at each ``fault_point``). A second run on a store being written fails with one line naming the
holder, or waits ``lock_wait`` seconds for it (``pipeline.infra.locks``; ``overwrite`` too deletes only under the
lock). A store built with another teacher, weights, resolution, manifest or codec is refused (or rebuilt
with ``overwrite``). The ``device`` the teacher runs on is not part of the store's key: both devices
compute in full fp32.
Workers receive paths and sequence ids, never tensors.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import functools
import json
import os
import queue
import shutil
import threading
import time
import warnings
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from types import MappingProxyType

import numpy as np
import torch
import zarr
from zarr.codecs import BloscCodec, ZstdCodec

import cache_schema.token_store as TS
from cache_schema import constants as C
from cache_schema.codecs import Float16BitRound, Uint8Quantize
from cache_schema.errors import ValidationError
from fr3d_core.teacher.tokens import EncodedFrame
from fr3d_core.teacher.stream import stream
from pipeline.infra.atomic import TMP_SUFFIX, atomic_path
from pipeline.infra.devices import exact_fp32, resolve_device
from pipeline.infra.faults import fault_point
from pipeline.data.frames import load_sequences, sequence_ids, store_crop, teacher_images
from pipeline.data.manifests import dataset_root_of, load_manifest, manifest_path
from pipeline.infra.locks import hold_lock
from pipeline.infra.machine import usable_cores
from pipeline.infra.read_ahead import ReadAhead
from pipeline.data.stores import (
    DEFAULT_CODEC,
    TeacherIdentity,
    frozen_teacher,
    input_crop,
    store_path,
    teacher_identity,
    weights_path,
)

POSE_STAGING = "_pose_staging"
ENCODE_BATCH = 16  # frames encoded at once; fixed so reruns reproduce the same numerics


def _blosc_zstd3_bitshuffle():
    return BloscCodec(cname="zstd", clevel=3, shuffle="bitshuffle")


# Codec name (the store's "codec" attribute, part of its key) -> the ``create_array`` keyword arguments of the
# spatial tokens (serializer / filters / compressors), given the store's ``channel_groups`` attribute (only
# "q8-groups" uses it). The lossless ones (the first six) are lossless for the pose array too; the lossy ones
# apply to the spatial tokens only: the pose array (96 values a frame, 0.2 % of the bytes) stays lossless with
# blosc zstd bitshuffle (:func:`pose_codec_kwargs`). Lossy codecs are cache_schema.codecs's; ratios and their
# effect on decoded depth and on FR3D's forecasts: `fr3d cache study` (docs in pipeline/studies/cache_study.py).
CODECS = MappingProxyType({
    "none": lambda groups=None: {"compressors": None},
    "zstd1": lambda groups=None: {"compressors": ZstdCodec(level=1)},
    "zstd3": lambda groups=None: {"compressors": ZstdCodec(level=3)},
    "lz4-bitshuffle": lambda groups=None: {"compressors": BloscCodec(cname="lz4", clevel=5, shuffle="bitshuffle")},
    "blosc-zstd3-shuffle": lambda groups=None: {"compressors": BloscCodec(cname="zstd", clevel=3, shuffle="shuffle")},
    "blosc-zstd3-bitshuffle": lambda groups=None: {"compressors": _blosc_zstd3_bitshuffle()},
    # float16 mantissa rounded to k of its 10 bits (relative error <= 2^-(k+1)), then blosc zstd bitshuffle
    **{f"bitround-k{k}": (lambda groups=None, k=k: {"filters": Float16BitRound(keepbits=k),
                                                     "compressors": _blosc_zstd3_bitshuffle()})
       for k in (7, 5, 4, 3)},
    # 8-bit codes per frame and channel (error <= (max - min) / 510 of the channel in that frame); the codes
    # fill their 8 bits, blosc zstd bitshuffle after it measured 0.4 % smaller than zstd or none
    "q8": lambda groups=None: {"serializer": Uint8Quantize(), "compressors": _blosc_zstd3_bitshuffle()},
    # 8-bit codes per frame and channel group (encoder, each decoder hook): coarser, but zstd after it
    # shrinks the codes of narrow channels
    "q8-groups": lambda groups=None: {"serializer": Uint8Quantize(channel_groups=sorted(groups.values())
                                                                  if groups else None),
                                      "compressors": ZstdCodec(level=3)},
})
LOSSY_CODECS = frozenset(n for n in CODECS if n.startswith(("bitround-", "q8")))


def codec_kwargs(name: str, channel_groups: dict | None = None) -> dict:
    """The ``create_array`` keyword arguments (serializer / filters / compressors) of the spatial tokens of a
    store of codec ``name`` (``channel_groups``: the store's attribute of that name)."""
    return CODECS[name](channel_groups)


def pose_codec_kwargs(name: str) -> dict:
    """The pose arrays' keyword arguments: the codec's own if lossless, else lossless blosc zstd bitshuffle."""
    return {"compressors": _blosc_zstd3_bitshuffle()} if name in LOSSY_CODECS else CODECS[name]()


class StaleStoreError(ValidationError):
    """An existing store was made with other settings; never silently reused."""


@dataclass
class ExtractConfig:
    """Every setting of the stage; the command's options and the flow's parameters default to these."""

    dataset: str = "synthetic"
    split: str = "val"
    weights: str | None = None  # default: the shipped small teacher
    long_side: int | None = None  # None: the teacher's own preprocessing size
    codec: str = DEFAULT_CODEC
    overwrite: bool = False
    threads: int | None = None  # torch threads per worker (None: torch's default in process, 1 on Dask)
    device: str = "cpu"  # "cpu", "cuda" or "cuda:N"; not part of the store's key
    workers: int = 1  # > 1: sequences in parallel on a local Dask cluster of that many processes
    scheduler: str | None = None  # address of an existing Dask scheduler (many machines / GPUs)
    lock_wait: float = 0.0  # seconds to wait for another run writing the same store (0: fail at once, naming it)

    def weights_path(self) -> Path:
        return weights_path(self.weights)


@dataclass
class ExtractSummary:
    store: str
    sequences: int
    extracted: int  # sequences extracted by this run
    frames: int
    seconds: float
    frames_per_s: float
    bytes: int
    raw_bytes: int
    compression_ratio: float
    skipped: list[str] = field(default_factory=list)  # handed to a worker but found complete already

    def line(self) -> str:
        return (f"{self.store}: {self.extracted}/{self.sequences} sequences extracted, {self.frames} frames in "
                f"{self.seconds:.1f} s ({self.frames_per_s:.1f} frames/s), {self.bytes / 1e6:.1f} MB on disk, "
                f"compression ratio {self.compression_ratio:.3f}")


@dataclass
class ExtractionPlan:
    """What one run of the stage does: the store (opened or created) and the sequences still to do."""

    config: ExtractConfig
    store: Path
    attrs: dict
    sequences: list[dict]  # id, offset, length, manifest rows, timestamps
    todo: list[int]  # indices of the sequences not complete yet
    device: str  # checked by resolve_device: present on this machine

    @property
    def label(self) -> str:
        return f"{self.config.dataset}/{self.config.split}"

    @property
    def on_dask(self) -> bool:
        return bool(self.config.scheduler) or self.config.workers > 1

    def frames_todo(self) -> int:
        return sum(self.sequences[i]["length"] for i in self.todo)

    def worker_threads(self, on_dask: bool) -> int | None:
        # Dask workers are separate processes side by side: one torch thread each unless told, so that
        # N of them do not oversubscribe the cores.
        return (self.config.threads or 1) if on_dask else self.config.threads

    def line(self) -> str:
        todo = f"{len(self.todo)} of {len(self.sequences)} sequences to do"
        return f"extract {self.label} -> {self.store}: {todo}"


def sequence_line(label: str, result: dict) -> str:
    """The log line of one :func:`extract_sequence` result (``label``: "dataset/split")."""
    done = " (already complete)" if result["skipped"] else ""
    return (f"extract {label}/{result['sequence']}: {result['frames']} frames in "
            f"{result['seconds']:.1f} s{done}")


def local_cluster_kwargs(workers: int) -> dict:
    """A local Dask cluster for extraction: processes (the teacher holds the GIL), one thread each."""
    return {"n_workers": workers, "threads_per_worker": 1, "processes": True, "dashboard_address": None}


@contextlib.contextmanager
def environ_restored() -> Iterator[None]:
    """Put this process's environment back as it was on exit. Dask's nanny writes its workers' pre-spawn
    environment (``MALLOC_TRIM_THRESHOLD_=65536``, ``OMP_NUM_THREADS=1``, ...) into the *parent's*
    ``os.environ`` before each spawn (distributed.yaml: "this leaks variables into the nanny process"), and
    every process started later inherits it: the demo's students, trained in subprocesses after its
    extraction, spent a third of their time in the kernel returning freed memory
    (docs/lab/2026-12-22-demo-environment-leak.md)."""
    saved = os.environ.copy()
    try:
        yield
    finally:
        os.environ.clear()
        os.environ.update(saved)


@contextlib.contextmanager
def local_cluster(workers: int, env: dict[str, str] | None = None) -> Iterator:
    """A local Dask cluster of ``workers`` processes (``env``: variables for them), closed on exit and leaving
    this process's environment as it was before the cluster started (every variable, not only Dask's)."""
    from distributed import LocalCluster

    with environ_restored():
        cluster = LocalCluster(**local_cluster_kwargs(workers), env=env or {})
        try:
            yield cluster
        finally:
            cluster.close()


@contextlib.contextmanager
def scheduler_address(scheduler: str | None, workers: int, env: dict[str, str] | None = None) -> Iterator[str]:
    """The Dask scheduler to extract on: ``scheduler`` when given, else that of a :func:`local_cluster` of
    ``workers`` processes made for the block (every local cluster of the project is made here or there)."""
    if scheduler:
        yield scheduler
        return
    with local_cluster(workers, env) as cluster:
        yield cluster.scheduler_address


# ------------------------------------------------------------------------------------------ planning


def _code_version() -> str:
    import subprocess

    try:
        return subprocess.run(["git", "describe", "--always", "--dirty"], capture_output=True, text=True, check=False,
                              cwd=Path(__file__).parent, timeout=5).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def channel_groups(tcfg) -> dict[str, list[int]]:
    """The spatial channels' groups, [start, stop) each: the encoder, then each decoder hook's block. A config
    that hooks one block twice (the micro test teacher) still gets a name per range: q8-groups needs them all."""
    names = [f"decoder_block_{b}" for b in tcfg.hooks[1:]]
    names = [n if names.count(n) == 1 else f"{n}_hook_{i + 1}" for i, n in enumerate(names)]
    return {"encoder": [0, tcfg.enc_dim], **{n: [tcfg.enc_dim + i * tcfg.dec_dim, tcfg.enc_dim + (i + 1) * tcfg.dec_dim]
                                             for i, n in enumerate(names)}}


def _store_attrs(cfg: ExtractConfig, ident: TeacherIdentity, table) -> dict:
    """The attributes a store of these settings has (``TS.STORE_KEY_ATTRS`` among them), as stored."""
    tcfg = ident.config
    crop = input_crop(cfg.dataset, cfg.split, tcfg, cfg.long_side)
    attrs = {
        "schema_version": TS.TOKEN_STORE_SCHEMA_VERSION,
        "dataset": cfg.dataset,
        "split": cfg.split,
        "teacher_preset": tcfg.name,
        "teacher_config": tcfg.to_dict(),
        "weights_sha256": ident.sha256,
        "weights_path": str(ident.weights),
        "input_size": list(crop.out_size),
        "crop": asdict(crop),
        "normalisation": "rgb / 127.5 - 1 (CUT3R: mean 0.5, std 0.5)",
        "manifest_fingerprint": (table.schema.metadata or {}).get(C.META_FINGERPRINT, b"").decode(),
        "codec": cfg.codec,
        "channel_groups": channel_groups(tcfg),
    }
    return json.loads(json.dumps(attrs))  # as stored: tuples become lists, so comparisons are like for like


def _sequences(table) -> list[dict]:
    """The split's sequences in store order: id, first frame, length, manifest rows, timestamps."""
    rows = table.to_pylist()
    by_seq: dict[str, list[int]] = {}
    for i, r in enumerate(rows):
        by_seq.setdefault(r[C.COL_SEQUENCE], []).append(i)
    seqs, offset = [], 0
    for sid in sequence_ids(table):
        idx = sorted(by_seq[sid], key=lambda i: rows[i][C.COL_FRAME])
        seqs.append({"id": sid, "offset": offset, "length": len(idx), "rows": idx,
                     "timestamps": [rows[i][C.COL_TIMESTAMP] for i in idx]})
        offset += len(idx)
    return seqs


def plan_store(cfg: ExtractConfig) -> tuple[Path, dict, list[dict]]:
    """Where the store goes, the attributes it must have, and its sequences (id, offset, manifest rows).

    The teacher is identified by its memoised identity, so planning builds no teacher for known weights."""
    table = load_manifest(cfg.dataset, cfg.split)
    attrs = _store_attrs(cfg, teacher_identity(cfg.weights), table)
    path = store_path(cfg.dataset, cfg.split, cfg.weights, cfg.long_side, cfg.codec)
    return path, attrs, _sequences(table)


def _existing_attrs(path: Path) -> dict | None:
    """The attributes of the store at ``path``; None where it has none or cannot be read (half made)."""
    try:
        existing = dict(zarr.open_group(str(path), mode="r").attrs)
    except Exception:  # noqa: BLE001 - any failure to open is a broken store, reported by the caller
        return None
    return existing if "schema_version" in existing else None


def _reusable(path: Path, attrs: dict, overwrite: bool) -> bool:
    """Whether the existing store at ``path`` has the wanted key attributes; a stale or half-made one is
    refused unless ``overwrite`` (then it is not reusable and gets rebuilt)."""
    existing = _existing_attrs(path)
    if existing is None:
        # Stores are created beside their path and renamed into place, so one without attributes was made some
        # other way or damaged from outside: nothing in it can be trusted.
        if not overwrite:
            raise StaleStoreError(str(path), "half-made token store (no readable attributes: a run was stopped "
                                             "while creating it); rerun with --overwrite to rebuild it")
        return False
    diff = TS.store_mismatch(existing, attrs)
    if diff and not overwrite:
        raise StaleStoreError(str(path), f"existing token store was made with other {', '.join(diff)}; "
                                         "rerun with --overwrite to rebuild it")
    return not diff


def _create_token_arrays(g: zarr.Group, attrs: dict, n: int) -> None:
    """The float16 token arrays of ``n`` frames, empty: spatial, pose, and the pose staging array."""
    tc = attrs["teacher_config"]
    H, W = attrs["input_size"]
    h, w = H // tc["patch_size"], W // tc["patch_size"]
    D, Cs = tc["dec_dim"], tc["enc_dim"] + 3 * tc["dec_dim"]
    g.create_array(TS.SPATIAL, shape=(n, h, w, Cs), chunks=(1, h, w, Cs), dtype="float16",
                   dimension_names=TS.DIMS[TS.SPATIAL], fill_value=0,
                   **codec_kwargs(attrs["codec"], attrs.get("channel_groups")))
    g.create_array(TS.POSE, shape=(n, D), chunks=(min(TS.POSE_CHUNK, max(n, 1)), D), dtype="float16",
                   dimension_names=TS.DIMS[TS.POSE], fill_value=0, **pose_codec_kwargs(attrs["codec"]))
    g.create_array(POSE_STAGING, shape=(n, D), chunks=(1, D), dtype="float16", dimension_names=TS.DIMS[TS.POSE],
                   fill_value=0)


def _write_index(g: zarr.Group, name: str, data: np.ndarray, text: bool = False) -> None:
    """A one-chunk index array (``text``: variable-length strings)."""
    a = g.create_array(name, shape=data.shape, chunks=(max(len(data), 1),), dtype=str if text else data.dtype,
                       dimension_names=TS.DIMS[name])
    a[:] = data


def _write_frame_index(g: zarr.Group, seqs: list[dict]) -> None:
    """Per frame: its sequence, index within it, timestamp and manifest row."""
    frame_seq = np.concatenate([[s["id"]] * s["length"] for s in seqs]) if seqs else np.array([], str)
    _write_index(g, TS.SEQUENCE_ID, frame_seq.astype(str), text=True)
    _write_index(g, TS.FRAME_INDEX, np.concatenate([np.arange(s["length"]) for s in seqs]).astype(np.int32))
    _write_index(g, TS.TIMESTAMP, np.concatenate([s["timestamps"] for s in seqs]).astype(np.int64))
    _write_index(g, TS.MANIFEST_ROW, np.concatenate([s["rows"] for s in seqs]).astype(np.int64))


def _write_sequence_index(g: zarr.Group, seqs: list[dict]) -> None:
    """Per sequence: id, first frame, length, and the completion flags (one chunk each, all 0)."""
    _write_index(g, TS.SEQ_ID, np.array([s["id"] for s in seqs]).astype(str), text=True)
    _write_index(g, TS.SEQ_OFFSET, np.array([s["offset"] for s in seqs], np.int64))
    _write_index(g, TS.SEQ_LENGTH, np.array([s["length"] for s in seqs], np.int32))
    g.create_array(TS.SEQ_COMPLETE, shape=(len(seqs),), chunks=(1,), dtype="uint8", fill_value=0,
                   dimension_names=TS.DIMS[TS.SEQ_COMPLETE])


def create_store(path: Path, attrs: dict, seqs: list[dict]) -> zarr.Group:
    """A new, empty store: token arrays, frame and sequence index, attributes with ``complete`` False.

    Built in a temporary folder beside ``path`` and renamed into place: a kill while creating leaves only
    the temporary (removed by the next run under the lock), never a store without attributes."""
    with atomic_path(path) as tmp:
        g = zarr.open_group(str(tmp), mode="w")
        _create_token_arrays(g, attrs, sum(s["length"] for s in seqs))
        _write_frame_index(g, seqs)
        fault_point("extract:store-creating")
        _write_sequence_index(g, seqs)
        g.attrs.update({**attrs, "created": dt.datetime.now(dt.UTC).isoformat(),
                        "code_version": _code_version(), "complete": False})
    return zarr.open_group(str(path), mode="r+")


def _staging_trash(store: Path) -> Path:
    """Where finalising moves the pose staging array (beside the store, outside it) before deleting it."""
    return store.with_name(f".{store.name}.pose-staging.trash")


def _clear_leftovers(path: Path) -> None:
    """Remove what a killed run left beside the store (a store being created, staged poses being deleted).
    Called under the store's lock only, when no other run can be using them. Only this store's: the
    folder holds the teacher's stores of other sizes, which other runs may be writing."""
    for tmp in path.parent.glob(f".{path.name}.*{TMP_SUFFIX}"):
        shutil.rmtree(tmp, ignore_errors=True)
    shutil.rmtree(_staging_trash(path), ignore_errors=True)


def open_or_create_store(path: Path, attrs: dict, seqs: list[dict], overwrite: bool = False) -> zarr.Group:
    """Open a matching store for resuming, or create it; refuse a stale one unless ``overwrite``."""
    if (path / "zarr.json").exists():
        if _reusable(path, attrs, overwrite):
            return zarr.open_group(str(path), mode="r+")
        shutil.rmtree(path)
    return create_store(path, attrs, seqs)


@contextlib.contextmanager
def plan_extraction(cfg: ExtractConfig) -> Iterator[ExtractionPlan]:
    """Step 1: check the settings, take the store's lock, open (or create) the store, and find the
    sequences still to do. The lock is held until the ``with`` block ends, so extraction and finalising
    run in it; another run on the same store fails with one line naming this one (or waits for it up to
    ``cfg.lock_wait`` s: two runs started together both end well, the second finding the work done)."""
    device = str(resolve_device(cfg.device))  # first: an absent GPU is an error before any work
    if cfg.codec not in CODECS:
        raise ValidationError(f"codec {cfg.codec}", f"unknown codec; use one of {', '.join(sorted(CODECS))}")
    path, attrs, seqs = plan_store(cfg)
    with hold_lock(path, "token store", wait=cfg.lock_wait):
        _clear_leftovers(path)
        g = open_or_create_store(path, attrs, seqs, overwrite=cfg.overwrite)
        todo = [i for i, done in enumerate(g[TS.SEQ_COMPLETE][:]) if not done]
        yield ExtractionPlan(config=cfg, store=path, attrs=attrs, sequences=seqs, todo=todo, device=device)


# ------------------------------------------------------------- overlap: frames decoded ahead, tokens written behind

PIPELINE_DEPTH = 2  # ENCODE_BATCH-sized batches decoded ahead of the teacher: bounded memory
WRITE_BLOCK = ENCODE_BATCH  # frames per write: one writer wake-up a batch (4-frame blocks measured slower)
WRITE_DEPTH = 2  # blocks waiting for the writer at most (~7 MB at the demo's size)
_END = object()


def _overlaps(device: str, threads: int | None = None) -> bool:
    """Whether decoding and writing in threads beside the teacher can gain: only where a core is free while
    it runs (a GPU teacher, or fewer torch threads than cores). A CPU teacher on every core (torch's default
    in process) measured slower with the threads, which then only take CPU and the GIL from its step loop."""
    return torch.device(device).type != "cpu" or (threads or torch.get_num_threads()) < usable_cores()


class _WriteBehind:
    """Runs the writes handed to it in order, in one daemon thread, at most ``depth`` of them waiting.

    ``join`` returns once every write is done, and raises the first failed write's exception as it was
    (``submit`` raises it too, as soon as it is known); writes after a failed one are dropped."""

    def __init__(self, depth: int = WRITE_DEPTH, threaded: bool = True):
        self._q: queue.Queue = queue.Queue(maxsize=depth)
        self._error: BaseException | None = None
        self._threaded = threaded  # not threaded: each write runs in submit
        self._thread = threading.Thread(target=self._run, name="fr3d-extract-write", daemon=True)
        if threaded:
            self._thread.start()

    def _run(self) -> None:
        while (job := self._q.get()) is not _END:
            if self._error is None:
                try:
                    job()
                except BaseException as e:  # noqa: BLE001 - raised in the caller by submit / join
                    self._error = e

    def submit(self, fn: Callable, *args) -> None:
        if self._error is not None:
            raise self._error
        if not self._threaded:
            fn(*args)
            return
        self._q.put(functools.partial(fn, *args))

    def join(self, raise_error: bool = True) -> None:
        if not self._threaded:
            return
        self._q.put(_END)
        self._thread.join()
        if raise_error and self._error is not None:
            raise self._error


def _sequence_input(store: str, seq_index: int) -> Iterator:
    """What the reader thread makes of one sequence: first its place in the store (with the arrays its
    tokens go to), then, unless it is complete, its frames decoded in ENCODE_BATCH-sized uint8 batches."""
    g = zarr.open_group(store, mode="r+")
    attrs = dict(g.attrs)
    offset, length = int(g[TS.SEQ_OFFSET][seq_index]), int(g[TS.SEQ_LENGTH][seq_index])
    sid, complete = str(g[TS.SEQ_ID][seq_index]), bool(g[TS.SEQ_COMPLETE][seq_index])
    yield {"id": sid, "complete": complete, "offset": offset, "length": length, "attrs": attrs,
           "spatial": g[TS.SPATIAL], "staging": g[POSE_STAGING], "flags": g[TS.SEQ_COMPLETE]}
    if complete:
        return
    table = _manifest(attrs["dataset"], attrs["split"])
    rows = g[TS.MANIFEST_ROW][offset : offset + length]
    root = dataset_root_of(table)
    for i in range(0, length, ENCODE_BATCH):
        # only this sequence's rows: per-sequence cost must not grow with the size of the split
        yield load_sequences(table.take(rows[i : i + ENCODE_BATCH]), root, sequences=[sid], depth=False,
                             threads=1)[0].rgb


def _reader(store: str, seq_index: int, threaded: bool = True) -> ReadAhead:
    """The sequence's frames, decoded in a thread a batch or two ahead of the teacher."""
    return ReadAhead(lambda: _sequence_input(store, seq_index), depth=PIPELINE_DEPTH, threaded=threaded,
                     name="fr3d-extract-read")


def _write_spatial(array, start: int, spatial: np.ndarray) -> None:
    array[start : start + len(spatial)] = spatial.astype(np.float16)


# ----------------------------------------------------------------------------------------- extraction

def _manifest(dataset: str, split: str):
    """The split's manifest, read and validated once per worker process (and again if the file changed)."""
    path = manifest_path(dataset, split)
    return _read_manifest(str(path), path.stat().st_mtime_ns, dataset, split)


@functools.lru_cache(maxsize=1)
def _read_manifest(path: str, mtime_ns: int, dataset: str, split: str):  # path and mtime: the cache key
    return load_manifest(dataset, split)


@torch.no_grad()
def token_blocks(teacher, batches, block: int = ENCODE_BATCH) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
    """Teacher tokens of one sequence as the step loop makes them: (first frame, pose (n, D), spatial
    (n, h, w, C)) float32 numpy on the CPU, every ``block`` frames and at the end of each batch.

    Args:
        batches: the sequence's images in order, (B, 3, H, W) in [-1, 1] with B = ENCODE_BATCH but for the
            last; each batch is encoded at once, then stepped through frame by frame.
    """
    device = next(teacher.parameters()).device
    state = memory = None
    start = 0
    with exact_fp32(device):
        for images in batches:
            enc = teacher.encode(images.to(device))
            poses, spatial = [], []
            frames = (EncodedFrame(tokens=enc.tokens[j : j + 1], pos=enc.pos, grid=enc.grid) for j in range(len(images)))
            for s in stream(teacher, frames, state=state, memory=memory):  # carried from the batch before
                state, memory = s.state, s.memory
                poses.append(s.tokens.pose[0])
                spatial.append(s.tokens.spatial[0])
                if len(spatial) == block or s.t == len(images) - 1:
                    yield start, torch.stack(poses).cpu().numpy(), torch.stack(spatial).cpu().numpy()
                    start += len(spatial)
                    poses, spatial = [], []


def sequence_tokens(teacher, images: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """Teacher tokens of one sequence: pose (T, D), spatial (T, h, w, C), float32 numpy on the CPU.

    The numerics of the store: :func:`extract_sequence` runs the same loop on the same batches.

    Args:
        images: (T, 3, H, W) in [-1, 1], on any device (moved to the teacher's).
    """
    images = images.to(next(teacher.parameters()).device)
    blocks = list(token_blocks(teacher, (images[i : i + ENCODE_BATCH] for i in range(0, len(images), ENCODE_BATCH))))
    return np.concatenate([b[1] for b in blocks]), np.concatenate([b[2] for b in blocks])


def extract_sequence(store: str, seq_index: int, threads: int | None = None, device: str = "cpu",
                     reader: ReadAhead | None = None) -> dict:
    """Step 2: extract one sequence into the store (a worker's unit of work: paths and ids in, a small dict
    out); a sequence already complete is skipped.

    Where :func:`_overlaps` says a core is free, a reader thread decodes the frames a batch or two ahead of
    the teacher and a writer thread writes the spatial tokens a batch behind it; the flag is written once
    the writer has finished. ``reader``: the sequence's :func:`_reader`, started earlier by the caller (it is
    closed here)."""
    t0 = time.perf_counter()
    if threads:
        torch.set_num_threads(threads)
    target = resolve_device(device)  # again here: a worker may run on a machine without the planner's GPU
    threaded = _overlaps(str(target))
    reader = reader or _reader(store, seq_index, threaded)
    try:
        frames = iter(reader)
        seq = next(frames)
        if seq["complete"]:
            return {"sequence": seq["id"], "frames": 0, "seconds": 0.0, "skipped": True}
        offset, length, attrs = seq["offset"], seq["length"], seq["attrs"]
        teacher = frozen_teacher(attrs["weights_path"], str(target))
        crop = store_crop(attrs)
        # on the CPU: the same crop numerics on every device
        images = (teacher_images(rgb, crop) for rgb in frames)
        writer, poses = _WriteBehind(threaded=threaded), []
        try:
            for start, pose, spatial in token_blocks(teacher, images, WRITE_BLOCK):
                poses.append(pose)
                writer.submit(_write_spatial, seq["spatial"], offset + start, spatial)
        except BaseException:
            writer.join(raise_error=False)  # nothing keeps writing after the call; the first error is raised
            raise
        writer.join()
    finally:
        reader.close()
    fault_point("extract:after-spatial")
    seq["staging"][offset : offset + length] = np.concatenate(poses).astype(np.float16)
    seq["flags"][seq_index] = 1  # last: the sequence is complete only once everything is written
    fault_point("extract:after-sequence")
    return {"sequence": seq["id"], "frames": length, "seconds": time.perf_counter() - t0, "skipped": False}


def finalize_store(store: str) -> dict:
    """Once every sequence is complete: poses into large chunks, metadata consolidated, store marked done.

    Safe to repeat after a kill at any point (one writer: the extraction's lock holder). The staged poses
    are copied while whole, then leave the store in one rename before they are deleted: a staging array
    deleted in place and killed half way would still be found, read as zeros, and be copied over the good
    poses of a store that validates."""
    g = zarr.open_group(store, mode="r+")
    done = g[TS.SEQ_COMPLETE][:]
    if not done.all():
        raise ValidationError(store, f"{int((done == 0).sum())} sequences are not complete; rerun the extraction")
    if POSE_STAGING in g:
        g[TS.POSE][:] = g[POSE_STAGING][:]
        fault_point("extract:poses-copied")
        trash = _staging_trash(Path(store))
        shutil.rmtree(trash, ignore_errors=True)
        os.rename(Path(store) / POSE_STAGING, trash)
        fault_point("extract:staging-moved")
        shutil.rmtree(trash)
    g.attrs["complete"] = True
    fault_point("extract:marked-complete")
    with warnings.catch_warnings():
        # zarr notes that consolidated metadata is not in the v3 spec yet; zarr-python reads it fine.
        warnings.filterwarnings("ignore", message="Consolidated metadata", category=UserWarning)
        zarr.consolidate_metadata(store)
    return TS.validate_token_store(Path(store))


def _finalised(store: str) -> bool:
    """Marked complete and consolidated (consolidating is the last step of :func:`finalize_store`)."""
    g = zarr.open_group(store, mode="r")
    return bool(g.attrs.get("complete")) and g.metadata.consolidated_metadata is not None


def store_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in Path(path).rglob("*") if p.is_file())


def finalize_extraction(plan: ExtractionPlan, results: list[dict], seconds: float) -> ExtractSummary:
    """Step 3: finalise the store if this run extracted anything (or an earlier run stopped before
    finalising), then the summary: frames, speed, sizes and compression ratio."""
    store = str(plan.store)
    if plan.todo or not _finalised(store):
        finalize_store(store)
    g = zarr.open_group(store, mode="r")
    raw = int(g[TS.SPATIAL].nbytes + g[TS.POSE].nbytes)
    size = store_bytes(plan.store)
    frames = sum(r["frames"] for r in results)
    skipped = [r["sequence"] for r in results if r["skipped"]]
    return ExtractSummary(store=store, sequences=len(plan.sequences), extracted=len(results) - len(skipped),
                          frames=frames, seconds=round(seconds, 3),
                          frames_per_s=round(frames / seconds, 3) if frames else 0.0, bytes=size,
                          raw_bytes=raw, compression_ratio=round(raw / max(size, 1), 4), skipped=skipped)


# ---------------------------------------------------------------------------------- the command's runner


def _extract_in_process(plan: ExtractionPlan, done: Callable[[dict], None]) -> None:
    """Sequence after sequence; where the threads gain (:func:`_overlaps`), the next one's frames are
    decoded while the current one runs, so the teacher does not wait at a sequence's start either."""
    store, threads = str(plan.store), plan.worker_threads(on_dask=False)
    ahead = _overlaps(plan.device, threads)
    reader = following = None  # following: the next sequence's reader, started before the current one runs
    try:
        for k, i in enumerate(plan.todo):
            reader, following = following, None
            if ahead and k + 1 < len(plan.todo):
                following = _reader(store, plan.todo[k + 1])
            done(extract_sequence(store, i, threads, plan.device, reader=reader))
    finally:
        for r in (reader, following):  # an error stopped the run: the readers it left (closing twice is harmless)
            if r is not None:
                r.close()


def _extract_on_dask(plan: ExtractionPlan, done: Callable[[dict], None]) -> None:
    """On a local cluster of ``workers`` processes, or on the scheduler at ``scheduler``."""
    from distributed import Client, as_completed

    cfg = plan.config
    with scheduler_address(cfg.scheduler, cfg.workers) as address, Client(address) as client:
        futs = [client.submit(extract_sequence, str(plan.store), i, plan.worker_threads(on_dask=True),
                              plan.device, pure=False) for i in plan.todo]
        for fut in as_completed(futs):
            done(fut.result())


def extract_tokens(cfg: ExtractConfig, progress: bool = True, log=print) -> ExtractSummary:
    """Extract (or complete) the token store of one split with the three steps; returns the summary.

    Sequences run in this process, or on Dask when ``cfg.workers`` > 1 or ``cfg.scheduler`` is set."""
    from tqdm import tqdm

    with plan_extraction(cfg) as plan:
        if not plan.todo:
            log(f"extract {plan.label}: every sequence is complete, nothing to extract")
        results: list[dict] = []
        bar = tqdm(total=plan.frames_todo(), desc=f"extract {plan.label}", unit="frame", disable=not progress)

        def done(r: dict) -> None:
            results.append(r)
            bar.update(r["frames"])
            log(sequence_line(plan.label, r))

        t0 = time.perf_counter()
        if plan.todo:
            (_extract_on_dask if plan.on_dask else _extract_in_process)(plan, done)
        bar.close()
        return finalize_extraction(plan, results, time.perf_counter() - t0)
