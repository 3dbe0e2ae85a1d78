"""Flow ``extract-tokens``: teacher tokens into a Zarr store, sequences in parallel on Dask.

The task runner is a ``DaskTaskRunner`` over a LocalCluster (``workers`` processes, one thread each) or,
when ``scheduler`` is given, an existing Dask scheduler, which is how a user spreads extraction over many
machines or GPUs. Tasks receive the store path and a sequence index, never tensors.
"""

from __future__ import annotations

from dataclasses import asdict

from prefect import flow, get_run_logger, task
from prefect_dask import DaskTaskRunner

from pipeline.extract import ExtractConfig, extract_sequence, finalize_store, open_or_create_store, plan_store, \
    store_bytes


@task(name="extract-sequence", retries=1, retry_delay_seconds=5)
def extract_sequence_task(store: str, seq_index: int, threads: int = 1) -> dict:
    r = extract_sequence(store, seq_index, threads)
    get_run_logger().info("%s: %d frames in %.1f s%s", r["sequence"], r["frames"], r["seconds"],
                          " (already complete)" if r["skipped"] else "")
    return r


def _runner(workers: int, scheduler: str | None) -> DaskTaskRunner:
    if scheduler:
        return DaskTaskRunner(address=scheduler)
    return DaskTaskRunner(cluster_class="distributed.LocalCluster",
                          cluster_kwargs={"n_workers": workers, "threads_per_worker": 1, "processes": True,
                                          "dashboard_address": None})


@flow(name="extract-tokens")
def extract_tokens_flow(
    dataset: str = "synthetic",
    split: str = "val",
    weights: str | None = None,
    long_side: int | None = None,
    codec: str | None = None,
    overwrite: bool = False,
    workers: int = 2,
    scheduler: str | None = None,
) -> dict:
    """Extract one split; the Dask cluster is made per run from ``workers`` / ``scheduler``."""
    logger = get_run_logger()
    cfg = ExtractConfig(dataset=dataset, split=split, weights=weights, long_side=long_side, overwrite=overwrite,
                        **({"codec": codec} if codec else {}))
    path, attrs, seqs = plan_store(cfg)
    g = open_or_create_store(path, attrs, seqs, overwrite=overwrite)
    todo = [i for i, c in enumerate(g["seq_complete"][:]) if not c]
    logger.info("extract %s/%s -> %s: %d of %d sequences to do", dataset, split, path, len(todo), len(seqs))
    results = []
    if todo:
        runner_flow = _extract_parallel.with_options(task_runner=_runner(workers, scheduler))
        results = runner_flow(str(path), todo)
    finalize_store(str(path))
    frames = sum(r["frames"] for r in results)
    size = store_bytes(path)
    logger.info("extract %s/%s: %d frames, store %.1f MB", dataset, split, frames, size / 1e6)
    return {"store": str(path), "sequences": len(seqs), "extracted": len(todo), "frames": frames, "bytes": size,
            "config": asdict(cfg)}


@flow(name="extract-tokens-parallel")
def _extract_parallel(store: str, todo: list[int]) -> list[dict]:
    futures = extract_sequence_task.map(store, todo)
    return [f.result() for f in futures]
