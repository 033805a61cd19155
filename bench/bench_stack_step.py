"""ControlStack.step three ways, side by side in one process: the Python reference, the compiled inner
controller inside the Python stack (MWOV_HIL_CONTROL=inner), and the whole step as one compiled call
(the default). Wall time per step, p50 and p99, over the measured states of a real case-2 run fed as
Python floats (as the HIL node passes them), in alternating blocks so that a change of machine load
hits the three alike. The numbers of the three are the same bits (tests/test_control_compiled.py);
this prints only their cost.

Run: python bench/bench_stack_step.py [--controllers nnasmc-ripple,nnasmc-robust] [--steps 3000] [--rounds 5]
"""

from __future__ import annotations

import argparse
import gc
import os
import platform
import time

import numpy as np

from mwov_hil.control import compiled
from mwov_hil.scenarios import load_scenario
from mwov_hil.scenarios.build import build_stack
from mwov_hil.sim import simulate

MODES = ("python", "inner", "stack")


def _stack(name: str, mode: str):  # noqa: ANN202 - a ControlStack
    st = build_stack(load_scenario("case2"), name)
    if mode != "python" and not compiled.compile_stack(st, whole=mode == "stack"):
        raise SystemExit(f"{name}: no compiled form here (numba missing, or MWOV_HIL_CONTROL=python)")
    return st


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--controllers", default="nnasmc-ripple,nnasmc-robust")
    ap.add_argument("--steps", type=int, default=3000, help="steps per block (default 3000)")
    ap.add_argument("--rounds", type=int, default=5, help="blocks per mode (default 5)")
    a = ap.parse_args()
    print(f"machine: {platform.machine()}, Python {platform.python_version()}, load {os.getloadavg()[0]:.2f}")
    run = simulate(load_scenario("case2"), "nnasmc-robust")
    q, w = run.block("q", 4)[:a.steps], run.block("w", 4)[:a.steps]
    rows = [(tuple(q[k].tolist()), tuple(w[k].tolist())) for k in range(len(q))]
    clock = time.perf_counter_ns
    print(f"\nControlStack.step, us per step ({a.rounds} blocks of {len(rows)} steps per mode, alternating):")
    print(f"{'controller':15s} {'mode':7s} {'p50':>8s} {'p99':>8s} {'p50/python':>11s}")
    for name in a.controllers.split(","):
        stacks = {m: _stack(name, m) for m in MODES}
        times: dict[str, list[int]] = {m: [] for m in MODES}
        gc.disable()
        try:
            for _ in range(a.rounds):
                for m in MODES:
                    st = stacks[m]
                    st.reset()
                    out = times[m]
                    for k, (qk, wk) in enumerate(rows):
                        t0 = clock()
                        st.step(k * 1e-3, qk, wk)
                        out.append(clock() - t0)
        finally:
            gc.enable()
        base = float(np.median(times["python"]))
        for m in MODES:
            t = np.array(times[m]) / 1e3
            print(f"{name:15s} {m:7s} {np.median(t):8.2f} {np.percentile(t, 99):8.2f} "
                  f"{np.median(t) / (base / 1e3):11.2f}")
    print(f"load at the end {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
