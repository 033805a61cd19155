"""The controller node: the same ControlStack as the simulation, fed from CAN frames at a fixed rate.

Each cycle keeps read -> update -> write apart (the ros2_control lesson):
  read   drain the receive queue; newest valid feedback per wheel (E2E-checked, multi-turn angles)
  update ControlStack.step(t_k, q, q')   -- pure numbers, the object the simulation runs
  write  one WheelTorqueCmd frame with counter and CRC
Real-time mode waits for absolute deadlines (RateLoop). Lockstep mode waits instead for a fresh
feedback frame from every wheel, so plant and controller advance together, deterministically.

Faults (docs/faults.md has the full table):
  ride through  a wheel whose newest frame is 1..stale_periods periods old: control on its last data
  hold          older than that: command zero torque (which keeps the drivers' watchdog fed) and say so;
                resume by itself when every wheel is fresh again
  fault stop    a hold longer than max_hold_s, or a driver that leaves ENABLED by itself (watchdog,
                reset, e-stop, over-temperature...): end the run; drivers are never re-enabled without a
                new run (an operator's decision, not the controller's)
Whatever ends the run -- the end of the trajectory, SIGINT/SIGTERM (`request_stop`), a fault, an
exception -- `shutdown()` sends zero torque and DISABLE.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import can
import numpy as np

from mwov_hil.control.stack import ControlStack
from mwov_hil.log.records import CYCLE_FIELDS
from mwov_hil.protocol import (
    DRIVER_STATUS_IDS,
    GROUND_TRUTH_POSE_ID,
    HOST_COMMAND_ID,
    PROTOCOL_VERSION,
    WHEEL_FEEDBACK_IDS,
    WHEEL_TORQUE_CMD_ID,
    ClampStats,
    Command,
    DriverStatus,
    FeedbackStatus,
    FrameDecoder,
    GroundTruthPose,
    HostCommand,
    RollingCounter,
    TorqueCommand,
    WheelFeedback,
    encode_host_command,
    encode_torque_command,
)
from mwov_hil.realtime.loop import RateLoop, TimingStats
from mwov_hil.realtime.sched import GcPause
from mwov_hil.runtime.wheels import DriverView, WheelInput

ALL_NODES = 0xF


class NodeError(RuntimeError):
    """A run that cannot start or continue; one line saying why. `code` is the CLI exit code:
    2 for a configuration the host refuses (protocol mismatch), 1 otherwise."""

    def __init__(self, message: str, code: int = 1) -> None:
        super().__init__(message)
        self.code = code


@dataclass(frozen=True)
class NodeConfig:
    lockstep: bool = False
    stale_periods: int = 3
    max_hold_s: float = 0.5
    startup_timeout_s: float = 5.0
    enable_timeout_s: float = 2.0
    lockstep_timeout_s: float = 2.0
    spin_s: float = 200e-6
    check_protocol: bool = True

    def __post_init__(self) -> None:
        if self.stale_periods < 1:
            raise ValueError("stale_periods must be >= 1")
        if not self.max_hold_s > 0:
            raise ValueError("max_hold_s must be > 0")


@dataclass
class RunResult:
    cycles: np.ndarray  # (N, len(CYCLE_FIELDS))
    truth: np.ndarray  # (M, 4): t_s, x, y, phi
    timing: TimingStats
    counters: dict[str, Any]
    events: list[tuple[float, str, str]] = field(default_factory=list)
    stopped_by: str = "end"  # "end" | "signal" | "fault"
    fault: str = ""  # why a fault stop happened
    wall_s: float = 0.0  # wall time of the loop


class _NullLog:
    def can(self, *a: Any, **k: Any) -> None: ...
    def cycle(self, *a: Any, **k: Any) -> None: ...
    def wheel_command(self, *a: Any, **k: Any) -> None: ...
    def wheel_feedback(self, *a: Any, **k: Any) -> None: ...
    def truth(self, *a: Any, **k: Any) -> None: ...
    def event(self, *a: Any, **k: Any) -> None: ...


class ControllerNode:
    def __init__(self, bus: can.BusABC, stack: ControlStack, steps: int, config: NodeConfig | None = None,
                 logger: Any = None, on_event: Callable[[str, str], None] | None = None,
                 progress: Callable[[int, int, "ControllerNode"], None] | None = None) -> None:
        self.bus = bus
        self.stack = stack
        self.steps = int(steps)
        self.cfg = config or NodeConfig()
        self.log = logger if logger is not None else _NullLog()
        self._on_event = on_event or (lambda level, text: None)
        self.progress = progress
        self.dt = stack.dt
        self.decoder = FrameDecoder(set(WHEEL_FEEDBACK_IDS) | set(DRIVER_STATUS_IDS) | {GROUND_TRUTH_POSE_ID})
        self.wheels = [WheelInput(n, dt=stack.dt) for n in (1, 2, 3, 4)]
        self.drivers = [DriverView(n) for n in (1, 2, 3, 4)]
        self.cmd_counter = RollingCounter()
        self.host_counter = RollingCounter()
        self.clamp = ClampStats()
        self.frames_tx = 0
        self.frames_rx = 0
        self.send_errors = 0
        self.holds = 0
        self.hold_events = 0
        self.ride_through = 0
        self.other_frames = 0  # error, remote and 29-bit frames (not protocol frames: CAN 2.0A only)
        self.fault = ""
        self.events: list[tuple[float, str, str]] = []
        self._truth: list[tuple[float, float, float, float]] = []
        self._stop_reason: str | None = None
        self._cycle = 0
        self._holding = False
        self._hold_since = 0
        self._t_start = time.perf_counter()
        self.enabled_sent = False
        self._rec = np.zeros((self.steps, len(CYCLE_FIELDS)))
        self._n = 0

    # -- small helpers ------------------------------------------------------------------------
    def event(self, level: str, text: str) -> None:
        t = time.perf_counter() - self._t_start
        self.events.append((t, level, text))
        self.log.event(time.time_ns(), level, text)
        self._on_event(level, text)

    def request_stop(self, reason: str = "signal") -> None:
        """Ask the loop to end at the next cycle (safe from a signal handler)."""
        self._stop_reason = reason

    def _send(self, can_id: int, data: bytes) -> None:
        try:
            self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))
            self.frames_tx += 1
            self.log.can(time.time_ns(), can_id, data, True)
        except can.CanError as e:
            self.send_errors += 1
            if self.send_errors in (1, 10, 100, 1000):
                self.event("error", f"CAN send failed ({self.send_errors} so far): {e}")

    def send_torque(self, u: list[float]) -> None:
        c = self.cmd_counter.next()
        self._send(WHEEL_TORQUE_CMD_ID, encode_torque_command(TorqueCommand((u[0], u[1], u[2], u[3]), c), self.clamp))
        self.log.wheel_command(time.time_ns(), u, c)

    def send_host(self, command: Command) -> None:
        self._send(HOST_COMMAND_ID, encode_host_command(HostCommand(command, ALL_NODES, self.host_counter.next())))

    # -- read ---------------------------------------------------------------------------------
    def poll(self, timeout: float = 0.0) -> int:
        """Drain received frames; returns how many arrived."""
        n = 0
        bus, dec, log = self.bus, self.decoder, self.log
        msg = bus.recv(timeout)
        while msg is not None:
            n += 1
            self.frames_rx += 1
            data = bytes(msg.data)
            log.can(time.time_ns(), msg.arbitration_id, data, False, int(msg.timestamp * 1e9) if msg.timestamp else None)
            if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
                self.other_frames += 1  # a 29-bit ID equal to one of ours is another node's frame
                m = None
            else:
                m = dec.decode(msg.arbitration_id, data)
            if m is not None:
                if isinstance(m, WheelFeedback):
                    w = self.wheels[m.node - 1]
                    if not w.update(m, self._cycle) and w.glitches in (1, 10, 100):
                        self.event("warning", f"wheel {w.node}: implausible encoder sample rejected "
                                              f"({w.glitches} so far); riding through on the last good one")
                elif isinstance(m, DriverStatus):
                    self.drivers[m.node - 1].update(m)
                elif isinstance(m, GroundTruthPose):
                    t_s = self._cycle * self.dt
                    self._truth.append((t_s, m.x_m, m.y_m, m.phi_rad))
                    log.truth(time.time_ns(), t_s, m.x_m, m.y_m, m.phi_rad)
            msg = bus.recv(0.0)
        return n

    # -- startup ------------------------------------------------------------------------------
    def _pause_gc(self) -> None:
        # Collect and freeze *before* enabling: a full collection can take tens of ms, longer than
        # the drivers' command watchdog, so it must not fall between ENABLE and the first command.
        if getattr(self, "_gc", None) is None:
            self._gc = GcPause()
            self._gc.__enter__()

    def startup(self, clock=time.monotonic) -> None:
        """Wait for all four heartbeats with our protocol version, then enable the drivers."""
        self._pause_gc()
        end = clock() + self.cfg.startup_timeout_s
        while clock() < end and not all(d.status is not None for d in self.drivers):
            self.poll(0.02)
            if self._stop_reason:
                raise NodeError("interrupted while waiting for the drivers")
        silent = [d.node for d in self.drivers if d.status is None]
        if silent:
            raise NodeError(f"no heartbeat from driver(s) {', '.join(map(str, silent))} within "
                            f"{self.cfg.startup_timeout_s:g} s on the bus; is the emulator or the robot powered and connected?")
        if self.cfg.check_protocol:
            wrong = [(d.node, d.status.protocol_version) for d in self.drivers if d.status.protocol_version != PROTOCOL_VERSION]
            if wrong:
                desc = ", ".join(f"driver {n} reports 0x{v:04X}" for n, v in wrong)
                raise NodeError(f"protocol version mismatch: {desc}, this host speaks 0x{PROTOCOL_VERSION:04X} "
                                "(firmware built from another DBC); refusing to run", code=2)
        self.event("info", "all four drivers present, protocol 0x%04X" % PROTOCOL_VERSION)
        if any(d.status is not None and int(d.status.state) == 2 for d in self.drivers):
            self.send_host(Command.CLEAR_FAULTS)
        self.send_host(Command.ENABLE)
        self.enabled_sent = True
        end = clock() + self.cfg.enable_timeout_s
        next_retry = clock() + 0.25
        while clock() < end and not all(d.enabled for d in self.drivers):
            # Real time: feed the drivers' command watchdog with zero torque while they enable.
            # Lockstep: every command advances the plant one period, so send none until the run.
            self.poll(0.0 if not self.cfg.lockstep else 0.005)
            if not self.cfg.lockstep:
                self.send_torque([0.0, 0.0, 0.0, 0.0])
                time.sleep(self.dt)
            if clock() > next_retry:  # a lost ENABLE frame is retried
                self.send_host(Command.ENABLE)
                next_retry = clock() + 0.25
        if not all(d.enabled for d in self.drivers):
            states = ", ".join(f"{d.node}: {d.state_name}" for d in self.drivers)
            raise NodeError(f"drivers did not enable within {self.cfg.enable_timeout_s:g} s ({states})")
        self.event("info", "drivers enabled")

    # -- the loop -----------------------------------------------------------------------------
    def _assess(self, k: int) -> tuple[str, str]:
        """("", "") to control; ("hold", why) to command zero torque; ("fault", why) to stop."""
        off = [d for d in self.drivers if not d.enabled]
        if off:
            why = "; ".join(f"driver {d.node} {d.state_name}" + (f" ({d.fault_text()})" if d.fault_text() else "") for d in off)
            return "fault", why
        # Feedback frames carry the drivers' fault bits at 1 kHz; a heartbeat announcing the fault may
        # have been lost (e.g. inside a pulled-cable silence), so do not wait for the next one.
        bad = [w for w in self.wheels if w.status & (FeedbackStatus.FAULT | FeedbackStatus.CMD_TIMEOUT)]
        if bad:
            return "fault", "; ".join(f"driver {w.node} reports " + ("command timeout" if w.status & FeedbackStatus.CMD_TIMEOUT else "a fault")
                                      + " in its feedback" for w in bad)
        ages = [w.age(k) for w in self.wheels]
        worst = max(ages)
        if worst > self.cfg.stale_periods:
            stale = [w.node for w, a in zip(self.wheels, ages) if a > self.cfg.stale_periods]
            return "hold", f"stale feedback from wheel(s) {','.join(map(str, stale))}"
        if worst > 0:
            self.ride_through += 1
        return "", ""

    def run(self) -> RunResult:
        """Run the trajectory, then stop the drivers (`shutdown()`). Call `shutdown()` again in a
        finally block: it covers the exits by exception and does nothing the second time."""
        clock = time.perf_counter
        n = self.steps
        starts = np.zeros(n)  # per executed cycle, in execution order
        late = np.zeros(n)
        comp = np.zeros(n)
        loop = RateLoop(self.dt, self.cfg.spin_s, clock)
        stack, inner, wheels = self.stack, self.stack.inner, self.wheels
        zero = [0.0, 0.0, 0.0, 0.0]
        stopped_by = "end"
        self._pause_gc()
        # (the GC stays paused until shutdown())
        loop.start()
        k = 0
        while k < n:
            if self._stop_reason:
                stopped_by = self._stop_reason
                break
            if self.cfg.lockstep:
                self._wait_lockstep(k)
                lateness = 0.0
            else:
                k, lateness = loop.wait()
                if k >= n:
                    break
            t0 = clock()
            self._cycle = k
            if not self.cfg.lockstep:
                self.poll(0.0)
            action, reason = self._assess(k)
            if action == "hold" and self._holding and (k - self._hold_since) * self.dt > self.cfg.max_hold_s:
                action, reason = "fault", f"{reason} for more than {self.cfg.max_hold_s:g} s"
            if action == "fault":
                self.fault = reason
                self.send_torque(zero)
                self.event("error", f"fault stop at t = {k * self.dt:.3f} s: {reason}")
                stopped_by = "fault"
                break
            if action == "hold":
                u = zero
                self.holds += 1
                if not self._holding:
                    self._holding, self._hold_since = True, k
                    self.hold_events += 1
                    self.event("warning", f"holding zero torque at t = {k * self.dt:.3f} s: {reason}")
            else:
                if self._holding:
                    self._holding = False
                    self.event("info", f"resumed control at t = {k * self.dt:.3f} s")
                q = [w.angle_rad for w in wheels]
                qd = [w.velocity_rad_s for w in wheels]
                u = stack.step(k * self.dt, q, qd)
            for w in wheels:
                w.fresh = False
            self.send_torque(u)
            c = clock() - t0
            j = self._n
            starts[j], late[j], comp[j] = t0, lateness, c
            self._record(k, lateness, c, loop.last_skipped > 0, action == "hold", u)
            if self.progress is not None and k % 100 == 0:
                self.progress(k, n, self)
            k += 1
        # Zero torque and DISABLE first: the statistics below take tens of ms on a long run, longer
        # than the drivers' 20 ms command watchdog. (Truth frames that arrive during the shutdown
        # belong to no control cycle: keep only those of the run.)
        n_truth = len(self._truth)
        self.shutdown()
        m = self._n
        timing = TimingStats.from_samples(starts[:m], self.dt, late[:m], comp[:m], loop.overruns, loop.skipped)
        wall = float(starts[m - 1] - starts[0]) if m > 1 else 0.0
        return RunResult(self._rec[:m].copy(), np.array(self._truth[:n_truth]).reshape(-1, 4), timing, self.counters(),
                         list(self.events), stopped_by, self.fault, wall)

    def _wait_lockstep(self, k: int) -> None:
        clock = time.monotonic
        end = clock() + self.cfg.lockstep_timeout_s
        wheels = self.wheels
        while not all(w.fresh for w in wheels):
            if self._stop_reason:
                return
            left = end - clock()
            if left <= 0:
                missing = [w.node for w in wheels if not w.fresh]
                raise NodeError(f"lockstep: no feedback from wheel(s) {', '.join(map(str, missing))} for "
                                f"{self.cfg.lockstep_timeout_s:g} s at cycle {k}")
            self._cycle = k
            self.poll(min(left, 0.05))

    def _record(self, k: int, lateness: float, compute: float, overrun: bool, hold: bool, u: list[float]) -> None:
        st, inner, wheels = self.stack, self.stack.inner, self.wheels
        r, e = st.ref[0], st.pose
        qd = st.q_d or [0.0] * 4
        row = (k, k * self.dt, r[0], r[1], r[2], e[0], e[1], e[2],
               *(w.angle_rad for w in wheels), *(w.velocity_rad_s for w in wheels),
               *qd, *st.qd_dot, *st.qd_ddot, *u, *inner.s, *inner.f_hat,
               inner.w_norm, float(inner.nn_active), lateness * 1e6, compute * 1e6,
               float(overrun), float(hold))
        if self._n < self.steps:
            self._rec[self._n] = row
            self._n += 1
        self.log.cycle(time.time_ns(), row)
        self.log.wheel_feedback(time.time_ns(), [w.angle_rad for w in wheels], [w.velocity_rad_s for w in wheels],
                                [w.counter for w in wheels], [int(w.status) for w in wheels],
                                [w.age(k) if w.last_cycle is not None else -1 for w in wheels])

    # -- shutdown -----------------------------------------------------------------------------
    def shutdown(self) -> None:
        """Zero torque, then DISABLE, always; safe to call more than once (later calls do nothing)."""
        if getattr(self, "_shut", False):
            return
        self._shut = True
        try:
            self.send_torque([0.0, 0.0, 0.0, 0.0])
            if self.enabled_sent:
                self.send_host(Command.DISABLE)
                # give the drivers a moment, and catch their last heartbeat for the log
                end = time.monotonic() + 0.15
                while time.monotonic() < end:
                    self.poll(0.01)
                self.send_torque([0.0, 0.0, 0.0, 0.0])
                self.send_host(Command.DISABLE)
        except Exception as e:  # the bus may be gone; nothing more we can do but say so
            self.event("error", f"shutdown: could not send zero torque / disable: {e}")
        finally:
            if getattr(self, "_gc", None) is not None:
                self._gc.__exit__(None, None, None)
                self._gc = None

    def counters(self) -> dict[str, Any]:
        d = self.decoder.counters.as_dict()
        return {
            "frames_tx": self.frames_tx,
            "frames_rx": self.frames_rx,
            "frames_rejected": self.decoder.counters.rejected,
            "decoder": d,
            "send_errors": self.send_errors,
            "hold_cycles": self.holds,
            "hold_events": self.hold_events,
            "ride_through_cycles": self.ride_through,
            "glitches_rejected": [w.glitches for w in self.wheels],
            "other_frames": self.other_frames,
            "clamped": self.clamp.total_clamped,
            "guard_saturated": self.stack.guard.saturated,
            "guard_nonfinite": self.stack.guard.nonfinite,
            "wheel_frames": [w.frames for w in self.wheels],
            "heartbeats": [d.heartbeats for d in self.drivers],
        }
