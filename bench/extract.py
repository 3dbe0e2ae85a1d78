"""Token extraction: pipeline frames/s vs the bare teacher forward on the same frames, and store size.

Run: ``make bench`` or ``.venv/bin/python bench/extract.py [--split val] [--sequences 4] [--device cuda]``
after ``make demo`` has ingested the synthetic world. Prints measured figures only: extraction throughput and
its ratio to the bare forward (the pipeline's overhead), bytes per frame and compression ratio for every
codec on the same real teacher tokens, with write and read speeds.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import torch
import zarr

import cache_schema.token_store as TS
from cache_schema import constants as C
from pipeline import paths
from pipeline.devices import resolve_device
from pipeline.extract import CODECS, ExtractConfig, extract_tokens, sequence_tokens
from pipeline.frames import load_sequences, sequence_ids
from pipeline.ingest import dataset_root_of, load_manifest
from pipeline.stores import frozen_teacher


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--dataset", default="synthetic")
    ap.add_argument("--split", default="val")
    ap.add_argument("--sequences", type=int, default=4, help="sequences to time")
    ap.add_argument("--weights", default=None, help="teacher (default: the shipped small teacher)")
    ap.add_argument("--device", default=ExtractConfig.device, help="where the teacher runs (both timings)")
    args = ap.parse_args()
    device = str(resolve_device(args.device))
    weights = Path(args.weights) if args.weights else paths.default_teacher_weights()

    table = load_manifest(args.dataset, args.split)
    ids = sequence_ids(table)[: args.sequences]
    teacher = frozen_teacher(weights, device)
    seqs = load_sequences(table, dataset_root_of(table), sequences=ids, depth=False)
    frames = sum(len(s) for s in seqs)

    # bare teacher: decoded frames already in memory, tokens kept in memory
    sequence_tokens(teacher, torch.from_numpy(seqs[0].rgb[:2]).permute(0, 3, 1, 2).float() / 127.5 - 1)  # warm-up
    t0 = time.perf_counter()
    tokens = []
    for s in seqs:
        x = torch.from_numpy(s.rgb).permute(0, 3, 1, 2).float() / 127.5 - 1
        tokens.append(sequence_tokens(teacher, x))
    bare = frames / (time.perf_counter() - t0)

    # the pipeline: a fresh cache, the same sequences (a manifest restricted to them)
    with tempfile.TemporaryDirectory() as tmp:
        os.environ["FR3D_CACHE"] = tmp
        dst = paths.manifest_split_dir(args.dataset, args.split)
        dst.mkdir(parents=True)
        sub = table.filter(pc.is_in(table.column(C.COL_SEQUENCE), value_set=pa.array(ids)))
        pq.write_table(sub, dst / "part-0.parquet")
        s = extract_tokens(ExtractConfig(dataset=args.dataset, split=args.split, weights=str(weights),
                                         device=device), progress=False, log=lambda *_: None)
    print(f"teacher {teacher.config.name}, {frames} frames of {args.dataset}/{args.split} "
          f"({seqs[0].rgb.shape[2]}x{seqs[0].rgb.shape[1]}) on {device}, "
          f"torch threads {torch.get_num_threads()}")
    print(f"bare teacher forward (encode + step, tokens in memory): {bare:.1f} frames/s")
    print(f"extract stage (decode PNG, forward, write Zarr, finalize): {s.frames_per_s:.1f} frames/s")
    print(f"pipeline / bare ratio: {s.frames_per_s / bare:.3f}")

    spatial = np.concatenate([t[1] for t in tokens]).astype(np.float16)
    raw = spatial.nbytes
    print(f"spatial tokens {spatial.shape[1:]} float16: {raw / frames / 1e3:.1f} kB/frame raw")
    print(f"{'codec':<24} {'bytes/frame':>12} {'ratio':>7} {'write MB/s':>11} {'read MB/s':>10}")
    for name in sorted(CODECS):
        with tempfile.TemporaryDirectory() as tmp:
            comp = CODECS[name]()
            g = zarr.open_group(f"{tmp}/c.zarr", mode="w")
            a = g.create_array(TS.SPATIAL, shape=spatial.shape, chunks=(1, *spatial.shape[1:]),
                               dtype="float16", compressors=comp)
            t0 = time.perf_counter()
            for i in range(len(spatial)):
                a[i] = spatial[i]
            tw = time.perf_counter() - t0
            size = sum(p.stat().st_size for p in Path(tmp, "c.zarr", TS.SPATIAL).rglob("*") if p.is_file())
            t0 = time.perf_counter()
            for i in range(len(spatial)):
                _ = a[i]
            tr = time.perf_counter() - t0
            print(f"{name:<24} {size / frames:>12.0f} {raw / size:>7.3f} {raw / tw / 1e6:>11.0f} {raw / tr / 1e6:>10.0f}")
            shutil.rmtree(f"{tmp}/c.zarr")


if __name__ == "__main__":
    main()
