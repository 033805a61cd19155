"""N offline simulations advancing together: the batched twin of sim.runner.simulate.

Each period k, for every member at once: the encoders report the plant state (BatchSensors), the
control stack computes u_k (BatchStack), the metrics take the row the single run would log, and the
plant integrates [t_k, t_k + dt] holding the torque the drivers receive (BatchPlant). A member that
diverges or reaches its own duration leaves the batch with its metrics; the rest go on.

Member j returns exactly what `simulate(scenarios[j], controller, overrides=overrides[j]).metrics`
returns, to rounding of the metric sums (tests/test_batch_equivalence.py holds it to 1e-9).
"""

from __future__ import annotations

from typing import Any, Callable, Mapping, Sequence

import numpy as np

import mwov_hil.libm as libm
from mwov_hil.control.batch import BATCH_CONTROLLERS, NoBatchedController
from mwov_hil.control.batch.jit import HAVE_NUMBA, KernelUnavailable
from mwov_hil.control.batch.stack import BatchStack
from mwov_hil.control.stack import ControlStack
from mwov_hil.scenarios.build import build_stack
from mwov_hil.scenarios.scenario import Scenario
from mwov_hil.sim.batch.compiled import run_compiled
from mwov_hil.sim.batch.member_major import run_member_major
from mwov_hil.sim.batch.member_major_exact import MIN_RUNS, run_member_major_exact
from mwov_hil.sim.batch.metrics import BatchMetrics
from mwov_hil.sim.batch.plant import BatchPlant
from mwov_hil.sim.batch.sensing import BatchSensors
from mwov_hil.sim.runner import DIVERGE_M

Progress = Callable[[int, int], None]


def group_members(scenarios: Sequence[Scenario], stacks: Sequence[ControlStack]) -> list[list[int]]:
    """Indices of the members that can share one batch: same control period and plant substeps,
    and the same structural options of the batched controller (BatchInner.group_key)."""
    groups: dict[Any, list[int]] = {}
    for j, (sc, st) in enumerate(zip(scenarios, stacks)):
        cls = BATCH_CONTROLLERS.get(st.inner.name)
        if cls is None:
            raise NoBatchedController(f"controller {st.inner.name!r} has no batched implementation "
                                      "(see mwov_hil/control/batch/base.py)")
        key = (st.dt, sc.plant.substeps, cls.group_key(st.inner))
        groups.setdefault(key, []).append(j)
    return list(groups.values())


BACKENDS = ("auto", "numpy", "compiled")
#: exact: the single run's arithmetic, bit for bit (the compiled engine) or to rounding of the metric
#: sums (numpy); fast: the compiled fast engine (control/batch/fastmath.py), metrics within FAST_RTOL
#: relative of exact for all but rare runs: the quantised sensors can turn a one-ulp difference into
#: one LSB in a reading (measured: 1 run in 1,000 beyond it, tests/test_sweep_fast.py)
MATHS = ("exact", "fast")
FAST_RTOL = 1e-6


def backend_for(controller: str, backend: str = "auto") -> str:
    """The backend a batch of `controller` runs on: "compiled" (numba kernel) or "numpy".

    Raises NoBatchedController (no batched class) or ValueError (compiled asked for but numba is
    missing or the controller has no kernel)."""
    cls = BATCH_CONTROLLERS.get(controller)
    if cls is None:
        raise NoBatchedController(f"controller {controller!r} has no batched implementation "
                                  "(see mwov_hil/control/batch/base.py)")
    if backend not in BACKENDS:
        raise ValueError(f"unknown batch backend {backend!r}; choose one of {', '.join(BACKENDS)}")
    can = HAVE_NUMBA and cls.kernel is not None
    if backend == "compiled" and not can:
        why = "numba is not installed" if not HAVE_NUMBA else f"{controller!r} has no compiled kernel"
        raise ValueError(f"compiled batch backend unavailable: {why}")
    if backend == "auto":
        return "compiled" if can else "numpy"
    return backend


def math_for(controller: str, backend: str = "auto", math: str = "exact") -> str:
    """The arithmetic a batch actually runs: "fast" only on the compiled backend (the numpy
    backend has no fast form and runs exact, which is within any tolerance of itself)."""
    if math == "fast" and backend_for(controller, backend) == "compiled":
        return "fast"
    return "exact"


def simulate_batch(
    scenarios: Sequence[Scenario],
    controller: str,
    overrides: Sequence[Mapping[str, Any] | None] | None = None,
    progress: Progress | None = None,
    backend: str = "auto",
    math: str = "exact",
) -> list[dict[str, Any]]:
    """Metrics of one run per scenario, all with `controller` (per-member parameter overrides).

    backend: "numpy" (arrays over the members), "compiled" (a numba kernel per member, see
    compiled.py) or "auto" (compiled where available). Both give the single run's numbers.
    math: "exact" (default) or "fast": the compiled engine's cheaper algebra, within FAST_RTOL of
    exact; it needs the compiled backend (on numpy, "fast" runs exact: see math_for).
    Raises ScenarioError for a bad scenario or controller parameter (as the single run does) and
    NoBatchedController when `controller` has no batched implementation.
    """
    which = backend_for(controller, backend)
    if math not in MATHS:
        raise ValueError(f"unknown math {math!r}; choose one of {', '.join(MATHS)}")
    fast = math_for(controller, backend, math) == "fast"
    if overrides is None:
        overrides = [None] * len(scenarios)
    if len(overrides) != len(scenarios):
        raise ValueError("one overrides mapping (or None) per scenario")
    with libm.defer_loops():  # the stacks give parameters; an engine that evaluates libm's functions loads them
        stacks = [build_stack(sc, controller, ov) for sc, ov in zip(scenarios, overrides)]
    out: list[dict[str, Any] | None] = [None] * len(scenarios)
    groups = group_members(scenarios, stacks)
    total = sum(max(scenarios[j].steps for j in g) for g in groups)
    base = 0
    for g in groups:
        sub = None if progress is None else (lambda k, n, b=base: progress(b + k, total))
        res = None
        if which == "compiled":
            kernel = BATCH_CONTROLLERS[controller].kernel
            try:
                if fast:  # members in the vector lanes where that engine applies (member_major.py)
                    res = run_member_major([scenarios[j] for j in g], [stacks[j] for j in g], kernel,
                                           BATCH_CONTROLLERS[controller].has_nn)
                elif len(g) >= MIN_RUNS:  # the same, exact (member_major_exact.py): a chunk that pays its compile
                    res = run_member_major_exact([scenarios[j] for j in g], [stacks[j] for j in g], kernel,
                                                 BATCH_CONTROLLERS[controller].has_nn)
                if res is None:
                    res, _ = run_compiled([scenarios[j] for j in g], [stacks[j] for j in g], kernel,
                                          BATCH_CONTROLLERS[controller].has_nn, fast=fast)
            except KernelUnavailable:
                if backend == "compiled":
                    raise
            if res is not None and sub is not None:
                sub(max(scenarios[j].steps for j in g), total)
        if res is None:
            res = _run([scenarios[j] for j in g], [stacks[j] for j in g], sub)
        for j, m in zip(g, res):
            out[j] = m
        base += max(scenarios[j].steps for j in g)
    return out  # type: ignore[return-value]


def _run(
    scenarios: Sequence[Scenario], stacks: Sequence[ControlStack], progress: Progress | None
) -> list[dict[str, Any]]:
    n = len(scenarios)
    dt = scenarios[0].dt
    plant = BatchPlant([sc.plant for sc in scenarios], [sc.start_pose for sc in scenarios])
    sensors = BatchSensors([sc.sensing for sc in scenarios])
    stack = BatchStack(stacks)
    has_nn = stack.inner.has_nn
    metrics = BatchMetrics(n, dt, has_nn)
    steps = np.array([sc.steps for sc in scenarios], dtype=np.int64)
    ids = np.arange(n)
    results: list[dict[str, Any] | None] = [None] * n
    parts = (plant, sensors, stack, metrics)
    kmax = int(steps.max())
    every = max(kmax // 100, 1)
    with np.errstate(over="ignore", invalid="ignore"):
        for k in range(kmax):
            t = k * dt
            x, y, phi = plant.x, plant.y, plant.phi  # the true pose at t_k (step() makes new arrays)
            q, w = sensors.measure(plant.q, plant.w)  # what the encoders report (eq 1's q, q')
            u = stack.step(k, q, w)
            ref = stack.r[0]
            metrics.add(t, ref, (x, y, phi), stack.qd_dot, w, u, stack.inner.nn_active() if has_nn else None)
            plant.step(sensors.actuate(u), dt)  # the torque the drivers receive (one wire LSB)
            ex, ey = ref[0] - x, ref[1] - y
            wn = plant.w
            diverged = ~(np.abs(ex) + np.abs(ey) < DIVERGE_M) | ~np.isfinite(wn[0] + wn[1] + wn[2] + wn[3])
            ended = diverged | (steps <= k + 1)
            if ended.any():
                for j in np.flatnonzero(ended):
                    results[int(ids[j])] = metrics.finish(int(j), bool(diverged[j]))
                keep = np.flatnonzero(~ended)
                if keep.size == 0:
                    break
                for p in parts:
                    p.take(keep)
                ids, steps = ids[keep], steps[keep]
            if progress is not None and k % every == 0:
                progress(k, kmax)
    if progress is not None:
        progress(kmax, kmax)
    return results  # type: ignore[return-value]
