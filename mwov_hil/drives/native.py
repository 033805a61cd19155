"""The native drive: the project's own protocol (firmware_proto/mwov.dbc), host side.

Frames: one WheelTorqueCmd (0x100) for all four wheels per period; WheelFeedback 0x201..0x204 per
period (24-bit wrapped angle, speed, 4-bit status, counter, CRC-8); DriverStatus 0x701..0x704
heartbeats at 10 Hz (state, fault bits, protocol version); HostCommand 0x010 (enable, disable,
e-stop, clear faults). Every frame carries a rolling counter and a CRC-8 (E2E profile: CRC over ID +
payload, counter window), checked by `FrameDecoder`.

Lifecycle: configure = wait for the four heartbeats and check their protocol version (refuse a
mismatch: firmware built from another DBC); activate = CLEAR_FAULTS if any driver is in FAULT, then
ENABLE (retried every 250 ms), feeding the drivers' command watchdog with zero torque meanwhile (not
in lockstep, where every command advances the plant), until all four report ENABLED; deactivate =
zero torque and DISABLE, twice, with a short wait between to catch the last heartbeats.

Health: the feedback's status bits (1 kHz) first, because a heartbeat announcing a fault can be lost
(a pulled cable); then the newest heartbeat's state; then liveness (no heartbeat for `liveness_s`).
The native protocol is at the wheel: gear ratio 1; ids are the DBC's nodes 1..4 in any order.
"""

from __future__ import annotations

import time
from typing import Any, ClassVar, Sequence

from mwov_hil.drives.base import DriveConfigError, DriveError, DriveSystem, WheelHealth
from mwov_hil.drives.config import DriveConfig, DriveOption, WheelMap, parse_bool, positive
from mwov_hil.drives.streams import Stream
from mwov_hil.model.sensing import Sensing
from mwov_hil.protocol import (
    DRIVER_STATUS_IDS,
    HOST_COMMAND_ID,
    PROTOCOL_VERSION,
    WHEEL_FEEDBACK_IDS,
    WHEEL_TORQUE_CMD_ID,
    AngleUnwrapper,
    ClampStats,
    Command,
    DriverFault,
    DriverState,
    DriverStatus,
    FeedbackStatus,
    FrameDecoder,
    HostCommand,
    RollingCounter,
    WheelFeedback,
    encode_host_command,
    torque_command_encoder,
)
from mwov_hil.protocol.busload import ScheduledMessage, steady_schedule
from mwov_hil.protocol.dbc import DBC_PATH

_FB_CMD_TIMEOUT, _FB_FAULT = int(FeedbackStatus.CMD_TIMEOUT), int(FeedbackStatus.FAULT)

ALL_NODES = 0xF
ENABLE_RETRY_S = 0.25
STARTUP_SETTLE_S = 0.1  # the loopback backlog (256 frames, ~60 ms of four drivers) is flushed well within this


class NativeDrive(DriveSystem):
    name = "native"
    summary = "the project's own protocol (firmware_proto/mwov.dbc): one torque frame, CRC-8 + counter"
    e2e = ("every frame carries a 4-bit rolling counter and a CRC-8 over ID + payload: corrupt, stale, "
           "repeated and reordered frames are rejected and counted; lost frames are counted from counter gaps")
    DEFAULT_WHEELS: ClassVar[WheelMap] = WheelMap(ids=(1, 2, 3, 4))
    dbc_path = str(DBC_PATH)
    e2e_checked = True
    OPTIONS = (
        DriveOption("check_protocol", True, "refuse drivers that report another protocol version", parse_bool),
        DriveOption("liveness_s", 0.5, "a driver with no heartbeat for this long is lost (s)", float, positive),
    )

    def __init__(self, *a: Any, **k: Any) -> None:
        super().__init__(*a, **k)
        m = self.wheel_map
        self._wheel_of_node = {n: i for i, n in enumerate(m.ids)}
        self._slot = [m.ids[i] - 1 for i in range(4)]  # wheel i's torque goes in slot node-1 of the frame
        self.decoder = FrameDecoder(set(WHEEL_FEEDBACK_IDS) | set(DRIVER_STATUS_IDS))
        self.rejected_at_startup = 0  # see _settle
        self.unwrap = [AngleUnwrapper() for _ in range(4)]
        self.status: list[DriverStatus | None] = [None] * 4
        self.fb_status = [FeedbackStatus(0)] * 4
        self.heartbeat_at = [0.0] * 4
        self.heartbeat_cycle = [0] * 4  # the control cycle in which each driver's newest heartbeat came
        self.heartbeats = [0] * 4
        self.cmd_counter = RollingCounter()
        self.host_counter = RollingCounter()
        self.clamp = ClampStats()
        self._encode_torque = torque_command_encoder(self.clamp)  # encode_torque_command's bytes, specialised
        self.enabled_sent = False
        self._deactivated = False
        self._cycle = 0

    @classmethod
    def validate(cls, config: DriveConfig) -> None:
        super().validate(config)
        w = config.wheels
        if sorted(w.ids) != [1, 2, 3, 4]:
            raise DriveConfigError(f"native drive ids must be the DBC's nodes 1..4 (in any order), got {list(w.ids)}")
        if any(r != 1.0 for r in w.gear_ratio):
            raise DriveConfigError("the native protocol is at the wheel (mwov.dbc): gear_ratio must be 1")
        if w.torque_constant_nm_per_a is not None:
            raise DriveConfigError("the native protocol commands torque, not current: no torque constant")

    @classmethod
    def sensing(cls, config: DriveConfig) -> Sensing:
        return Sensing.native()

    @classmethod
    def schedule(cls, config: DriveConfig, rate_hz: float) -> tuple[ScheduledMessage, ...]:
        return steady_schedule()

    def identity(self, wheel: int) -> dict[str, Any]:
        st = self.status[wheel]
        if st is None:
            return {"firmware": None, "errors": None}
        return {"firmware": f"protocol 0x{st.protocol_version:04X}", "errors": str(st.faults) if st.faults else "none"}

    def rx_streams(self) -> list[Stream]:
        """WheelFeedback 0x200 + node every period, DriverStatus 0x700 + node at 10 Hz (the DBC's nodes)."""
        ids = self.wheel_map.ids
        return ([Stream(WHEEL_FEEDBACK_IDS[n - 1], i, f"WheelFeedback{n}") for i, n in enumerate(ids)]
                + [Stream(DRIVER_STATUS_IDS[n - 1], i, f"DriverStatus{n}", "heartbeat") for i, n in enumerate(ids)])

    # -- frames -----------------------------------------------------------------------------------
    def _send_host(self, command: Command) -> None:
        assert self.io is not None
        self.io.send(HOST_COMMAND_ID, encode_host_command(HostCommand(command, ALL_NODES, self.host_counter.next())))

    def write(self, torques_nm: Sequence[float]) -> None:
        assert self.io is not None
        t = [0.0] * 4
        sign, slot = self.wheel_map.sign, self._slot
        t[slot[0]] = sign[0] * torques_nm[0]
        t[slot[1]] = sign[1] * torques_nm[1]
        t[slot[2]] = sign[2] * torques_nm[2]
        t[slot[3]] = sign[3] * torques_nm[3]
        c = self.cmd_counter.next()
        self.io.send(WHEEL_TORQUE_CMD_ID, self._encode_torque(t[0], t[1], t[2], t[3], c))
        self.last_cmd_counter = c

    def poll(self, timeout_s: float, cycle: int) -> int:
        assert self.io is not None
        self._cycle = cycle
        frames = self.io.recv_frames(timeout_s)  # (CAN ID, data) pairs: no Message built where the bus can help it
        if not frames:
            return 0
        n = 0
        sign, wheel_of = self.wheel_map.sign, self._wheel_of_node
        for m in self.decoder.decode_pairs(frames):  # the cycle's frames in one call (FrameDecoder.decode's checks)
            if m is None:
                continue
            n += 1
            if isinstance(m, WheelFeedback):
                i = wheel_of[m.node]
                s = sign[i]
                un = self.unwrap[i]
                angle = s * un.peek(m.angle_rad)
                if self.accept_sample(i, angle, s * m.velocity_rad_s, cycle, counter=m.counter):
                    un.update(m.angle_rad)  # the unwrapper stays on the last good sample otherwise
                    self.fb_status[i] = m.status
                    self._judge(i)
            elif isinstance(m, DriverStatus):
                i = wheel_of[m.node]
                self.status[i] = m
                self.heartbeats[i] += 1
                self.heartbeat_at[i] = self.clock()
                self.heartbeat_cycle[i] = cycle
                self._judge(i)
        return n

    # -- health ----------------------------------------------------------------------------------
    def _judge(self, i: int) -> None:
        w, st, fb = self.wheels[i], self.status[i], self.fb_status[i]
        f = int(fb)  # on ints: enum.Flag's & costs microseconds, and this runs for every feedback frame
        if f & _FB_CMD_TIMEOUT:
            w.health, w.detail = WheelHealth.CMD_TIMEOUT, "reports command timeout in its feedback"
        elif f & _FB_FAULT:
            w.health, w.detail = WheelHealth.FAULT, "reports a fault in its feedback"
        elif st is None:
            w.health, w.detail = WheelHealth.LOST, "silent"
        elif int(st.state) == DriverState.ENABLED:
            w.health, w.detail = WheelHealth.OK, ""
        elif int(st.state) == DriverState.FAULT:
            w.health, w.detail = WheelHealth.FAULT, self._fault_text(st)
        else:
            faults = self._fault_text(st) if int(st.faults) else ""
            w.health, w.detail = WheelHealth.INACTIVE, self._state_name(st) + (f": {faults}" if faults else "")
        w.code = f if st is None else f | (int(st.faults) << 8)

    @staticmethod
    def _state_name(st: DriverStatus) -> str:
        try:
            return DriverState(int(st.state)).name.lower()
        except ValueError:
            return f"state {int(st.state)}"

    @staticmethod
    def _fault_text(st: DriverStatus) -> str:
        bits = DriverFault(int(st.faults))
        return ", ".join((b.name or "").lower() for b in DriverFault if b in bits) or "fault"

    def read(self, cycle: int) -> Sequence[Any]:
        now = self.clock()
        live = self.cfg.opt("liveness_s")
        for i, w in enumerate(self.wheels):
            # lockstep: lost only when missing in plant time too (a 0.6 s host stall fault-stopped the 1-hour soak)
            # (the wall-clock test first: it is the cheap one, and this runs every cycle)
            if (self.status[i] is not None and now - self.heartbeat_at[i] > live and w.health != WheelHealth.LOST
                    and self.heartbeat_missing(i, self.heartbeat_at[i], now, cycle, live, self.heartbeat_cycle[i])):
                w.health, w.detail = WheelHealth.LOST, f"no heartbeat for {now - self.heartbeat_at[i]:.2f} s"
        return self.wheels

    # -- lifecycle -------------------------------------------------------------------------------
    def configure(self, timeout_s: float) -> None:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end and any(s is None for s in self.status):
            self.check_interrupt("waiting for the drivers")
            self.poll(0.02, 0)
        silent = [self.wheel_map.ids[i] for i in range(4) if self.status[i] is None]
        if silent:
            raise DriveError(f"no heartbeat from driver(s) {', '.join(map(str, silent))} within {timeout_s:g} s "
                             "on the bus; is the emulator or the robot powered and connected?")
        if self.cfg.opt("check_protocol"):
            wrong = [(self.wheel_map.ids[i], s.protocol_version) for i, s in enumerate(self.status)
                     if s is not None and s.protocol_version != PROTOCOL_VERSION]
            if wrong:
                desc = ", ".join(f"driver {n} reports 0x{v:04X}" for n, v in wrong)
                raise DriveError(f"protocol version mismatch: {desc}, this host speaks 0x{PROTOCOL_VERSION:04X} "
                                 "(firmware built from another DBC); refusing to run", exit_code=2)
        self._settle()
        self.on_event("info", "all four drivers present, protocol 0x%04X" % PROTOCOL_VERSION)
        self.lifecycle = "inactive"

    def _settle(self) -> None:
        """Read off what the drivers sent before this host was listening, then restart the E2E check.

        Drivers send whether or not anyone reads. Frames queued meanwhile overflow the host's receive
        queue (SocketCAN's rcvbuf; the loopback bus's per-receiver backlog), so the first frames read
        are old and followed by a gap of any length: their 4-bit counters jump by a random amount
        mod 16 and are judged stale or out of order. Those are start-up artefacts, not bus faults.
        The counters stay cumulative (an injected fault is counted whenever it happens);
        `rejected_at_startup` says how many of the rejections came before the run could begin.
        """
        end = time.monotonic() + STARTUP_SETTLE_S
        while time.monotonic() < end:
            self.poll(0.005, 0)
        self.rejected_at_startup = self.decoder.counters.rejected
        self.decoder.e2e.reset()  # the next frame of each ID starts a sequence

    def activate(self, timeout_s: float) -> None:
        if any(s is not None and int(s.state) == DriverState.FAULT for s in self.status):
            self._send_host(Command.CLEAR_FAULTS)
        self._send_host(Command.ENABLE)
        self.enabled_sent = True
        self._deactivated = False
        clock = time.monotonic
        end = clock() + timeout_s
        next_retry = clock() + ENABLE_RETRY_S
        enabled = self._all_enabled
        while clock() < end and not enabled():
            self.check_interrupt("enabling the drivers")
            # Real time: feed the drivers' command watchdog with zero torque while they enable.
            # Lockstep: every command advances the plant one period, so send none until the run.
            self.poll(0.0 if not self.lockstep else 0.005, 0)
            if not self.lockstep:
                self.write([0.0, 0.0, 0.0, 0.0])
                time.sleep(self.dt)
            if clock() > next_retry:  # a lost ENABLE frame is retried
                self._send_host(Command.ENABLE)
                next_retry = clock() + ENABLE_RETRY_S
        if not enabled():
            states = ", ".join(f"{self.wheel_map.ids[i]}: {'silent' if s is None else self._state_name(s)}"
                               for i, s in enumerate(self.status))
            raise DriveError(f"drivers did not enable within {timeout_s:g} s ({states})")
        for i in range(4):
            self._judge(i)
        self.lifecycle = "active"
        self.on_event("info", "drivers enabled")

    def _all_enabled(self) -> bool:
        return all(s is not None and int(s.state) == DriverState.ENABLED for s in self.status)

    def deactivate(self) -> None:
        if self._deactivated or self.io is None:
            return
        self._deactivated = True
        zero = [0.0, 0.0, 0.0, 0.0]
        for attempt in (1, 2):  # a failure in the full sequence (MemoryError, a dead bus): once more, minimal
            try:
                self.write(zero)
                if self.enabled_sent:
                    self._send_host(Command.DISABLE)
                    if attempt == 1:
                        end = time.monotonic() + 0.15  # give the drivers a moment, and catch their last heartbeat
                        while time.monotonic() < end:
                            self.poll(0.01, self._cycle)
                        self.write(zero)
                        self._send_host(Command.DISABLE)
                break
            except Exception as e:  # the bus may be gone; nothing more we can do but say so
                try:
                    self.on_event("error", f"shutdown: could not send zero torque / disable: {type(e).__name__}: {e}")
                except Exception:
                    pass
        self.lifecycle = "inactive"

    def extra_counters(self) -> dict[str, Any]:
        d = self.decoder.counters
        return {
            "frames_rejected": d.rejected,
            "rejected_at_startup": self.rejected_at_startup,
            "rejected_by": {"bad CRC": d.bad_crc, "stale": d.stale, "out of order": d.out_of_order,
                            "wrong DLC": d.wrong_dlc, "unknown ID": d.unknown_id},
            "frames_lost": d.skipped,  # inferred from counter gaps
            "decoder": d.as_dict(),
            "heartbeats": list(self.heartbeats),
            "clamped": self.clamp.total_clamped,
        }
