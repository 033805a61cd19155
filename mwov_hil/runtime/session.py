"""A HIL session: the bus (embedded, a real bus, or in-process virtual), the plant emulator when
there is no robot, the drive system, the controller node, logging, and a shutdown that always leaves
the robot safe. This is the composition of one run; it knows no protocol.

The emulator is never imported here: as a child process it is `python -m plant_emulator` (a process
boundary, like real drivers), and in-process (for `-i virtual`) it is a callable the CLI injects
(`SessionConfig.start_emulator`, found through the `mwov_hil.emulators` entry point).
"""

from __future__ import annotations

import dataclasses

import os
import sys
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable, Protocol

import can

from mwov_hil.bus.embedded import embedded_bus_spec
from mwov_hil.bus.factory import BusSpec, open_bus
from mwov_hil.control.stack import ControlStack
from mwov_hil.drives import DriveConfig, get_drive_class
from mwov_hil.drives.base import DriveSystem
from mwov_hil.errors import MwovHilError
from mwov_hil.log.sink import RunSink
from mwov_hil.runtime.children import Child
from mwov_hil.runtime.compose import compile_control, make_node
from mwov_hil.runtime.node import ControllerNode, NodeConfig, RunResult
from mwov_hil.runtime.stop_latch import StopLatch
from mwov_hil.scenarios import Scenario
from mwov_hil.scenarios.robot import Limits

if TYPE_CHECKING:
    from mwov_hil.realtime.stall import StallMonitor

PY = sys.executable


class Stoppable(Protocol):
    def stop(self) -> None: ...


#: (bus spec, scenario, drive config, lockstep, command timeout in ms or None) -> a running emulator
StartEmulator = Callable[[BusSpec, Scenario, DriveConfig, bool, "float | None"], Stoppable]


@dataclass
class SessionConfig:
    scenario_arg: str  # what the user passed (name or TOML path), handed on to the emulator
    scenario: Scenario
    controller: str
    bus: BusSpec
    embedded: bool  # a private loopback channel + the emulator as a child process
    emulator: bool  # start an emulator on the given bus (in-process for virtual)
    node: NodeConfig = field(default_factory=NodeConfig)
    drives: DriveConfig | None = None  # None: the native drive with its defaults
    emulator_args: list[str] = field(default_factory=list)
    #: the robot on several buses: every bus (the first is `bus`); or, on the embedded default, how many
    #: loopback channels to make. `bus_of_wheel[i]`: wheel i+1's bus (None: the wheels split in order)
    buses: list[BusSpec] | None = None
    n_buses: int = 1
    bus_of_wheel: tuple[int, ...] | None = None
    #: the embedded default's first loopback channel (None: a new one); the run names it before the log
    #: opens, so the log's per-bus prediction carries the channels' names
    embedded_spec: BusSpec | None = None
    cmd_timeout_ms: float | None = None  # the emulated drivers' watchdog (None: the emulator's 20 ms)
    on_event: Callable[[str, str], None] | None = None
    progress: Callable[[int, int, ControllerNode], None] | None = None
    rt_priority: int | None = None  # SCHED_FIFO for the control thread only, applied after every child started
    cpu: int | None = None
    emulator_cpu: int | None = None  # pin the emulator child to this CPU
    start_emulator: StartEmulator | None = None  # in-process emulator (virtual bus), injected by the CLI
    limits: Limits | None = None  # first-motion limits: torque guard, speed, soft start (the envelope: node)
    latch: StopLatch | None = None  # the operator stop (its inputs: the CLI's signals and keys, the bus frame)
    stack: ControlStack | None = None  # the controller, built once by RunRequest.resolve (None: built here)


class Session:
    """:raises ChildError, BusError, DriveError: from `open()`, each with one line."""

    def __init__(self, cfg: SessionConfig, logger: RunSink | None = None) -> None:
        self.cfg = cfg
        self.logger = logger
        self.children: list[Child] = []
        self.bus: can.BusABC | None = None
        self.node: ControllerNode | None = None
        self.drive: DriveSystem | None = None
        self._emu: Stoppable | None = None
        self.spec: BusSpec = cfg.bus  # the bus actually used (the embedded channel once open() ran)
        self.specs: list[BusSpec] = [cfg.bus]  # every bus (several on a robot with several buses)
        self.buses: list[can.BusABC] = []
        self.stall_monitor: StallMonitor | None = None  # realtime/stall.py: real-time runs only
        if cfg.drives is None:
            from mwov_hil.drives import DEFAULT_DRIVE, build_config

            cfg.drives = build_config(DEFAULT_DRIVE)

    def _emulator_argv(self, spec: BusSpec) -> list[str]:
        c = self.cfg
        assert c.drives is not None
        bus_args = BusSpec.specs_to_args(self.specs) if len(self.specs) > 1 else spec.to_args()
        if len(self.specs) > 1 and c.bus_of_wheel is not None:
            bus_args += ["--bus-of-wheel", ",".join(map(str, c.bus_of_wheel))]
        argv = [PY, "-m", "plant_emulator", *bus_args, "--scenario", c.scenario_arg, "--plant", c.scenario.plant.kind,
                "-q", *c.drives.to_args()]
        if c.node.lockstep:
            argv.append("--lockstep")
        if c.cmd_timeout_ms is not None:
            argv += ["--cmd-timeout-ms", str(c.cmd_timeout_ms)]
        if c.rt_priority is not None:  # the emulator is a real-time node too; it says if FIFO is refused
            argv += ["--rt", str(c.rt_priority)]
        if c.emulator_cpu is not None:
            argv += ["--cpu", str(c.emulator_cpu)]
        # faults given on our command line (the scenario file's come with the file)
        return argv + c.scenario.faults.to_args() + list(c.emulator_args)

    def open(self) -> ControllerNode:
        c = self.cfg
        assert c.drives is not None
        sc = c.scenario
        controller: str | ControlStack = c.stack if c.stack is not None else c.controller
        if c.stack is None and c.limits is not None:
            from mwov_hil.scenarios.build import build_stack

            controller = build_stack(sc, c.controller, limits=c.limits)
        if isinstance(controller, ControlStack):
            # the compiled inner controller now, before any child starts: a first run after an install
            # compiles it (said once), which no emulator or drive should wait for
            compile_control(controller, c.on_event)
        if c.emulator:
            # the emulator child's compiled plant, into numba's cache now: its first compile would
            # otherwise run inside the child's start-up and may outlast its ready timeout
            from mwov_hil.model import plant_compiled

            if not plant_compiled.warm():
                if c.on_event is not None:
                    c.on_event("info", "compiling the plant emulator's kernel once (10-60 s; cached, later runs "
                                       "start at once)")
                plant_compiled.make_plant(sc.plant, sc.start_pose)
        if c.drives.kind == "native":
            # the native drive's compiled feedback step (drives/native_rx.py), into numba's cache now, said once
            from mwov_hil.drives import native_rx

            if not native_rx.warm() and c.on_event is not None:
                c.on_event("info", "compiling the native drive's feedback step once (1-3 s; cached, later runs "
                                   "start at once)")
            native_rx.compiled_step()
        if get_drive_class(c.drives.kind).uses_bus:  # (the fake drive is in-process, with no bus)
            specs = list(c.buses) if c.buses else [c.bus]
            if c.embedded:  # a private loopback channel per bus: no hub process, no port (bus/embedded.py)
                first = c.embedded_spec or embedded_bus_spec()
                specs = [first] + [
                    dataclasses.replace(first, channel=f"{first.channel}-{k}") for k in range(1, c.n_buses)
                ]
            if get_drive_class(c.drives.kind).fd_mode(c.drives)[0]:
                # CAN FD drives (moteus): python-can opens the bus for FD frames only when asked
                specs = [x if "fd" in x.options else dataclasses.replace(x, options={**x.options, "fd": True})
                         for x in specs]
            self.specs = specs
            spec = specs[0]
            self.spec = spec
            if c.emulator and spec.interface != "virtual":
                emu = Child("plant-emulator", self._emulator_argv(spec), r"plant-emulator: ready")
                self.children.append(emu)
                emu.start()
            elif c.emulator:
                if c.start_emulator is None:
                    raise RuntimeError("an in-process emulator needs SessionConfig.start_emulator")
                self._emu = c.start_emulator(spec, sc, c.drives, c.node.lockstep, c.cmd_timeout_ms)
            # a foreign server on a socketcand port is given --startup-timeout to greet, as drivers are
            for x in specs:
                self.buses.append(open_bus(x, handshake_timeout_s=c.node.startup_timeout_s))
            self.bus = self.buses[0]
        if not c.node.lockstep:
            self._start_stall_monitor()
        self.node = make_node(self.buses if len(self.buses) > 1 else self.bus, sc, controller, drives=c.drives,
                              node=c.node, sink=self.logger, on_event=c.on_event, progress=c.progress, latch=c.latch,
                              bus_of_wheel=c.bus_of_wheel)
        self.drive = self.node.drive
        return self.node

    def run(self) -> RunResult:
        """Startup, the run, and the safe stop right after the loop ends, before anything else
        (the drivers' 20 ms watchdog would trip if we first spent time on summaries)."""
        assert self.node is not None
        try:
            if self.cfg.rt_priority is not None or self.cfg.cpu is not None:
                # Here, not earlier: the emulator, stall monitor, log writer and Rerun were started by this
                # thread (open() and the CLI) and would have inherited SCHED_FIFO; only the control thread
                # should have it. And before startup: between ENABLE and the first command the drivers'
                # watchdog is as tight as in the loop (under load a normal-priority controller missed it).
                from mwov_hil.realtime.sched import apply_realtime

                for m in apply_realtime(self.cfg.rt_priority, self.cfg.cpu).messages:
                    if self.cfg.on_event:
                        self.cfg.on_event("info", m)
            if self.cfg.rt_priority is None and not self.cfg.node.lockstep:
                # A real-time run holds the CPUs' wake-up latency at 0 with or without --rt: a wake-up on a halted
                # vCPU waits for the host, and in one sitting a 1 kHz sleeper missed its deadline by > 2 ms 2-203
                # times in 8 s with the CPUs free to halt, 0-14 times held (docs/performance.md, "Idle CPUs"; another
                # sitting saw 0-3 either way); lockstep has no deadline to keep
                from mwov_hil.realtime.sched import hold_unless_allowed

                line = hold_unless_allowed()[1]
                if self.cfg.on_event:
                    self.cfg.on_event("info", line)
            self.node.startup()
            res = self.node.run()
        finally:
            self.node.shutdown()
            from mwov_hil.realtime.sched import release_cpu_wake_latency

            release_cpu_wake_latency()  # (the loop is over: the CPUs may sleep again)
            if self.cfg.rt_priority is not None:
                try:  # back to normal scheduling for the summary and the clean-up
                    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
                except OSError:
                    pass
        res.counters = self.node.counters()  # after the shutdown, so they include its frames
        stats = getattr(self.bus, "stats", None)  # the loopback bus counts what it dropped for slow members
        if callable(stats):
            res.counters["bus"] = stats()
        if len(self.buses) > 1:
            per = [getattr(b, "stats", None) for b in self.buses]
            res.counters["bus_stats"] = [f() if callable(f) else None for f in per]
        self._check_stalls(res)
        return res

    def _start_stall_monitor(self) -> None:
        from mwov_hil.realtime.stall import StallMonitor

        try:
            self.stall_monitor = StallMonitor().start()
        except (OSError, RuntimeError, MwovHilError) as e:  # the run goes on; the summary says it was not monitored
            if self.cfg.on_event:
                self.cfg.on_event("warning", f"host-stall monitor not started: {e}")

    def _check_stalls(self, res: RunResult) -> None:
        """Holds and fault stops against the host-stall monitor: counters, and one log event each."""
        import time

        from mwov_hil.runtime.host_stalls import classify

        assert self.node is not None
        c = self.cfg
        rep = classify(self.stall_monitor, self.node.marks, c.scenario.dt, c.node.stale_periods,
                       c.cmd_timeout_ms, c.node.max_hold_s)
        res.counters["host_stalls"] = rep
        if self.logger is not None:
            for e in rep["events"]:
                # short: one line of the log's event list per hold or fault stop
                what = e["text"].split(":", 1)[0]  # "holding zero torque at t = 1.091 s", "fault stop at t = ..."
                self.logger.event(
                    time.time_ns(),
                    "info",
                    f"host-stall check: {what}: "
                    + ("coincided with a host stall" if e["verdict"] == "host" else "not a host stall")
                    + f" (longest stall {e['stall_ms']:.1f} ms, trips at {e['trip_ms']:g} ms)",
                    kind="stall_check",
                    event_wall_ns=e["wall_ns"],
                    verdict=e["verdict"],
                    stall_ms=e["stall_ms"],
                )

    def close(self) -> None:
        """Safe stop: zero torque + the drives' safe state (node.shutdown), then the bus, then the children.

        Every step runs even when an earlier one failed: an error (a bus that will not shut down, a
        MemoryError) is dropped, as the drive has reported it; an interrupt is raised at the end, after
        the robot is stopped and every child is gone."""
        first: BaseException | None = None

        def step(f: Callable[[], object]) -> None:
            nonlocal first
            try:
                f()
            except Exception:  # keep going: the next steps stop the robot and the children
                pass
            except BaseException as e:
                first = first or e

        if self.node is not None:
            step(self.node.shutdown)
        if self.drive is not None:
            step(self.drive.close)
        for b in self.buses or ([self.bus] if self.bus is not None else []):
            step(b.shutdown)
        if self._emu is not None:
            step(self._emu.stop)
        for child in reversed(self.children):
            step(child.stop)
        if self.stall_monitor is not None:
            step(self.stall_monitor.close)
            self.stall_monitor = None
        if first is not None:
            raise first
