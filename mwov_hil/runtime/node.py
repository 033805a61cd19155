"""The controller node: the loop only, over any drive system (ros2_control's read -> update -> write).

Each cycle:
    pacer.wait     real time: the next absolute deadline, then the frames that arrived;
                   lockstep: until every wheel has a fresh sample (realtime/pacer.py)
    drive.read     four WheelStates: angle, speed, sample age, typed health (drives/)
    supervisor     control, ride through, hold or fault stop (runtime/supervisor.py, docs/faults.md)
    stack.step     ControlStack.step(t_k, q, q'): pure numbers, the object the simulation runs
    drive.write    the four wheel torques, in whatever frames the drive speaks
    recorder       the cycle row to the streaming summary and the run log (runtime/recorder.py)

Whatever ends the run (the end of the trajectory, SIGINT/SIGTERM via `request_stop`, a fault, an
exception), `shutdown()` makes the drive command zero torque and leave its torque-producing state.

The operator stop (`latch`, runtime/stop_latch.py) is checked every cycle right after the feedback is
read: a stop commands zero torque in that cycle (the first frame the drive sends), then the drives'
safe state (`deactivate`), and freezes the controller (ControlStack.frozen: odometry on, nothing
integrates); the trajectory stands still and the run waits, sending zero torque, until a reset. A
reset enables the drives again (`activate`, which feeds them zero torque), the torque limit ramps
up again (soft start) and the trajectory goes on from where it stood, so the run is as long as the
trajectory plus the time stopped. The tracking-error envelope (`NodeConfig.envelope_m/_rad`) is a
fault stop.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Literal

import numpy as np

from mwov_hil.metrics.accumulator import TimingAccumulator
from mwov_hil.control.stack import ControlStack
from mwov_hil.drives.base import DriveError, DriveSystem
from mwov_hil.errors import MwovHilError
from mwov_hil.log.sink import RunSink
from mwov_hil.realtime.loop import TimingStats
from mwov_hil.realtime.pacer import LockstepPacer, Pacer, PacerTimeout, RealTimePacer
from mwov_hil.realtime.sched import GcPause
from mwov_hil.runtime.recorder import Recorder
from mwov_hil.runtime.stop_latch import StopLatch, Transition
from mwov_hil.runtime.supervisor import Supervisor, SupervisorConfig, Verdict

StopReason = Literal["end", "signal", "fault"]


class NodeError(MwovHilError):
    """A run that cannot start or continue; one line saying why (exit code 1 unless given)."""


@dataclass(frozen=True)
class NodeConfig:
    """:param lockstep: pace on fresh feedback instead of the clock (deterministic runs).
    :param stale_periods: ride-through periods on old data before holding (1..100).
    :param max_hold_s: a hold longer than this is a fault stop.
    :param envelope_m: a position tracking error (reference - odometry) above this is a fault stop
        (None: no envelope); `envelope_rad` the same for the heading.
    :raises ValueError: one line, for values the supervisor refuses."""

    lockstep: bool = False
    stale_periods: int = 3
    max_hold_s: float = 0.5
    startup_timeout_s: float = 5.0
    enable_timeout_s: float = 2.0
    lockstep_timeout_s: float = 2.0
    spin_s: float = 50e-6  # with 1 ns timer slack a sleep wakes <= 33 us late at p99 (realtime/loop.py)
    envelope_m: float | None = None
    envelope_rad: float | None = None
    #: after an operator reset the reference speeds up from rest over this time (ControlStack.retime_from)
    resume_ramp_s: float = 1.0

    def __post_init__(self) -> None:
        self.supervisor.check()
        for name in ("envelope_m", "envelope_rad"):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a number > 0, got {v!r}")
        if not (isinstance(self.resume_ramp_s, (int, float)) and 0 <= self.resume_ramp_s <= 60):
            raise ValueError(f"resume_ramp_s must be in 0..60 s, got {self.resume_ramp_s!r}")
        for name in ("startup_timeout_s", "enable_timeout_s", "lockstep_timeout_s"):
            v = getattr(self, name)
            if not (0 < v <= 3600):
                raise ValueError(f"{name} must be in (0, 3600] s, got {v!r}")

    @property
    def supervisor(self) -> SupervisorConfig:
        return SupervisorConfig(self.stale_periods, self.max_hold_s)


@dataclass
class RunResult:
    cycles: np.ndarray  # (N, len(CYCLE_FIELDS)): the kept cycles only (Recorder keep_s; none by default)
    truth: np.ndarray  # (M, 4): t_s, x, y, phi of the kept window
    timing: TimingStats
    counters: dict[str, Any]
    events: list[tuple[float, str, str]] = field(default_factory=list)
    stopped_by: StopReason = "end"
    fault: str = ""  # why a fault stop happened
    wall_s: float = 0.0  # wall time of the loop
    #: the streaming summary of every cycle and truth sample (Recorder.finish(): RunAccumulator.finish());
    #: None: compute it from `cycles` and `truth` (a RunResult built by hand)
    stats: dict[str, Any] | None = None
    n_cycles: int = 0  # cycles executed (len(cycles) is only what was kept)


class ControllerNode:
    """Runs `stack` over `drive` for `steps` cycles.

    :param drive: a DriveSystem, not yet configured (`startup()` configures and activates it).
    :param recorder: where cycles go (default: the streaming summary and `sink`).
    :param keep_cycles_s: without `recorder`: keep the last this many seconds of cycle rows in
        `RunResult.cycles` (default none: constant memory; math.inf: all).
    :param on_event: (level, text) for the user (stderr in the CLI).
    :param progress: called every 100 cycles with (k, steps, node).
    :param pacer: builds the pacing policy from the node (default: real time, or lockstep per config);
        tests pass e.g. `lambda node: FreeRunPacer(node.poll)`.
    :param latch: the operator stop (module docstring); None: no operator stop.
    """

    def __init__(self, drive: DriveSystem, stack: ControlStack, steps: int, config: NodeConfig | None = None,
                 recorder: Recorder | None = None, sink: RunSink | None = None,
                 on_event: Callable[[str, str], None] | None = None,
                 progress: Callable[[int, int, "ControllerNode"], None] | None = None,
                 pacer: Callable[["ControllerNode"], Pacer] | None = None, keep_cycles_s: float | None = None,
                 latch: StopLatch | None = None) -> None:
        self.drive = drive
        self.stack = stack
        self.steps = int(steps)
        self.cfg = config or NodeConfig()
        self.dt = stack.dt
        self.rec = recorder or Recorder(stack, self.steps, sink, keep_s=keep_cycles_s)
        self._on_event = on_event or (lambda level, text: None)
        self.progress = progress
        self._make_pacer = pacer
        self.latch = latch
        self.stopped = False  # latched by the operator (the loop's state; the latch decides)
        self.paused_cycles = 0  # cycles the trajectory stood still for operator stops
        self.events: list[tuple[float, str, str]] = []
        self.fault = ""
        self._stop_reason: StopReason | None = None
        self._t_start = time.perf_counter()
        self._gc: GcPause | None = None
        self._shut = False
        drive.on_event = self.event
        drive.should_stop = lambda: self._stop_reason is not None
        self.marks: list[tuple[str, int, str]] = []  # (kind, wall ns, text) of holds and fault stops
        #: checked after configure, before activate (drive, startup timeout); raises DriveError to refuse
        self.preflight: Callable[[DriveSystem, float], None] | None = None
        self.sup = Supervisor(self.cfg.supervisor, self.dt, drive.sample_interval_cycles,
                              describe=drive.health_text, announce=self._announce)

    # -- small helpers ------------------------------------------------------------------------
    def event(self, level: str, text: str, kind: str = "", **fields: Any) -> None:
        """`kind` ("hold", "fault_stop", "operator_stop", ...) marks an event whose wall time the
        host-stall check needs (runtime/host_stalls.py); the log gets it as fields `kind` and
        `wall_ns`, plus `fields`."""
        self.events.append((time.perf_counter() - self._t_start, level, text))
        if kind:
            wall = time.time_ns()
            self.marks.append((kind, wall, text))
            self.rec.event(level, text, kind=kind, wall_ns=wall, **fields)
        else:
            self.rec.event(level, text, **fields)
        self._on_event(level, text)

    def _announce(self, level: str, text: str) -> None:
        """The supervisor's transitions: a hold starts ("holding zero torque ...") or control resumes."""
        self.event(level, text, kind="hold" if text.startswith("holding") else "")

    def request_stop(self, reason: StopReason = "signal") -> None:
        """Ask the loop to end at the next cycle (safe from a signal handler)."""
        self._stop_reason = reason

    @property
    def holds(self) -> int:
        return self.sup.hold_cycles

    def poll(self, timeout_s: float, k: int) -> int:
        self.rec.cycle = k  # ground truth that arrives now describes cycle k
        return self.drive.poll(timeout_s, k)

    def _pause_gc(self) -> None:
        # Collect and freeze *before* activating: a full collection can take tens of ms, longer than
        # the drivers' command watchdog, so it must not fall between enable and the first command.
        if self._gc is None:
            self._gc = GcPause()
            self._gc.__enter__()

    # -- startup ------------------------------------------------------------------------------
    def startup(self) -> None:
        """Configure and activate the drives (DriveError with one line if they do not come up)."""
        self._pause_gc()
        self.drive.configure(self.cfg.startup_timeout_s)
        if self.preflight is not None:  # (runtime/preflight.py: refuses what would silently fail)
            self.preflight(self.drive, self.cfg.startup_timeout_s)
        self.drive.activate(self.cfg.enable_timeout_s)

    def _pacer(self) -> Pacer:
        if self._make_pacer is not None:
            return self._make_pacer(self)
        if self.cfg.lockstep:
            d = self.drive
            return LockstepPacer(self.poll, d.all_fresh, self.cfg.lockstep_timeout_s,
                                 stop=lambda: self._stop_reason is not None,
                                 missing=lambda: "wheel(s) " + ", ".join(str(w.wheel) for w in d.wheels if not w.fresh))
        return RealTimePacer(self.dt, self.poll, self.cfg.spin_s)

    # -- the loop -----------------------------------------------------------------------------
    def run(self) -> RunResult:
        """Run the trajectory, then stop the drives (`shutdown()`). Call `shutdown()` again in a
        finally block: it covers the exits by exception and does nothing the second time."""
        clock = time.perf_counter
        n = self.steps
        # period error |start_k - start_(k-1) - dt| in us, folded into a histogram every 200 cycles
        # (constant memory: the run may last a day); lateness and compute are in the cycle rows
        perr = TimingAccumulator()
        perr_buf: list[float] = []
        first_start = last_start = 0.0
        drive, stack, sup, rec = self.drive, self.stack, self.sup, self.rec
        pacer = self._pacer()
        zero = [0.0, 0.0, 0.0, 0.0]
        stopped_by: StopReason = "end"
        hold, fault = Verdict.HOLD, Verdict.FAULT
        dt = self.dt
        self._pause_gc()  # (the GC stays paused until shutdown())
        rec.recording = True
        pacer.start()
        j = k = 0
        latch = self.latch
        lockstep = self.cfg.lockstep and self._make_pacer is None
        env_m, env_rad = self.cfg.envelope_m, self.cfg.envelope_rad
        stop_k = 0  # the cycle of the latest operator stop (the trajectory stands at its time)
        resumed = False  # an operator reset: the next controlled cycle reports its command
        end = n  # the run's last cycle + 1: the trajectory's, plus the time stopped and the resume ramps' lag
        while self.stopped or k < end:
            if self._stop_reason:
                stopped_by = self._stop_reason
                break
            if self.stopped and lockstep:
                # Lockstep while stopped: a drive out of its enabled state may send no fresh feedback
                # (an idle ODrive's estimates are not taken, a CiA 402 drive in PRE-OPERATIONAL sends
                # no PDOs), so pace on the wall clock; each zero command still advances the plant.
                time.sleep(dt)
                self.poll(0.0, k)
                lateness = 0.0
            else:
                try:
                    k, lateness = pacer.wait(k)
                except PacerTimeout as e:
                    raise NodeError(str(e)) from None
            if not self.stopped and k >= end:
                break
            t0 = clock()
            wheels = drive.read(k)
            if latch is not None and latch.pending:
                for tr in latch.take():
                    if tr.action == "stop":
                        drive.write(zero)  # the first zero-torque frame, before anything else
                        rec.command(zero, drive.last_cmd_counter)
                        if resumed:  # reset, then stopped again before control resumed: still standing
                            self.paused_cycles += k - stop_k
                            resumed = False
                        self.stopped, stop_k = True, k
                        stack.frozen = True
                        self._operator_stop(k, tr)
                    elif tr.action == "reset":
                        if not self._operator_reset(k, tr):
                            break
                        resumed = True  # control from the next cycle on, on feedback taken then
                    else:
                        self.event(
                            "info",
                            f"operator {tr.input.kind} ({tr.input.source}) at t = {k * dt:.3f} s ignored: {tr.why}",
                            kind="operator_ignored",
                            source=tr.input.source,
                            t_s=k * dt,
                        )
                if self.fault:
                    stopped_by = "fault"
                    break
                if self._stop_reason:
                    continue  # (a signal during the drives' enable: the top of the loop ends the run)
                wheels = drive.read(k)  # (the drives' state after deactivate/activate)
                stopped_now = self.stopped
                if resumed:
                    # The drives are enabled again; this cycle still sends zero (its feedback is from
                    # before the enable), control starts with the next one.
                    self.stopped = False
            else:
                stopped_now = self.stopped
            if stopped_now:
                # Zero torque every cycle (it keeps every drive's watchdog fed, and in lockstep it is
                # what advances the plant); the frozen stack keeps the odometry going.
                stack.step((stop_k - self.paused_cycles) * dt, [w.angle_rad for w in wheels],
                           [w.velocity_rad_s for w in wheels])
                u = zero
                verdict = Verdict.CONTROL
            else:
                if resumed:  # the trajectory goes on from where it stood
                    self.paused_cycles += k - stop_k
                    sup.holding = False  # a hold cut short by the stop is over; the drives start afresh
                    stack.frozen = False
                    stack.restart_soft_start()
                    stack.retime_from((k - self.paused_cycles) * dt, self.cfg.resume_ramp_s)
                    rec.t_offset_s = self.paused_cycles * dt + stack.trajectory_lag_s
                    end = n + self.paused_cycles + int(math.ceil(stack.trajectory_lag_s / dt - 1e-9))
                verdict, reason = sup.assess(wheels, k)
                if verdict is fault:
                    self.fault = reason
                    drive.write(zero)
                    rec.command(zero, drive.last_cmd_counter)
                    self.event("error", f"fault stop at t = {k * dt:.3f} s: {reason}", kind="fault_stop")
                    stopped_by = "fault"
                    break
                if verdict is hold:
                    u = zero
                else:
                    nonfinite = stack.faults
                    if len(wheels) == 4:  # (the four wheels written out: this runs every cycle, inside its compute)
                        w0, w1, w2, w3 = wheels
                        u = stack.step((k - self.paused_cycles) * dt,
                                       [w0.angle_rad, w1.angle_rad, w2.angle_rad, w3.angle_rad],
                                       [w0.velocity_rad_s, w1.velocity_rad_s, w2.velocity_rad_s, w3.velocity_rad_s])
                    else:
                        u = stack.step((k - self.paused_cycles) * dt, [w.angle_rad for w in wheels],
                                       [w.velocity_rad_s for w in wheels])
                    if stack.faults != nonfinite:
                        # The guard zeroed a NaN/inf command. On a robot that is a broken controller, not a
                        # disturbance to ride through: stop, and say so (it used to be zeroed in silence).
                        self.fault = "the controller's torque command was not finite (NaN or inf)"
                    elif env_m is not None or env_rad is not None:
                        err = stack.outer.error
                        ep = math.hypot(err[0], err[1])
                        if env_m is not None and ep > env_m:
                            self.fault = (f"tracking error {ep * 100:.1f} cm is beyond the envelope of "
                                          f"{env_m * 100:g} cm")
                        elif env_rad is not None and abs(err[2]) > env_rad:
                            self.fault = (f"heading error {abs(err[2]):.3f} rad is beyond the envelope of "
                                          f"{env_rad:g} rad")
                    if self.fault:
                        drive.write(zero)
                        rec.command(zero, drive.last_cmd_counter)
                        self.event("error", f"fault stop at t = {k * dt:.3f} s: {self.fault}", kind="fault_stop")
                        stopped_by = "fault"
                        break
                    if resumed:
                        resumed = False
                        peak = max(abs(v) for v in u)
                        self.event("info", f"control resumed at t = {k * dt:.3f} s after the operator reset: "
                                           f"first command peak |u| = {peak:.4g} N*m (torque limit "
                                           f"{stack.torque_limit_now_nm:.4g} N*m, ramping)",
                                   kind="operator_resume", peak_u_nm=peak, limit_nm=stack.torque_limit_now_nm,
                                   t_s=k * dt)
            drive.consume()
            drive.write(u)
            rec.command(u, drive.last_cmd_counter)
            c = clock() - t0
            if j:
                perr_buf.append(abs(t0 - last_start - dt) * 1e6)
                if len(perr_buf) >= 200:
                    perr.add(np.array(perr_buf))
                    perr_buf.clear()
            else:
                first_start = t0
            last_start = t0
            j += 1
            rec.cycle_row(k, wheels, u, lateness, c, pacer.last_skipped > 0, verdict is hold)
            rec.step()  # one ~0.1 ms stage of the streaming summary, after the torques went out
            if self.progress is not None and k % 100 == 0:
                self.progress(k, n, self)
            k += 1
        # Zero torque and the drives' safe state first: the statistics below take tens of ms on a
        # long run, longer than the drivers' 20 ms command watchdog.
        self.shutdown()
        stats = rec.finish()
        perr.add(np.array(perr_buf))
        timing = _timing(j, perr, rec.acc.lateness, rec.acc.compute, pacer.overruns, pacer.skipped)
        wall = float(last_start - first_start) if j > 1 else 0.0
        return RunResult(rec.cycles(), rec.truth_array(), timing, self.counters(), list(self.events),
                         stopped_by, self.fault, wall, stats=stats, n_cycles=j)

    # -- the operator stop --------------------------------------------------------------------
    def _operator_stop(self, k: int, tr: Transition) -> None:
        """Zero torque went out in this cycle; say so (with the time from the input to that frame),
        then the drives' safe state."""
        i = tr.input
        zero_ns = time.time_ns()
        src = i.source + (f" {i.detail}" if i.detail else "")
        self.event("warning", f"operator stop at t = {k * self.dt:.3f} s ({src}): zero torque "
                              f"{(zero_ns - i.wall_ns) / 1e6:.2f} ms after the input; drives to their safe state, "
                              "the controller frozen; a reset resumes", kind="operator_stop", source=i.source,
                   input_wall_ns=i.wall_ns, zero_cmd_wall_ns=zero_ns, t_s=k * self.dt)
        self.drive.deactivate()

    def _operator_reset(self, k: int, tr: Transition) -> bool:
        """Enable the drives again with a zero command; False (and `fault` set) if they do not come up."""
        i = tr.input
        self.event("warning", f"operator reset at t = {k * self.dt:.3f} s ({i.source}): enabling the drives "
                              "with a zero command", kind="operator_reset", source=i.source, input_wall_ns=i.wall_ns,
                   t_s=k * self.dt)
        try:
            self.drive.activate(self.cfg.enable_timeout_s)
        except DriveError as e:
            if self._stop_reason is None:
                self.fault = f"the drives did not come back after the operator reset: {e}"
            return False
        return True

    # -- shutdown -----------------------------------------------------------------------------
    def shutdown(self) -> None:
        """Zero torque and the drives' safe state, always; safe to call more than once."""
        if self._shut:
            return
        self._shut = True
        self.rec.recording = False  # what arrives from now on describes no control cycle
        try:
            self.drive.deactivate()
        except BaseException:
            # deactivate() never raises by contract; if it does anyway (a bug, MemoryError), the last
            # resort is one zero-torque command before the exception goes on
            try:
                self.drive.write([0.0, 0.0, 0.0, 0.0])
            except BaseException:
                pass
            raise
        finally:
            if self._gc is not None:
                self._gc.__exit__(None, None, None)
                self._gc = None

    def counters(self) -> dict[str, Any]:
        c = self.drive.counters()
        c.update({
            "drive": self.drive.name,
            "hold_cycles": self.sup.hold_cycles,
            "hold_events": self.sup.hold_events,
            "ride_through_cycles": self.sup.ride_through_cycles,
            "guard_saturated": self.stack.guard.saturated,
            "guard_nonfinite": self.stack.guard.nonfinite,
            **(self.latch.counters() if self.latch is not None else {}),
            "operator_paused_cycles": self.paused_cycles,
        })
        return c


def _timing(cycles: int, period_error_us: TimingAccumulator, lateness_us: TimingAccumulator,
            compute_us: TimingAccumulator, overruns: int, skipped: int) -> TimingStats:
    """TimingStats from the streaming histograms (percentiles within 1 us of the exact value below
    65.5 ms, maxima exact: metrics/accumulator.py TimingAccumulator)."""
    def pct(a: TimingAccumulator, q: float) -> float:
        v = a.percentile(q)
        return float("nan") if v is None else float(v)

    def mx(a: TimingAccumulator) -> float:
        a.flush()
        return float(a.max) if a.n else float("nan")

    return TimingStats(
        cycles=int(cycles),
        period_error_p50_us=pct(period_error_us, 50), period_error_p99_us=pct(period_error_us, 99),
        period_error_max_us=mx(period_error_us),
        lateness_p50_us=pct(lateness_us, 50), lateness_p99_us=pct(lateness_us, 99), lateness_max_us=mx(lateness_us),
        compute_p50_us=pct(compute_us, 50), compute_p99_us=pct(compute_us, 99),
        overruns=int(overruns), skipped=int(skipped),
    )
