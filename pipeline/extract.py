"""The ``extract-tokens`` stage: run the frozen teacher over a manifest split into a Zarr token store.

Store: ``$FR3D_CACHE/tokens/<dataset>/<split>/<teacher preset>-<weights sha[:12]>/<H>x<W>.zarr`` (layout
in ``cache_schema.token_store``). One call of :func:`extract_sequence` handles one sequence: the
teacher steps through its frames (state and pose memory carried), the spatial tokens go to their
one-frame chunks, the pose tokens to a staging array with one-frame chunks (so concurrent writers of
different sequences never share a chunk), and the sequence's ``seq_complete`` flag is written last.
:func:`finalize_store` (one writer, once every sequence is complete) copies the poses into their
1024-frame chunks and consolidates the metadata.

A rerun skips complete sequences; a killed run resumes and ends with the same store. A store built with
another teacher, weights, resolution, manifest or codec is refused (or rebuilt with ``overwrite``).
Workers receive paths and sequence ids, never tensors.
"""

from __future__ import annotations

import datetime as dt
import json
import shutil
import time
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import zarr
from zarr.codecs import BloscCodec, ZstdCodec

import cache_schema.token_store as TS
from cache_schema import constants as C
from cache_schema.errors import ValidationError
from fr3d_core.teacher.tokens import EncodedFrame
from pipeline import paths
from pipeline.frames import load_sequences, sequence_ids, store_crop, teacher_images
from pipeline.ingest import dataset_root_of, load_manifest, manifest_path
from pipeline.stores import frozen_teacher, input_crop, teacher_identity, weights_path

POSE_STAGING = "_pose_staging"
ENCODE_BATCH = 16  # frames encoded at once; fixed so reruns reproduce the same numerics

CODECS = {
    "none": lambda: None,
    "zstd1": lambda: ZstdCodec(level=1),
    "zstd3": lambda: ZstdCodec(level=3),
    "lz4-bitshuffle": lambda: BloscCodec(cname="lz4", clevel=5, shuffle="bitshuffle"),
    "blosc-zstd3-shuffle": lambda: BloscCodec(cname="zstd", clevel=3, shuffle="shuffle"),
    "blosc-zstd3-bitshuffle": lambda: BloscCodec(cname="zstd", clevel=3, shuffle="bitshuffle"),
}
# Chosen by bench/extract.py on the shipped teacher's tokens: best ratio (1.11 vs 1.06 for zstd1) at about
# the same write speed; extraction is bound by the teacher, not the codec.
DEFAULT_CODEC = "blosc-zstd3-bitshuffle"


class StaleStoreError(ValidationError):
    """An existing store was made with other settings; never silently reused."""


@dataclass
class ExtractConfig:
    dataset: str = "synthetic"
    split: str = "val"
    weights: str | None = None  # default: the shipped small teacher
    long_side: int | None = None  # None: the teacher's own preprocessing size
    codec: str = DEFAULT_CODEC
    overwrite: bool = False
    threads: int | None = None  # torch threads per worker (None: torch's default)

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
    skipped: list[str] = field(default_factory=list)

    def line(self) -> str:
        return (f"{self.store}: {self.extracted}/{self.sequences} sequences extracted, {self.frames} frames in "
                f"{self.seconds:.1f} s ({self.frames_per_s:.1f} frames/s), {self.bytes / 1e6:.1f} MB on disk, "
                f"compression ratio {self.compression_ratio:.3f}")


# ------------------------------------------------------------------------------------------ planning


def _code_version() -> str:
    import subprocess

    try:
        return subprocess.run(["git", "describe", "--always", "--dirty"], capture_output=True, text=True,
                              cwd=Path(__file__).parent, timeout=5).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def plan_store(cfg: ExtractConfig) -> tuple[Path, dict, list[dict]]:
    """Where the store goes, the attributes it must have, and its sequences (id, offset, manifest rows)."""
    table = load_manifest(cfg.dataset, cfg.split)
    fingerprint = (table.schema.metadata or {}).get(C.META_FINGERPRINT, b"").decode()
    ident = teacher_identity(cfg.weights)
    tcfg, sha, weights = ident.config, ident.sha256, ident.weights
    rows = table.to_pylist()
    crop = input_crop(cfg.dataset, cfg.split, tcfg, cfg.long_side)
    H, W = crop.out_size
    attrs = {
        "schema_version": TS.TOKEN_STORE_SCHEMA_VERSION,
        "dataset": cfg.dataset,
        "split": cfg.split,
        "teacher_preset": tcfg.name,
        "teacher_config": tcfg.to_dict(),
        "weights_sha256": sha,
        "weights_path": str(weights),
        "input_size": [H, W],
        "crop": asdict(crop),
        "normalisation": "rgb / 127.5 - 1 (CUT3R: mean 0.5, std 0.5)",
        "manifest_fingerprint": fingerprint,
        "codec": cfg.codec,
        "channel_groups": {"encoder": [0, tcfg.enc_dim],
                           **{f"decoder_block_{b}": [tcfg.enc_dim + i * tcfg.dec_dim,
                                                     tcfg.enc_dim + (i + 1) * tcfg.dec_dim]
                              for i, b in enumerate(tcfg.hooks[1:])}},
    }
    attrs = json.loads(json.dumps(attrs))  # as stored: tuples become lists, so comparisons are like for like
    seqs, offset = [], 0
    by_seq: dict[str, list[int]] = {}
    for i, r in enumerate(rows):
        by_seq.setdefault(r[C.COL_SEQUENCE], []).append(i)
    for sid in sequence_ids(table):
        idx = sorted(by_seq[sid], key=lambda i: rows[i][C.COL_FRAME])
        seqs.append({"id": sid, "offset": offset, "length": len(idx), "rows": idx,
                     "timestamps": [rows[i][C.COL_TIMESTAMP] for i in idx]})
        offset += len(idx)
    return paths.tokens_dir() / cfg.dataset / cfg.split / ident.store_name / f"{H}x{W}.zarr", attrs, seqs


def open_or_create_store(path: Path, attrs: dict, seqs: list[dict], overwrite: bool = False) -> zarr.Group:
    """Open a matching store for resuming, or create it; refuse a stale one unless ``overwrite``."""
    if (path / "zarr.json").exists():
        existing = dict(zarr.open_group(str(path), mode="r").attrs)
        diff = TS.store_mismatch(existing, attrs)
        if not diff:
            return zarr.open_group(str(path), mode="r+")
        if not overwrite:
            raise StaleStoreError(str(path), f"existing token store was made with other {', '.join(diff)}; "
                                             "rerun with --overwrite to rebuild it")
        shutil.rmtree(path)
    tc = attrs["teacher_config"]
    H, W = attrs["input_size"]
    h, w = H // tc["patch_size"], W // tc["patch_size"]
    n = sum(s["length"] for s in seqs)
    n_seq = len(seqs)
    comp = CODECS[attrs["codec"]]()
    kw = {"compressors": comp} if comp is not None else {"compressors": None}
    path.parent.mkdir(parents=True, exist_ok=True)
    g = zarr.open_group(str(path), mode="w")
    D, Cs = tc["dec_dim"], tc["enc_dim"] + 3 * tc["dec_dim"]
    g.create_array(TS.SPATIAL, shape=(n, h, w, Cs), chunks=(1, h, w, Cs), dtype="float16",
                   dimension_names=TS.DIMS[TS.SPATIAL], fill_value=0, **kw)
    g.create_array(TS.POSE, shape=(n, D), chunks=(min(TS.POSE_CHUNK, max(n, 1)), D), dtype="float16",
                   dimension_names=TS.DIMS[TS.POSE], fill_value=0, **kw)
    g.create_array(POSE_STAGING, shape=(n, D), chunks=(1, D), dtype="float16", dimension_names=TS.DIMS[TS.POSE],
                   fill_value=0)
    frame_seq = np.concatenate([[s["id"]] * s["length"] for s in seqs]) if seqs else np.array([], str)
    fi = np.concatenate([np.arange(s["length"]) for s in seqs]).astype(np.int32)
    ts = np.concatenate([s["timestamps"] for s in seqs]).astype(np.int64)
    rows = np.concatenate([s["rows"] for s in seqs]).astype(np.int64)
    for name, data in ((TS.SEQUENCE_ID, frame_seq.astype(str)), (TS.FRAME_INDEX, fi), (TS.TIMESTAMP, ts),
                       (TS.MANIFEST_ROW, rows)):
        a = g.create_array(name, shape=data.shape, chunks=(max(len(data), 1),), dtype=data.dtype if name != TS.SEQUENCE_ID else str,
                           dimension_names=TS.DIMS[name])
        a[:] = data
    for name, data in ((TS.SEQ_ID, np.array([s["id"] for s in seqs]).astype(str)),
                       (TS.SEQ_OFFSET, np.array([s["offset"] for s in seqs], np.int64)),
                       (TS.SEQ_LENGTH, np.array([s["length"] for s in seqs], np.int32))):
        a = g.create_array(name, shape=data.shape, chunks=(max(n_seq, 1),), dtype=data.dtype if name != TS.SEQ_ID else str,
                           dimension_names=TS.DIMS[name])
        a[:] = data
    g.create_array(TS.SEQ_COMPLETE, shape=(n_seq,), chunks=(1,), dtype="uint8", fill_value=0,
                   dimension_names=TS.DIMS[TS.SEQ_COMPLETE])
    g.attrs.update({**attrs, "created": dt.datetime.now(dt.timezone.utc).isoformat(), "code_version": _code_version(),
                    "complete": False})
    return g


# ----------------------------------------------------------------------------------------- extraction

_MANIFESTS: dict[tuple, object] = {}


def _manifest(dataset: str, split: str):
    """The split's manifest, read and validated once per worker process (and again if the file changed)."""
    path = manifest_path(dataset, split)
    key = (dataset, split, path.stat().st_mtime_ns)
    if key not in _MANIFESTS:
        _MANIFESTS.clear()
        _MANIFESTS[key] = load_manifest(dataset, split)
    return _MANIFESTS[key]


@torch.no_grad()
def sequence_tokens(teacher, images: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """Teacher tokens of one sequence: pose (T, D), spatial (T, h, w, C), float32 numpy.

    Args:
        images: (T, 3, H, W) in [-1, 1].
    """
    enc_tokens, enc = [], None
    for i in range(0, len(images), ENCODE_BATCH):
        enc = teacher.encode(images[i : i + ENCODE_BATCH])
        enc_tokens.append(enc.tokens)
    tokens_all = torch.cat(enc_tokens)
    state, memory = teacher.init_state(1)
    poses, spatial = [], []
    for t in range(len(images)):
        frame = EncodedFrame(tokens=tokens_all[t : t + 1], pos=enc.pos, grid=enc.grid)
        tok, state, memory = teacher.step(state, memory, frame)
        poses.append(tok.pose[0])
        spatial.append(tok.spatial[0])
    return torch.stack(poses).numpy(), torch.stack(spatial).numpy()


def extract_sequence(store: str, seq_index: int, threads: int | None = None) -> dict:
    """Extract one sequence into the store (a worker's unit of work: paths and ids in, a small dict out)."""
    t0 = time.perf_counter()
    if threads:
        torch.set_num_threads(threads)
    g = zarr.open_group(store, mode="r+")
    attrs = dict(g.attrs)
    sid = str(g[TS.SEQ_ID][seq_index])
    if g[TS.SEQ_COMPLETE][seq_index]:
        return {"sequence": sid, "frames": 0, "seconds": 0.0, "skipped": True}
    offset, length = int(g[TS.SEQ_OFFSET][seq_index]), int(g[TS.SEQ_LENGTH][seq_index])
    table = _manifest(attrs["dataset"], attrs["split"])
    rows = g[TS.MANIFEST_ROW][offset : offset + length]
    # only this sequence's rows: per-sequence cost must not grow with the size of the split
    seq = load_sequences(table.take(rows), dataset_root_of(table), sequences=[sid], depth=False)[0]
    images = teacher_images(seq.rgb, store_crop(attrs))
    teacher = frozen_teacher(attrs["weights_path"])
    pose, spatial = sequence_tokens(teacher, images)
    g[TS.SPATIAL][offset : offset + length] = spatial.astype(np.float16)
    g[POSE_STAGING][offset : offset + length] = pose.astype(np.float16)
    g[TS.SEQ_COMPLETE][seq_index] = 1  # last: the sequence is complete only once everything is written
    return {"sequence": sid, "frames": length, "seconds": time.perf_counter() - t0, "skipped": False}


def finalize_store(store: str) -> dict:
    """Once every sequence is complete: poses into large chunks, metadata consolidated, store marked done."""
    g = zarr.open_group(store, mode="r+")
    done = g[TS.SEQ_COMPLETE][:]
    if not done.all():
        raise ValidationError(store, f"{int((done == 0).sum())} sequences are not complete; rerun the extraction")
    if POSE_STAGING in g:
        g[TS.POSE][:] = g[POSE_STAGING][:]
        del g[POSE_STAGING]
    g.attrs["complete"] = True
    with warnings.catch_warnings():
        # zarr notes that consolidated metadata is not in the v3 spec yet; zarr-python reads it fine.
        warnings.filterwarnings("ignore", message="Consolidated metadata", category=UserWarning)
        zarr.consolidate_metadata(store)
    return TS.validate_token_store(Path(store))


def store_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in Path(path).rglob("*") if p.is_file())


def extract_tokens(cfg: ExtractConfig, workers: int = 1, scheduler: str | None = None, progress: bool = True,
                   log=print) -> ExtractSummary:
    """Extract (or complete) the token store of one split; returns the summary.

    Args:
        workers: >1 runs sequences in parallel on a local Dask cluster of that many processes.
        scheduler: address of an existing Dask scheduler (many machines / GPUs); overrides ``workers``.
    """
    from tqdm import tqdm

    path, attrs, seqs = plan_store(cfg)
    g = open_or_create_store(path, attrs, seqs, overwrite=cfg.overwrite)
    todo = [i for i, c in enumerate(g[TS.SEQ_COMPLETE][:]) if not c]
    t0 = time.perf_counter()
    frames = 0
    bar = tqdm(total=sum(seqs[i]["length"] for i in todo), desc=f"extract {cfg.dataset}/{cfg.split}", unit="frame",
               disable=not progress)
    if todo and (scheduler or workers > 1):
        from distributed import Client, LocalCluster, as_completed

        cluster = None if scheduler else LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                                      dashboard_address=None)
        with Client(scheduler or cluster) as client:
            futs = [client.submit(extract_sequence, str(path), i, cfg.threads or 1, pure=False) for i in todo]
            for fut in as_completed(futs):
                r = fut.result()
                frames += r["frames"]
                bar.update(r["frames"])
                log(f"extract {cfg.dataset}/{cfg.split}/{r['sequence']}: {r['frames']} frames in {r['seconds']:.1f} s")
        if cluster is not None:
            cluster.close()
    else:
        for i in todo:
            r = extract_sequence(str(path), i, cfg.threads)
            frames += r["frames"]
            bar.update(r["frames"])
            log(f"extract {cfg.dataset}/{cfg.split}/{r['sequence']}: {r['frames']} frames in {r['seconds']:.1f} s")
    bar.close()
    seconds = time.perf_counter() - t0
    if todo or not dict(zarr.open_group(str(path), mode="r").attrs).get("complete"):
        finalize_store(str(path))
    else:
        log(f"extract {cfg.dataset}/{cfg.split}: store complete, nothing to do")
    g = zarr.open_group(str(path), mode="r")
    raw = g[TS.SPATIAL].nbytes + g[TS.POSE].nbytes
    size = store_bytes(path)
    return ExtractSummary(store=str(path), sequences=len(seqs), extracted=len(todo), frames=frames,
                          seconds=round(seconds, 3), frames_per_s=round(frames / seconds, 3) if frames else 0.0,
                          bytes=size, raw_bytes=int(raw), compression_ratio=round(raw / max(size, 1), 4))
