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

import math
import time
from typing import Any, ClassVar, Sequence

import numpy as np

from mwov_hil.drives.base import DriveConfigError, DriveError, DriveSystem, WheelHealth
from mwov_hil.drives import native_rx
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
from mwov_hil.protocol.codec import _field as field_of, frame_builders
from mwov_hil.protocol.dbc import DBC_PATH

_FB_CMD_TIMEOUT, _FB_FAULT = int(FeedbackStatus.CMD_TIMEOUT), int(FeedbackStatus.FAULT)
_FB_BAD = _FB_CMD_TIMEOUT | _FB_FAULT
_OK = WheelHealth.OK

_STATUS_FLAGS: tuple[FeedbackStatus, ...] = tuple(FeedbackStatus(i) for i in range(16))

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
        self._rx: Any = None  # the compiled feedback step (drives/native_rx.py), None: the Python path only
        self._rx_arrays_fresh: bool = False  # its arrays hold the newest receive state (or the same as the objects)
        self._rx_objects_fresh: bool = True  # the Python objects (decoder, unwrappers, filters) do
        self._rx_setup()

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
        self.credit_freeze(cycle)  # (real time: a whole-host freeze before this poll; nothing in lockstep)
        if not frames:
            return 0
        if self._rx is None:
            return self._poll_python(frames, cycle, True)
        if not self._rx_arrays_fresh:
            self._rx_to_arrays()
        n = len(frames)
        try:
            if n == 4:  # (a cycle's four feedback frames: one call)
                (a, da), (b, db), (c, dc), (d, dd) = frames
                r = self._rx(4, a, b, c, d, da, db, dc, dd, self._rx_si, self._rx_sf, cycle, self._rx_table)
                if r & 15 == 15:
                    self._rx_objects_fresh = False
                    self._rx_taken(r >> 4 & 15, cycle, 4)
                    return 4
            else:
                r = 0
        except (TypeError, OverflowError):  # an ID or data of other types than the kernel's: the Python path
            return self._poll_python(frames, cycle, True)
        return self._poll_fused(frames, cycle, r if n == 4 else -1)

    def _freeze_credited(self, extra: int) -> None:
        """`credit_freeze` (drives/base.py; the native frame carries no time) moved the filters' last cycles back:
        the fused step's copy of the same state too, whichever of the two is current."""
        if self._rx is not None:
            si = self._rx_si
            for k in range(4):
                si[16 * k + native_rx.I_PCYCLE] -= extra

    def _poll_fused(self, frames: list[tuple[int, bytes]], cycle: int, first: int) -> int:
        """The compiled feedback step (drives/native_rx.py) on the cycle's frames, four at a time; the frames it
        leaves (other IDs; from the first feedback frame it is not sure of on, everything) go to the Python path.
        `first`: the kernel's answer for the first four frames, if asked already (else -1)."""
        si, sf, rx, table = self._rx_si, self._rx_sf, self._rx, self._rx_table
        n = len(frames)
        left: list[tuple[int, bytes]] = []
        touched = False  # a feedback frame is left: the Python path needs the state in its objects
        got = 0
        for at in range(0, n, 4):
            chunk = frames[at:at + 4]
            m = len(chunk)
            if touched:
                left += chunk
                continue
            if at == 0 and first >= 0:
                r = first
            else:
                (a, da), (b, db), (c, dc), (d, dd) = chunk + [(0, b"")] * (4 - m)
                try:
                    r = rx(m, a, b, c, d, da, db, dc, dd, si, sf, cycle, table)
                except (TypeError, OverflowError):  # (an ID or data of other types: the Python path)
                    left += chunk
                    touched = True
                    continue
            taken = r & 15
            if taken:
                t = bin(taken).count("1")
                got += t
                self._rx_objects_fresh = False
                self._rx_taken(r >> 4 & 15, cycle, t)
            if taken != (1 << m) - 1:
                left += [f for j, f in enumerate(chunk) if not taken >> j & 1]
            touched = touched or bool(r & 256)
        return got + (self._poll_python(left, cycle, touched) if left else 0)

    def _rx_taken(self, nodes: int, cycle: int, t: int) -> None:
        """The fused step took `t` frames of the nodes in the bit set `nodes`: their samples into the wheels, as
        accept_sample, update and _judge do on the Python path."""
        c = self.decoder.counters
        c.received += t
        c.accepted += t
        sfv, siv, flags, fb, status, ok = self._rx_sfv, self._rx_siv, _STATUS_FLAGS, self.fb_status, self.status, \
            self._st_ok
        now = self.clock()
        nan = math.nan
        for k, i, w in self._rx_wheels:
            if not nodes >> k & 1:
                continue
            f = 8 * k
            w.angle_rad, w.velocity_rad_s = sfv[f + 2], sfv[f + 3]
            w.torque_nm = w.temperature_c = nan
            b = 16 * k
            w.counter = siv[b + 8]
            w.last_cycle = cycle
            w.stamp_s = now
            w.fresh = True
            w.samples += 1
            code = siv[b + 7]
            fb[i] = flags[code]
            st = status[i]
            if not code & _FB_BAD and st is not None and st is ok[i][0]:
                # _judge's answer for an enabled driver whose feedback reports no fault (its last branch
                # taken, checked for the heartbeat object once, where it came)
                w.health, w.detail, w.code = _OK, "", code | ok[i][1]
            else:
                self._judge(i)

    def _poll_python(self, frames: list[tuple[int, bytes]], cycle: int, feedback: bool) -> int:
        """The reference path (and the only one without numba): FrameDecoder, AngleUnwrapper, Plausibility.
        `feedback`: the frames may hold feedback frames (their state must be in the Python objects)."""
        if feedback and self._rx is not None:
            if not self._rx_objects_fresh:
                self._rx_to_python()
            self._rx_arrays_fresh = False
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
                # (for the fused step's _judge: this heartbeat says enabled, and the fault bits of its code)
                self._st_ok[i] = (m if int(m.state) == DriverState.ENABLED else None, int(m.faults) << 8)
                self.heartbeats[i] += 1
                self.heartbeat_at[i] = self.clock()
                self.heartbeat_cycle[i] = cycle
                self._judge(i)
        return n

    # -- the fused step's state: the Python objects' (E2EChecker, AngleUnwrapper, Plausibility), in arrays --------
    def _rx_setup(self) -> None:
        """The compiled feedback step, where numba is and the DBC's WheelFeedback is what it is written for."""
        self._rx = None
        self._rx_arrays_fresh = False
        self._rx_objects_fresh = True
        self._rx_si: np.ndarray = np.empty(0, dtype=np.int64)
        self._rx_sf: np.ndarray = np.empty(0)
        self._rx_siv: memoryview = self._rx_si.data
        self._rx_sfv: memoryview = self._rx_sf.data
        self._rx_wheel_of: list[int] = []
        self._rx_wheels: tuple[tuple[int, int, Any], ...] = ()
        self._st_ok: list[tuple[DriverStatus | None, int]] = [(None, 0)] * 4
        self._rx_table: np.ndarray = native_rx.TABLE
        if not native_rx.HAVE_COMPILED:
            return
        table = frame_builders()
        si = np.full(native_rx.N_I, -1, dtype=np.int64)
        sf = np.zeros(native_rx.N_F)
        for k in range(4):
            fl = table[WHEEL_FEEDBACK_IDS[k]][0]
            sa, ma, ga = field_of(fl, "Angle")
            sw, mw, gw = field_of(fl, "Velocity")
            ss, ms, _ = field_of(fl, "Status")
            un = self.unwrap[self._wheel_of_node[k + 1]]
            if (WHEEL_FEEDBACK_IDS[k] != native_rx.FEEDBACK_BASE + k or fl.signal("Angle").scale != un.lsb_rad
                    or un._span != ma + 1 or sa != 0 or fl.dlc > 8):
                return  # another layout than the kernel's: the Python path only
            b = 16 * k
            si[b + native_rx.I_DLC], si[b + native_rx.I_CSHIFT] = fl.dlc, fl.counter_shift
            si[b + native_rx.I_SA], si[b + native_rx.I_MA], si[b + native_rx.I_GA] = sa, ma, ga
            si[b + native_rx.I_SW], si[b + native_rx.I_MW] = sw, mw
            si[native_rx.I_GW + k], si[native_rx.I_SS + k], si[native_rx.I_MS + k] = gw, ss, ms
            si[native_rx.I_SPAN + k] = un._span
            f = 8 * k
            sf[f + native_rx.F_KA], sf[f + native_rx.F_KW] = fl.signal("Angle").scale, fl.signal("Velocity").scale
            sf[f + native_rx.F_LSB] = un.lsb_rad
        self._rx_si, self._rx_sf = si, sf
        self._rx_siv, self._rx_sfv = si.data, sf.data  # (memoryviews: indexing gives Python ints and floats)
        self._rx_wheel_of = [self._wheel_of_node[k + 1] for k in range(4)]
        self._rx_wheels = tuple((k, self._rx_wheel_of[k], self.wheels[self._rx_wheel_of[k]]) for k in range(4))
        self._rx_table = native_rx.TABLE
        self._rx = native_rx.compiled_step()

    def _rx_to_arrays(self) -> None:
        """The Python objects' state into the fused step's arrays."""
        si, sf, e2e = self._rx_si, self._rx_sf, self.decoder.e2e
        last, rej = e2e._last, e2e._rejected
        sign = self.wheel_map.sign
        for k in range(4):
            cid, i, b, f = WHEEL_FEEDBACK_IDS[k], self._rx_wheel_of[k], 16 * k, 8 * k
            un, p = self.unwrap[i], self.plausible[i]
            si[b + native_rx.I_LAST] = last.get(cid, -1)
            si[b + native_rx.I_REJ] = rej.get(cid, -1)
            si[b + native_rx.I_ULAST] = -1 if un._last is None else un._last
            si[b + native_rx.I_UTOTAL] = un._total
            # (a filter with no sample, or judging by measurement windows, is the Python path's)
            si[b + native_rx.I_PHAS] = int(p._cycle is not None and p._earliest_s is None)
            si[b + native_rx.I_PCYCLE] = p._cycle or 0
            si[b + native_rx.I_PRUN] = p._run
            sf[f + native_rx.F_PANGLE], sf[f + native_rx.F_PVEL] = p._angle, p._velocity
            sf[f + native_rx.F_SIGN] = sign[i]
            sf[native_rx.F_DT + 4 * k], sf[native_rx.F_MAXS + 4 * k] = p.dt, p.max_speed_rad_s
            sf[native_rx.F_MAXA + 4 * k] = p.max_accel_rad_s2
        self._rx_arrays_fresh = self._rx_objects_fresh = True

    def _rx_to_python(self) -> None:
        """The fused step's arrays back into the Python objects (before the Python path touches them)."""
        siv, sfv, e2e = self._rx_siv, self._rx_sfv, self.decoder.e2e
        last, rej = e2e._last, e2e._rejected
        for k in range(4):
            cid, i, b, f = WHEEL_FEEDBACK_IDS[k], self._rx_wheel_of[k], 16 * k, 8 * k
            un, p = self.unwrap[i], self.plausible[i]
            if siv[b + native_rx.I_LAST] >= 0:
                last[cid] = siv[b + native_rx.I_LAST]
            if siv[b + native_rx.I_REJ] >= 0:
                rej[cid] = siv[b + native_rx.I_REJ]
            else:
                rej.pop(cid, None)
            if siv[b + native_rx.I_ULAST] >= 0:
                un._last, un._total = siv[b + native_rx.I_ULAST], siv[b + native_rx.I_UTOTAL]
            if siv[b + native_rx.I_PHAS]:
                p._cycle, p._run = siv[b + native_rx.I_PCYCLE], siv[b + native_rx.I_PRUN]
                p._angle, p._velocity = sfv[f + native_rx.F_PANGLE], sfv[f + native_rx.F_PVEL]
        self._rx_objects_fresh = True

    def rx_state_to_python(self) -> None:
        """Bring the decoder's, unwrappers' and filters' objects up to date (the fused step keeps their state in
        arrays while it runs): for whoever reads or changes them other than through `poll`."""
        if self._rx is not None and not self._rx_objects_fresh:
            self._rx_to_python()
        self._rx_arrays_fresh = False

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
        hb = self.heartbeat_at
        if now - min(hb[0], hb[1], hb[2], hb[3]) <= live:
            return self.wheels  # (every heartbeat recent: the loop below would change nothing; this runs every cycle)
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
        self.rx_state_to_python()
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
