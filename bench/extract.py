"""Token extraction: pipeline frames/s vs the bare teacher forward on the same frames, and store size.

Run: ``make bench`` or ``.venv/bin/python bench/extract.py [--split val] [--sequences 4] [--device cuda]``
after ``make demo`` has ingested the synthetic world. Prints measured figures only: extraction throughput and
its ratio to the bare forward (the pipeline's overhead), bytes per frame and compression ratio for every
codec on the same real teacher tokens, with write and read speeds.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import torch
import zarr

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import cache_schema.token_store as TS  # noqa: E402
from cache_schema import constants as C  # noqa: E402
from pipeline.infra import paths  # noqa: E402
from pipeline.infra.devices import resolve_device  # noqa: E402
from pipeline.stages.extract import (  # noqa: E402
    CODECS,
    DEFAULT_CODEC,
    ExtractConfig,
    channel_groups,
    codec_kwargs,
    extract_tokens,
    sequence_tokens,
)
from pipeline.data.frames import load_sequences, sequence_ids  # noqa: E402
from pipeline.data.manifests import dataset_root_of, load_manifest  # noqa: E402
from pipeline.data.stores import frozen_teacher  # noqa: E402
from bench.report import Report  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--dataset", default="synthetic")
    ap.add_argument("--split", default="val")
    ap.add_argument("--sequences", type=int, default=4, help="sequences to time")
    ap.add_argument("--weights", default=None, help="teacher (default: the shipped small teacher)")
    ap.add_argument("--device", default=ExtractConfig.device, help="where the teacher runs (both timings)")
    ap.add_argument("--rounds", type=int, default=3, help="alternated rounds of bare forward and stage")
    ap.add_argument("--threads", type=int, default=None,
                    help="torch threads of both sides (fewer than the cores: the stage overlaps decode and writes)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = str(resolve_device(args.device))
    weights = Path(args.weights) if args.weights else paths.default_teacher_weights()

    table = load_manifest(args.dataset, args.split)
    ids = sequence_ids(table)[: args.sequences]
    teacher = frozen_teacher(weights, device)
    seqs = load_sequences(table, dataset_root_of(table), sequences=ids, depth=False)
    frames = sum(len(s) for s in seqs)
    sequence_tokens(teacher, torch.from_numpy(seqs[0].rgb[:2]).permute(0, 3, 1, 2).float() / 127.5 - 1)  # warm-up

    def bare_forward() -> tuple[float, list]:
        """Decoded frames already in memory, tokens kept in memory."""
        t0 = time.perf_counter()
        tokens = [sequence_tokens(teacher, torch.from_numpy(s.rgb).permute(0, 3, 1, 2).float() / 127.5 - 1)
                  for s in seqs]
        return frames / (time.perf_counter() - t0), tokens

    def stage(codec: str) -> float:
        """The extract stage on a fresh cache holding a manifest of the same sequences."""
        with tempfile.TemporaryDirectory() as tmp:
            os.environ["FR3D_CACHE"] = tmp
            dst = paths.manifest_split_dir(args.dataset, args.split)
            dst.mkdir(parents=True)
            sub = table.filter(pc.is_in(table.column(C.COL_SEQUENCE), value_set=pa.array(ids)))
            pq.write_table(sub, dst / "part-0.parquet")
            return extract_tokens(ExtractConfig(dataset=args.dataset, split=args.split, weights=str(weights),
                                                device=device, codec=codec, threads=args.threads),
                                  progress=False,
                                  log=lambda *_: None).frames_per_s

    # Alternated rounds, medians and the ratio per round: the machine's speed drifts between the two sides.
    bare, piped = [], []
    for _ in range(args.rounds):
        b, tokens = bare_forward()
        bare.append(b)
        piped.append(stage(DEFAULT_CODEC))
    ratios = sorted(p / b for p, b in zip(piped, bare))
    rep = Report("extract", f"teacher {teacher.config.name}, {frames} frames of {args.dataset}/{args.split} "
                            f"({seqs[0].rgb.shape[2]}x{seqs[0].rgb.shape[1]}) on {device}, torch threads "
                            f"{torch.get_num_threads()}, {args.rounds} alternated rounds (medians)")
    rep.row("bare teacher forward (encode + step, tokens in memory)", float(np.median(bare)), "frames/s")
    rep.row(f"extract stage (decode PNG, forward, write Zarr {DEFAULT_CODEC}, finalise)", float(np.median(piped)),
            "frames/s", vs=("bare forward", float(np.median(bare))), goal=">= 0.95",
            note=f"per-round ratios {', '.join(f'{r:.3f}' for r in ratios)}")

    spatial = np.concatenate([t[1] for t in tokens]).astype(np.float16)
    raw = spatial.nbytes
    groups = channel_groups(teacher.config)
    for name in sorted(CODECS, key=lambda n: (n != DEFAULT_CODEC, n)):
        with tempfile.TemporaryDirectory() as tmp:
            g = zarr.open_group(f"{tmp}/c.zarr", mode="w")
            a = g.create_array(TS.SPATIAL, shape=spatial.shape, chunks=(1, *spatial.shape[1:]),
                               dtype="float16", **codec_kwargs(name, groups))
            t0 = time.perf_counter()
            for i in range(len(spatial)):
                a[i] = spatial[i]
            tw = time.perf_counter() - t0
            size = sum(p.stat().st_size for p in Path(tmp, "c.zarr", TS.SPATIAL).rglob("*") if p.is_file())
            t0 = time.perf_counter()
            for i in range(len(spatial)):
                _ = a[i]
            tr = time.perf_counter() - t0
        default = " (default)" if name == DEFAULT_CODEC else ""
        rep.row(f"codec {name}{default}: bytes/frame", size / frames, "B", vs=("raw float16", raw / frames),
                goal="<= 0.5" if default else "",
                note=f"{raw / tw / 1e6:.0f} MB/s write, {raw / tr / 1e6:.0f} MB/s read (zarr, one frame a call)")
    rep.finish()

if __name__ == "__main__":
    main()
