"""Run a sweep into its output directory, resuming whatever an earlier, interrupted run finished."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from mwov_hil.sweep.design import Design
from mwov_hil.sweep.engines import ENGINES, default_workers, run_dask, run_local
from mwov_hil.sweep.spec import SweepError, SweepSpec
from mwov_hil.sweep.store import Store


@dataclass
class SweepStats:
    total_runs: int
    resumed_runs: int  # finished before this session (not recomputed)
    computed_runs: int = 0
    chunks: int = 0
    wall_s: float = 0.0
    cpu_s: float = 0.0  # summed over the workers
    backends: dict[str, int] = field(default_factory=dict)
    maths: dict[str, int] = field(default_factory=dict)  # runs per arithmetic (exact / fast)
    workers_seen: set[int] = field(default_factory=set)

    def to_dict(self) -> dict[str, Any]:
        d = {k: v for k, v in vars(self).items() if k != "workers_seen"}
        d["worker_processes"] = len(self.workers_seen)
        return d


def run_sweep(spec: SweepSpec, out: Path, engine: str = "local", workers: int | None = None, address: str | None = None,
              backend: str = "auto", restart: bool = False,
              progress: Callable[[SweepStats], None] | None = None, math: str = "exact") -> SweepStats:
    """Compute every run of `spec` not yet in `out`; returns what this session did.

    math: "exact" (bit for bit with `sim`) or "fast" (every metric within sim.batch.FAST_RTOL).
    Raises SweepError for bad input (engine, math, directory of another sweep, unreachable scheduler).
    """
    from mwov_hil.sim.batch import MATHS

    if math not in MATHS:
        raise SweepError(f"unknown math {math!r}; choose one of {', '.join(MATHS)}")
    if engine not in ENGINES:
        raise SweepError(f"unknown engine {engine!r}; choose one of {', '.join(ENGINES)}")
    if address and engine != "dask":
        raise SweepError("--address goes with --engine dask")
    store = Store(out, spec, restart=restart)
    design = Design(spec)
    w = workers or default_workers()
    done = store.done_ranges()
    todo = design.chunks(w, done)
    resumed = sum(e - a for rs in done.values() for a, e in rs)
    stats = SweepStats(spec.total_runs, resumed)
    t0 = time.perf_counter()

    def on_result(res: dict[str, Any]) -> None:
        c = tuple(res["chunk"])
        store.write_part(c, res["rows"])
        stats.computed_runs += c[2] - c[1]
        stats.chunks += 1
        stats.cpu_s += res["cpu_s"]
        stats.backends[res["backend"]] = stats.backends.get(res["backend"], 0) + c[2] - c[1]
        stats.maths[res["math"]] = stats.maths.get(res["math"], 0) + c[2] - c[1]
        stats.workers_seen.add(res["pid"])
        stats.wall_s = time.perf_counter() - t0
        if progress is not None:
            progress(stats)

    if todo:
        if engine == "local":
            run_local(spec, todo, w, backend, on_result, math)
        else:
            run_dask(spec, todo, address, w, backend, on_result, math)
    stats.wall_s = time.perf_counter() - t0
    store.combine()
    return stats
