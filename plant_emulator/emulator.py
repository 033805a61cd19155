"""A CAN node that behaves like four motor drivers on a real robot.

Real-time mode: every control period on the wall clock (RateLoop, absolute deadlines) it takes the
newest valid command, integrates the true plant over the elapsed periods with RK4 (zero-order hold),
and sends the four WheelFeedback frames; GroundTruthPose at 100 Hz; DriverStatus heartbeats at 10 Hz.
Lockstep mode: the plant advances exactly one control period per valid torque command and answers
with the feedback of the new state, so a run is deterministic and reproduces the offline simulation.

The plant is frozen until the first ENABLE (the disturbance clock tau_d(t) starts then), so the
paper's time origin is the start of the run. Frames it cannot accept are counted, never raised.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable

import can

from mwov_hil.model.plant import Plant
from mwov_hil.protocol import (
    DRIVER_STATUS_IDS,
    GROUND_TRUTH_POSE_ID,
    HOST_COMMAND_ID,
    PROTOCOL_VERSION,
    WHEEL_FEEDBACK_IDS,
    WHEEL_TORQUE_CMD_ID,
    DriverFault,
    DriverState,
    DriverStatus,
    FrameDecoder,
    GroundTruthPose,
    HostCommand,
    RollingCounter,
    TorqueCommand,
    WheelFeedback,
    encode_driver_status,
    encode_ground_truth_pose,
    encode_wheel_feedback,
)
from mwov_hil.realtime.loop import RateLoop
from mwov_hil.scenarios import Scenario
from plant_emulator.drivers import Driver
from plant_emulator.faults import FaultInjector


@dataclass(frozen=True)
class EmulatorConfig:
    lockstep: bool = False
    cmd_timeout_s: float = 0.020
    status_rate_hz: float = 10.0
    truth_every: int = 10  # plant periods between ground-truth frames (10 -> 100 Hz at 1 kHz)
    protocol_version: int = PROTOCOL_VERSION  # what the drivers report (override to emulate other firmware)
    temperature_c: float = 35.0
    bus_voltage_v: float = 24.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.cmd_timeout_s) and self.cmd_timeout_s > 0):  # inf would disable the watchdog
            raise ValueError(f"command timeout must be > 0 s and finite, got {self.cmd_timeout_s}")
        if not self.status_rate_hz > 0:
            raise ValueError("status rate must be > 0")
        if self.truth_every < 1:
            raise ValueError("truth_every must be >= 1")
        if not 0 <= self.protocol_version <= 0xFFFF:
            raise ValueError("protocol version must be a 16-bit value")


class PlantEmulator:
    def __init__(self, bus: can.BusABC, scenario: Scenario, config: EmulatorConfig | None = None,
                 on_event: Callable[[str], None] | None = None) -> None:
        self.bus = bus
        self.sc = scenario
        self.cfg = config or EmulatorConfig()
        self.dt = scenario.dt
        self.plant = Plant(scenario.plant, scenario.start_pose)
        self.limit = scenario.plant.torque_limit_nm
        self.drivers = [Driver(n) for n in (1, 2, 3, 4)]
        self.decoder = FrameDecoder({HOST_COMMAND_ID, WHEEL_TORQUE_CMD_ID})
        self.fb_counters = [RollingCounter() for _ in range(4)]
        self.st_counters = [RollingCounter() for _ in range(4)]
        self.truth_counter = RollingCounter()
        self.on_event = on_event or (lambda text: None)
        self.running = False  # the plant clock runs from the first ENABLE
        self.steps = 0
        self.last_cmd_wall: float | None = None
        self.watchdog_trips = 0
        self.frames_sent = 0
        self.frames_rx = 0  # every frame read from the bus (drain / lockstep loop)
        self.other_frames = 0  # error, remote and 29-bit frames (not protocol frames: CAN 2.0A only)
        self.send_errors = 0
        self.timeout_at_wall: float | None = None  # when the watchdog last tripped (for tests)
        self._stop = False
        self.faults = FaultInjector(scenario.faults)
        if scenario.faults.active and self.cfg.lockstep:
            raise ValueError("fault injection needs real-time mode: in lockstep a lost frame would stall the run")
        self._now = 0.0  # wall time of the current tick (for delayed frames)

    @property
    def t_s(self) -> float:
        """Plant time: seconds since the first ENABLE."""
        return self.steps * self.dt

    # -- receive ------------------------------------------------------------------------------
    def handle(self, msg: can.Message, now: float) -> bool:
        """Process one received frame. Returns True for a valid torque command."""
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            self.other_frames += 1
            return False
        m = self.decoder.decode(msg.arbitration_id, bytes(msg.data))
        if m is None:
            for d in self.drivers:
                d.rx_errors = min(d.rx_errors + 1, 255)
            return False
        if isinstance(m, TorqueCommand):
            for d, t in zip(self.drivers, m.torques_nm):
                if d.state == DriverState.ENABLED:
                    d.torque_cmd_nm = t
            self.last_cmd_wall = now
            return True
        if isinstance(m, HostCommand):
            changed = False
            for d in self.drivers:
                if m.node_mask & (1 << (d.node - 1)):
                    ev = d.command(int(m.command))
                    if ev:
                        changed = True
                        self.on_event(ev)
            if changed:
                self.send_status()  # tell the host at once, not at the next 10 Hz heartbeat
            if int(m.command) == 1 and any(d.state == DriverState.ENABLED for d in self.drivers):
                if not self.running:
                    self.running = True
                    self.faults.armed = True
                    self.on_event("plant clock started")
                self.last_cmd_wall = now  # the watchdog counts from the enable
        return False

    def drain(self, now: float, timeout: float = 0.0) -> int:
        """Read every pending frame; returns the number of valid torque commands among them."""
        n = 0
        msg = self.bus.recv(timeout)
        while msg is not None:
            self.frames_rx += 1
            if not self.faults.rx_lost(self.t_s):
                n += self.handle(msg, now)
            msg = self.bus.recv(0.0)
        return n

    # -- watchdog -----------------------------------------------------------------------------
    def check_watchdog(self, now: float) -> None:
        if self.last_cmd_wall is None:
            return
        if now - self.last_cmd_wall > self.cfg.cmd_timeout_s:
            tripped = False
            for d in self.drivers:
                if d.state == DriverState.ENABLED:
                    d.fault(DriverFault.COMMAND_TIMEOUT)
                    tripped = True
            if tripped:
                self.watchdog_trips += 1
                self.timeout_at_wall = now
                self.on_event(f"watchdog: no valid command for {(now - self.last_cmd_wall) * 1e3:.1f} ms, torque zeroed")

    # -- transmit -----------------------------------------------------------------------------
    def _send(self, can_id: int, data: bytes) -> None:
        for cid, d in self.faults.tx(can_id, data, self.t_s, self._now):
            self._put(cid, d)

    def _put(self, can_id: int, data: bytes) -> None:
        try:
            self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))
            self.frames_sent += 1
        except can.CanError:
            self.send_errors += 1

    def inject_timed_faults(self) -> None:
        """Driver reset, encoder glitch and babble, on the plant clock (real-time mode)."""
        f, t = self.faults, self.t_s
        if f.reset_due(t):
            f.reset_done = True
            f.stats.resets += 1
            i = f.cfg.reset_node - 1
            self.drivers[i].reset()
            self.fb_counters[i] = RollingCounter()
            self.st_counters[i] = RollingCounter()
            self.on_event(f"fault: driver {i + 1} reset at t = {t:.3f} s")
            self.send_status()
        for cid, d in f.babble_frames(t, self.dt):
            self._put(cid, d)

    def send_feedback(self) -> None:
        st = self.plant.state
        glitch = self.faults.glitch_due(self.t_s)
        for i, d in enumerate(self.drivers):
            angle = st[i]
            if glitch and i == self.faults.cfg.glitch_node - 1:
                angle += self.faults.cfg.glitch_rad  # a wild value with a valid CRC
                self.faults.glitch_done = True
                self.faults.stats.glitches += 1
            data = encode_wheel_feedback(WheelFeedback(i + 1, angle, st[4 + i], d.feedback_status(), self.fb_counters[i].next()))
            self._send(WHEEL_FEEDBACK_IDS[i], data)

    def send_truth(self) -> None:
        x, y, phi = self.plant.pose
        phi = math.atan2(math.sin(phi), math.cos(phi))
        self._send(GROUND_TRUTH_POSE_ID, encode_ground_truth_pose(GroundTruthPose(x, y, phi, self.truth_counter.next())))

    def send_status(self) -> None:
        for i, d in enumerate(self.drivers):
            msg = DriverStatus(d.node, d.state, d.faults, int(round(self.cfg.temperature_c)), self.cfg.bus_voltage_v,
                               self.cfg.protocol_version, d.rx_errors, self.st_counters[i].next())
            self._send(DRIVER_STATUS_IDS[i], encode_driver_status(msg))

    # -- plant --------------------------------------------------------------------------------
    def advance(self, periods: int = 1) -> None:
        if not self.running:
            return
        u = [d.applied_torque(self.limit) for d in self.drivers]
        for _ in range(periods):
            self.plant.step(u, self.dt)
            self.steps += 1
            if self.steps % self.cfg.truth_every == 0:
                self.send_truth()

    # -- loops --------------------------------------------------------------------------------
    def stop(self) -> None:
        self._stop = True

    def run(self, duration_s: float | None = None, clock=time.perf_counter) -> None:
        if self.cfg.lockstep:
            self._run_lockstep(duration_s, clock)
        else:
            self._run_realtime(duration_s, clock)

    def _run_realtime(self, duration_s: float | None, clock) -> None:
        loop = RateLoop(self.dt, clock=clock)
        t0 = loop.start()
        status_every = max(1, int(round(1.0 / (self.cfg.status_rate_hz * self.dt))))
        last_k = -1
        while not self._stop:
            k, _ = loop.wait()
            now = clock()
            self._now = now
            if duration_s is not None and now - t0 > duration_s:
                break
            self.drain(now)
            self.check_watchdog(now)
            if self.running:
                self.inject_timed_faults()
            for cid, d in self.faults.due(now):  # delayed frames (also heartbeats before the first ENABLE)
                self._put(cid, d)
            self.advance(k - last_k if last_k >= 0 else 1)  # integrate the wall-clock time that passed
            last_k = k
            self.send_feedback()
            if k % status_every == 0:
                self.send_status()

    def _run_lockstep(self, duration_s: float | None, clock) -> None:
        t0 = clock()
        next_status = t0
        period_status = 1.0 / self.cfg.status_rate_hz
        was_running = False
        while not self._stop:
            now = clock()
            if duration_s is not None and now - t0 > duration_s:
                break
            if now >= next_status:
                self.send_status()
                next_status = now + period_status
            msg = self.bus.recv(min(0.02, max(0.0, next_status - now)))
            if msg is None:
                continue
            self.frames_rx += 1
            now = clock()
            if self.handle(msg, now):
                if self.running:
                    self.advance(1)
                    self.send_feedback()
            if self.running and not was_running:
                self.send_feedback()  # the state at t = 0, for the controller's first cycle
                self.send_status()
            was_running = self.running
