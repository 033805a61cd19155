"""Controller step cost and offline-simulation wall time.

Prints, for every controller: the cost of one inner-controller update and of one whole ControlStack
step (odometry + outer PID + inner + guard), median and p99 over many steps fed with the states of a
real case-2 run; then the wall time of one 30 s simulated run (30,000 control steps + RK4 plant),
median of 3 (`--steps-only` skips that part). The budget: inner step <= 15 us median.
Timings are measured side by side in one process; the VM is noisy, so read ratios. The states are fed
as Python floats, as the simulation and the HIL node pass them. Budget for nnasmc-ripple: 25 us.
"""

from __future__ import annotations

import gc
import platform
import statistics
import sys
import time

import numpy as np

from mwov_hil.control import CONTROLLERS
from mwov_hil.scenarios import load_scenario
from mwov_hil.scenarios.build import build_stack
from mwov_hil.sim import simulate

STEPS = 20_000
#: the inner step's median budget (us) where it is not the default 15
BUDGET_US = {"nnasmc-ripple": 25.0}


def step_costs(name: str, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    sc = load_scenario("case2")
    stack = build_stack(sc, name)
    inner = stack.inner
    clock = time.perf_counter_ns
    n = len(states)
    t_inner = np.empty(n)
    t_stack = np.empty(n)
    # Python floats, as simulate() and the HIL node pass them (numpy scalars would make every
    # pure-Python controller 2-3x slower than it runs)
    rows = [tuple(r[k:k + 4].tolist() for k in (0, 4, 8, 12, 16)) for r in states]
    gc.disable()
    try:
        for k, (q, w, qd, wd, ad) in enumerate(rows):
            a = clock()
            inner.update(q, w, qd, wd, ad)
            t_inner[k] = clock() - a
        stack.reset()
        for k, (q, w, _, _, _) in enumerate(rows):
            a = clock()
            stack.step(k * 1e-3, q, w)
            t_stack[k] = clock() - a
    finally:
        gc.enable()
    return t_inner / 1e3, t_stack / 1e3


def main() -> None:
    print(f"machine: {platform.machine()}, {platform.python_implementation()} {platform.python_version()}, "
          f"numpy {np.__version__}")
    ref = simulate(load_scenario("case2"), "nnasmc-robust")
    st = np.hstack(
        [ref.block("q", 4), ref.block("w", 4), ref.block("qd", 4), ref.block("wd", 4), np.zeros((len(ref.data), 4))]
    )[:STEPS]
    print(f"\nController step cost over {len(st)} steps of a real case-2 trajectory (us):")
    print(
        f"{'controller':15s} {'inner p50':>10s} {'inner p99':>10s} {'stack p50':>10s} {'stack p99':>10s}  "
        "inner p50 <= budget (15 us; nnasmc-ripple 25 us)"
    )
    base = None
    for name in CONTROLLERS:
        ti, ts = step_costs(name, st)
        base = np.median(ts) - np.median(ti) if name == "pid" else base
        print(
            f"{name:15s} {np.median(ti):10.2f} {np.percentile(ti, 99):10.2f} {np.median(ts):10.2f} "
            f"{np.percentile(ts, 99):10.2f}  "
            f"{'PASS' if np.median(ti) <= BUDGET_US.get(name, 15.0) else 'MISS'}"
        )
    print(f"(stack minus inner for pid, i.e. odometry + trajectory + outer loop + guard: {base:.2f} us)")
    if "--steps-only" in sys.argv:
        return
    print("\nWall time of one 30 s simulated run (case 1, 30,000 steps, RK4 plant, 1 substep), median of 3:")
    for name in ("pid", "smc", "nnasmc", "nnasmc-robust", "adrc", "dob", "smc-eso", "nnasmc-eso"):
        sc = load_scenario("case1")
        walls = []
        for _ in range(3):
            t0 = time.perf_counter()
            simulate(sc, name)
            walls.append(time.perf_counter() - t0)
        print(f"{name:15s} {statistics.median(walls):6.3f} s   (runs: {', '.join(f'{w:.3f}' for w in walls)})")


if __name__ == "__main__":
    main()
