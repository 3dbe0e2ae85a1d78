"""Fixtures of the pipeline tests: small token stores, and what is costly enough to make once per run."""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.factories import fake_token_store


@pytest.fixture
def stores(tmp_path):
    """Two small token stores: sequences of 9, 12 and 5 frames, and one of 10."""
    return [fake_token_store(tmp_path / "a.zarr", [9, 12, 5]), fake_token_store(tmp_path / "b.zarr", [10], seed=1)]


@dataclass
class ShippedForecasts:
    """``fr3d forecast`` with its defaults (the shipped teacher and FR3D) on the tiny world's val sequence, as a
    folder of its 12 frames and as an mp4 of the same frames written by OpenCV."""

    frames: Path  # the folder of PNG frames
    video: Path  # clip.mp4 (mp4v, 10 frames/s)
    folder_out: Path  # the folder's forecast
    video_out: Path  # the video's
    cache: Path  # the $FR3D_CACHE they ran with


def write_mp4(frames: list[Path], path: Path, fps: float = 10.0) -> Path:
    import cv2

    first = cv2.imread(str(frames[0]))
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (first.shape[1], first.shape[0]))
    assert writer.isOpened(), "OpenCV cannot write mp4v here"
    for f in frames:
        writer.write(cv2.imread(str(f)))
    writer.release()
    return path


@pytest.fixture(scope="session")
def shipped_forecasts(tiny_world_dir, tmp_path_factory) -> ShippedForecasts:
    from pipeline.cli import main
    from pipeline.tools.forecast_files import FORMAT

    root = tmp_path_factory.mktemp("forecast")
    frames = root / "frames"
    shutil.copytree(tiny_world_dir / "val" / "seq_0000" / "rgb", frames)
    video = write_mp4(sorted(frames.glob("*.png")), root / "clip.mp4")
    folder_out, video_out = root / "out-folder", root / "out-video"
    # a previous forecast in --out is replaced whole (its stray file goes with it)
    folder_out.mkdir()
    (folder_out / "forecast.json").write_text(f'{{"format": "{FORMAT}"}}')
    (folder_out / "stale.txt").write_text("from an earlier run")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("FR3D_CACHE", str(root / "cache"))
        mp.setenv("FR3D_DATA", str(root / "data"))
        for src, out in ((frames, folder_out), (video, video_out)):
            assert main(["forecast", str(src), "--out", str(out), "--no-progress"]) == 0
    return ShippedForecasts(frames, video, folder_out, video_out, root / "cache")
