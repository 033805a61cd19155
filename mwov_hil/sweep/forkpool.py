"""The local engine's worker pool on Linux: workers forked from a parent that has already imported
the simulator and loaded its compiled engines (worker.preload), one chunk in flight per worker.

Why not a spawn-started ProcessPoolExecutor: each spawned worker starts an interpreter, imports
numpy, numba and the simulator and loads the engine from numba's cache again, ~2 s of CPU per
worker per command, which on two cores is most of a short sweep. Forked workers share the
parent's loaded code. A ProcessPoolExecutor cannot fork safely: it forks on demand while its
manager thread runs; here every worker is forked at once, before any thread of ours exists, and
talks to the parent over its own pipe (no feeder threads).

One chunk in flight per worker (the next is sent before the parent writes the finished one's
Parquet part), so the last chunks go to whichever worker is free, and a Ctrl-C loses at most the
chunks being computed. A worker ignores SIGINT: the parent, which gets the Ctrl-C, ends them.
"""

from __future__ import annotations

import multiprocessing
import multiprocessing.connection as mpc
import signal
import sys
from typing import Any, Callable, NoReturn, Sequence

from mwov_hil.sweep.spec import SweepError, SweepSpec
from mwov_hil.sweep.worker import preload, run_chunk

Chunk = tuple[int, int, int]


def fork_available() -> bool:
    return sys.platform.startswith("linux") and "fork" in multiprocessing.get_all_start_methods()


def _serve(conn: Any, spec: SweepSpec, backend: str, math: str) -> None:
    """A worker: chunks in, results (or the exception) out, until the parent sends None."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    for sig in (signal.SIGTERM, signal.SIGHUP):  # not the parent's handlers (cli/main.py raises on them)
        signal.signal(sig, signal.SIG_DFL)
    while True:
        try:
            chunk = conn.recv()
        except EOFError:  # the parent is gone
            return
        if chunk is None:
            return
        try:
            res: tuple[str, Any] = ("ok", run_chunk(spec, chunk, backend, math))
        except Exception as e:  # the parent raises it (a bad run's SweepError, say)
            res = ("error", e)
        try:
            conn.send(res)
        except Exception as e:  # an exception that does not pickle
            conn.send(("error", RuntimeError(f"{type(res[1]).__name__}: {res[1]} ({e})")))


def run_forked(spec: SweepSpec, todo: Sequence[Chunk], workers: int, backend: str,
               on_result: Callable[[dict[str, Any]], None], math: str = "exact") -> None:
    """Compute `todo` on `workers` forked processes; on_result(result) in this process, in the
    order the chunks finish. Raises what a chunk raised, or SweepError when a worker dies."""
    preload(spec, backend, math)
    ctx = multiprocessing.get_context("fork")
    pending = list(todo)[::-1]
    n = max(1, min(workers, len(pending)))
    procs: list[Any] = []
    conns: list[Any] = []
    busy: dict[int, Chunk] = {}  # worker index -> its chunk
    try:
        for _ in range(n):
            here, there = ctx.Pipe()
            p = ctx.Process(target=_serve, args=(there, spec, backend, math), daemon=True, name="mwov-sweep")
            p.start()
            there.close()
            procs.append(p)
            conns.append(here)

        def give(i: int) -> None:
            if pending:
                busy[i] = pending.pop()
                try:
                    conns[i].send(busy[i])
                except OSError:  # its end is closed: it died
                    died(i)

        def died(i: int) -> NoReturn:
            procs[i].join(1.0)
            raise SweepError(f"a sweep worker died (exit code {procs[i].exitcode}) during chunk {busy[i]}; "
                             "run the command again to resume")

        for i in range(n):
            give(i)
        while busy:
            ready = mpc.wait([conns[i] for i in busy] + [procs[i].sentinel for i in busy])
            for i in list(busy):
                if conns[i] in ready and conns[i].poll():
                    try:
                        kind, res = conns[i].recv()
                    except (EOFError, OSError):  # its end closed mid-message: it died
                        died(i)
                    if kind != "ok":
                        raise res
                    del busy[i]
                    give(i)  # before on_result: the worker computes while the parent writes the part
                    on_result(res)
                elif procs[i].sentinel in ready and not procs[i].is_alive():
                    died(i)
    finally:
        _stop(procs, conns)


def _stop(procs: list[Any], conns: list[Any]) -> None:
    """Ask every worker to end, then end whichever did not within a second (SIGTERM, then SIGKILL)."""
    for c in conns:
        try:
            c.send(None)
        except OSError:
            pass
    for p in procs:
        p.join(1.0)
        if p.is_alive():
            p.terminate()
            p.join(2.0)
        if p.is_alive():
            p.kill()
            p.join()
    for c in conns:
        c.close()
