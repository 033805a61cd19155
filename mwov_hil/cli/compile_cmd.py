"""`mwov-hil compile`: compile every numba kernel into the on-disk caches now (sim/precompile.py)."""

from __future__ import annotations

import argparse
import os

from mwov_hil.cli.common import CliError


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "compile",
        help="compile every kernel now (after an install or an upgrade), so no later command waits for one",
        description="Compile the compiled kernels (the sweeps' and sim's engines, exact and fast, the 1 kHz loop's "
        "compiled control steps, the plant emulator's RK4, the native drive's feedback step) into numba's on-disk "
        "caches, several at a time. A cold kernel costs 10-60 s of one core; a cached one only loads. Without numba "
        "there is nothing to compile.",
    )
    p.add_argument("-j", "--jobs", type=int, default=len(os.sched_getaffinity(0)),
                   help="kernels compiled at once, each in its own process (default: the usable cores)")
    p.add_argument("--list", action="store_true", help="list the kernels and exit")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from mwov_hil.sim.precompile import precompile, tasks

    if args.jobs < 1:
        raise CliError(f"--jobs must be >= 1, got {args.jobs}")
    todo = tasks()
    if args.list or not todo:
        for family, name in todo:
            print(f"{family:12s} {name}")
        if not todo:
            print("nothing to compile: numba is not installed (every command runs its Python path)")
        return 0
    print(f"compiling {len(todo)} kernels, {args.jobs} at a time (cached ones only load)", flush=True)

    def done(task: tuple[str, str], seconds: float, k: int, n: int) -> None:
        print(f"  [{k}/{n}] {task[0]:12s} {task[1]:16s} {seconds:6.1f} s", flush=True)

    wall = precompile(args.jobs, done)
    print(f"done: {len(todo)} kernels in {wall:.1f} s")
    return 0
