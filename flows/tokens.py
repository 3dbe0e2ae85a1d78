"""Flow ``extract-tokens``: teacher tokens into a Zarr store, sequences in parallel on Dask.

The flow runs the stage's own three steps (``pipeline.stages.extract``: plan, one task per sequence, finalise), so
it makes the same store and returns the same summary as ``fr3d extract``. Its parameters are the fields of
``ExtractConfig`` with the same defaults. The task runner is a ``DaskTaskRunner`` over a LocalCluster
(``workers`` processes, one thread each) or, when ``scheduler`` is given, an existing Dask scheduler, which
is how a user spreads extraction over many machines or GPUs. Tasks receive the store path and a sequence
index, never tensors. A worker runs one task at a time with one torch thread (or a GPU), so the task
decodes its frames ahead of the teacher and writes its tokens behind it in threads of its own
(``extract_sequence``) where a core is left free, instead of leaving the teacher idle meanwhile. Several
runs can share one cluster: ``local_cluster`` gives the address for their ``scheduler`` (the demo extracts
its four splits on one, instead of starting workers four times).

One run at a time per store: the flow holds the store's lock (``pipeline.infra.locks``) from planning to the end
of finalising, like ``fr3d extract`` does, so a deployment run next to a CLI run (or a second deployment
run) on the same split fails at once with one line naming the holder, or queues behind it for up to
``lock_wait`` seconds (``--param lock_wait=3600``). A worker killed mid-sequence loses nothing: Dask
retries the task elsewhere and the sequence is written again (it is complete only once its flag is set).
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator
from dataclasses import asdict

from prefect import flow, get_run_logger, task, unmapped
from prefect_dask import DaskTaskRunner

from pipeline.stages.extract import (
    ExtractConfig,
    extract_sequence,
    finalize_extraction,
    plan_extraction,
    scheduler_address,
    sequence_line,
)


@task(name="extract-sequence", retries=1, retry_delay_seconds=5)
def extract_sequence_task(store: str, seq_index: int, threads: int | None, device: str, label: str) -> dict:
    r = extract_sequence(store, seq_index, threads, device)
    get_run_logger().info(sequence_line(label, r))
    return r


def _worker_env() -> dict[str, str]:
    """The Prefect API of this process, for the local workers: without it each worker process starts a
    temporary Prefect server of its own (two per split, ~10 s before its first task, as many to stop)."""
    from prefect.settings import PREFECT_API_URL

    url = PREFECT_API_URL.value()
    if not url:
        from prefect.server.api.server import SubprocessASGIServer

        server = SubprocessASGIServer()  # the running temporary server of this process, if any
        url = server.api_url if server.server_process is not None else None
    return {"PREFECT_API_URL": url} if url else {}


@contextlib.contextmanager
def local_cluster(workers: int) -> Iterator[str]:
    """One local Dask cluster for several runs of the flow (the demo's splits), as ``extract_tokens_flow``
    would make per run: yields its scheduler's address for their ``scheduler``, closed on exit (also on an
    error). Its workers start (and import torch) once instead of once per split, and use this process's
    Prefect API; enter it inside a flow, where that API is known."""
    with scheduler_address(None, workers, _worker_env()) as address:
        yield address


@flow(name="extract-tokens")
def extract_tokens_flow(
    dataset: str = ExtractConfig.dataset,
    split: str = ExtractConfig.split,
    weights: str | None = ExtractConfig.weights,
    long_side: int | None = ExtractConfig.long_side,
    codec: str = ExtractConfig.codec,
    overwrite: bool = ExtractConfig.overwrite,
    threads: int | None = ExtractConfig.threads,
    device: str = ExtractConfig.device,
    workers: int = ExtractConfig.workers,
    scheduler: str | None = ExtractConfig.scheduler,
    lock_wait: float = ExtractConfig.lock_wait,
) -> dict:
    """Extract one split; the Dask cluster is made per run from ``workers`` / ``scheduler`` (even for one
    worker: the tasks run in worker processes). Returns ``ExtractSummary``'s fields and the config."""
    logger = get_run_logger()
    cfg = ExtractConfig(dataset=dataset, split=split, weights=weights, long_side=long_side, codec=codec,
                        overwrite=overwrite, threads=threads, device=device, workers=workers,
                        scheduler=scheduler, lock_wait=lock_wait)
    with plan_extraction(cfg) as plan:
        logger.info(plan.line())
        t0 = time.perf_counter()
        results = []
        if plan.todo:
            # the cluster is made here, not by the task runner, so that it leaves os.environ as it found it
            with scheduler_address(cfg.scheduler, cfg.workers, _worker_env()) as address:
                parallel = _extract_parallel.with_options(task_runner=DaskTaskRunner(address=address))
                results = parallel(str(plan.store), plan.todo, plan.worker_threads(on_dask=True), plan.device,
                                   plan.label)
        summary = finalize_extraction(plan, results, time.perf_counter() - t0)
    logger.info(summary.line())
    return {**asdict(summary), "config": asdict(cfg)}


@flow(name="extract-tokens-parallel")
def _extract_parallel(store: str, todo: list[int], threads: int | None, device: str,
                      label: str) -> list[dict]:
    futures = extract_sequence_task.map(unmapped(store), todo, unmapped(threads), unmapped(device),
                                        unmapped(label))
    return [f.result() for f in futures]
