"""The embedded bus, side by side in one run: the loopback bus, the socketcand hub, python-can `virtual`.

1. Command -> 4 feedback frames: send one WheelTorqueCmd, wait for all four WheelFeedback frames from a
   lockstep plant emulator (decode, RK4 step, encode, send). loopback and hub: the emulator is a
   separate process (the hub a third); virtual: the emulator is a thread of this process (python-can's
   virtual bus cannot leave it). The three run at once and are measured in alternating blocks, so a
   change of machine load hits all three.
2. The real `mwov-hil run` at 1 kHz (case 2, robust NNASMC, MCAP log on) on each bus, in rotation:
   the controller's cycle compute p50/p99 (its own summary), overruns, holds, and the CPU of every
   process of the tree (controller, plant emulator, log writer, host-stall monitor, hub) from
   /proc/<pid>/stat between 3 s after the start and the end.
3. Under load: two CPU-bound processes started here (each ends by itself after the run's length),
   the README's main command on the default bus (and on the hub for comparison), against a quiet run
   of the same command just before: completes without a fault stop? RMSE against the quiet run.

The 10-minute real-time soak is bench/soak.py (`--modes realtime`), with the stall monitor's verdict.

Run: python bench/bench_bus.py [--rounds 2] [--seconds 15] [--latency-n 3000] [--parts 1,2,3]
         [--baseline-python OTHER_CHECKOUT/.venv/bin/python]   (parts 1 and 2: "before", that checkout's loopback
                                                                 default, in the same sitting)
         [--buses loopback]   (parts 1 and 2: only these buses)
         [--controllers nnasmc-robust,nnasmc-ripple]   (part 2: these controllers, each bus and the baseline)
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

import can
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))

from mwov_hil.bus.embedded import embedded_bus_spec  # noqa: E402
from mwov_hil.bus.factory import BusSpec, open_bus  # noqa: E402
from mwov_hil.protocol import (  # noqa: E402
    HOST_COMMAND_ID,
    WHEEL_FEEDBACK_IDS,
    WHEEL_TORQUE_CMD_ID,
    Command,
    HostCommand,
    TorqueCommand,
    encode_host_command,
    encode_torque_command,
)
from mwov_hil.realtime.sched import GcPause  # noqa: E402
from mwov_hil.runtime.children import Child  # noqa: E402
from proctree import descendants  # noqa: E402  (bench/ is on sys.path when run as a script)

PY = sys.executable
HZ = os.sysconf("SC_CLK_TCK")
BUSES = ("loopback", "hub", "virtual")
KEEP_GOING = False  # --keep-going: part 2 keeps a run that ended with exit 1 (too many holds) and says so
RT: list[str] = []  # ["--rt", PRIO] with --rt: every process under test at SCHED_FIFO (see main())


def pct(a, q) -> float:
    return float(np.percentile(a, q)) if len(a) else float("nan")


def uptime() -> str:
    return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()


def start_hub() -> tuple[Child, int]:
    hub = Child(
        "hub", [PY, "-m", "mwov_hil", "bus", "--port", "0", *RT], r"listening on ([\d.]+):(\d+)", echo_stderr=False
    )
    return hub, int(hub.start().group(2))


def hub_spec(port: int) -> BusSpec:
    return BusSpec("socketcand", "vcan0", None, {"host": "127.0.0.1", "port": port})


# -- 1. latency -------------------------------------------------------------------------------------
class _Target:
    """One bus with a lockstep emulator answering on it."""

    def __init__(self, kind: str) -> None:
        self.kind, self.children, self.thread, self.emu = kind, [], None, None
        if kind == "virtual":
            from mwov_hil.scenarios import load_scenario
            from plant_emulator import EmulatorConfig, PlantEmulator

            ch = f"bench-{uuid.uuid4().hex}"
            self._eb = can.Bus(interface="virtual", channel=ch)
            self.bus = can.Bus(interface="virtual", channel=ch)
            self.emu = PlantEmulator(self._eb, load_scenario("case2"), EmulatorConfig(lockstep=True))
            self.thread = threading.Thread(target=self.emu.run, daemon=True)
            self.thread.start()
        else:
            if kind == "hub":
                hub, port = start_hub()
                self.children.append(hub)
                spec = hub_spec(port)
            else:
                spec = embedded_bus_spec()
            emu = Child(
                "emu",
                [PY, "-m", "plant_emulator", *spec.to_args(), "--scenario", "case2", "--lockstep", "-q", *RT],
                r"plant-emulator: ready",
                echo_stderr=False,
            )
            emu.start()
            self.children.append(emu)
            self.bus = open_bus(spec)
        self.bus.send(can.Message(arbitration_id=HOST_COMMAND_ID, is_extended_id=False,
                                  data=encode_host_command(HostCommand(Command.ENABLE, 0xF, 0))))
        time.sleep(0.3)
        while self.bus.recv(0.05) is not None:
            pass
        self.i = 0
        self.round_trips(200)  # (warm-up, not counted: each round opens its targets afresh)

    def round_trips(self, n: int) -> np.ndarray:
        out = np.zeros(n)
        want = set(WHEEL_FEEDBACK_IDS)
        bus = self.bus
        for j in range(n):
            data = encode_torque_command(TorqueCommand((0.1, 0.1, 0.1, 0.1), self.i % 16))
            self.i += 1
            t0 = time.perf_counter()
            bus.send(can.Message(arbitration_id=WHEEL_TORQUE_CMD_ID, data=data, is_extended_id=False))
            got: set[int] = set()
            while got != want:
                m = bus.recv(1.0)
                if m is None:
                    raise RuntimeError(f"{self.kind}: no feedback")
                if m.arbitration_id in want:
                    got.add(m.arbitration_id)
            out[j] = time.perf_counter() - t0
        return out * 1e6

    def close(self) -> None:
        self.bus.shutdown()
        if self.emu is not None:
            self.emu.stop()
            self.thread.join(2)
            self._eb.shutdown()
        for c in reversed(self.children):
            c.stop()


def _baseline_latency(baseline_py: str, n: int) -> np.ndarray:
    """Part 1's loopback round trips of another checkout: this script run by its venv's python from its directory
    (so that its emulator is its own code), the samples handed back in a file."""
    with tempfile.TemporaryDirectory(prefix="bench-bus-base-") as d:
        out = Path(d) / "rt.npy"
        cwd = str(Path(baseline_py).absolute().parents[2])
        subprocess.run([baseline_py, str(Path(__file__).absolute()), "--parts", "1", "--buses", "loopback",
                        "--latency-n", str(n), "--rounds", "1", "--latency-out", str(out), *RT],
                       cwd=cwd, check=True, stdout=subprocess.DEVNULL)
        return np.load(out)


def latency(n: int, rounds: int, buses: tuple[str, ...] = BUSES, baseline_py: str | None = None,
            out_path: str | None = None) -> dict[str, np.ndarray]:
    """`baseline_py`: after each round, the same number of loopback round trips by another checkout's code (its
    own process tree), so old and new alternate in one sitting."""
    buses = tuple(b for b in BUSES if b in buses)
    res: dict[str, list[np.ndarray]] = {k: [] for k in buses}
    base: list[np.ndarray] = []
    targets: dict[str, _Target] = {}
    try:
        for _ in range(rounds):
            # (the targets are opened for each round and closed before the baseline's: a real-time emulator holds
            # the CPUs' wake-up latency for as long as it lives, which would speed up the other checkout's too)
            targets = {k: _Target(k) for k in buses}
            with GcPause():
                for k, t in targets.items():
                    res[k].append(t.round_trips(max(1, n // rounds)))
            for t in targets.values():
                t.close()
            targets = {}
            if baseline_py:
                base.append(_baseline_latency(baseline_py, max(1, n // rounds)))
    finally:
        for t in targets.values():
            t.close()
    if out_path:  # (a newer checkout's bench asked for our samples: it prints them)
        np.save(out_path, np.concatenate(res["loopback"]))
    print(f"\n1. Command -> 4 feedback frames (lockstep emulator's work included), {n} round trips per bus "
          f"in {rounds} alternating blocks")
    print(f"{'bus':58s} {'p50 us':>8s} {'p99 us':>8s} {'max us':>9s}")
    desc = {"loopback": "loopback (new default: emulator process, no hub)",
            "hub": "socketcand hub (hub + emulator processes, 127.0.0.1)",
            "virtual": "python-can virtual (emulator thread, same process)"}
    out = {}
    for k in buses:
        r = np.concatenate(res[k])
        out[k] = r
        print(f"{desc[k]:58s} {pct(r, 50):8.0f} {pct(r, 99):8.0f} {r.max():9.0f}")
    if base:
        r = np.concatenate(base)
        out["baseline"] = r
        label = "baseline: loopback of " + str(baseline_py)
        print(f"{label:58.58s} {pct(r, 50):8.0f} {pct(r, 99):8.0f} {r.max():9.0f}")
        print("   (baseline: the same round trips by the other checkout's code, its block after each of ours)")
    print("   target (loopback): p50 <= 80 us")
    return out


# -- 2. real runs: compute and CPU of the process tree ------------------------------------------------

def _cpu_s(pid: int) -> float | None:
    try:
        f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(f[11]) + int(f[12])) / HZ
    except (OSError, IndexError):
        return None


def _role(pid: int) -> str:
    try:
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return "?"
    for key, name in (("process_writer", "log writer"), ("plant_emulator", "plant emulator"),
                      ("realtime.stall", "stall monitor"), ("mwov_hil bus", "hub"), ("mwov_hil run", "controller")):
        if key in cmd:
            return name
    return cmd[:40]


def run_tree(kind: str, seconds: float, log_dir: str, extra: list[str] | None = None,
             baseline_py: str | None = None, controller: str = "nnasmc-robust") -> dict:
    """One real `mwov-hil run` on `kind`; per-process CPU (cores) in steady state and the summary.
    kind "baseline": the embedded default of another checkout (`baseline_py`: its venv's python)."""
    hub = None
    argv = [baseline_py if kind == "baseline" and baseline_py else PY, "-m", "mwov_hil", "run", "--scenario", "case2",
            "--controller", controller, "--duration", str(seconds),
            "--json", "-q", "--log-dir", log_dir, *RT, *(extra or [])]
    if kind == "hub":
        hub, port = start_hub()
        argv += [*hub_spec(port).to_args(), "--emulator"]
    elif kind == "virtual":
        argv += ["-i", "virtual"]
    cwd = str(Path(baseline_py).absolute().parents[2]) if kind == "baseline" and baseline_py else None
    p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=cwd)
    cpu: dict[str, float] = {}
    try:
        # past start-up (imports, heartbeats, enable): the first sample once the controller's summary
        # clock runs; every 0.25 s the tree is looked up again, and each process counts from when it
        # was first seen to its last sample while the controller was alive
        time.sleep(min(4.0, seconds / 3))
        first: dict[int, float] = {}
        last: dict[int, float] = {}
        roles: dict[int, str] = {}
        t0 = t_last = time.monotonic()
        while True:
            pids = [p.pid, *descendants(p.pid)] + ([hub.proc.pid] if hub and hub.proc else [])
            for q in pids:
                v = _cpu_s(q)
                if v is None:
                    continue
                if q not in first:
                    first[q], roles[q] = v, _role(q)
                last[q] = v
            if p.poll() is not None:
                break
            t_last = time.monotonic()
            if t_last >= t0 + seconds - min(4.0, seconds / 3) - 1.0:
                break
            time.sleep(0.25)
        dt = t_last - t0
        for q in first:
            if dt > 0.5:
                cpu[roles[q]] = cpu.get(roles[q], 0.0) + (last[q] - first[q]) / dt
        out, err = p.communicate(timeout=seconds + 120)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        if hub is not None:
            hub.stop()
    if p.returncode not in (0, 3):
        # exit 1 with a summary: the run ran to its end but held more than its budget (a loaded machine);
        # its CPU figures stand, and the table says how it ended. No summary: the run itself failed.
        try:
            s = json.loads(out)
        except ValueError:
            s = None
        if not KEEP_GOING or not isinstance(s, dict):
            raise SystemExit(f"{kind}: run failed ({p.returncode}): {err[-1500:]}")
        s["stopped_by"] = f"{s.get('stopped_by')}(exit {p.returncode})"
        return {"cpu": cpu, "summary": s}
    s = json.loads(out)
    return {"cpu": cpu, "summary": s}


def trees(seconds: float, rounds: int, baseline_py: str | None = None,
          buses: tuple[str, ...] = BUSES, controllers: tuple[str, ...] = ("nnasmc-robust",)) -> dict[str, list[dict]]:
    """Every (bus, controller) in rotation, the baseline checkout's right after each of ours (O N O N)."""
    kinds = buses + (("baseline",) if baseline_py else ())
    rows = [(c, k) for c in controllers for k in kinds]
    res: dict[tuple[str, str], list[dict]] = {r: [] for r in rows}
    with tempfile.TemporaryDirectory(prefix="bench-bus-") as d:
        for _ in range(rounds):
            for c, k in rows:
                res[(c, k)].append(run_tree(k, seconds, d, baseline_py=baseline_py, controller=c))
    roles = ["controller", "plant emulator", "log writer", "stall monitor", "hub"]
    print(
        f"\n2. `mwov-hil run` at 1 kHz, {seconds:g} s x {rounds} per bus and controller in rotation (case 2, "
        "MCAP log on): CPU of each process in steady state (cores, mean), the controller's cycle compute (median "
        "of the runs' p50 and p99), the wake-up lateness and the period error (us, medians of the runs')"
    )
    print(f"{'bus':10s} {'controller':14s} " + " ".join(f"{r:>14s}" for r in roles)
          + f" {'tree':>7s} {'compute p50':>12s} {'p99':>7s} {'late p50':>9s} {'p99':>7s} {'period err p99':>15s}"
          + f" {'overruns':>9s} {'holds':>6s} {'ended':>7s}")
    for c, k in rows:
        rs = res[(c, k)]
        cpu = {r: float(np.mean([x["cpu"].get(r, 0.0) for x in rs])) for r in roles}
        tree = sum(cpu.values())
        c50 = np.median([x["summary"]["timing"]["compute_p50_us"] for x in rs])
        c99 = np.median([x["summary"]["timing"]["compute_p99_us"] for x in rs])
        l50, l99, pe99 = (np.median([x["summary"]["timing"].get(f, float("nan")) for x in rs])
                          for f in ("lateness_p50_us", "lateness_p99_us", "period_error_p99_us"))
        ov = sum(x["summary"]["timing"]["overruns"] for x in rs)
        holds = sum(x["summary"]["counters"]["hold_events"] for x in rs)
        ended = ",".join(sorted({x["summary"]["stopped_by"] for x in rs}))
        print(f"{k:10s} {c:14s} " + " ".join(f"{cpu[r]:14.3f}" for r in roles)
              + f" {tree:7.3f} {c50:12.1f} {c99:7.1f} {l50:9.1f} {l99:7.1f} {pe99:15.1f}"
              + f" {ov:9d} {holds:6d} {ended:>7s}")
    print(
        "   targets (loopback): tree <= 0.35 cores, compute p50 <= 40 us (virtual: the emulator is a "
        "thread of the controller)"
    )
    if baseline_py:
        print(f"   baseline: the embedded default (loopback) of the checkout of {baseline_py}, in the same rotation")
    return res


# -- 3. under load ----------------------------------------------------------------------------------
def _hogs(seconds: float, n: int = 2) -> list[subprocess.Popen]:
    code = f"import time\nend = time.monotonic() + {seconds:.1f}\nx = 0\nwhile time.monotonic() < end:\n    x += 1\n"
    return [subprocess.Popen([PY, "-c", code]) for _ in range(n)]


def _main_command(kind: str, log_dir: str) -> dict:
    """The README's main command (`mwov-hil run --scenario case2 --controller nnasmc-robust`), on `kind`."""
    hub = None
    argv = [PY, "-m", "mwov_hil", "run", "--scenario", "case2", "--controller", "nnasmc-robust", "--json", "-q",
            "--log-dir", log_dir]  # verbatim: never --rt here, whatever the bench's own --rt
    if kind == "hub":
        hub = Child(
            "hub", [PY, "-m", "mwov_hil", "bus", "--port", "0"], r"listening on ([\d.]+):(\d+)", echo_stderr=False
        )
        port = int(hub.start().group(2))
        argv += [*hub_spec(port).to_args(), "--emulator"]
    t0 = time.monotonic()
    try:
        p = subprocess.run(argv, capture_output=True, text=True, timeout=900)
    finally:
        if hub is not None:
            hub.stop()
    s = json.loads(p.stdout) if p.stdout.strip() else {}
    return {"code": p.returncode, "s": s, "wall": time.monotonic() - t0, "err": p.stderr}


def under_load(kinds=("loopback", "hub")) -> None:
    from mwov_hil.scenarios import load_scenario

    dur = load_scenario("case2").duration_s
    print(f"\n3. Under load: the README's main command ({dur:g} s real time) quiet, then with two CPU-bound processes "
          f"started here (each ends by itself after {dur + 20:g} s); {os.cpu_count()} CPUs")
    print(
        f"{'bus':10s} {'run':6s} {'exit':>4s} {'ended':>6s} {'RMSE pos m':>11s} {'x quiet':>8s} "
        f"{'overruns':>9s} {'holds':>6s} "
        f"{'host/ours':>10s} {'compute p50':>12s}  load"
    )
    with tempfile.TemporaryDirectory(prefix="bench-load-") as d:
        for kind in kinds:
            quiet = _main_command(kind, d)
            load_before = os.getloadavg()[0]
            hogs = _hogs(dur + 20)
            try:
                loaded = _main_command(kind, d)
            finally:
                for h in hogs:
                    h.wait()
            q_rmse = quiet["s"].get("rmse_pos_m", float("nan"))
            for name, r, ld in (("quiet", quiet, None), ("loaded", loaded, load_before)):
                s = r["s"]
                if not s:
                    print(f"{kind:10s} {name:6s} {r['code']:4d} no summary: {r['err'][-300:]}")
                    continue
                hs = s["counters"].get("host_stalls") or {}
                ratio = s.get("rmse_pos_m", float("nan")) / q_rmse if q_rmse else float("nan")
                print(
                    f"{kind:10s} {name:6s} {r['code']:4d} {s['stopped_by']:>6s} "
                    f"{s.get('rmse_pos_m', float('nan')):11.4f} "
                    f"{ratio:8.2f} {s['timing']['overruns']:9d} {s['counters']['hold_events']:6d} "
                    f"{hs.get('holds_host', 0):>4d}/{hs.get('holds', 0) - hs.get('holds_host', 0):<5d} "
                    f"{s['timing']['compute_p50_us']:12.1f}  {'' if ld is None else f'{ld:.2f} + 2 hogs'}"
                )
                for e in hs.get("events", []):
                    if e["kind"] == "fault_stop":
                        print(f"{'':17s} fault stop: {e['verdict']} (longest host stall {e['stall_ms']:.1f} ms in the "
                              f"window, the watchdog trips at {e['trip_ms']:g} ms): {e['text'][:110]}")
    print("   target (loopback, loaded): exit 0, ended by the end (no fault stop), RMSE <= 2x the quiet run")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=2, help="rotations of the three buses (default 2)")
    ap.add_argument("--seconds", type=float, default=15.0, help="length of each real run in part 2 (default 15)")
    ap.add_argument("--latency-n", type=int, default=3000, help="round trips per bus in part 1 (default 3000)")
    ap.add_argument("--parts", default="1,2,3", help="which parts to run (default 1,2,3)")
    ap.add_argument("--buses", default=",".join(BUSES),
                    help=f"parts 1 and 2: the buses to run (default {','.join(BUSES)})")
    ap.add_argument("--controllers", default="nnasmc-robust",
                    help="part 2: the controllers to run, comma-separated (default nnasmc-robust; the README's job "
                         "runs nnasmc-ripple)")
    ap.add_argument("--rt", type=int, default=None, metavar="PRIO",
                    help="run every process under test at SCHED_FIFO PRIO (controller, emulator, hub, this process "
                         "for part 1): on a machine loaded by others this measures our own cost, as a quiet machine "
                         "would (the log writer stays at normal priority); the baseline checkout may apply it to "
                         "its controller only")
    ap.add_argument("--baseline-python", default=None, metavar="PY",
                    help="part 2 also runs the embedded default of another checkout, e.g. the one before this "
                         "change: git worktree add /tmp/before <rev> && (cd /tmp/before && python3 -m venv .venv "
                         "&& .venv/bin/pip install -q -e .) then --baseline-python /tmp/before/.venv/bin/python")
    ap.add_argument("--latency-out", default=None, help=argparse.SUPPRESS)  # (part 1 run for a newer bench)
    ap.add_argument("--keep-going", action="store_true",
                    help="part 2: keep a run that ended with exit 1 (it held more than its budget, as on a loaded "
                         "machine): its CPU figures stand, the table's `ended` column says exit 1")
    a = ap.parse_args()
    global KEEP_GOING
    KEEP_GOING = a.keep_going
    import platform

    print(
        f"machine: {platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}, "
        f"python-can {can.__version__}"
    )
    print(f"uptime at start: {uptime()}")
    parts = set(a.parts.split(","))
    if a.rt is not None:
        RT[:] = ["--rt", str(a.rt)]
        print(f"all processes under test at SCHED_FIFO {a.rt} (--rt)")
    if "1" in parts:
        if a.rt is not None:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(a.rt))
            except (PermissionError, OSError) as e:
                print(f"   (this process: SCHED_FIFO refused: {e})")
        latency(a.latency_n, a.rounds, tuple(b for b in a.buses.split(",") if b),
                a.baseline_python if "loopback" in a.buses.split(",") else None, a.latency_out)
        if a.rt is not None:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        print(f"   uptime: {uptime()}")
    if "2" in parts:
        trees(a.seconds, a.rounds, a.baseline_python, tuple(b for b in a.buses.split(",") if b),
              tuple(c for c in a.controllers.split(",") if c))
        print(f"   uptime: {uptime()}")
    if "3" in parts:
        under_load()
        print(f"   uptime: {uptime()}")


if __name__ == "__main__":
    main()
