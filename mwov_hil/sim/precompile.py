"""Every numba kernel compiled into the on-disk caches at once (`mwov-hil compile`), so no later command pays it.

numba compiles a kernel on its first call and caches it on disk: the sweeps' and `sim`'s engines and the 1 kHz
loop's controller cycles in the kernel cache (control/batch/jit.py `cache_dir`), the plant emulator's RK4, the
native drive's feedback step and the kernels' helpers in `__pycache__` beside their sources. A cold kernel costs
10-60 s of one core, ~35 of them after an install or an edit. `precompile(jobs=N)` compiles them all, N at a
time in child processes (each kernel once: numba does not share a compile between processes that start it
together), and says what each took; a kernel already cached only loads (a fraction of a second). The test suite
calls it once before its xdist workers start, so the workers load every kernel instead of both compiling each.

A kernel is compiled by one real call through the code path that uses it (a 50-step batch run, a
controller's compiled inner, the compiled plant's step), so its compiled signature is the one that path asks for.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Callable, Sequence

#: a task: (family, controller name or "") — family "engine" (`sim`/sweeps, --math exact), "engine-fast"
#: (--math fast, one member at a time), "engine-mm" (--math fast, members in the vector lanes: robust NNASMC's,
#: sim/batch/member_major.py), "engine-mmx" (--math exact, members in the vector lanes: robust NNASMC's chunks of
#: 64 runs or more, sim/batch/member_major_exact.py), "stack" (the HIL loop's whole compiled control step),
#: "cycle" (its compiled inner controller alone: MWOV_HIL_CONTROL=inner), "plant" (the emulator's RK4),
#: "native-rx" (the native drive's feedback step)
Task = tuple[str, str]


def tasks() -> list[Task]:
    """What there is to compile here (empty without numba)."""
    from mwov_hil.control.batch import BATCH_CONTROLLERS
    from mwov_hil.control.batch.jit import HAVE_NUMBA
    from mwov_hil.control.compiled import available

    if not HAVE_NUMBA:
        return []
    out: list[Task] = []
    for name in sorted(BATCH_CONTROLLERS):
        if BATCH_CONTROLLERS[name].kernel is None:
            continue
        out += [("engine", name), ("engine-fast", name)]
        if name == "nnasmc-robust":
            out += [("engine-mm", name), ("engine-mmx", name)]
        if available(name):
            out += [("stack", name), ("cycle", name)]
    out.append(("plant", ""))
    out.append(("native-rx", ""))
    return out


def compile_one(task: Task) -> None:
    """Compile (or load) one kernel through the call that uses it."""
    from mwov_hil.scenarios import load_scenario

    family, name = task
    sc = dataclasses.replace(load_scenario("case1"), duration_s=0.05)
    if family == "engine":
        from mwov_hil.sim.batch import simulate_batch

        simulate_batch([sc], name, backend="compiled", math="exact")
    elif family in ("engine-fast", "engine-mm"):
        from mwov_hil.control.batch import BATCH_CONTROLLERS
        from mwov_hil.scenarios.build import build_stack
        from mwov_hil.sim.batch.compiled import run_compiled
        from mwov_hil.sim.batch.member_major import run_member_major

        cls, stacks = BATCH_CONTROLLERS[name], [build_stack(sc, name)]
        if family == "engine-fast":  # the one-member fast engine (a chunk the member-major one does not take)
            run_compiled([sc], stacks, cls.kernel, cls.has_nn, fast=True)
        elif run_member_major([sc], stacks, cls.kernel, cls.has_nn) is None:
            raise ValueError(f"the member-major engine does not take {name!r} on {sc.name}")
    elif family == "engine-mmx":
        from mwov_hil.control.batch import BATCH_CONTROLLERS
        from mwov_hil.scenarios.build import build_stack
        from mwov_hil.sim.batch.member_major_exact import run_member_major_exact

        cls = BATCH_CONTROLLERS[name]
        if run_member_major_exact([sc], [build_stack(sc, name)], cls.kernel, cls.has_nn) is None:
            raise ValueError(f"the member-major exact engine does not take {name!r} on {sc.name}")
    elif family in ("stack", "cycle"):
        from mwov_hil.control.compiled import compile_stack
        from mwov_hil.scenarios.build import build_stack

        compile_stack(build_stack(sc, name), whole=family == "stack")  # (each calls its kernel once)
    elif family == "plant":
        from mwov_hil.model.plant_compiled import make_plant

        make_plant(sc.plant, sc.start_pose).step([0.0] * 4, sc.dt)
    elif family == "native-rx":
        from mwov_hil.drives.native_rx import compiled_step

        compiled_step()
    else:
        raise ValueError(f"unknown kernel family {family!r}")


def _timed(task: Task) -> float:
    t0 = time.perf_counter()
    compile_one(task)
    return time.perf_counter() - t0


def precompile(jobs: int = 1, on_done: Callable[[Task, float, int, int], None] | None = None,
               only: Sequence[Task] | None = None) -> float:
    """Compile every kernel of `tasks()` (or `only` these), in `jobs` processes (1: in this one; more: child
    processes, each importing once and taking the next kernel when it is free). `on_done(task, seconds, done,
    total)` after each. Returns the wall seconds; a kernel that fails to compile raises its error here."""
    todo = list(tasks() if only is None else only)
    t0 = time.perf_counter()
    if jobs <= 1:
        for k, t in enumerate(todo, 1):
            s = _timed(t)
            if on_done is not None:
                on_done(t, s, k, len(todo))
        return time.perf_counter() - t0
    # The costly ones first (the NN controllers' engines), so the last free process does not start a long one
    # alone at the end.
    todo.sort(key=lambda t: (t[0] == "plant", "nnasmc" not in t[1], t[0] != "engine"))
    # spawn, not fork: a fork of a process that runs threads (pytest's, numba's) may hold a lock forever
    with ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = {pool.submit(_timed, t): t for t in todo}
        try:
            for k, f in enumerate(as_completed(futures), 1):
                s = f.result()
                if on_done is not None:
                    on_done(futures[f], s, k, len(todo))
        except BaseException:
            pool.shutdown(wait=True, cancel_futures=True)
            raise
    return time.perf_counter() - t0
