"""A CAN node that behaves like four motor drivers on a real robot, for any drive protocol.

The drive protocol (frames, state machines, watchdogs) is a `DeviceSet` from plant_emulator/devices/,
chosen by the drive configuration; this module owns what every protocol shares: the true plant, the
clock, fault injection and the ground-truth sideband.

Real-time mode: every control period on the wall clock (RateLoop, absolute deadlines) it takes every
frame that arrived, runs the drivers' watchdogs and timed frames, integrates the true plant over the
elapsed periods with RK4 holding the torques the drivers produce (zero-order hold), and sends the
drivers' feedback; GroundTruthPose at 100 Hz; heartbeats at the status rate.
Lockstep mode: the plant advances exactly one control period per complete command set and the
drivers answer with the feedback of the new state, so a run is deterministic and reproduces the
offline simulation.
SYNC-driven drivers (`DeviceSet.sync_driven`, CANopen): in real time the emulator waits for frames
instead of sleeping, so a SYNC is answered as it arrives, and sends their feedback only then; in
lockstep a SYNC is always answered, and the plant advances one period before the answer when the
SYNC closes a command period (`DeviceSet.lockstep_step`).

The plant is frozen until the first driver produces torque (the disturbance clock tau_d(t) starts
then), so the paper's time origin is the start of the run. Frames it cannot accept are counted,
never raised. Ground truth (native GroundTruthPose, 0x300 by default) is emulator-only data for
analysis; it is sent on the same bus unless its ID collides with the drive protocol's.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, field
from typing import Callable

import can

from mwov_hil.drives.config import DriveConfig
from mwov_hil.drives.multibus import RoutedBus
from mwov_hil.drives.registry import DEFAULT_DRIVE, build_config
from mwov_hil.model.plant_compiled import make_plant
from mwov_hil.protocol import (
    GROUND_TRUTH_POSE_ID,
    PROTOCOL_VERSION,
    WHEEL_TORQUE_CMD_ID,
    GroundTruthPose,
    RollingCounter,
    encode_ground_truth_pose,
)
from mwov_hil.realtime.loop import RateLoop
from mwov_hil.scenarios import Scenario
from plant_emulator.devices import DeviceLimits, DeviceSet, get_device_class, native_compiled
from plant_emulator.devices.setup import DeviceSetup, wired
from plant_emulator.faults import FaultInjector

#: at most this many periods' feedback a late real-time pass sends (`_step_and_answer`; the rest is a real gap)
MAX_CATCH_UP = 50


@dataclass(frozen=True)
class EmulatorConfig:
    """:param drives: which drive protocol the emulated drivers speak, with its wheel map."""

    lockstep: bool = False
    cmd_timeout_s: float = 0.020
    status_rate_hz: float = 10.0
    truth_every: int = 10  # plant periods between ground-truth frames (10 -> 100 Hz at 1 kHz)
    truth_id: int | None = GROUND_TRUTH_POSE_ID  # None: no ground-truth sideband
    protocol_version: int = PROTOCOL_VERSION  # native drivers report this (override to emulate other firmware)
    temperature_c: float = 35.0
    bus_voltage_v: float = 24.0
    drives: DriveConfig = field(default_factory=lambda: build_config(DEFAULT_DRIVE))
    #: the drives as they ship or as the twin's defaults have them, and settings made on them
    device_setup: DeviceSetup = field(default_factory=DeviceSetup)
    #: the native twin's period compiled (devices/native_compiled.py) where numba is installed, no fault is
    #: injected and the plant steps compiled; False (or MWOV_HIL_EMULATOR_PERIOD=python): the Python reference
    compiled_period: bool = True

    def __post_init__(self) -> None:
        if not (math.isfinite(self.cmd_timeout_s) and self.cmd_timeout_s > 0):  # inf would disable the watchdog
            raise ValueError(f"command timeout must be > 0 s and finite, got {self.cmd_timeout_s}")
        if not (math.isfinite(self.status_rate_hz) and self.status_rate_hz > 0):
            raise ValueError("status rate must be > 0")
        if self.truth_every < 1:
            raise ValueError("truth_every must be >= 1")
        if not 0 <= self.protocol_version <= 0xFFFF:
            raise ValueError("protocol version must be a 16-bit value")
        if self.truth_id is not None and not 0 <= self.truth_id <= 0x7FF:
            raise ValueError(f"truth_id must be an 11-bit CAN ID, got {self.truth_id!r}")


def _recv_all(bus: can.BusABC | RoutedBus, timeout: float) -> list[can.Message]:
    out = []
    msg = bus.recv(timeout)
    while msg is not None:
        out.append(msg)
        msg = bus.recv(0.0)
    return out


class PlantEmulator:
    """The emulated robot on one bus. `run()` blocks until `stop()` (or `duration_s`).

    :raises ValueError: a configuration the emulator cannot run (fault injection in lockstep, a drive
        kind without a device twin, a ground-truth ID that collides with the drive protocol).
    """

    def __init__(self, bus: can.BusABC | RoutedBus, scenario: Scenario, config: EmulatorConfig | None = None,
                 on_event: Callable[[str], None] | None = None) -> None:
        self.bus = bus
        self.sc = scenario
        self.cfg = config or EmulatorConfig()
        self.dt = scenario.dt
        self.plant = make_plant(scenario.plant, scenario.start_pose)  # compiled RK4 where numba is installed
        self.on_event = on_event or (lambda text: None)
        self._glitch: dict[int, float] | None = None  # a glitch that goes out with the next SYNC's answer
        setup = self.cfg.device_setup
        limits = DeviceLimits(scenario.plant.torque_limit_nm, self.cfg.cmd_timeout_s, self.cfg.status_rate_hz, setup)
        cls = get_device_class(self.cfg.drives.kind)
        kw = cls.emulator_options(self.cfg)
        # the wheel map the robot really has (a swapped plug, a motor mounted the other way)
        drives = wired(self.cfg.drives, setup.parsed(cls.SETTINGS, cls.name))
        # see _hold / _flush: Messages, or (id, data) for classic 11-bit frames on a bus with send_classic_batch
        self._outbox: list[can.Message | tuple[int, bytes]] | None = None
        self._outbox_depth = 0
        self._send_batch: Callable[[list[can.Message]], None] | None = getattr(bus, "send_batch", None)
        self._send_classic: Callable[[list[tuple[int, bytes]]], None] | None = getattr(bus, "send_classic_batch", None)
        self.devices: DeviceSet = cls(drives, self.dt, limits, self._send, self.on_event, **kw)
        self.devices.send_many = self._send_many  # type: ignore[method-assign]
        # the loopback bus's receive without a Message per plain classic frame (a RoutedBus has its own
        # recv_frames, of pairs: it goes through recv_batch as before)
        self._recv_frames: Callable[[float], list] | None = (
            getattr(bus, "recv_frames", None) if hasattr(bus, "frame_message") else None)
        if self._recv_frames is not None:
            self.devices.frame_message = bus.frame_message  # type: ignore[union-attr]
        truth = self.cfg.truth_id
        if truth is not None and truth in self.devices.ids():
            raise ValueError(f"ground-truth ID 0x{truth:03X} collides with the {cls.name} drives' IDs; "
                             "choose another --truth-id or --no-truth")
        self.truth_counter = RollingCounter()
        if truth is not None:
            # Parse the native DBC now, not at the first truth frame: its lazy load (cantools, ~10 ms)
            # stalled the loop at plant step 10, a 12 ms gap in every non-native drive's feedback that
            # the host held as stale at t = 10 ms in every real-time run (native drives load it earlier).
            encode_ground_truth_pose(GroundTruthPose(0.0, 0.0, 0.0, 0))
        #: called with (t_s, x, y, phi) at every ground-truth instant (also with --no-truth): a live view
        self.on_truth: Callable[[float, float, float, float], None] | None = None
        self.steps = 0
        self.frames_sent = 0
        self.frames_rx = 0  # every frame read from the bus (drain / lockstep loop)
        self.other_frames = 0  # error and remote frames, and 29-bit ones the protocol does not use
        self.send_errors = 0
        self._stop = False
        self.faults = FaultInjector(scenario.faults)
        # no fault configured (every run but the fault studies): no frame goes through the injector, which
        # would only hand each one back (its checks cost about a tenth of the emulator's CPU per period)
        self._no_faults = not scenario.faults.active
        if scenario.faults.active and self.cfg.lockstep:
            raise ValueError("fault injection needs real-time mode: in lockstep a lost frame would stall the run")
        self._accept_extended = self.devices.accepts_extended
        # the period's torque checks, drivers' torques, plant step and feedback encode compiled (the same frames,
        # states and counts, tests/test_emulator_compiled.py): only the native twin has it, and not with faults
        use = getattr(self.devices, "use_compiled", None)
        want = bool(use is not None and self.cfg.compiled_period and self._no_faults
                    and os.environ.get("MWOV_HIL_EMULATOR_PERIOD", "").lower() != "python"
                    and getattr(self.plant, "compiled_step", False))
        if want and not native_compiled.warm():
            self.on_event("compiling the plant emulator's period kernels once (a few s of one core; cached, later runs "
                          "start at once)")
        self._compiled = want and bool(use())  # type: ignore[misc]
        # the real-time period in one compiled call (`_period`): on a bus with recv_frames and send_classic_batch
        self._fused = self._compiled and self._recv_frames is not None and self._send_classic is not None
        self.devices.lockstep_mode = self.cfg.lockstep
        self._now = 0.0  # wall time of the current tick (for delayed frames)
        self._loop: RateLoop | None = None  # real time, sync-driven twins: the deadlines (see _catch_up)
        self._last_k = -1  # real time: the last period the plant was integrated to
        self._wall_minus_loop = 0.0  # time.time() - the loop's clock, for the frames' bus timestamps
        #: timed faults as they fired: (name, wall time), and since when the drivers have produced zero
        #: torque on all four wheels without a break (None: they produce torque now): the robot is safe
        #: from then on. `fault_to_zero_s` combines the two.
        self.fault_log: list[tuple[str, float]] = []
        self.zero_since: float | None = None
        send_status = self.devices.send_status

        def status_unless_lost() -> None:  # heartbeat loss: the status frames stop, feedback goes on
            if not self.faults.heartbeats_lost(self.t_s):
                self._hold()
                try:
                    send_status()
                finally:
                    self._flush()

        self.devices.send_status = status_unless_lost  # type: ignore[method-assign]

    @property
    def t_s(self) -> float:
        """Plant time: seconds since the first driver produced torque."""
        return self.steps * self.dt

    @property
    def running(self) -> bool:
        return self.devices.running

    # -- receive ------------------------------------------------------------------------------
    def handle(self, msg: can.Message, now: float) -> bool:
        """Process one received frame. Returns True when it completed a command set."""
        if msg.is_error_frame or (msg.is_remote_frame and not self.devices.accepts_remote) \
                or (msg.is_extended_id and not self._accept_extended):
            self.other_frames += 1
            return False
        was = self.devices.running
        done = self.devices.handle(msg, now)
        if self.devices.running and not was:
            self.faults.armed = True  # frame faults act from the first enable
        return done

    def drain(self, now: float, timeout: float = 0.0) -> int:
        """Read every pending frame; returns the number of completed command sets among them."""
        n = 0
        if self._recv_frames is not None:
            return self._drain_frames(now, timeout)
        batch = getattr(self.bus, "recv_batch", None)  # the loopback bus: all pending frames, one call
        msgs = batch(timeout) if batch is not None else _recv_all(self.bus, timeout)
        for msg in msgs:
            self.frames_rx += 1
            if self._no_faults or not self.faults.rx_lost(self.t_s):
                n += self.handle(msg, now)
        return n

    def _drain_frames(self, now: float, timeout: float) -> int:
        """`drain` on the loopback bus: its plain classic data frames come as (stamp ns, CAN ID, data), with no
        Message built, and go to the drivers' `handle_frame`; every other frame is a Message, through `handle`.
        (A plain classic data frame is none of the frames `handle` counts as other frames.)"""
        return self._take_frames(self._recv_frames(timeout), now)  # type: ignore[misc]

    def _take_frames(self, items: list, now: float) -> int:
        n = 0
        devices = self.devices
        for item in items:
            self.frames_rx += 1
            if not self._no_faults and self.faults.rx_lost(self.t_s):
                continue
            if type(item) is tuple:
                was = devices.running
                n += devices.handle_frame(item[1], item[2], now, item[0])
                if devices.running and not was:
                    self.faults.armed = True  # frame faults act from the first enable
            else:
                n += self.handle(item, now)
        return n

    # -- transmit -----------------------------------------------------------------------------
    def _send(self, can_id: int, data: bytes) -> None:
        if self._no_faults:
            self._put(can_id, data)
            return
        for cid, d in self.faults.tx(can_id, data, self.t_s, self._now):
            self._put(cid, d)

    def _send_many(self, frames: list[tuple[int, bytes]]) -> None:
        """`_send` of each frame in order (a period's feedback): with no fault injection, classic 11-bit frames
        and a batch being held for a bus with `send_classic_batch`, straight into the batch."""
        box = self._outbox
        if self._no_faults and box is not None and self._send_classic is not None and self.devices.classic_only:
            box.extend(frames)  # (what _put appends for each: the ids are the drives' 11-bit ones)
            return
        for cid, d in frames:
            self._send(cid, d)

    def _send_frames(self, frames: list[tuple[int, bytes]]) -> None:
        """The compiled period's feedback frames: in one `send_classic_batch` when no batch is being held, else into
        it (`_send_many`); a failed send as `_flush` handles one."""
        send = self._send_classic
        if send is not None and self._outbox is None:
            try:
                send(frames)
                self.frames_sent += len(frames)
            except (can.CanError, OSError):
                self._send_held(frames, classic_tried=True)  # type: ignore[arg-type]
            return
        self._hold()
        try:
            self._send_many(frames)
        finally:
            self._flush()

    def _put(self, can_id: int, data: bytes, sideband: bool = False) -> None:
        fd, brs = (False, False) if sideband else self.devices.frame_flags(can_id)
        if self._outbox is not None and self._send_classic is not None and not fd and can_id <= 0x7FF:
            self._outbox.append((can_id, data))  # (the same frame: _flush sends it without a Message)
            return
        msg = can.Message(arbitration_id=can_id, data=data, is_extended_id=can_id > 0x7FF, is_fd=fd,
                          bitrate_switch=brs)
        if self._outbox is not None:
            self._outbox.append(msg)
            return
        self._send_msg(msg)

    def _send_msg(self, msg: can.Message) -> None:
        try:
            self.bus.send(msg)
            self.frames_sent += 1
        except (can.CanError, OSError):  # a transport that lost its peer (python-can's socketcand: BrokenPipeError)
            self.send_errors += 1

    def _hold(self) -> None:
        """Collect the frames sent from now until `_flush()` (nested: the outermost flush sends)."""
        self._outbox_depth += 1
        if self._outbox is None:
            self._outbox = []

    def _flush(self) -> None:
        """Send what `_hold()` collected, in order. On a bus with `send_batch` (loopback) in one go: one
        lock and one doorbell for the four feedback frames of a period instead of four, which is most of
        the emulator's CPU per period and of the time from a command to its last feedback frame."""
        self._outbox_depth -= 1
        if self._outbox_depth > 0 or self._outbox is None:
            return
        held, self._outbox = self._outbox, None
        self._send_held(held)

    def _send_held(self, held: list[can.Message | tuple[int, bytes]], classic_tried: bool = False) -> None:
        """`_flush`'s send: classic frames given as (id, data) in one `send_classic_batch`, else in one `send_batch`,
        else one by one (each failure counted). `classic_tried`: send_classic_batch has just failed for them."""
        if not classic_tried and self._send_classic is not None and all(type(m) is tuple for m in held):
            try:
                self._send_classic(held)  # type: ignore[arg-type]
                self.frames_sent += len(held)
                return
            except (can.CanError, OSError):
                pass  # (nothing was sent: one by one below counts what fails, as before)
        msgs = [can.Message(arbitration_id=m[0], data=m[1], is_extended_id=False) if type(m) is tuple else m
                for m in held]
        if len(msgs) > 1 and self._send_batch is not None:
            try:
                self._send_batch(msgs)  # type: ignore[arg-type]
                self.frames_sent += len(msgs)
                return
            except (can.CanError, OSError):
                pass
        for m in msgs:
            self._send_msg(m)  # type: ignore[arg-type]

    def send_truth(self) -> None:
        if self.cfg.truth_id is None:
            return
        x, y, phi = self.plant.pose
        phi = math.atan2(math.sin(phi), math.cos(phi))
        frame = encode_ground_truth_pose(GroundTruthPose(x, y, phi, self.truth_counter.next()))
        for cid, d in self.faults.tx(self.cfg.truth_id, frame, self.t_s, self._now):
            self._put(cid, d, sideband=True)  # a classic frame, whatever the drives' frames are

    def send_feedback(self, glitch: dict[int, float] | None = None) -> None:
        st = self.plant.state
        if self._compiled and not glitch:
            self._send_frames(self.devices.feedback_compiled(st))  # type: ignore[attr-defined]
            return
        self._hold()
        try:
            self.devices.send_feedback(st[0:4], st[4:8], self.steps, glitch)
        finally:
            self._flush()

    def inject_timed_faults(self) -> dict[int, float] | None:
        """Driver reset, babble and encoder glitch, on the plant clock (real-time mode)."""
        f, t = self.faults, self.t_s
        f.armed = True  # (also for drivers that start producing torque outside handle(): at a SYNC)
        if f.silent(t) and not any(n == "silence" for n, _ in self.fault_log):
            self.fault_log.append(("silence", self._now))
        if f.heartbeats_lost(t) and not any(n == "heartbeat_loss" for n, _ in self.fault_log):
            self.fault_log.append(("heartbeat_loss", self._now))
            self.on_event(f"fault: heartbeats stop at t = {t:.3f} s")
        if f.reset_due(t):
            f.reset_done = True
            f.stats.resets += 1
            i = f.cfg.reset_node - 1
            self.on_event(f"fault: driver {i + 1} reset at t = {t:.3f} s")
            self.fault_log.append(("reset", self._now))
            self.devices.reset(i)
        for cid, d in f.babble_frames(t, self.dt):
            self._put(cid, d)
        if f.drive_fault_due(t):
            f.drive_fault_done = True
            i = f.cfg.drive_fault_node - 1
            if self.devices.fault(i, f.cfg.drive_fault_code):
                f.stats.drive_faults += 1
                self.fault_log.append(("drive_fault", self._now))
                self.on_event(f"fault: driver {i + 1} internal fault 0x{f.cfg.drive_fault_code:04X} at t = {t:.3f} s")
            else:
                self.on_event(f"fault: the {self.devices.name} twin cannot inject a drive fault; ignored")
        if f.glitch_due(t):
            f.glitch_done = True
            f.stats.glitches += 1
            return {f.cfg.glitch_node - 1: f.cfg.glitch_rad}
        return None

    # -- plant --------------------------------------------------------------------------------
    def advance(self, periods: int = 1, answer: int = 0) -> None:
        """The plant over `periods` periods; `answer`: the feedback sent after each of the last `answer` steps but
        the final one (`_step_and_answer`'s catch-up; the final one's the caller sends)."""
        if not self.devices.running:
            return
        first_answer = periods - 1 - answer
        if self._compiled and periods >= 1:
            step, plant, dt = self.devices.step_compiled, self.plant, self.dt  # type: ignore[attr-defined]
            for j in range(periods):
                zero = step(plant, dt)  # (the drivers' torques do not change between the periods)
                if j == 0:
                    self._zero_clock(zero)
                self._stepped()
                if first_answer <= j < periods - 1:
                    self.send_feedback(None)
            return
        u = self.devices.torques(self.plant.state[4:8])
        self._zero_clock(u == [0.0, 0.0, 0.0, 0.0])
        for j in range(periods):
            self.plant.step(u, self.dt)
            self._stepped()
            if first_answer <= j < periods - 1:
                self.send_feedback(None)

    def _step_and_answer(self, periods: int, glitch: dict[int, float] | None) -> None:
        """`advance(periods)` (none: 0), then `send_feedback(glitch)`. With the compiled period, a ground-truth frame
        that falls due in these periods goes to the bus in one send with the feedback (the same frames in the same
        order; one doorbell, one wake-up of each reader, instead of two every 10 ms)."""
        te = self.cfg.truth_every
        hold = self._compiled and periods > 0 and self.cfg.truth_id is not None and self.steps % te + periods >= te
        if hold:
            self._hold()
        # A driver that sends every period on its own clock (`feedback_every_period`): a late pass sends the feedback
        # of the periods it passed too (the last MAX_CATCH_UP; the rest is a real gap). One frame with the state
        # `periods` later, its counter one on, made the host see the pass's motion arrive between two of its
        # control cycles: after a pass late between its clock read and its send (a VM's vCPU stolen), the host
        # took the late frame in one cycle and this one in the next, 10 ms of motion "in 1 ms" (rejected three
        # times, then a false re-synchronisation).
        catch_up = 0
        if periods > 1 and self.devices.feedback_every_period and not self.cfg.lockstep:
            catch_up = min(periods - 1, MAX_CATCH_UP)
        try:
            if periods:
                self.advance(periods, catch_up)
            self.send_feedback(glitch)
        finally:
            if hold:
                self._flush()

    def _zero_clock(self, zero: bool) -> None:
        if not zero:
            self.zero_since = None
        elif self.zero_since is None:
            self.zero_since = self._now

    def _stepped(self) -> None:
        self.steps += 1
        if self.steps % self.cfg.truth_every == 0:
            self.send_truth()
            if self.on_truth is not None:
                x, y, phi = self.plant.pose
                self.on_truth(self.t_s, x, y, math.atan2(math.sin(phi), math.cos(phi)))

    # -- loops --------------------------------------------------------------------------------
    def stop(self) -> None:
        self._stop = True

    def run(self, duration_s: float | None = None, clock: Callable[[], float] = time.perf_counter) -> None:
        if self.cfg.lockstep:
            self._run_lockstep(duration_s, clock)
        else:
            self._run_realtime(duration_s, clock)

    def _serve(self, seconds: float) -> None:
        """SYNC-driven drivers: handle frames as they arrive for `seconds` (the loop's sleep), answering
        each SYNC at once with the current plant state."""
        clock = time.perf_counter
        end = clock() + seconds
        while True:
            left = end - clock()
            if left <= 0:
                return
            msg = self.bus.recv(left)
            if msg is None:
                return
            self.frames_rx += 1
            now = clock()
            self._now = now
            at = self._catch_up(msg, now)
            if not self.faults.rx_lost(self.t_s) and self.handle(msg, at):
                self.send_feedback(self._glitch)
                self._glitch = None

    def _catch_up(self, msg: can.Message, now: float) -> float:
        """A sync-driven twin's frame, before it is handled: integrate the plant up to the period the
        frame ARRIVED in (its bus timestamp, on the loop's clock), with the torques in force until then;
        returns that arrival time (`now` when the frame carries no usable timestamp).

        A drive that answers when asked (a SYNC, a moteus query) measures when the frame reaches it,
        microseconds after it was sent. This process may come to it late (descheduled, the GIL): without
        this it answered every queued request with the state of the last period it had integrated and
        then jumped by the whole delay, a sequence no real wheel produces (the host's plausibility
        filter rejected it, and a moteus run fault-stopped)."""
        loop = self._loop
        at = msg.timestamp - self._wall_minus_loop
        if not now - 1.0 < at <= now:  # no timestamp (0), another clock, or from the future: now
            at = now
        if loop is None or self._last_k < 0:
            return at
        k = int((at - loop.t0) / self.dt)
        if k > self._last_k:
            self.advance(k - self._last_k)
            self._last_k = k
        return at

    def _run_realtime(self, duration_s: float | None, clock: Callable[[], float]) -> None:
        sync = self.devices.sync_driven
        self._glitch = None
        # No spin: the plant integrates the periods that really passed, so a wake-up 15-30 us late
        # (1 ns timer slack) changes nothing but when the feedback leaves; spinning cost 20 % of a core.
        loop = (
            RateLoop(self.dt, clock=clock, spin_s=0.0, sleep=self._serve)
            if sync
            else RateLoop(self.dt, clock=clock, spin_s=0.0)
        )
        t0 = loop.start()
        self._loop = loop if sync else None
        # python-can stamps frames with the wall clock (time.time(), the kernel's for SocketCAN)
        self._wall_minus_loop = time.time() - clock()
        status_period = self.devices.status_period_s or 1.0 / self.cfg.status_rate_hz
        status_every = max(1, int(round(status_period / self.dt)))
        self._last_k = -1
        next_status = 0
        dev = self.devices
        while not self._stop:
            k, _ = loop.wait()
            now = clock()
            self._now = now
            if duration_s is not None and now - t0 > duration_s:
                break
            self._period(k, now)
            if k >= next_status:  # not `k % n == 0`: after an overrun k jumps and would skip heartbeats
                dev.send_status()
                next_status = (k // status_every + 1) * status_every

    def _period(self, k: int, now: float) -> None:
        """One real-time period (`k` the loop's period, `now` its clock; `_now` set): every frame that arrived, the
        drivers' watchdogs and timed faults, the plant over the periods that passed, the feedback.

        With the compiled period on the loopback bus, a period whose one frame is a torque command (nearly every
        period) is one compiled call (`NativeDevices.period_compiled`): the same checks, counts, step and frames."""
        dev = self.devices
        sync = dev.sync_driven
        periods = 0
        if k > self._last_k:
            periods = k - self._last_k if self._last_k >= 0 else 1
        if self._fused and periods == 1 and dev.running:
            items = self._recv_frames(0.0)  # type: ignore[misc]  # (drain's receive)
            if len(items) == 1 and type(items[0]) is tuple and items[0][1] == WHEEL_TORQUE_CMD_ID:
                self.frames_rx += 1
                self._last_k = k
                got = dev.period_compiled(self.plant, self.dt, items[0][2], now)  # type: ignore[attr-defined]
                if got is not None:
                    self._answer_stepped(*got)
                    return
                dev.tick(now, k)  # (rejected and counted: the period goes on as below, its drain done)
                self._step_and_answer(1, None)
                return
            self._take_frames(items, now)
        elif sync:
            self._drain_sync(now)
        else:
            self.drain(now)
        dev.tick(now, k)
        glitch = None
        if not self._no_faults:
            glitch = self.inject_timed_faults() if dev.running else None
            for cid, d in self.faults.due(now):  # delayed frames (also heartbeats before the first enable)
                self._put(cid, d)
        # integrate the wall-clock time that passed (a sync-driven twin may have caught up already)
        if k > self._last_k:
            periods = k - self._last_k if self._last_k >= 0 else 1
            self._last_k = k
        else:
            periods = 0
        if sync:
            if periods:
                self.advance(periods)
            self._glitch = glitch or self._glitch  # goes out with the answer to the next SYNC
        else:
            self._step_and_answer(periods, glitch)

    def _answer_stepped(self, zero: bool, frames: list[tuple[int, bytes]]) -> None:
        """After a compiled period that stepped the plant one period: what `advance(1)` does after the step (the
        zero-torque clock, the step count, a ground-truth frame due) and the feedback `frames` sent, with the
        truth frame in the same send."""
        self._zero_clock(zero)
        truth = self.cfg.truth_id is not None and (self.steps + 1) % self.cfg.truth_every == 0
        if truth:
            self._hold()
        try:
            self._stepped()
            self._send_frames(frames)
        finally:
            if truth:
                self._flush()

    def _drain_sync(self, now: float) -> None:
        clock = time.perf_counter
        msg = self.bus.recv(0.0)
        while msg is not None:
            self.frames_rx += 1
            # the clock when this frame is taken (a long drain must not date later frames at its start)
            at = self._catch_up(msg, max(now, clock()))
            if not self.faults.rx_lost(self.t_s) and self.handle(msg, at):
                self.send_feedback(self._glitch)
                self._glitch = None
            msg = self.bus.recv(0.0)

    def _run_lockstep(self, duration_s: float | None, clock: Callable[[], float]) -> None:
        t0 = clock()
        next_status = t0
        period_status = self.devices.status_period_s or 1.0 / self.cfg.status_rate_hz
        was_running = False
        dev = self.devices
        # the loopback bus: a plain classic frame as (stamp ns, CAN ID, data), with no Message nor python-can's recv
        # around our bus's (the command of every step); any other bus, and any other frame, as a Message
        recv = getattr(self.bus, "recv_frame", None) if self._recv_frames is not None else None
        if recv is None:
            recv = self.bus.recv
        while not self._stop:
            now = clock()
            if duration_s is not None and now - t0 > duration_s:
                break
            if now >= next_status:
                dev.send_status()
                next_status = now + period_status
            msg = recv(min(0.02, max(0.0, next_status - now)))
            if msg is None:
                continue
            self.frames_rx += 1
            was_running = self._lockstep_take(msg, clock(), was_running)

    def _lockstep_take(self, item: can.Message | tuple[int, int, bytes], now: float, was_running: bool) -> bool:
        """One received frame in lockstep, a Message or the loopback bus's (stamp ns, CAN ID, data) of `recv_frame`."""
        if type(item) is tuple:
            return self._lockstep_raw(item, now, was_running)
        return self._lockstep_frame(item, now, was_running)  # type: ignore[arg-type]

    def _lockstep_raw(self, item: tuple[int, int, bytes], now: float, was_running: bool) -> bool:
        """`_lockstep_frame` of a plain classic data frame given as (stamp ns, CAN ID, data): a torque command while
        the drivers run straight to the compiled period (the checks `_lockstep_frame` makes hold for it), any other
        as the Message the bus would have given."""
        _ts, can_id, data = item
        dev = self.devices
        if self._compiled and was_running and can_id == WHEEL_TORQUE_CMD_ID and dev.running:
            got = dev.period_compiled(self.plant, self.dt, data, now)  # type: ignore[attr-defined]
            if got is not None:
                self._answer_stepped(*got)
            return dev.running
        return self._lockstep_frame(self.bus.frame_message(*item), now, was_running)  # type: ignore[union-attr]

    def _lockstep_frame(self, msg: can.Message, now: float, was_running: bool) -> bool:
        """One received frame in lockstep (`was_running`: the drivers ran before it); returns whether they run now."""
        dev = self.devices
        if (self._compiled and was_running and msg.arbitration_id == WHEEL_TORQUE_CMD_ID and not msg.is_extended_id
                and not msg.is_remote_frame and not msg.is_error_frame and dev.running):
            # a torque command while the drivers run: checks, step and answer in one compiled call (as `_period`)
            got = dev.period_compiled(self.plant, self.dt, bytes(msg.data), now)  # type: ignore[attr-defined]
            if got is not None:
                self._answer_stepped(*got)
            return dev.running
        done = self.handle(msg, now)
        started = dev.running and not was_running
        if done:
            if self._compiled:  # (the native twin: one period per command set, an answer while running)
                if dev.running:
                    self._step_and_answer(1, None)
            else:
                if dev.running and dev.lockstep_step():
                    self.advance(1)
                if dev.running or dev.sync_driven:
                    self.send_feedback()
        elif started:
            # the state at t = 0, for the controller's first cycle; not when the frame that started
            # the plant was itself a complete command (a drive without an enable, such as the C620),
            # whose step's feedback has just gone out: a second frame would look like the next step
            self.send_feedback()
        if started:
            dev.send_status()
        return dev.running

    def fault_to_zero_s(self, name: str) -> float | None:
        """Seconds from the timed fault `name` until the drivers produced zero torque for good (they did
        not produce any afterwards); None if it never fired or torque is still produced."""
        fired = dict(self.fault_log).get(name)
        if fired is None or self.zero_since is None:
            return None
        return max(self.zero_since - fired, 0.0)

    def stats_line(self) -> str:
        d = self.devices.stats()
        return (f"{self.steps} plant steps, {self.frames_sent} frames sent, {d['rx_rejected']} rejected, "
                f"{d['watchdog_trips']} watchdog trip(s)")
