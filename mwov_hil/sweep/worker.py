"""The unit of work of every engine: one chunk of runs (one variant, consecutive points) -> rows.

`run_chunk` is a plain top-level function of picklable arguments, so a process pool and Dask ship
it the same way. A row holds the run's identity, every sampled value and every metric that
`mwov-hil sim --json` prints.
"""

from __future__ import annotations

import os
import time
from typing import Any

from mwov_hil.metrics.table import compute_metrics  # noqa: F401  (the metric keys' definition)
from mwov_hil.sweep.design import Design
from mwov_hil.sweep.spec import SweepSpec

#: metric columns, in the order compute_metrics builds them (None allowed where it gives None)
METRIC_KEYS = (
    "rmse_pos_m",
    "rmse_x_m",
    "rmse_y_m",
    "rmse_phi_rad",
    "max_pos_m",
    "max_x_m",
    "max_y_m",
    "max_phi_rad",
    "rmse_x_all_m",
    "rmse_y_all_m",
    "rmse_phi_all_rad",
    "rmse_pos_all_m",
    "max_pos_all_m",
    "rmse_wheel_rad_s",
    "rms_torque_nm",
    "chattering_nm",
    "nn_activity",
    "diverged",
    "samples",
    "error_samples",
    "duration_s",
)

_DESIGNS: dict[str, Design] = {}


def _design(spec: SweepSpec) -> Design:
    key = spec.digest()
    if key not in _DESIGNS:
        _DESIGNS[key] = Design(spec)
    return _DESIGNS[key]


def preload(spec: SweepSpec, backend: str = "auto", math: str = "exact") -> None:
    """Import the simulator and load every compiled engine the sweep's controllers use (numba's
    cache load of an engine costs ~0.7 s of CPU in a fresh process): one 10 ms run of each
    controller's first variant. The local engine calls this in the parent before it forks its
    workers, so they inherit the loaded code instead of each loading it again."""
    import dataclasses

    from mwov_hil.sim.batch import simulate_batch
    from mwov_hil.sim.batch.member_major_exact import MIN_RUNS

    d = _design(spec)
    # as many runs as a chunk takes the member-major exact engine with (so that engine is the one loaded)
    n = min(spec.chunk, MIN_RUNS) if math == "exact" else 1
    seen: set[str] = set()
    for v in range(len(d.variants)):
        r = d.run(v, 0)
        if r.controller in seen:
            continue
        seen.add(r.controller)
        sc = dataclasses.replace(d.scenario(r), duration_s=0.01)
        simulate_batch([sc] * n, r.controller, backend=backend, math=math)


def run_chunk(
    spec: SweepSpec, chunk: tuple[int, int, int], backend: str = "auto", math: str = "exact"
) -> dict[str, Any]:
    """Simulate points [a, b) of variant v; returns {"chunk", "rows", "backend", "math", "cpu_s", "pid"}
    ("math": the arithmetic the chunk ran, see sim.batch.math_for)."""
    from mwov_hil.sim.batch import backend_for, math_for, simulate_batch

    c0 = time.process_time()
    v, a, b = chunk
    d = _design(spec)
    runs = [d.run(v, p) for p in range(a, b)]
    scenarios = [d.scenario(r) for r in runs]
    ctl = runs[0].controller
    metrics = simulate_batch(scenarios, ctl, backend=backend, math=math)
    rows = []
    for r, m in zip(runs, metrics):
        row: dict[str, Any] = {"run_id": r.run_id, "variant": r.label, "controller": ctl, "point": r.point,
                               "seed": r.seed}
        row.update({k: val for k, val in r.params.items()})
        row.update({f"gain.{k}": val for k, val in r.gains.items()})
        row.update({k: m[k] for k in METRIC_KEYS})
        rows.append(row)
    return {"chunk": chunk, "rows": rows, "backend": backend_for(ctl, backend), "math": math_for(ctl, backend, math),
            "cpu_s": time.process_time() - c0,
            "pid": os.getpid()}
