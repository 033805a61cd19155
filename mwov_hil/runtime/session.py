"""A HIL session: the bus (embedded hub, a real bus, or in-process virtual), the plant emulator when
there is no robot, the controller node, logging, and a shutdown that always leaves the robot safe.
"""

from __future__ import annotations

import sys
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import can

from mwov_hil.bus.factory import BusSpec, open_bus
from mwov_hil.runtime.children import Child
from mwov_hil.runtime.node import ControllerNode, NodeConfig, RunResult
from mwov_hil.scenarios import Scenario
from mwov_hil.scenarios.build import build_stack

PY = sys.executable


@dataclass
class SessionConfig:
    scenario_arg: str  # what the user passed (name or TOML path), handed on to the emulator
    scenario: Scenario
    controller: str
    bus: BusSpec
    embedded: bool  # start hub + emulator as child processes
    emulator: bool  # start an emulator on the given bus (in-process for virtual)
    node: NodeConfig = field(default_factory=NodeConfig)
    emulator_args: list[str] = field(default_factory=list)
    cmd_timeout_ms: float | None = None  # the emulated drivers' watchdog (None: the emulator's 20 ms)
    on_event: Callable[[str, str], None] | None = None
    progress: Callable[[int, int, ControllerNode], None] | None = None
    rt_priority: int | None = None  # SCHED_FIFO for the control thread only, applied after every child started
    cpu: int | None = None


class Session:
    def __init__(self, cfg: SessionConfig, logger: Any = None) -> None:
        self.cfg = cfg
        self.logger = logger
        self.children: list[Child] = []
        self.bus: can.BusABC | None = None
        self.node: ControllerNode | None = None
        self._emu_thread: threading.Thread | None = None
        self._emu = None
        self._emu_bus: can.BusABC | None = None

    def _emulator_argv(self, spec: BusSpec) -> list[str]:
        c = self.cfg
        argv = [PY, "-m", "plant_emulator", *spec.to_args(), "--scenario", c.scenario_arg, "--plant", c.scenario.plant.kind, "-q"]
        if c.node.lockstep:
            argv.append("--lockstep")
        if c.cmd_timeout_ms is not None:
            argv += ["--cmd-timeout-ms", str(c.cmd_timeout_ms)]
        from dataclasses import fields

        from mwov_hil.scenarios.faults import FaultConfig

        default = FaultConfig()
        for f in fields(FaultConfig):  # hand on faults given on our command line (the file's come with it)
            v = getattr(c.scenario.faults, f.name)
            if v != getattr(default, f.name) and v is not None:
                argv += ["--fault", f"{f.name}={v}"]
        return argv + list(c.emulator_args)

    def open(self) -> ControllerNode:
        c = self.cfg
        spec = c.bus
        if c.embedded:
            hub = Child("hub", [PY, "-m", "mwov_hil", "bus", "--port", "0"], r"listening on ([\d.]+):(\d+)")
            self.children.append(hub)
            m = hub.start()
            spec = BusSpec("socketcand", "vcan0", None, {"host": m.group(1), "port": int(m.group(2))})
        if c.emulator and spec.interface != "virtual":
            emu = Child("plant-emulator", self._emulator_argv(spec), r"plant-emulator: ready")
            self.children.append(emu)
            emu.start()
        elif c.emulator:
            self._start_inprocess_emulator(spec)
        self.bus = open_bus(spec)
        self.node = ControllerNode(self.bus, build_stack(c.scenario, c.controller), c.scenario.steps, c.node,
                                   logger=self.logger, on_event=c.on_event, progress=c.progress)
        return self.node

    def _start_inprocess_emulator(self, spec: BusSpec) -> None:
        from plant_emulator.emulator import EmulatorConfig, PlantEmulator

        self._emu_bus = open_bus(spec)
        kw = {} if self.cfg.cmd_timeout_ms is None else {"cmd_timeout_s": self.cfg.cmd_timeout_ms / 1000.0}
        self._emu = PlantEmulator(self._emu_bus, self.cfg.scenario, EmulatorConfig(lockstep=self.cfg.node.lockstep, **kw))
        self._emu_thread = threading.Thread(target=self._emu.run, name="plant-emulator", daemon=True)
        self._emu_thread.start()

    def run(self) -> RunResult:
        """Startup, the run, and the safe stop right after the loop ends, before anything else
        (the drivers' 20 ms watchdog would trip if we first spent time on summaries)."""
        assert self.node is not None
        try:
            self.node.startup()
            if self.cfg.rt_priority is not None or self.cfg.cpu is not None:
                # Here, not earlier: hub, emulator, log writer and Rerun were started by this thread and
                # would have inherited SCHED_FIFO; only the control thread should have it.
                from mwov_hil.realtime.sched import apply_realtime

                for m in apply_realtime(self.cfg.rt_priority, self.cfg.cpu).messages:
                    if self.cfg.on_event:
                        self.cfg.on_event("info", m)
            res = self.node.run()
        finally:
            self.node.shutdown()
            if self.cfg.rt_priority is not None:
                import os

                try:  # back to normal scheduling for the summary and the clean-up
                    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
                except OSError:
                    pass
        # counters after the shutdown, so they include its frames (the log has them too)
        res.counters = self.node.counters()
        return res

    def close(self) -> None:
        """Safe stop: zero torque + DISABLE (node.shutdown), then the bus, then the children."""
        if self.node is not None:
            self.node.shutdown()
        if self.bus is not None:
            try:
                self.bus.shutdown()
            except Exception:
                pass
        if self._emu is not None:
            self._emu.stop()
            if self._emu_thread is not None:
                self._emu_thread.join(timeout=3)
            if self._emu_bus is not None:
                self._emu_bus.shutdown()
        for child in reversed(self.children):
            child.stop()
