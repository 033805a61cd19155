"""Where the chunks run: in-process / a local process pool (`local`), or a Dask cluster (`dask`).

Both engines call the same `worker.run_chunk` and hand each finished chunk to `on_result` in the
parent, which writes its Parquet part; so results stream to disk as they arrive and the engine does
not change a single number (every run depends on its own parameters only).

Dask: `address` connects to a running scheduler (`Client(address)`); without one we start a
`LocalCluster` bound to 127.0.0.1 with no dashboard. A worker lost mid-sweep is Dask's to handle:
the scheduler reruns its chunk on another worker; the parent receives each chunk's result once
(and Store.write_part ignores a second copy), so nothing is counted twice.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from typing import Any, Callable, Sequence

from mwov_hil.sweep.spec import SweepError, SweepSpec
from mwov_hil.sweep.worker import run_chunk

ENGINES = ("local", "dask")
Chunk = tuple[int, int, int]
OnResult = Callable[[dict[str, Any]], None]


def default_workers() -> int:
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1))


def run_local(spec: SweepSpec, todo: Sequence[Chunk], workers: int, backend: str, on_result: OnResult,
              math: str = "exact") -> None:
    """workers == 1: in this process. Otherwise `workers` processes, forked from this one once it
    has loaded the compiled engines (forkpool.py) where fork is safe (Linux), else a spawn-started
    process pool, `workers` chunks in flight at a time (plus one queued each); a Ctrl-C loses at
    most the chunks being computed."""
    if workers <= 1:
        for c in todo:
            on_result(run_chunk(spec, c, backend, math))
        return
    from mwov_hil.sweep.forkpool import fork_available, run_forked

    if fork_available():
        run_forked(spec, todo, workers, backend, on_result, math)
        return
    ctx = multiprocessing.get_context("spawn")
    pending = list(todo)[::-1]
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as ex:
        running: set[Any] = set()
        try:
            while pending or running:
                while pending and len(running) < 2 * workers:
                    running.add(ex.submit(run_chunk, spec, pending.pop(), backend, math))
                done, running = wait(running, return_when=FIRST_COMPLETED)
                for f in done:
                    on_result(f.result())
        except BaseException:
            for f in running:
                f.cancel()
            ex.shutdown(wait=False, cancel_futures=True)
            raise


def dask_available() -> bool:
    try:
        import dask.distributed  # noqa: F401
    except ImportError:
        return False
    return True


def start_local_cluster(workers: int) -> Any:
    """A LocalCluster of `workers` single-threaded worker processes on 127.0.0.1, no dashboard."""
    from dask.distributed import LocalCluster

    return LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                        dashboard_address=None, protocol="tcp", silence_logs=logging.ERROR)


def run_dask(spec: SweepSpec, todo: Sequence[Chunk], address: str | None, workers: int, backend: str,
             on_result: OnResult, math: str = "exact") -> None:
    if not dask_available():
        raise SweepError("--engine dask needs dask distributed: pip install -e '.[scale]'")
    from dask.distributed import Client, as_completed

    cluster = None
    try:
        if address:
            try:
                client = Client(address, timeout="10s")
            except (OSError, TimeoutError) as e:
                raise SweepError(f"cannot reach the Dask scheduler at {address}: {e}") from None
        else:
            cluster = start_local_cluster(workers)
            client = Client(cluster)
        with client:
            [spec_f] = client.scatter([spec], broadcast=True)
            futs = [client.submit(run_chunk, spec_f, c, backend, math, pure=False,
                                  key=f"mwov-chunk-{spec.digest()}-{c[0]}-{c[1]}") for c in todo]
            try:
                for f in as_completed(futs):
                    on_result(f.result())
                    f.release()
            except BaseException:
                client.cancel(futs)
                raise
    finally:
        if cluster is not None:
            cluster.close()
