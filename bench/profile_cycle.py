"""Where the controller's 1 ms cycle goes: per-stage timers and a cProfile of the loop.

A lockstep run (case 2, robust NNASMC by default) over a loopback bus with the plant emulator as a
child process, as `mwov-hil run --lockstep` has it, with the real log writer process behind the ring;
`--realtime`: paced on the clock at 1 kHz with the emulator on its own clock, as `mwov-hil run` has it.
Lockstep paces on the emulator's answer, so no deadline is missed whatever the load; the stage
times are thread CPU time of the controller's loop (time.thread_time_ns), so the emulator's work and
the wait for it are not in them.

Stages (runtime/node.py's order): poll = the receive and decode of the cycle's frames (the wait for
the emulator is not CPU time), read = drive.read, assess = the supervisor, step = ControlStack.step,
write = drive.write (encode, send), record = recorder.command + cycle_row + step (the cycle row, the
log ring). Inside poll (where the drive has them): poll.recv = FrameIO.recv or recv_frames (the bus, then each
frame's bookkeeping and log record), poll.bus = the bus's batch receive alone, poll.decode = the decoder's batch
(CRC, E2E counter, the message). Each timer costs about 0.2 us of the stage it wraps. In real time the
rest of the loop thread is mostly the pacer: the wake-up and the spin before each deadline.

Run: python bench/profile_cycle.py [--seconds 5] [--controller nnasmc-robust] [--realtime]
         [--cprofile 25 [--sort cumulative]] [--cprofile-emulator OUT.prof] [--control auto|python]
         [--baseline-python OTHER/.venv/bin/python [--rounds 2]]   (O N O N, one table of both)
     (another checkout: cd OTHER && OTHER/.venv/bin/python THIS/bench/profile_cycle.py ..., from OTHER's directory
     so that its emulator, `python -m plant_emulator`, is its own code too)
"""

from __future__ import annotations

import argparse
import cProfile
import dataclasses
import io
import json
import os
import subprocess
import pstats
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable

import can
import numpy as np

from mwov_hil.bus.embedded import embedded_bus_spec
from mwov_hil.bus.factory import open_bus
from mwov_hil.log.process_logger import open_process_run_log
from mwov_hil.runtime.children import Child
from mwov_hil.runtime.compose import make_node
from mwov_hil.runtime.node import NodeConfig
from mwov_hil.scenarios import load_scenario

PY = sys.executable
STAGES = ("poll", "read", "assess", "step", "write", "record")
#: inside poll (where the drive has them): the bus receive + log of each frame, and the decode + checks
SUBSTAGES = ("poll.recv", "poll.bus", "poll.decode")


def _timed(acc: dict[str, list[int]], stage: str, fn: Callable[..., Any]) -> Callable[..., Any]:
    clock = time.thread_time_ns
    out = acc[stage]

    def wrapper(*a: Any, **kw: Any) -> Any:
        t0 = clock()
        try:
            return fn(*a, **kw)
        finally:
            out.append(clock() - t0)

    return wrapper


HZ = os.sysconf("SC_CLK_TCK")


def cpu_s(pid: int) -> float:
    """utime + stime of a process (s), from /proc."""
    with open(f"/proc/{pid}/stat") as f:
        v = f.read().rsplit(")", 1)[1].split()
    return (int(v[11]) + int(v[12])) / HZ


def switches(pid: int) -> int:
    """Context switches of every thread of a process, voluntary (a sleep or wait that blocked: a wake-up
    later) and not (preempted), from /proc."""
    n = 0
    for t in os.listdir(f"/proc/{pid}/task"):
        try:
            with open(f"/proc/{pid}/task/{t}/status") as f:
                for line in f:
                    if "ctxt_switches" in line:
                        n += int(line.split()[-1])
        except OSError:  # (a thread that ended)
            pass
    return n


def run(seconds: float, controller: str, control: str, profile: int, realtime: bool = False,
        sort: str = "tottime", emu_profile: str | None = None,
        json_out: str | None = None) -> None:
    sc = dataclasses.replace(load_scenario("case2"), duration_s=seconds)
    spec = embedded_bus_spec()
    prof_emu = ["-m", "cProfile", "-o", emu_profile] if emu_profile else []
    emu = Child("emu", [PY, *prof_emu, "-m", "plant_emulator", *spec.to_args(), "--scenario", "case2",
                 *([] if realtime else ["--lockstep"]), "-q"],
                r"plant-emulator: ready", echo_stderr=False)
    emu.start()
    bus: can.BusABC = open_bus(spec)
    sink = open_process_run_log(Path(tempfile.mkdtemp(prefix="profile-cycle-")), "case2", controller,
                                mode="hil" if realtime else "hil-lockstep", config={}, attachments={})
    kw: dict[str, Any] = {} if control == "auto" else {"control": control}  # (auto: also a checkout without it)
    ncfg: dict[str, Any] = {"lockstep": not realtime}
    node = make_node(bus, sc, controller, node=NodeConfig(**ncfg), sink=sink,
                     on_event=lambda level, text: print(f"  {level}: {text}", file=sys.stderr), **kw)
    acc: dict[str, list[int]] = {s: [] for s in STAGES + SUBSTAGES}
    pacers: list[Any] = []
    make_pacer = node._pacer

    def keep_pacer() -> Any:
        pacers.append(make_pacer())
        return pacers[-1]

    node._pacer = keep_pacer  # type: ignore[method-assign]
    d, rec, sup = node.drive, node.rec, node.sup
    if not profile:
        d.poll = _timed(acc, "poll", d.poll)  # type: ignore[method-assign]
        io_, dec = getattr(d, "io", None), getattr(d, "decoder", None)
        if io_ is not None and dec is not None and hasattr(dec, "decode_pairs") and hasattr(io_, "recv_frames"):
            # (the receive without Messages: FrameIO.recv_frames, the bus's recv_frames, decode_pairs)
            io_.recv_frames = _timed(acc, "poll.recv", io_.recv_frames)
            if getattr(io_, "_raw", None) is not None:
                io_._raw = _timed(acc, "poll.bus", io_._raw)
            elif getattr(io_, "_batch", None) is not None:
                io_._batch = _timed(acc, "poll.bus", io_._batch)
            dec.decode_pairs = _timed(acc, "poll.decode", dec.decode_pairs)
        elif io_ is not None and dec is not None and hasattr(dec, "decode_batch"):
            io_.recv = _timed(acc, "poll.recv", io_.recv)
            if getattr(io_, "_batch", None) is not None:
                io_._batch = _timed(acc, "poll.bus", io_._batch)
            dec.decode_batch = _timed(acc, "poll.decode", dec.decode_batch)
        d.read = _timed(acc, "read", d.read)  # type: ignore[method-assign]
        d.write = _timed(acc, "write", d.write)  # type: ignore[method-assign]
        sup.assess = _timed(acc, "assess", sup.assess)  # type: ignore[method-assign]
        node.stack.step = _timed(acc, "step", node.stack.step)  # type: ignore[method-assign]
        rec.command = _timed(acc, "record", rec.command)  # type: ignore[method-assign]
        rec.cycle_row = _timed(acc, "record", rec.cycle_row)  # type: ignore[method-assign]
        rec.step = _timed(acc, "record", rec.step)  # type: ignore[method-assign]
    # thread CPU time, not wall: a wall-clock profile charges the emulator's turn on the CPU (it is woken by our
    # torque frame's doorbell and may preempt us inside the send) to whatever call was running here
    pr = cProfile.Profile(time.thread_time_ns, 1e-9)
    try:
        node.startup()
        for v in acc.values():
            v.clear()
        t_cpu = time.thread_time()
        assert emu.proc is not None
        pids = {"controller": os.getpid(), "plant emulator": emu.proc.pid, "log writer": sink.proc.pid}
        c0 = {k: cpu_s(p) for k, p in pids.items()}
        w0 = {k: switches(p) for k, p in pids.items()}
        if profile:
            pr.enable()
        res = node.run()
        if profile:
            pr.disable()
        t_cpu = time.thread_time() - t_cpu
        c1 = {k: cpu_s(p) for k, p in pids.items()}
        w1 = {k: switches(p) for k, p in pids.items()}
    finally:
        node.shutdown()
        bus.shutdown()
        emu.stop()
        sink.close()
    n = res.n_cycles
    mode = "real-time" if realtime else "lockstep"
    print(f"{controller} ({type(node.stack.inner).__name__}), {n} {mode} cycles, load {os.getloadavg()[0]:.2f}; "
          f"loop thread CPU {t_cpu / n * 1e6:.1f} us per cycle; the run's compute p50/p99 "
          f"{res.timing.compute_p50_us:.1f} / {res.timing.compute_p99_us:.1f} us")
    tm = res.timing
    margin = getattr(getattr(pacers[0], "loop", None), "margin", None) if pacers else None
    if realtime:
        print(f"timing: wake-up lateness p50/p99 {tm.lateness_p50_us:.1f} / {tm.lateness_p99_us:.1f} us, period error "
              f"p50/p99 {tm.period_error_p50_us:.1f} / {tm.period_error_p99_us:.1f} us, overruns {tm.overruns}"
              + (f"; spin margin at the end {margin * 1e6:.1f} us, set lower than spin_s "
                 f"{getattr(pacers[0].loop, 'lowered', 0)} times" if margin is not None else ""))
    tree = {k: (c1[k] - c0[k]) / n * 1e6 for k in pids}
    print("process CPU per cycle, us (= cores x 1000 at 1 kHz, before the real-time pacer's spin): "
          + ", ".join(f"{k} {v:.1f}" for k, v in tree.items()) + f"; tree {sum(tree.values()):.1f}")
    print("context switches (wake-ups) per cycle, every thread: "
          + ", ".join(f"{k} {(w1[k] - w0[k]) / n:.2f}" for k in pids))
    if profile:
        s = io.StringIO()
        pstats.Stats(pr, stream=s).sort_stats(sort).print_stats(profile)
        print("\n".join(line[:150] for line in s.getvalue().splitlines() if line.strip()))
        return
    print(f"{'stage':8s} {'calls/cycle':>11s} {'p50 us':>8s} {'p99 us':>8s} {'us/cycle':>9s}")
    total = 0.0
    for st in STAGES + SUBSTAGES:
        if not acc[st]:
            continue
        a = np.array(acc[st], dtype=float) / 1e3
        per = a.sum() / n
        total += per if st in STAGES else 0.0
        print(f"{st:8s} {len(a) / n:11.2f} {np.percentile(a, 50):8.1f} {np.percentile(a, 99):8.1f} {per:9.1f}")
    print(f"{'sum':8s} {'':11s} {'':8s} {'':8s} {total:9.1f}   (the rest of the loop thread: "
          f"{t_cpu / n * 1e6 - total:.1f} us per cycle)")
    if json_out:  # (one side of --baseline-python: the figures its table shows)
        fig: dict[str, float] = {"load": os.getloadavg()[0], "compute p50 (the run's)": tm.compute_p50_us}
        for st in STAGES + SUBSTAGES:
            if acc[st]:
                fig[("  " if st in SUBSTAGES else "") + st] = float(np.sum(acc[st])) / 1e3 / n
        fig["rest of the loop thread"] = t_cpu / n * 1e6 - total
        fig.update({f"{k} process": v for k, v in tree.items()})
        fig["tree"] = sum(tree.values())
        fig.update({f"{k} switches": (w1[k] - w0[k]) / n for k in pids})
        if realtime:
            fig.update({"lateness p50": tm.lateness_p50_us, "lateness p99": tm.lateness_p99_us,
                        "period error p99": tm.period_error_p99_us})
        Path(json_out).write_text(json.dumps(fig))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--controller", default="nnasmc-robust")
    ap.add_argument("--control", choices=("auto", "python"), default="auto")
    ap.add_argument("--realtime", action="store_true",
                    help="pace on the clock at 1 kHz (the emulator in real time too) instead of lockstep")
    ap.add_argument("--sort", default="tottime", help="--cprofile: the order (tottime, cumulative, ...)")
    ap.add_argument("--cprofile-emulator", default=None, metavar="OUT",
                    help="also run the emulator under cProfile, its stats to OUT (read them with pstats)")
    ap.add_argument("--cprofile", type=int, default=0, metavar="N", help="cProfile the loop instead, top N by own time")
    ap.add_argument("--baseline-python", default=None, metavar="PY",
                    help="run this profile O N O N: OTHER/.venv/bin/python on that checkout (from its directory) and "
                         "this checkout's python, `--rounds` times each, and print one table of both")
    ap.add_argument("--rounds", type=int, default=2, help="--baseline-python: rounds (default 2)")
    ap.add_argument("--json-out", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.baseline_python:
        side_by_side(a)
        return
    run(a.seconds, a.controller, a.control, a.cprofile, a.realtime, a.sort, a.cprofile_emulator,
        a.json_out)


def side_by_side(a: argparse.Namespace) -> None:
    """The same profile of two checkouts in alternation (each its own process tree), one table (us per cycle)."""
    here = Path(__file__).absolute()
    sides = (("old", a.baseline_python, Path(a.baseline_python).absolute().parents[2]),
             ("new", sys.executable, here.parents[1]))
    args = ["--seconds", str(a.seconds), "--controller", a.controller, "--control", a.control,
            *(["--realtime"] if a.realtime else [])]
    cols: list[tuple[str, dict[str, float]]] = []
    with tempfile.TemporaryDirectory(prefix="profile-cycle-") as d:
        for r in range(a.rounds):
            for name, py, cwd in sides:
                out = Path(d) / f"{name}{r}.json"
                subprocess.run([py, str(here), *args, "--json-out", str(out)], cwd=str(cwd), check=True,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                cols.append((f"{name} r{r + 1}", json.loads(out.read_text())))
    mode = "real time" if a.realtime else "lockstep"
    print(f"{a.controller}, {mode}, {a.seconds:g} s per run, O N alternating ({sides[0][1]} vs this checkout); "
          "us per cycle (thread CPU of the stages, process CPU = cores x 1000), switches per cycle")
    keys = list(dict.fromkeys(k for _, c in cols for k in c))
    print(f"{'':34s}" + "".join(f"{n:>10s}" for n, _ in cols))
    for k in keys:
        print(f"{k:34s}" + "".join(f"{c.get(k, float('nan')):10.2f}" if "switches" in k or k == "load"
                                   else f"{c.get(k, float('nan')):10.1f}" for _, c in cols))


if __name__ == "__main__":
    main()
