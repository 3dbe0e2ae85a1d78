"""A clip to forecast from: a folder of frames, a video file, or a sequence of the project's manifests.

Every kind is read the same way: frame after frame in time order, as (H, W, 3) uint8 RGB of one size, each with
its index in the clip and a name for messages (its file, or the video and its frame number). Frames are decoded
only as far as they are asked for, so a long video is never held in memory whole.

- folder: every ``.png`` / ``.jpg`` / ``.jpeg`` in it, sorted by name; ``fps`` (None: 10 Hz) is its frame rate.
- video: read with OpenCV; ``fps`` resamples it (the frame nearest each 1/fps instant; only downwards), None
  keeps the file's own rate.
- ``dataset/split:sequence``: the frames of that sequence's manifest rows, at the manifest's timestamps.

Problems are :class:`cache_schema.errors.ValidationError` naming the input and what is wrong with it.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cache_schema.errors import ValidationError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
FOLDER_FPS = 10.0  # a folder's frame rate unless told: the synthetic world's, KITTI's and Waymo's
MANIFEST_SPEC = re.compile(r"^(?P<dataset>[\w.-]+)/(?P<split>[\w.-]+):(?P<sequence>.+)$")


@dataclass
class Clip:
    """Frames in time order. ``length`` is known up front for folders and manifests; for a video it is the
    container's count until the frames have been read (then the frames actually decoded)."""

    kind: str  # "folder", "video" or "manifest"
    source: str  # what was asked for: the path, or dataset/split:sequence
    fps: float  # frame rate of the frames handed out
    length: int | None
    names: list[str] = field(default_factory=list)  # per frame: its file or video frame, once read
    source_fps: float | None = None  # a video's own rate
    K: np.ndarray | None = None  # (3, 3) a manifest's intrinsics of the frames
    timestamps_ns: np.ndarray | None = None  # (T,) a manifest's timestamps (else index / fps)
    _reader: object = None

    def frames(self, stop: int | None = None) -> Iterator[tuple[int, np.ndarray]]:
        """(index, rgb) of the frames up to ``stop`` (exclusive; None: all), every one of the first's size."""
        size = None
        for i, (name, rgb) in enumerate(self._reader(stop)):
            if i >= len(self.names):
                self.names.append(name)
            if size is None:
                size = rgb.shape
            elif rgb.shape != size:
                raise ValidationError(f"{self.source}: {name}", f"frame is {rgb.shape[1]}x{rgb.shape[0]}, the "
                                                                f"clip's first {size[1]}x{size[0]}; one clip has "
                                                                "frames of one size")
            yield i, rgb
        if stop is None:
            self.length = len(self.names)

    def timestamps(self, n: int) -> np.ndarray:
        """(n,) int64 nanoseconds of the first ``n`` frames."""
        if self.timestamps_ns is not None and len(self.timestamps_ns) >= min(n, 2):
            return self.timestamps_ns[:n]
        return np.round(np.arange(n) * 1e9 / self.fps).astype(np.int64)


def is_manifest_spec(text: str) -> bool:
    """Whether ``text`` names a manifest sequence (``dataset/split:sequence``) rather than a file or folder."""
    return MANIFEST_SPEC.match(text) is not None and not Path(text).exists()


def open_clip(source: str, fps: float | None = None) -> Clip:
    """The clip ``source`` names (a folder, a video file or ``dataset/split:sequence``)."""
    if fps is not None and not fps > 0:
        raise ValidationError(f"--fps {fps}", "a frame rate is positive")
    if is_manifest_spec(source):
        if fps is not None:
            raise ValidationError(f"--fps {fps}", f"{source} has the timestamps of its manifest; drop --fps")
        return _manifest_clip(source)
    path = Path(source)
    if path.is_dir():
        return _folder_clip(path, fps)
    if path.is_file():
        return _video_clip(path, fps)
    raise ValidationError(source, "no such folder or file (nor a dataset/split:sequence of the manifests)")


# ------------------------------------------------------------------------------------------ folders


def _folder_clip(path: Path, fps: float | None) -> Clip:
    from pipeline.data.images import read_rgb

    files = sorted(p for p in path.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise ValidationError(str(path), f"no frames in the folder (files ending {', '.join(IMAGE_SUFFIXES)})")

    def read(stop):
        for p in files[:stop]:
            yield p.name, read_rgb(p)  # a truncated or undecodable file is a ValidationError naming it

    return Clip("folder", str(path), float(fps or FOLDER_FPS), len(files), _reader=read)


# ------------------------------------------------------------------------------------------- videos


def _video_clip(path: Path, fps: float | None) -> Clip:
    import cv2

    cap = cv2.VideoCapture(str(path))
    ok = cap.isOpened()
    own = float(cap.get(cv2.CAP_PROP_FPS)) if ok else 0.0
    count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) if ok else 0
    first_ok = ok and cap.read()[0]
    cap.release()
    if not first_ok:
        raise ValidationError(str(path), "not a video OpenCV can read (no frame decodes), nor a folder of frames")
    if not own > 0:
        if fps is None:
            raise ValidationError(str(path), "the video states no frame rate; pass --fps")
        own = fps
    if fps is not None and fps > own * (1 + 1e-6):
        raise ValidationError(f"--fps {fps:g}", f"{path} has {own:g} frames a second; resampling only drops frames")
    rate = float(fps or own)
    keep_every = own / rate  # source frames per kept frame

    def read(stop):
        cap = cv2.VideoCapture(str(path))
        try:
            src, kept = 0, 0
            while stop is None or kept < stop:
                ok, bgr = cap.read()
                if not ok:
                    return
                if src == round(kept * keep_every):  # the source frame nearest the kept frame's instant
                    yield f"{path.name} frame {src}", np.ascontiguousarray(bgr[..., ::-1])
                    kept += 1
                src += 1
        finally:
            cap.release()

    length = int(np.floor((count - 1) / keep_every)) + 1 if count > 0 else None
    return Clip("video", str(path), rate, length, source_fps=own, _reader=read)


# ---------------------------------------------------------------------------------------- manifests


def manifest_sequence(source: str):
    """(dataset, split, sequence id, the split's manifest table, the sequence's row numbers in frame order)."""
    from cache_schema import constants as C
    from pipeline.data.manifests import load_manifest, manifest_path

    m = MANIFEST_SPEC.match(source)
    dataset, split, sid = m["dataset"], m["split"], m["sequence"]
    if not manifest_path(dataset, split).is_file():
        raise ValidationError(source, f"no manifest of {dataset}/{split}; run `fr3d ingest --dataset {dataset}`")
    table = load_manifest(dataset, split)
    seqs, frames = table.column(C.COL_SEQUENCE).to_pylist(), table.column(C.COL_FRAME).to_pylist()
    rows = sorted((i for i, s in enumerate(seqs) if s == sid), key=lambda i: frames[i])
    if not rows:
        raise ValidationError(source, f"no sequence {sid!r} in the manifest of {dataset}/{split}")
    return dataset, split, sid, table, rows


def _manifest_clip(source: str) -> Clip:
    from cache_schema import constants as C
    from fr3d_core.horizons import frame_interval_s
    from pipeline.data.frames import load_sequences
    from pipeline.data.manifests import dataset_root_of

    _, _, sid, table, rows = manifest_sequence(source)
    part = table.take(rows)
    ts = np.asarray(part.column(C.COL_TIMESTAMP).to_pylist(), np.int64)
    r0 = part.slice(0, 1).to_pylist()[0]
    K = np.array([[r0["fx"], 0, r0["cx"]], [0, r0["fy"], r0["cy"]], [0, 0, 1]], float)
    names = [f"{source} frame {f}" for f in part.column(C.COL_FRAME).to_pylist()]
    root = dataset_root_of(table)
    batch = 16

    def read(stop):
        n = len(rows) if stop is None else min(stop, len(rows))
        for i in range(0, n, batch):
            seq = load_sequences(table.take(rows[i : min(i + batch, n)]), root, sequences=[sid], depth=False,
                                 threads=1)[0]
            for j, rgb in enumerate(seq.rgb):
                yield names[i + j], rgb

    fps = 1.0 / frame_interval_s(ts) if len(ts) > 1 else FOLDER_FPS
    return Clip("manifest", source, fps, len(rows), K=K, timestamps_ns=ts, _reader=read)
