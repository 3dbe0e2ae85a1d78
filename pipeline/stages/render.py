"""The ``render-world`` stage: draw the synthetic driving world to disk as a dataset like any other.

Layout under ``<out>`` (default ``$FR3D_DATA/synthetic``)::

    <split>/_split.json                       written last: split hash, settings, sequence list
    <split>/seq_0007/meta.json                intrinsics, timestamps, per-frame c2w, agent boxes, ...
    <split>/seq_0007/rgb/frame_0012.png       uint8 RGB
    <split>/seq_0007/depth/frame_0012.png     uint16, metres = value / 256, 0 = invalid (sky)
    <split>/seq_0007/motion/frame_0012.png    uint8, 255 = agent moving faster than 0.2 m/s
    <split>/seq_0007/instance/frame_0012.png  uint16 instance ids, consistent over time, 0 = background

Each sequence folder is written beside its target and renamed into place, so a crash leaves only
complete sequences; a rerun removes the crash's temporaries and renders what is missing or stale (its hash
differs) and nothing else. One run at a time writes ``<out>`` (the lock ``<out>.lock``). Kill points of the
fault suite: ``render:after-frame``, ``render:sequence-before-rename``, ``render:sequence-moved-aside``
(re-rendering a stale sequence), ``render:after-sequence``, ``render:before-record``,
``render:record-before-rename``.
"""

from __future__ import annotations

import multiprocessing as mp
import shutil
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path
from types import MappingProxyType

import numpy as np
from tqdm import tqdm

from fr3d_core.synthetic import WorldConfig, make_scenario, render_frame
from fr3d_core.synthetic.config import (
    default_world,
    full_world,
    teacher_mixed_world,
    teacher_motion_world,
    teacher_world,
    tiny_world,
)
from pipeline.data import images
from pipeline.infra import paths
from pipeline.infra.atomic import atomic_path, read_json, sweep_temporaries, write_json
from cache_schema.synthetic import META, SPLIT_RECORD, frame_name, sequence_id
from pipeline.infra.faults import fault_point
from pipeline.infra.locks import hold_lock

WORLDS = MappingProxyType({"default": default_world, "full": full_world, "teacher": teacher_world, "teacher-mixed": teacher_mixed_world,
          "teacher-motion": teacher_motion_world, "tiny": tiny_world})


@dataclass
class RenderConfig:
    """Settings of the stage; ``fr3d render``'s flags and the ``render-world`` flow's parameters are these
    fields (same names, same defaults; tests/test_stage_settings.py walks them)."""

    # world preset: 'default' = train/val/zs-wide/zs-12hz, 'full' = the default plus 224 more training sequences
    # in new towns (extra-train: 8x the default's training data), 'teacher' = many short sequences for training the
    # small teacher, 'teacher-mixed' = other cameras, palettes and 12 Hz for fine-tuning it, 'teacher-motion' =
    # 496 long sequences for the teacher's motion curriculum, 'tiny' = a
    # seconds-long smoke world
    world: str = "default"
    scale: float = 1.0  # multiplies the number of sequences per split
    seed: int | None = None  # world seed (None: the preset's)
    splits: tuple[str, ...] | None = None  # only these splits (None: every split of the preset)
    workers: int = 2  # parallel render processes
    out: str | None = None  # output folder (None: $FR3D_DATA/synthetic)

    def world_config(self) -> WorldConfig:
        if self.world not in WORLDS:
            raise ValueError(f"unknown world preset {self.world!r}; known: {sorted(WORLDS)}")
        kwargs = {"scale": self.scale} if self.seed is None else {"scale": self.scale, "seed": self.seed}
        return WORLDS[self.world](**kwargs)

    def out_dir(self) -> Path:
        # "" (an empty form field) means the default too
        return Path(self.out) if self.out else paths.artefact("synthetic-world")


@dataclass
class SplitSummary:
    split: str
    sequences: int
    frames: int
    rendered: int  # frames rendered by this run (0 = up to date)
    seconds: float


@dataclass
class RenderSummary:
    out: str
    splits: list[SplitSummary] = field(default_factory=list)

    @property
    def frames_rendered(self) -> int:
        return sum(s.rendered for s in self.splits)


def _render_sequence(world: WorldConfig, split: str, index: int, split_dir: str) -> tuple[str, int, float]:
    """Render one sequence into its folder (atomically). Runs in a worker process."""
    t0 = time.perf_counter()
    spec = world.split(split)
    sc = make_scenario(spec, index, world.seed)
    cam = spec.camera
    fx, fy, cx, cy = cam.intrinsics()
    target = Path(split_dir) / sequence_id(index)
    agents = []
    with atomic_path(target, fault="render:sequence") as tmp:
        for f in range(sc.n_frames):
            fr = render_frame(sc.boxes(f), sc.c2w[f], cam, sc.grid, spec.town_style)
            name = frame_name(f)
            images.write_rgb(tmp / "rgb" / name, fr.rgb)
            images.write_depth(tmp / "depth" / name, fr.depth)
            images.write_mask(tmp / "motion" / name, fr.moving)
            images.write_instances(tmp / "instance" / name, fr.instance)
            agents.append(sc.agent_states(f))
            fault_point("render:after-frame")
        meta = {
            "split_hash": world.split_hash(split),
            "seed": world.seed,
            "split": split,
            "index": index,
            "behaviour": sc.behaviour,
            "style": spec.style,
            "fps": spec.fps,
            "width": cam.width,
            "height": cam.height,
            "intrinsics": {"fx": fx, "fy": fy, "cx": cx, "cy": cy},
            "timestamps_ns": sc.timestamps_ns.tolist(),
            "cam_to_world": [m.reshape(16).tolist() for m in sc.c2w],
            "ego_speed_mps": np.round(sc.ego_speed, 4).tolist(),
            "agents": agents,
            "town": sc.meta,
        }
        write_json(tmp / META, meta)
    fault_point("render:after-sequence")
    return sequence_id(index), sc.n_frames, time.perf_counter() - t0


def _is_current(seq_dir: Path, split_hash: str) -> bool:
    meta = seq_dir / META
    if not meta.is_file():
        return False
    try:
        return read_json(meta).get("split_hash") == split_hash
    except ValueError:
        return False


def render_world(cfg: RenderConfig, progress: bool = True, log=print) -> RenderSummary:
    """Render (or bring up to date) the synthetic world. Returns what was done.

    Raises:
        LockedError: another process is rendering into the same folder.
    """
    world = cfg.world_config()
    out = cfg.out_dir()
    names = cfg.splits or tuple(s.name for s in world.splits)
    summary = RenderSummary(out=str(out))
    with hold_lock(out, "synthetic world rendering"):
        for split in names:
            summary.splits.append(_render_split(cfg, world, out / split, progress, log))
    return summary


def _render_split(cfg: RenderConfig, world: WorldConfig, split_dir: Path, progress: bool, log) -> SplitSummary:
    """Bring one split up to date: render its missing or stale sequences, then write its record."""
    split = split_dir.name
    spec = world.split(split)
    h = world.split_hash(split)
    record = split_dir / SPLIT_RECORD
    sweep_temporaries(split_dir)
    if record.is_file() and read_json(record).get("split_hash") == h:
        log(f"render {split}: up to date ({spec.n_sequences} sequences)")
        return SplitSummary(split, spec.n_sequences, spec.n_sequences * spec.n_frames, 0, 0.0)
    if record.is_file():
        record.unlink()  # the split is being rebuilt: it is not complete until the record is back
    todo = [i for i in range(spec.n_sequences) if not _is_current(split_dir / sequence_id(i), h)]
    # Sequences beyond the configured count belong to another configuration.
    for stale in split_dir.glob("seq_*"):
        if stale.is_dir() and int(stale.name[4:]) >= spec.n_sequences:
            shutil.rmtree(stale)
    split_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    bar = tqdm(total=len(todo) * spec.n_frames, desc=f"render {split}", unit="frame", disable=not progress)
    _render_sequences(world, split, todo, split_dir, cfg.workers, bar)
    bar.close()
    dt = time.perf_counter() - t0
    fault_point("render:before-record")
    write_json(record, {"split_hash": h, "world": cfg.world, "seed": world.seed, "spec": asdict(spec),
                        "sequences": [sequence_id(i) for i in range(spec.n_sequences)]}, fault="render:record")
    frames = len(todo) * spec.n_frames
    log(f"render {split}: {len(todo)} sequences, {frames} frames in {dt:.1f} s "
        f"({frames / max(dt, 1e-9):.1f} frames/s)")
    return SplitSummary(split, spec.n_sequences, spec.n_sequences * spec.n_frames, frames, dt)


def _render_sequences(world: WorldConfig, split: str, todo: list[int], split_dir: Path, workers: int,
                      bar: tqdm) -> None:
    """Render the ``todo`` sequences of ``split``, in ``workers`` processes where there is more than one."""
    if workers > 1 and len(todo) > 1:
        ctx = mp.get_context("spawn")  # no fork after threads (Prefect, zarr) may have started
        with ProcessPoolExecutor(workers, mp_context=ctx) as pool:
            futs = [pool.submit(_render_sequence, world, split, i, str(split_dir)) for i in todo]
            for fut in as_completed(futs):
                _, n, _ = fut.result()
                bar.update(n)
    else:
        for i in todo:
            _, n, _ = _render_sequence(world, split, i, str(split_dir))
            bar.update(n)
