"""`mwov-hil sweep --math exact|fast`: whole-command throughput, per-chunk overhead, and the tolerance.

Every sweep here is the whole command a user types (`python -m mwov_hil sweep SPEC -o OUT --restart
-j W [--math fast]`: process start, workers, Parquet, summary, plots, worst runs), timed from outside,
in the order old / exact / fast for each size, so the three share the machine's load of the moment.
`--old-python PY` is an interpreter that imports the code to compare with (its kernels compile
into the same cache, under their own names). An editable install's import hook takes precedence
over PYTHONPATH (in spawned workers too), so give the old tree an interpreter of its own that
shares this venv's packages:

    git archive main | (mkdir -p /tmp/old && tar -x -C /tmp/old)
    python3 -m venv --without-pip /tmp/oldvenv
    printf '/tmp/old\n%s\n' "$(.venv/bin/python -c 'import numpy, os;
    print(os.path.dirname(os.path.dirname(numpy.__file__)))')" \
        > /tmp/oldvenv/lib/python3.11/site-packages/old.pth

Throughput is "runs of 30 s per minute": runs x (duration / 30 s) / wall x 60. The 10,000-run row
uses 3 s runs by default (--durations) so it ends within minutes; a row of shorter runs carries
relatively more fixed cost, so it understates the rate of 30 s runs.

The tolerance figure is the largest relative difference of any metric between the exact and the
fast 1,000-run sweeps (the same runs, joined on run_id).

    python bench/bench_sweep_math.py --old-python /tmp/oldvenv/bin/python   # ~15 min on a quiet 2-core machine
    python bench/bench_sweep_math.py --quick                   # a smoke run
    # one row, exact only, three rounds, two older trees beside this one (no overhead / fixed-cost parts):
    python bench/bench_sweep_math.py --older-python OLDER/bin/python --old-python OLD/bin/python \
        --rows 1000 --maths exact --repeat 3 --no-extras
    # the per-chunk overhead and the fixed cost (part by part, old and new) alone:
    python bench/bench_sweep_math.py --old-python OLD/bin/python --extras-only
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Sequence

ROOT = Path(__file__).resolve().parent.parent
CTL = "nnasmc-robust"

SWEEP = """
[sweep]
name = "bench-math"
base = "case2"
samples = {samples}
sampler = "random"
seed = 3
chunk = {chunk}
worst = 3

[scenario]
duration_s = {duration}

[params]
"plant.mass_scale" = {{ uniform = [0.7, 1.3] }}
"plant.inertia_scale" = {{ uniform = [0.7, 1.3] }}
"plant.friction_scale" = {{ log_uniform = [0.5, 3.0] }}
"disturbance.amplitude_nm" = {{ uniform = [5.0, 30.0] }}
"disturbance.frequency_rad_s" = {{ log_uniform = [0.5, 5.0] }}
"disturbance.phase_rad" = {{ uniform = [0.0, 6.283185307179586] }}
"sensing.angle_noise_rad" = {{ uniform = [0.0, 5e-4] }}
"sensing.speed_noise_rad_s" = {{ uniform = [0.0, 0.05] }}
"sensing.delay_samples" = {{ choice = [0, 1, 2, 3] }}

[controllers.{ctl}]
"""


def load() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def spec_file(tmp: Path, samples: int, duration: float, chunk: int) -> Path:
    p = tmp / f"s{samples}_{duration:g}_{chunk}.toml"
    p.write_text(SWEEP.format(samples=samples, duration=duration, chunk=chunk, ctl=CTL))
    return p


def command(spec: Path, out: Path, workers: int, math_: str | None, python: str | None) -> dict[str, Any]:
    """The whole sweep command in a child process: wall, and the CPU of it and its workers."""
    cmd = [
        python or sys.executable,
        "-m",
        "mwov_hil",
        "sweep",
        str(spec),
        "-o",
        str(out),
        "--restart",
        "-j",
        str(workers),
    ]
    if math_ is not None:
        cmd += ["--math", math_]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=spec.parent)
    wall = time.perf_counter() - t
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({r.returncode}):\n{r.stderr[-2000:]}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return {"wall_s": wall, "cpu_s": cpu, "out": out}


def member_steps(out: Path) -> int:
    """Simulated control periods of every run of a sweep's output (the `samples` metric summed)."""
    import pyarrow.parquet as pq

    return int(sum(pq.read_table(out / "runs.parquet", columns=["samples"]).column("samples").to_pylist()))


def per_min(runs: int, duration: float, wall: float) -> float:
    return runs * duration / 30.0 / wall * 60.0


def chunk_overhead(samples: int, duration: float, chunk: int, math_: str) -> dict[str, float]:
    """One chunk through run_chunk's steps in this process, each timed (CPU): what a chunk costs
    besides the kernel itself."""
    from mwov_hil.control.batch import BATCH_CONTROLLERS
    from mwov_hil.scenarios.build import build_stack
    from mwov_hil.sim.batch import compiled
    from mwov_hil.sweep import load_spec
    from mwov_hil.sweep.store import Store
    from mwov_hil.sweep.worker import METRIC_KEYS, _design

    with tempfile.TemporaryDirectory() as td:
        spec = load_spec(spec_file(Path(td), samples, duration, chunk))
        # numba's first load in a process (its type registries, ~0.3 s of CPU) outside the timing, as in a worker,
        # which the parent's preload readied before the fork (reading the spec no longer does it)
        from mwov_hil import libm

        libm.warm()
        fast = math_ in ("fast", "fast1")  # fast1: the one-member fast engine (a chunk member_major does not take)
        cls = BATCH_CONTROLLERS[CTL]
        kernel = cls.kernel
        t: dict[str, float] = {}
        c = time.process_time()
        d = _design(spec)
        runs = [d.run(0, p) for p in range(chunk)]
        scenarios = [d.scenario(r) for r in runs]
        t["design + scenarios"] = time.process_time() - c
        c = time.process_time()
        stacks = [build_stack(sc, CTL, None) for sc in scenarios]
        t["control stacks"] = time.process_time() - c
        c = time.process_time()
        pack_p = kernel.pack_fast if fast and kernel.pack_fast is not None else kernel.pack
        P, S0 = pack_p([st.inner for st in stacks])
        pk = compiled.pack(scenarios, stacks)
        t["pack (arrays for the kernel)"] = time.process_time() - c
        eng = compiled.engine_for(kernel, fast)
        out = compiled.np.zeros((chunk, compiled.NOUT))
        z = compiled.np.zeros((0, compiled.TRACE_COLS))
        mm = mmx = None
        if math_ == "fast":  # the engine simulate_batch runs for `--math fast` (member-major where it applies)
            from mwov_hil.sim.batch import member_major as mm

            if not mm.supports(kernel, P, pk["e"]):
                mm = None
        if math_ == "exact":  # and for `--math exact` (member-major where this tree has it and it applies)
            try:
                from mwov_hil.sim.batch import member_major_exact as mmx
            except ImportError:
                mmx = None
            if mmx is not None and not (chunk >= mmx.MIN_RUNS and mmx.supports(kernel, P, pk["e"])):
                mmx = None
        c = time.process_time()
        if mmx is not None:
            with mmx.vector_checks():
                mmx.engine(int(P[0, mmx._PW]))(
                    compiled.np.ascontiguousarray(P), compiled.np.ascontiguousarray(S0.copy()), pk["e"], pk["times"],
                    pk["shapes"], pk["mt"], pk["gn"], pk["tables"], pk["dt"], pk["sub"], compiled.SETTLE_S,
                    compiled.DIVERGE_M, out, mmx.shared_reference(pk["e"]))
        elif mm is not None:
            with mm.vector_checks():
                mm.engine(mm.layer_of(P))(compiled.np.ascontiguousarray(P), compiled.np.ascontiguousarray(S0.copy()),
                                          pk["e"], pk["times"], pk["shapes"], pk["mt"], pk["gn"], pk["tables"],
                                          pk["dt"], pk["sub"], compiled.SETTLE_S, compiled.DIVERGE_M, out,
                                          mm.shared_reference(pk["e"]))
        else:
            eng(
                compiled.np.ascontiguousarray(P),
                compiled.np.ascontiguousarray(S0.copy()),
                pk["e"],
                pk["times"],
                pk["shapes"],
                pk["mt"],
                pk["gn"],
                pk["tables"],
                pk["dt"],
                pk["sub"],
                compiled.SETTLE_S,
                compiled.DIVERGE_M,
                out,
                z,
                z,
            )
        t["kernel"] = time.process_time() - c
        c = time.process_time()
        ms = [compiled.metrics_from(o, cls.has_nn) for o in out]
        rows = []
        for r, m in zip(runs, ms):
            row = {"run_id": r.run_id, "variant": r.label, "controller": CTL, "point": r.point, "seed": r.seed}
            row.update(r.params)
            row.update({f"gain.{k}": v for k, v in r.gains.items()})
            row.update({k: m[k] for k in METRIC_KEYS})
            rows.append(row)
        Store(Path(td) / "o", spec).write_part((0, 0, chunk), rows)
        t["metrics + Parquet part"] = time.process_time() - c
        return t


FIXED_PARTS = r"""
import json, sys, time
from pathlib import Path
t0, c0, T = time.perf_counter(), time.process_time(), {}
def lap(name):
    global t0, c0
    t, c = time.perf_counter(), time.process_time()
    T[name] = (t - t0, c - c0)
    t0, c0 = t, c
from mwov_hil.cli.main import build_parser
build_parser(["sweep"])
lap("imports (the sweep command)")
from mwov_hil.sweep import Design, load_spec
from mwov_hil.sweep.store import Store
spec = load_spec(Path(sys.argv[1])); out = Path(sys.argv[2]); store = Store(out, spec, restart=True)
figures = None
try:
    from mwov_hil.sweep.figproc import FigureProcess
    figures = FigureProcess.start()
except ImportError:  # a tree from before the figure process: it draws in the parent
    pass
lap("spec + store")
from mwov_hil.sweep.worker import preload
preload(spec, "auto", sys.argv[3])
lap("simulator + engine load (numba cache)")
from mwov_hil.sweep.forkpool import run_forked
run_forked(spec, Design(spec).chunks(2), 2, "auto", lambda r: store.write_part(tuple(r["chunk"]), r["rows"]),
           sys.argv[3])
lap("fork 2 workers, 2 runs, Parquet parts")
store.combine(); table = Store(out, spec).read()
from mwov_hil.sweep.summary import summarize, write_summary
rows = summarize(table); write_summary(rows, out)
lap("combine + summary")
if figures is None:
    from mwov_hil.sweep.plots import write_plots
    write_plots(table, rows, spec, out / "plots")
    lap("plots (matplotlib import + 2 figures)")
    from mwov_hil.sweep.worst import write_worst
    write_worst(table, spec, out / "worst")
    lap("worst runs")
else:
    figures.send(table, spec, rows, out / "plots")
    from mwov_hil.sweep.worst import write_worst
    write_worst(table, spec, out / "worst")
    lap("worst runs")
    figures.result()
    figures.close()
    lap("plots (the figure process's draw)")
print(json.dumps(T))
"""


def fixed_parts(spec: Path, out: Path, math_: str, python: str | None = None) -> dict[str, tuple[float, float]]:
    """The fixed cost of a command, part by part (wall, CPU of the parent), in a fresh interpreter
    (`python`: another tree's) doing what `mwov-hil sweep` does; the workers' and the figure
    process's CPU are not in it (the workers run 2 runs of 10 ms)."""
    r = subprocess.run([python or sys.executable, "-c", FIXED_PARTS, str(spec), str(out), math_], capture_output=True,
                       text=True, check=True, cwd=spec.parent)
    return {k: tuple(v) for k, v in json.loads(r.stdout.strip().splitlines()[-1]).items()}


def worst_difference(exact_dir: Path, fast_dir: Path) -> tuple[float, str, int]:
    import pyarrow.parquet as pq

    from mwov_hil.sweep.worker import METRIC_KEYS

    e = pq.read_table(exact_dir / "runs.parquet").to_pydict()
    f = pq.read_table(fast_dir / "runs.parquet").to_pydict()
    fi = {rid: i for i, rid in enumerate(f["run_id"])}
    worst, where, n = 0.0, "", 0
    for i, rid in enumerate(e["run_id"]):
        j = fi[rid]
        n += 1
        for k in METRIC_KEYS:
            a, b = e[k][i], f[k][j]
            if isinstance(a, float) and isinstance(b, float):
                dd = 0.0 if a == b else abs(b - a) / abs(a) if a else math.inf
                if dd > worst:
                    worst, where = dd, f"run {rid} {k}: exact {a!r}, fast {b!r}"
            elif a != b:
                return math.inf, f"run {rid} {k}: exact {a!r}, fast {b!r}", n
    return worst, where, n


def kernel_ab(rounds: int, chunk: int, duration: float) -> None:
    """The exact kernels alone, one chunk in this process, alternated: the one-member engine (exact1) and what
    `--math exact` runs (exact: member-major where this tree has it), CPU per member-step, paired per round."""
    ks: dict[str, list[float]] = {"exact1": [], "exact": []}
    for _ in range(rounds):
        for m in ks:
            ks[m].append(chunk_overhead(chunk, duration, chunk, m)["kernel"])
    steps = chunk * round(duration * 1000)  # runs of `duration` at 1 ms (none of the study's runs diverges early)
    us = {m: [v / steps * 1e6 for v in vs] for m, vs in ks.items()}
    pair = [b / a for a, b in zip(us["exact1"], us["exact"])]
    print(f"\nExact kernels A/B: one chunk of {chunk} runs of {duration:g} s in this process, {rounds} rounds "
          "alternated (CPU us per member-step):")
    for m, vs in us.items():
        print(f"  {m:6s}: " + " ".join(f"{v:.3f}" for v in vs) + f"; median {statistics.median(vs):.3f}")
    print("  exact/exact1 per round: " + " ".join(f"{r:.3f}" for r in pair) + f"; median {statistics.median(pair):.3f}")


def extras(a: argparse.Namespace, variants: Sequence[tuple[str, str | None, str | None]],
           sizes: Sequence[tuple[int, float]]) -> None:
    """The per-chunk overhead and the fixed cost of a command, part by part."""
    cd = sizes[min(1, len(sizes) - 1)][1]
    print(f"\nPer-chunk overhead: one chunk of {a.chunk} runs of {cd:g} s in one process (CPU s):")
    for m in ("exact1", "exact", "fast1", "fast"):  # exact1/fast1: the one-member engines; exact/fast: what the
        # command runs (member-major where the tree has it and it applies)
        t = chunk_overhead(a.chunk, cd, a.chunk, m)
        over = sum(v for k, v in t.items() if k != "kernel")
        parts = ", ".join(f"{k} {v:.3f}" for k, v in t.items())
        print(f"  {m:6s}: {parts}; overhead {over:.3f} s = {over / (over + t['kernel']) * 100:.1f} % of the chunk")
    if a.kernel_ab > 0:
        kernel_ab(a.kernel_ab, a.chunk, cd)
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        tiny = spec_file(tmp, 2, 0.01, 1)
        print(f"\nFixed cost of a command: 2 runs of 10 ms ({a.workers} workers, Parquet, summary, plots, worst runs), "
              "5 rounds with the trees alternated, median (min), wall s / CPU s of the command, its workers and "
              "its figure process:")
        fx: dict[str, list[dict[str, Any]]] = {name: [] for name, _, _ in variants}
        for i in range(5):
            for name, mth, tree in variants:
                fx[name].append(command(tiny, tmp / f"t{i}", a.workers, mth, tree))
        for name, _, _ in variants:
            ws, cs = [r["wall_s"] for r in fx[name]], [r["cpu_s"] for r in fx[name]]
            print(f"  {name:9s}: wall {statistics.median(ws):5.2f} ({min(ws):4.2f}) s, "
                  f"CPU {statistics.median(cs):5.2f} ({min(cs):4.2f}) s")
        trees = ([("old", a.old_python)] if a.old_python else []) + [("new", None)]
        fparts: dict[str, list[dict[str, tuple[float, float]]]] = {name: [] for name, _ in trees}
        for i in range(3):  # the trees alternated, so they share the load of the moment
            for name, py in trees:
                fparts[name].append(fixed_parts(tiny, tmp / f"p{name}{i}", "exact", py))
        keys = list(dict.fromkeys(k for name, _ in trees for k in fparts[name][0]))
        print("  its parts (exact, in one fresh interpreter doing what the command does, median of 3; wall s / CPU s "
              "of the parent, in the order they run):")
        print(f"    {'':44s}" + "".join(f"{name:>15s}" for name, _ in trees))
        for k in keys:
            cells = []
            for name, _ in trees:
                ps = [p[k] for p in fparts[name] if k in p]
                cells.append(f"{statistics.median(p[0] for p in ps):6.2f} / {statistics.median(p[1] for p in ps):4.2f}"
                             if ps else f"{'-':>13s}")
            print(f"    {k:44s}" + "".join(f"{c:>15s}" for c in cells))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--old-python", default=None, help="an interpreter importing the code to compare with (exact only)")
    ap.add_argument("--older-python", default=None,
                    help="a second, older interpreter to compare with (exact only; its column is 'older')")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--chunk", type=int, default=128, help="runs per chunk (the spec default)")
    ap.add_argument("--repeat", type=int, default=1, help="rounds of the whole table (medians over them)")
    ap.add_argument("--durations", type=float, nargs=3, default=(30.0, 30.0, 3.0), metavar=("D200", "D1000", "D10000"),
                    help="run length of each row in s (default 30 30 3: the 10,000-run row ends within minutes)")
    ap.add_argument("--quick", action="store_true", help="20 / 100 / 400 runs of 3 s: a smoke run")
    ap.add_argument("--rows", type=int, nargs="+", default=None, metavar="RUNS",
                    help="only these rows of the table (of 200 1000 10000), e.g. --rows 1000")
    ap.add_argument("--maths", nargs="+", default=("exact", "fast"), choices=("exact", "fast"),
                    help="the new tree's arithmetics to time (default both)")
    ap.add_argument("--no-old-fast", dest="old_fast", action="store_false",
                    help="without the old tree's --math fast column (a tree from before --math fast has none)")
    ap.add_argument("--kernel-ab", type=int, default=3, metavar="ROUNDS",
                    help="rounds of the exact kernels' in-process A/B (one-member vs member-major; 0: none)")
    ap.add_argument("--no-extras", action="store_true", help="the table only (no per-chunk overhead, no fixed cost)")
    ap.add_argument("--extras-only", action="store_true",
                    help="the per-chunk overhead and the fixed cost only (no table, no tolerance; ~2 min)")
    a = ap.parse_args()
    from mwov_hil.control.batch.jit import NUMBA_VERSION

    sizes = [(20, 3.0), (100, 3.0), (400, 1.0)] if a.quick else list(zip((200, 1000, 10_000), a.durations))
    if a.rows:
        sizes = [(n, d) for n, d in sizes if n in a.rows] or sizes
    print(
        f"machine: {platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}, numba "
        f"{NUMBA_VERSION or 'absent'}"
    )
    print(
        f"controller {CTL}, case 2 under the study's uncertainty; {a.workers} workers, chunk {a.chunk}; "
        f"load before: {load()}"
    )
    variants = ([("older", None, a.older_python)] if a.older_python else []) + (
        [("old exact", None, a.old_python)] if a.old_python else []) + (
        [("old fast", "fast", a.old_python)] if a.old_python and "fast" in a.maths and a.old_fast else []) + [
        (m, m, None) for m in ("exact", "fast") if m in a.maths
    ]
    if a.extras_only:
        extras(a, variants, sizes)
        print(f"\nload after: {load()}")
        return
    res: dict[tuple[str, int], list[dict[str, Any]]] = {}
    dirs: dict[tuple[str, int], Path] = {}
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        warm = spec_file(tmp, 130, 0.05, 128)  # a chunk of 128: the member-major engines' size too
        for _name, m, tree in variants:  # compile / load every engine once, outside the timing
            command(warm, tmp / "warm", a.workers, m, tree)
        for rnd in range(a.repeat):
            for n, d in sizes:
                spec = spec_file(tmp, n, d, a.chunk)
                for name, m, tree in variants:
                    out = tmp / f"{name.replace(' ', '_')}_{n}"
                    r = command(spec, out, a.workers, m, tree)
                    res.setdefault((name, n), []).append(r)
                    dirs[(name, n)] = out
                    print(
                        f"  round {rnd + 1}: {name:9s} {n:6d} runs of {d:g} s: wall {r['wall_s']:7.1f} s, "
                        f"cpu {r['cpu_s']:7.1f} s, "
                        f"load {load()}",
                        file=sys.stderr,
                        flush=True,
                    )
            if rnd == 0 and {"exact", "fast"} <= set(a.maths):
                mid = sizes[min(1, len(sizes) - 1)][0]
                tol = worst_difference(dirs[("exact", mid)], dirs[("fast", mid)])
        print(
            f"\nWhole command, runs of 30 s per minute (median of {a.repeat} round(s); wall, then CPU of "
            "the command and its workers):"
        )
        head = f"{'runs':>7s} {'run s':>6s} " + " ".join(f"{name:>22s}" for name, _, _ in variants)
        old_fast = any(name == "old fast" for name, _, _ in variants)
        print(head + f" {'fast/exact':>10s}" + (f" {'exact/old':>10s}" if a.old_python else "")
              + (f" {'fast/old f':>10s}" if old_fast else ""))
        for n, d in sizes:
            cells, rates = [], {}
            for name, _, _ in variants:
                w = statistics.median(r["wall_s"] for r in res[(name, n)])
                c = statistics.median(r["cpu_s"] for r in res[(name, n)])
                rates[name] = per_min(n, d, w)
                cells.append(f"{rates[name]:7.0f}/min {w:6.1f}s {c:5.0f}c")
            ratio = rates["fast"] / rates["exact"] if len(a.maths) == 2 else math.nan
            line = f"{n:7d} {d:6g} " + " ".join(f"{x:>22s}" for x in cells) + f" {ratio:10.2f}"
            if a.old_python and "exact" in a.maths:
                line += f" {rates['exact'] / rates['old exact']:10.2f}"
            if old_fast:
                line += f" {rates['fast'] / rates['old fast']:10.2f}"
            print(line)
        print("  (targets, 1,000 runs of 30 s, whole command: exact >= 3,000/min, fast >= 6,000/min)")
        print(f"\nWhere the wall goes (median round): CPU of the command and its workers per simulated member-step, "
              f"and the core-seconds ({a.workers} x wall - CPU) no process of the command used (start-up and figures "
              "on one core, the last chunks' tail, other load):")
        for n, _d in sizes:
            cells = []
            for name, _, _ in variants:
                rs = res[(name, n)]
                w = statistics.median(r["wall_s"] for r in rs)
                c = statistics.median(r["cpu_s"] for r in rs)
                ms = member_steps(dirs[(name, n)])
                cells.append(f"{name} {c / ms * 1e6:.2f} us/step, idle {a.workers * w - c:5.1f} core-s")
            print(f"  {n:6d} runs: " + " | ".join(cells))
        if len(a.maths) < 2:
            print(f"\nload after: {load()}")
            return
        worst, where, nrun = tol
        print(f"\nTolerance: largest relative metric difference fast vs exact over {nrun} runs: {worst:.3g}"
              f" (stated: 1e-06){'; at ' + where if where else ''}")
    if a.no_extras:
        print(f"\nload after: {load()}")
        return
    extras(a, variants, sizes)
    print(f"\nload after: {load()}")


if __name__ == "__main__":
    main()
