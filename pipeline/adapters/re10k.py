"""RealEstate10K adapter: the released camera files plus frames the user extracted from the videos.

Layout read (``root`` = the RealEstate10K folder)::

    <root>/{train,test}/<clip id>.txt                          camera files, as released
    <root>/frames/{train,test}/<clip id>/<timestamp>.png|.jpg  one image per camera line, named by the
                                                               line's timestamp (microseconds)

RealEstate10K ships no images: decode each clip's YouTube video at the timestamps of its camera file
(e.g. ``ffmpeg -ss <t>`` per line, or a tool such as ``real_estate_10k_tools``) and save the frames as
above, at any resolution (intrinsics are scaled to the stored image). Clips whose frames are missing
are reported and left out.

Camera file: line 1 is the video URL; every other line holds 19 numbers: timestamp (us from the video
start), fx fy cx cy normalised by the image width / height, two unused zeros, and the 3x4 row-major
world-to-camera matrix (OpenCV axes). Manifest: pixel intrinsics = normalised x stored width/height,
``c2w = inv(w2c)`` in the clip's own SLAM world (not re-centred, its translations are small), no depth, no
masks, ``extras.scale = "arbitrary"`` (SLAM poses have an unknown per-clip scale).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cache_schema.errors import ValidationError
from cache_schema.manifest import FrameRecord
from fr3d_core import rigid
from pipeline.adapters.base import AdapterResult, DatasetAdapter, SkipRecord
from pipeline.adapters.common import check_rigid, frame_record, image_size, relpath, split_folders

FRAMES_DIR = "frames"
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
LINE_NUMBERS = 19


@dataclass
class CameraLine:
    """One frame of a RealEstate10K camera file."""

    timestamp_us: int
    intrinsics: np.ndarray  # fx, fy, cx, cy normalised by width / height
    w2c: np.ndarray  # (4, 4)
    line: int


def read_camera_file(path: Path) -> tuple[str, list[CameraLine]]:
    """(video URL, frames) of one camera file; errors name the file and line."""
    path = Path(path)
    lines = path.read_text().splitlines()
    if not lines or not lines[0].strip():
        raise ValidationError(str(path), "empty camera file (line 1 must be the video URL)")
    url = lines[0].strip()
    out = []
    for n, text in enumerate(lines[1:], start=2):
        if not text.strip():
            continue
        parts = text.split()
        where = f"{path}:{n}"
        if len(parts) != LINE_NUMBERS:
            raise ValidationError(
                where,
                f"expected {LINE_NUMBERS} numbers (timestamp, fx fy cx cy, 0 0, 3x4 w2c), got {len(parts)}",
            )
        try:
            ts = int(parts[0])
            vals = np.array([float(x) for x in parts[1:]], dtype=np.float64)
        except ValueError:
            raise ValidationError(where, "non-numeric value (the timestamp must be an integer)") from None
        if not np.all(np.isfinite(vals)):
            raise ValidationError(where, "non-finite value")
        intr = vals[:4]
        if np.any(intr <= 0):
            raise ValidationError(where, f"normalised intrinsics must be positive, got {intr.tolist()}")
        w2c = check_rigid(vals[6:].reshape(3, 4), where, "w2c")
        out.append(CameraLine(ts, intr, w2c, n))
    return url, out


class RealEstate10KAdapter(DatasetAdapter):
    name = "re10k"
    version = "1"

    def splits(self) -> list[str]:
        return split_folders(
            self.root, lambda p: p.is_dir() and p.name != FRAMES_DIR and any(p.glob("*.txt"))
        )

    def clips(self, split: str) -> list[Path]:
        return sorted((self.root / split).glob("*.txt"))

    def input_files(self, split: str) -> list[Path]:
        files = self.clips(split)
        frames = self.root / FRAMES_DIR / split
        if frames.is_dir():
            files += sorted(p for p in frames.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES)
        return files

    def scan(self, split: str) -> AdapterResult:
        result = AdapterResult()
        for clip_file in self.clips(split):
            self._scan_clip(split, clip_file, result)
        return result

    def _frame_files(self, split: str, clip: str) -> dict[int, Path]:
        d = self.root / FRAMES_DIR / split / clip
        if not d.is_dir():
            return {}
        return {
            int(p.stem): p for p in d.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.stem.isdigit()
        }

    def _scan_clip(self, split: str, clip_file: Path, result: AdapterResult) -> None:
        clip = clip_file.stem
        where = f"re10k/{split}/{clip}"
        url, lines = read_camera_file(clip_file)
        files = self._frame_files(split, clip)
        if not files:
            result.skipped.append(
                SkipRecord(
                    where,
                    f"no extracted frames under {FRAMES_DIR}/{split}/{clip}/ ({len(lines)} camera lines)",
                )
            )
            return
        extra = sorted(set(files) - {ln.timestamp_us for ln in lines})
        if extra:
            result.skipped.append(
                SkipRecord(where, f"{len(extra)} frame file(s) without a camera line, ignored")
            )
        usable = _usable_lines(clip_file, where, lines, files, result.skipped)
        for k, (ln, img) in enumerate(usable):
            result.records.append(self._record(split, clip, k, ln, img, url))

    def _record(self, split: str, clip: str, k: int, ln: CameraLine, img: Path, url: str) -> FrameRecord:
        """The manifest row of one camera line, its intrinsics scaled to the stored image."""
        w, h = image_size(img)
        return frame_record(
            self,
            split,
            clip,
            k,
            timestamp_ns=ln.timestamp_us * 1000,
            image_path=relpath(img, self.root),
            size=(w, h),
            intrinsics=ln.intrinsics * [w, h, w, h],
            cam_to_world=rigid.invert(ln.w2c),
            extras={
                "scale": "arbitrary",
                "youtube_url": url,
                "timestamp_us": ln.timestamp_us,
                "intrinsics_normalised": ln.intrinsics.tolist(),
                "world_frame": "the clip's SLAM world (arbitrary scale, not re-centred)",
                "motion_mask_source": "none",
                "distortion": None,
            },
        )


def _usable_lines(
    clip_file: Path, where: str, lines: list[CameraLine], files: dict[int, Path], skipped: list[SkipRecord]
) -> list[tuple[CameraLine, Path]]:
    """(camera line, frame file) of the lines with an extracted frame and a strictly later timestamp;
    the others are reported."""
    out: list[tuple[CameraLine, Path]] = []
    for ln in lines:
        img = files.get(ln.timestamp_us)
        if img is None:
            skipped.append(SkipRecord(f"{where} t={ln.timestamp_us}", "frame not extracted"))
            continue
        if out and ln.timestamp_us <= out[-1][0].timestamp_us:
            skipped.append(SkipRecord(f"{clip_file}:{ln.line}", "timestamp not after the previous line's"))
            continue
        out.append((ln, img))
    return out
