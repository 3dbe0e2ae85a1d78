"""Which token store belongs to a teacher, found without building the teacher; one frozen teacher per process.

A store's path is ``$FR3D_CACHE/tokens/<dataset>/<split>/<teacher preset>-<weights sha[:12]>/<H>x<W>-<codec>.zarr``.
The sha is :func:`fr3d_core.teacher.checkpoint.weights_sha256` of the weights as the teacher holds them. It
costs a full load of the checkpoint (3.2 GB for the official one), so it is computed once per weights file and
remembered in ``$FR3D_CACHE/teacher-identities.json``, keyed by the file's resolved path, size and mtime: a
rewritten file is hashed again, a moved or copied one too.
"""

from __future__ import annotations

import functools
import json
import os
from dataclasses import dataclass
from pathlib import Path

import pyarrow.parquet as pq

from cache_schema import constants as C
from cache_schema.errors import ValidationError
from fr3d_core.teacher.checkpoint import load_checkpoint, read_teacher_header, weights_sha256
from fr3d_core.teacher.config import TeacherConfig
from fr3d_core.teacher.preprocess import CropRecord, plan_crop
from pipeline.infra import paths
from pipeline.infra.atomic import write_json
from pipeline.data.manifests import manifest_path


@dataclass(frozen=True)
class TeacherIdentity:
    """What keys a teacher's caches: its config and the hash of its weights."""

    config: TeacherConfig
    sha256: str
    weights: Path

    @property
    def store_name(self) -> str:
        return f"{self.config.name}-{self.sha256[:12]}"


def weights_path(weights: str | os.PathLike | None) -> Path:
    """The weights file meant by a setting (None: the shipped small teacher)."""
    return Path(weights) if weights else paths.default_teacher_weights()


def _file_key(path: Path) -> str:
    st = path.stat()
    return f"{path.resolve()}|{st.st_size}|{st.st_mtime_ns}"


def teacher_identity(weights: str | os.PathLike | None = None) -> TeacherIdentity:
    """Config and weights hash of a checkpoint; the model is built only the first time a file is seen."""
    path = weights_path(weights)
    if not path.is_file():
        raise ValidationError(str(path), "no such teacher weights file")
    return _identity(_file_key(path), path)


@functools.lru_cache(maxsize=None)
def _identity(key: str, path: Path) -> TeacherIdentity:
    """Once per file version and process; across processes the memo file under the cache remembers it."""
    memo_file = paths.artefact("teacher-identities")
    ident = _remembered(_read_memo(memo_file).get(key), path)
    if ident is None:
        model = frozen_teacher(path)
        config = read_teacher_header(path)[0] if path.suffix == ".safetensors" else model.config
        ident = TeacherIdentity(config, weights_sha256(model), path)
        memo = {**_read_memo(memo_file), key: {"config": config.to_dict(), "sha256": ident.sha256}}
        write_json(memo_file, memo)
    return ident


def _read_memo(path: Path) -> dict:
    try:
        memo = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}  # absent or unreadable: it is only a memo, hashing again is always right
    return memo if isinstance(memo, dict) else {}


def _remembered(entry, path: Path) -> TeacherIdentity | None:
    """The identity a memo entry holds; None where there is none or it is malformed (then hash again)."""
    try:
        return TeacherIdentity(TeacherConfig.from_dict(entry["config"]), str(entry["sha256"]), path)
    except (KeyError, TypeError, ValueError):
        return None


def input_crop(dataset: str, split: str, config: TeacherConfig, long_side: int | None = None) -> CropRecord:
    """The resize-and-crop from the split's frame size to the teacher's input (one size per split)."""
    path = manifest_path(dataset, split)
    if not path.is_file():
        raise ValidationError(str(path), f"no manifest for {dataset}/{split}; run `fr3d ingest --dataset {dataset}`")
    sizes = pq.read_table(path, columns=[C.COL_HEIGHT, C.COL_WIDTH])
    sizes = set(zip(sizes[C.COL_HEIGHT].to_pylist(), sizes[C.COL_WIDTH].to_pylist()))
    if len(sizes) != 1:
        raise ValidationError(str(path), f"frames of several sizes {sorted(sizes)}; one store needs one input size")
    return plan_crop(sizes.pop(), long_side or config.long_side, config.patch_size)


# The smallest codec within 1 % of the lossless store's decoded-depth AbsRel and FR3D forecast AbsRel at
# 1.0 s (`fr3d cache study`, docs/cache.md): 2.3x smaller than raw float16, where the best lossless one
# (blosc-zstd3-bitshuffle) gives 1.11x.
DEFAULT_CODEC = "q8-groups"


def store_path(dataset: str, split: str, weights: str | os.PathLike | None = None,
               long_side: int | None = None, codec: str | None = None) -> Path:
    """Where the extract stage puts (or put) the token store of a split for a teacher and a codec (None: the
    default one). The codec is in the name, so a lossless and a lossy store of one split live side by side
    (the codec study needs both) and a store of another codec is never picked up."""
    ident = teacher_identity(weights)
    H, W = input_crop(dataset, split, ident.config, long_side).out_size
    return paths.tokens_dir() / dataset / split / ident.store_name / f"{H}x{W}-{codec or DEFAULT_CODEC}.zarr"


def resolve_stores(specs, teacher_weights: str | None = None, codec: str | None = None) -> list[Path]:
    """Token store paths for "dataset/split" specs (the store the extract stage made for that teacher, of
    ``codec``, None: the default one) or explicit ``.zarr`` paths. A missing store is a ValidationError
    naming it."""
    out = []
    for spec in specs:
        if spec.rstrip("/").endswith(".zarr"):
            path = Path(spec)
        elif "/" not in spec:
            raise ValidationError(spec, "a token store is named dataset/split (e.g. synthetic/train) or by its "
                                        ".zarr path")
        else:
            dataset, split = spec.split("/", 1)
            path = store_path(dataset, split, teacher_weights, codec=codec)
        if not (path / "zarr.json").exists():
            raise ValidationError(str(path), f"no token store for {spec}; run `fr3d extract` first")
        out.append(path)
    return out


def store_teacher(attrs: dict, teacher_weights: str | os.PathLike | None = None, store: str = "token store") -> Path:
    """The weights file of a store's teacher: the configured one (``teacher_weights``, None: the shipped one)
    when its hash is the store's, else the path the store recorded. A moved or removed weights file is a
    one-line error, never a teacher other than the one that made the tokens."""
    configured = weights_path(teacher_weights)
    if configured.is_file() and teacher_identity(configured).sha256 == attrs["weights_sha256"]:
        return configured
    recorded = Path(attrs["weights_path"])
    if recorded.is_file() and teacher_identity(recorded).sha256 == attrs["weights_sha256"]:
        return recorded
    raise ValidationError(str(store), f"its teacher (weights sha256 {attrs['weights_sha256'][:12]}, recorded at "
                                      f"{recorded}) is not there; pass --teacher-weights with those weights")


def frozen_teacher(weights: str | os.PathLike, device: str = "cpu"):
    """The frozen teacher of a weights file, loaded once per process and device (every stage, split and the
    runtime profile share it); a rewritten file is loaded again."""
    path = Path(weights)
    return _frozen_teacher(str(path.resolve()), path.stat().st_mtime_ns, str(device))


@functools.lru_cache(maxsize=2)
def _frozen_teacher(weights: str, mtime_ns: int, device: str):
    return load_checkpoint(weights).freeze().to(device)
