"""DJI RoboMaster C620 ESC + M3508 motor, host side (registry name "dji-c620").

The wire and its units are in `codec.py`, the rotor unwrap in `unwrap.py`, the current limits in
`limits.py`, the options in `options.py`.

Lifecycle. The C620 has no enable, no state machine and no documented command timeout (audit M-D4):
- configure: wait for feedback from the four mapped ESC IDs (and name any unmapped ESC ID that
  answers instead: an ESC whose ID is set differently); measure their feedback rate;
- activate: nothing to send. The wheels are OK when their feedback is present and the limits allow;
  the ESCs produce current from the first write;
- deactivate: zero current in every group frame until the ESCs' own feedback reports zero current
  (at least three frames, at most shutdown_confirm_s): the ESC keeps its last set-point, and nothing
  but the host stops it, so after a pulled cable the zeros must still be going out when it is back.

Health (the frame has no status byte): LOST when an ESC's feedback is absent for `liveness_s`
(Taproot's 100 ms disconnect timeout [D4]); then all four currents are sent as zero, whatever the
controller asks, until feedback returns. FAULT for an over-temperature stop or (option) an
ambiguous turn count. The current limits are the host's: the C620's range (peak_current_a), an I²t
fold-back to the motor's continuous current, and a temperature derate (`CurrentLimiter`).
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any, ClassVar, Sequence

from mwov_hil.drives.base import DriveConfigError, DriveError, DriveSystem, WheelHealth, WheelState
from mwov_hil.drives.config import DriveConfig, WheelMap
from mwov_hil.drives.confirm import await_replies
from mwov_hil.drives.dji_c620.codec import (CMD_ID_1_4, CMD_ID_5_8, ESC_IDS, FEEDBACK_BASE, M3508_GEAR_RATIO,
                                            M3508_KT_ROTOR_NM_PER_A, RAD_S_PER_RPM, RAW_PER_A, ROTOR_COUNTS, WheelScale,
                                            decode_feedback, encode_currents, group_of)
from mwov_hil.drives.dji_c620.limits import CurrentLimiter
from mwov_hil.drives.dji_c620.options import OPTIONS as DJI_C620_OPTIONS
from mwov_hil.drives.dji_c620.unwrap import AMBIGUOUS, EXACT, INCONSISTENT, UNDECIDED, RotorUnwrap, UnwrapStep
from mwov_hil.model.sensing import Sensing
from mwov_hil.protocol.busload import ScheduledMessage

ZERO_CONFIRM_A = 0.2  # a feedback current this close to 0 confirms a zero set-point (assumed sensor noise)

# host-side code bits in WheelState.code (the C620 has no status word of its own)
CODE_FOLDED = 1  # I²t fold-back active
CODE_DERATED = 2  # temperature derate active
CODE_OVER_TEMP = 4  # over-temperature stop
CODE_UNWRAP = 8  # a turn count was ambiguous since activation


class DjiC620Drive(DriveSystem):
    """Four C620 ESCs driving M3508 motors (the wire and the model: codec.py).

    :raises DriveConfigError: ESC IDs outside 1..8, no torque constant, limits that contradict.
    """

    name = "dji-c620"
    summary = ("DJI RoboMaster C620 + M3508: 0x200/0x1FF group current frames, 1 kHz feedback; "
               "no enable, no counter, no CRC")
    e2e = ("no counter and no CRC beyond CAN's own: staleness is judged from arrival time only (a wheel "
           "whose feedback is absent for liveness_s is LOST and all currents go to zero); a duplicated, "
           "replayed or delayed frame cannot be told from a new one (frames_lost is None); a corrupt "
           "payload that passes CAN's CRC is caught only where angle and speed disagree (the unwrap's "
           "bound) or the plausibility filter")
    DEFAULT_WHEELS: ClassVar[WheelMap] = WheelMap(ids=(1, 2, 3, 4), gear_ratio=(M3508_GEAR_RATIO,) * 4,
                                                  torque_constant_nm_per_a=(M3508_KT_ROTOR_NM_PER_A,) * 4)
    OPTIONS = DJI_C620_OPTIONS

    def __init__(self, *a: Any, **k: Any) -> None:
        super().__init__(*a, **k)
        m, o = self.wheel_map, self.cfg.options
        kt = m.torque_constant_nm_per_a
        assert kt is not None  # validate() refuses None
        self.scale = [WheelScale.of(m.gear_ratio[i], kt[i], o["efficiency"]) for i in range(4)]
        self._wheel_of_esc = m.wheel_of()
        self._slots = [group_of(n) for n in m.ids]
        self.groups = sorted({g for g, _ in self._slots}, reverse=True)  # 0x200 first
        period = 1.0 / o["feedback_rate_hz"]
        self.feedback_period_s = period
        self.sample_interval_cycles = max(1, math.ceil(period / self.dt - 1e-9))
        jitter = 0.0 if self.lockstep else o["stamp_jitter_ms"] / 1000.0
        self.unwrap = []
        for i in range(4):
            accel_rpm_s = o["max_wheel_accel_rad_s2"] * m.gear_ratio[i] / RAD_S_PER_RPM
            self.unwrap.append(RotorUnwrap(jitter, accel_rpm_s, self.dt if self.lockstep else period))
        self.limiter = [CurrentLimiter(o["peak_current_a"], o["continuous_current_a"], o["i2t_time_constant_s"],
                                       o["temp_derate_c"], o["temp_stop_c"]) for _ in range(4)]
        # lockstep: the emulated ESCs send their idle feedback at the emulator's status rate (10 Hz) until
        # the first command, and the plant waits for the host; judge presence over at least 0.5 s there
        self.liveness_s = max(o["liveness_s"], 0.5) if self.lockstep else o["liveness_s"]
        self._raw_peak = int(o["peak_current_a"] * RAW_PER_A)
        self.rx_at: list[float | None] = [None] * 4  # host receive time of the newest frame
        self.rx_count = [0] * 4
        self._first_stamp: list[float | None] = [None] * 4
        self._last_stamp: list[float | None] = [None] * 4
        self._stamp_src: list[str | None] = [None] * 4
        self._lock_t = [0.0] * 4
        self._temps: list[list[float]] = [[] for _ in range(4)]
        self._pending: list[tuple[UnwrapStep, int, int, int, int, float | None] | None] = [None] * 4
        self._n_since = [0] * 4  # frames received per ESC since its last committed sample
        self._inconsistent_run = [0] * 4
        self._implausible_run = [0] * 4
        self._unwrap_fault = [False] * 4
        self.current_raw = [0] * 4  # last set-point sent per wheel (ESC sign)
        self.unmapped: dict[int, int] = {}
        self.rejected = {"wrong DLC": 0, "angle out of range": 0, "unknown ID": 0, "unmapped ESC": 0,
                         "angle/speed inconsistent": 0}
        self.unwrap_counts = {"long_gap_exact": 0, "undecided": 0, "resolved_by_sequence": 0,
                              "resolved_by_stamps": 0, "ambiguous": 0, "inconsistent": 0, "clock_conflicts": 0,
                              "stamps_bunched": 0}
        self.max_gap_s = 0.0
        self.gaps = 0  # arrivals later than 1.5 feedback periods
        self.clamped = 0
        self.non_finite = 0
        self.limited_cycles = [0] * 4
        self.zeroed_lost_cycles = 0
        self.over_temp_stops = 0
        self._deactivated = False
        self._cycle = 0
        self._fb_current: list[int | None] = [None] * 4  # newest feedback current per wheel (raw)
        self.shutdown_confirmed: bool | None = None
        self.shutdown_frames = 0

    # -- declared parameters ------------------------------------------------------------------
    @classmethod
    def validate(cls, config: DriveConfig) -> None:
        super().validate(config)
        w, o = config.wheels, config.options
        bad = [n for n in w.ids if n not in ESC_IDS]
        if bad:
            raise DriveConfigError(f"dji-c620 ESC IDs must be 1..8 (0x200 carries 1-4, 0x1FF 5-8), got {list(w.ids)}")
        if w.torque_constant_nm_per_a is None:
            raise DriveConfigError("dji-c620 is commanded in current: it needs torque_constant_nm_per_a "
                                   "(the rotor's Kt, N*m/A; the M3508's is 0.3 / (3591/187) = 0.01562)")
        if o.get("continuous_current_a", 10.0) > o.get("peak_current_a", 20.0):
            raise DriveConfigError(f"dji-c620 continuous_current_a ({o['continuous_current_a']:g} A) must not "
                                   f"exceed peak_current_a ({o['peak_current_a']:g} A)")
        if not o.get("temp_derate_c", 70.0) < o.get("temp_stop_c", 85.0):
            raise DriveConfigError(f"dji-c620 temp_derate_c ({o['temp_derate_c']:g} °C) must be below "
                                   f"temp_stop_c ({o['temp_stop_c']:g} °C)")

    @classmethod
    def sensing(cls, config: DriveConfig) -> Sensing:
        """The C620's quantisation at the wheel: angle 2*pi/8192/gear rad (one rotor count), speed
        2*pi/60/gear rad/s (one rotor rpm), torque one current LSB (20/16384 A * kt * gear * efficiency),
        torque range +-peak_current_a. Wheels with different ratios: the coarsest LSBs.

        Lockstep tolerance: the emulated C620 rounds the rotor angle, rpm and current to the nearest
        count with the same expression as model/sensing.quantise (round(x / lsb), LSB computed alike),
        and the host's conversions are exact multiples of the LSB, so a lockstep run sees the values a
        simulation with this Sensing sees; they can differ only where x / lsb lies within float
        rounding (~1e-16 relative) of a half count, by one LSB. So every measured angle, speed and
        every torque agrees with sim to one LSB of this Sensing, and the runs to the effect of such
        one-LSB flips (tests/test_drive_dji.py measures them; bench/dji_c620.py prints them).
        The host's I²t and temperature limits are not modelled by sim: runs that reach them differ.
        """
        w, o = config.wheels, config.options
        kt = w.torque_constant_nm_per_a or (M3508_KT_ROTOR_NM_PER_A,) * 4
        eff = o.get("efficiency", 1.0)
        peak = o.get("peak_current_a", 20.0)
        sc = [WheelScale.of(w.gear_ratio[i], kt[i], eff) for i in range(4)]
        a = max(s.angle_lsb_rad for s in sc)
        v = max(s.speed_lsb_rad_s for s in sc)
        t = max(s.torque_lsb_nm for s in sc)
        t_max = int(peak * RAW_PER_A) * min(s.torque_lsb_nm for s in sc)
        v_max = 32767 * min(s.speed_lsb_rad_s for s in sc)
        return Sensing(angle_lsb_rad=a, speed_lsb_rad_s=v, torque_lsb_nm=t, speed_range_rad_s=(-v_max, v_max),
                       torque_range_nm=(-t_max, t_max))

    @classmethod
    def schedule(cls, config: DriveConfig, rate_hz: float) -> tuple[ScheduledMessage, ...]:
        """The group frame(s) the wheel map needs, at the control rate, and four feedback frames at the
        ESCs' own rate (feedback_rate_hz, independent of the control rate)."""
        ids = config.wheels.ids
        fb_rate = config.options.get("feedback_rate_hz", 1000.0)
        out = []
        if any(n <= 4 for n in ids):
            out.append(ScheduledMessage("C620Current1-4", CMD_ID_1_4, 8, "HOST", 0.0, True))
        if any(n >= 5 for n in ids):
            out.append(ScheduledMessage("C620Current5-8", CMD_ID_5_8, 8, "HOST", 0.0, True))
        for n in ids:
            out.append(ScheduledMessage(f"C620Feedback{n}", FEEDBACK_BASE + n, 8, f"ESC{n}", fb_rate, False))
        return tuple(out)

    has_watchdog = False
    watchdog_note = ("the C620 has no documented command timeout: it keeps its last current when the host goes "
                     "silent (only the host's zero frames, or cutting power, stop it)")

    def fix_hint(self, code: str, wheel: int, **facts: Any) -> str:
        esc = self.wheel_map.ids[wheel]
        if code == "feedback_period":
            return (f"set ESC {esc}'s feedback rate back to 1000 Hz (its default) with RoboMaster Assistant, or lower "
                    f"the control rate")
        if code == "missing":
            return (f"check ESC {esc}: power, CAN wiring (1 Mbit/s); its ID is set with the SET button (the green LED "
                    f"blinks the ID): --drive-ids must match")
        if code == "no_watchdog":
            return "wire the robot's e-stop to cut the ESCs' power; the host sends zero current on every stop"
        return super().fix_hint(code, wheel, **facts)

    @classmethod
    def frame_address(cls, config: DriveConfig, can_id: int) -> int | None:
        """Feedback 0x200 + n is ESC n's; the command frames (0x200, 0x1FF) carry four ESCs each."""
        return can_id - FEEDBACK_BASE if FEEDBACK_BASE < can_id <= FEEDBACK_BASE + 8 else None

    @classmethod
    def bus_advice(cls, config: DriveConfig, rate_hz: float, bitrate: int) -> list[str]:
        out = []
        if any(n <= 4 for n in config.wheels.ids) and any(n >= 5 for n in config.wheels.ids):
            out.append("set the four ESCs to IDs 1-4 (or all four to 5-8): one group frame per period instead of two")
        out.append("lower the ESCs' feedback rate in RoboMaster Assistant and say so with "
                   "--dji-c620-feedback-rate-hz (the feedback does not follow the control rate)")
        out.append("two buses, two ESCs each")
        return out

    # -- frames in --------------------------------------------------------------------------------
    def poll(self, timeout_s: float, cycle: int) -> int:
        if self.io is None:
            return 0
        self._cycle = cycle
        msgs = self.io.recv(timeout_s)
        # real time: a whole-host freeze before this poll stood the cycle count still while the ESCs sent on;
        # what the receive queue kept of it is judged from the first frame on (base.credit_freeze)
        self.credit_freeze(cycle)
        n = 0
        for m in msgs:
            esc = m.arbitration_id - FEEDBACK_BASE
            if esc not in ESC_IDS:
                self.rejected["unknown ID"] += 1
                continue
            i = self._wheel_of_esc.get(esc)
            if i is None:
                self.rejected["unmapped ESC"] += 1
                self.unmapped[esc] = self.unmapped.get(esc, 0) + 1
                continue
            data = bytes(m.data)
            if len(data) != 8:
                self.rejected["wrong DLC"] += 1
                continue
            count, rpm, cur, temp = decode_feedback(data)
            if count >= ROTOR_COUNTS:
                self.rejected["angle out of range"] += 1
                continue
            n += 1
            self._fb_current[i] = cur
            self._take(i, count, rpm, cur, temp, m.timestamp, cycle)
        return n

    def _stamp(self, i: int, bus_t: float) -> float | None:
        """The sample time used by the unwrap: the frame's bus timestamp (SocketCAN kernel time, the
        hub's or the virtual bus's), else the host's receive time; None when the source changed."""
        if self.lockstep:  # one plant period per emulated feedback frame, whatever the wall clock did
            self._lock_t[i] += self.dt
            return self._lock_t[i]
        src, t = ("bus", bus_t) if bus_t else ("host", self.clock())
        if self._stamp_src[i] not in (None, src):
            self._stamp_src[i] = src
            return None
        self._stamp_src[i] = src
        return t

    def _take(self, i: int, count: int, rpm: int, cur: int, temp: int, bus_t: float, cycle: int) -> None:
        now = self.clock()
        self.rx_at[i] = now
        self.rx_count[i] += 1
        t = self._stamp(i, bus_t)
        if t is not None:
            if self._first_stamp[i] is None:
                self._first_stamp[i] = t
            self._last_stamp[i] = t
        self._temperature(i, float(temp))
        un = self.unwrap[i]
        if un.observe(t):
            self.unwrap_counts["stamps_bunched"] += 1
        p = self._pending[i]
        if p is not None:  # the previous frame was UNDECIDED: this one's stamp decides it
            self._pending[i] = None
            step0, c0, r0, cur0, temp0, t0 = p
            total, how = un.resolve(step0, un.bunched(t0, t))
            if how != AMBIGUOUS:
                self.unwrap_counts["resolved_by_" + how] += 1
            step0 = dataclasses.replace(step0, total=total, status=AMBIGUOUS if how == AMBIGUOUS else EXACT,
                                        turns_vs_shortest=(total - step0.shortest) // ROTOR_COUNTS)
            # the decided sample is used (one frame late): the chain the plausibility filter checks
            # stays one frame at a time
            self._use(i, step0, c0, r0, cur0, temp0, t0, cycle, now)
        self._n_since[i] += 1
        step = un.peek(count, rpm, t, self._n_since[i])
        if step.status == UNDECIDED:
            self._pending[i] = (step, count, rpm, cur, temp, t)  # the next frame decides
            self.unwrap_counts["undecided"] += 1
            return
        if step.status == INCONSISTENT and self._inconsistent_run[i] < 2:
            self._inconsistent_run[i] += 1
            self.rejected["angle/speed inconsistent"] += 1
            self.unwrap_counts["inconsistent"] += 1
            return  # ride through on the last good sample; the third in a row is taken (re-synchronise)
        self._use(i, step, count, rpm, cur, temp, t, cycle, now)

    def _use(self, i: int, step: UnwrapStep, count: int, rpm: int, cur: int, temp: int, t: float | None,
             cycle: int, now: float) -> None:
        """A decided sample: through the plausibility filter, then into the unwrap and the wheel state."""
        un = self.unwrap[i]
        assert step.total is not None
        s = self.wheel_map.sign[i]
        sc = self.scale[i]
        angle = s * step.total * sc.angle_lsb_rad
        if not self.accept_sample(i, angle, s * rpm * sc.speed_lsb_rad_s, cycle,
                                  torque_nm=s * cur * sc.torque_lsb_nm, temperature_c=float(temp), stamp_s=now):
            self._implausible_run[i] += 1
            return  # the unwrap stays on the last good sample
        # the plausibility filter counts time in control cycles, a clock independent of the frames'
        # stamps: a wrap other than the shortest, taken only after that filter refused it, means the
        # clocks disagree about the gap, so the turn count is in doubt
        doubt = self._implausible_run[i] > 0 and step.turns_vs_shortest != 0
        self._implausible_run[i] = 0
        self._inconsistent_run[i] = 0
        un.commit(step.total, count, rpm, t)
        self._n_since[i] = 0
        if step.gap_s > 1.5 * un.period_s:
            self.gaps += 1
            self.max_gap_s = max(self.max_gap_s, step.gap_s)
        if step.status in (AMBIGUOUS, INCONSISTENT):
            if step.seq_total is not None and step.total == step.seq_total and step.gap_s < 4 * un.period_s:
                self._ambiguous(i, step.gap_s, rpm, "the stamps (not believed: they have bunched) and the frame "
                                                    "sequence disagree about the gap")
            else:
                self._ambiguous(i, step.gap_s, rpm)
        elif doubt:
            self.unwrap_counts["clock_conflicts"] += 1
            self._flag(i, f"rotor turn count may be off by {step.turns_vs_shortest:+d} turn(s): the frames' "
                          "timestamps and the control cycles disagree about the gap")
        elif step.turns_vs_shortest:
            self.unwrap_counts["long_gap_exact"] += 1  # shortest-difference would have lost a turn here

    def _ambiguous(self, i: int, gap_s: float, rpm: int, why: str = "") -> None:
        self.unwrap_counts["ambiguous"] += 1
        why = why or f"after a {gap_s * 1e3:.1f} ms feedback gap"
        self._flag(i, f"rotor turn count uncertain at {rpm} rpm, {why} (stamped gap {gap_s * 1e3:.1f} ms; one rotor "
                      f"turn = {2 * math.pi / self.wheel_map.gear_ratio[i]:.3f} rad at the wheel)")

    def _flag(self, i: int, text: str) -> None:
        u = self.unwrap_counts
        n = u["ambiguous"] + u["clock_conflicts"]
        if self.cfg.opt("unwrap_ambiguous") == "fault":
            self._unwrap_fault[i] = True
        if n in (1, 2, 10, 100, 1000):
            self.on_event("warning", f"wheel {i + 1} (ESC {self.wheel_map.ids[i]}): {text} ({n} so far)")

    def _temperature(self, i: int, t_c: float) -> None:
        # median of the last three frames: one corrupt temperature byte must not stop a motor
        buf = self._temps[i]
        buf.append(t_c)
        if len(buf) > 3:
            del buf[0]
        med = sorted(buf)[len(buf) // 2]
        ev = self.limiter[i].set_temperature(med)
        if ev:
            if self.limiter[i].over_temp:
                self.over_temp_stops += 1
            self.on_event("warning", f"wheel {i + 1} (ESC {self.wheel_map.ids[i]}): {ev}")

    # -- health ---------------------------------------------------------------------------------
    def read(self, cycle: int) -> Sequence[WheelState]:
        now = self.clock()
        for i in range(4):
            self._judge(i, now)
        return self.wheels

    def _judge(self, i: int, now: float) -> None:
        w, lim, at = self.wheels[i], self.limiter[i], self.rx_at[i]
        esc = self.wheel_map.ids[i]
        if at is None:
            w.health, w.detail = WheelHealth.LOST, f"no feedback from ESC {esc} (0x{FEEDBACK_BASE + esc:03X})"
        elif now - at > self.liveness_s:
            w.health, w.detail = WheelHealth.LOST, f"no feedback for {(now - at) * 1e3:.0f} ms"
        elif lim.over_temp:
            w.health, w.detail = WheelHealth.FAULT, f"over temperature ({lim.temperature_c:.0f} °C)"
        elif self._unwrap_fault[i]:
            w.health, w.detail = WheelHealth.FAULT, "rotor turn count ambiguous after a feedback gap"
        elif self.lifecycle != "active":
            w.health, w.detail = WheelHealth.INACTIVE, "configured, not active" if self.lifecycle == "inactive" else ""
        else:
            w.health, w.detail = WheelHealth.OK, ""
        t = lim.temperature_c
        w.code = ((CODE_FOLDED if lim.folded else 0) | (CODE_DERATED if t >= lim.derate_c else 0)
                  | (CODE_OVER_TEMP if lim.over_temp else 0) | (CODE_UNWRAP if self._unwrap_fault[i] else 0))

    # -- frames out -----------------------------------------------------------------------------
    def write(self, torques_nm: Sequence[float]) -> None:
        if self.io is None:
            return
        active = self.lifecycle == "active"
        lost = any(w.health == WheelHealth.LOST for w in self.wheels)
        if active and lost:
            self.zeroed_lost_cycles += 1
        raw = [0, 0, 0, 0]
        for i in range(4):
            r = 0
            lim = self.limiter[i]
            if active and not lost:
                t = float(torques_nm[i])
                if not math.isfinite(t):
                    self.non_finite += 1
                else:
                    x = self.wheel_map.sign[i] * t / self.scale[i].torque_lsb_nm
                    r_lim = min(self._raw_peak, int(lim.limit_a() * RAW_PER_A))
                    if abs(x) > self._raw_peak + 0.5:
                        self.clamped += 1
                    elif abs(x) > r_lim + 0.5:
                        self.limited_cycles[i] += 1
                    r = max(-r_lim, min(r_lim, round(x))) if abs(x) < 1e9 else int(math.copysign(r_lim, x))
            ev = lim.update(r / RAW_PER_A, self.dt)
            if ev:
                self.on_event("warning", f"wheel {i + 1} (ESC {self.wheel_map.ids[i]}): {ev}")
            raw[i] = r
        self.current_raw = raw
        self._send(raw)

    def _send(self, raw: Sequence[int]) -> bool:
        assert self.io is not None
        frames = {g: [0, 0, 0, 0] for g in self.groups}
        for i, (g, slot) in enumerate(self._slots):
            frames[g][slot] = raw[i]
        ok = True
        for g in self.groups:
            ok = self.io.send(g, encode_currents(frames[g])) and ok
        return ok

    # -- lifecycle ------------------------------------------------------------------------------
    def configure(self, timeout_s: float) -> None:
        """Wait for feedback from the four mapped ESC IDs; name unmapped ones that answer instead."""
        clock = time.monotonic
        end = clock() + timeout_s
        need = 1 if self.lockstep else 2
        while clock() < end and min(self.rx_count) < need:
            self.check_interrupt("waiting for the C620 ESCs")
            self.poll(0.02, 0)
        ids = self.wheel_map.ids
        missing = [ids[i] for i in range(4) if self.rx_count[i] == 0]
        if missing:
            desc = ", ".join(f"{n} (0x{FEEDBACK_BASE + n:03X})" for n in missing)
            msg = f"no feedback from C620 ESC ID(s) {desc} within {timeout_s:g} s"
            if self.unmapped:
                other = ", ".join(f"{n} (0x{FEEDBACK_BASE + n:03X})" for n in sorted(self.unmapped))
                msg += (f"; ESC ID(s) {other} answer instead, which no wheel maps: is an ESC's ID set "
                        "differently (its ID button), or --drive-ids wrong?")
            else:
                msg += "; is the robot powered and the bus at 1 Mbit/s?"
            raise DriveError(msg)
        if not self.lockstep:
            # the feedback rate can be changed in RoboMaster Assistant: check it before trusting it
            end2 = min(end, clock() + 0.05)
            while clock() < end2:
                self.poll(0.01, 0)
            expect = self.cfg.opt("feedback_rate_hz")
            for i in range(4):
                t0, t1 = self._first_stamp[i], self._last_stamp[i]
                if t0 is not None and t1 is not None and t1 - t0 >= 0.02 and self.rx_count[i] > 1:
                    rate = (self.rx_count[i] - 1) / (t1 - t0)
                    if rate < 0.5 * expect:
                        self.on_event("warning", f"ESC {ids[i]} sends feedback at ~{rate:.0f} Hz, expected "
                                                 f"{expect:g} Hz: set --dji-c620-feedback-rate-hz (or the ESC, "
                                                 "in RoboMaster Assistant)")
        self.lifecycle = "inactive"
        now = self.clock()
        for i in range(4):
            self._judge(i, now)
        self.on_event("info", f"four C620 ESCs present (IDs {', '.join(map(str, ids))})")

    def activate(self, timeout_s: float) -> None:
        """Nothing to send (the C620 has no enable): active once every wheel's feedback is present and
        its limits allow current."""
        self._deactivated = False
        clock = time.monotonic
        end = clock() + timeout_s
        while True:
            now = self.clock()
            ok = all(at is not None and now - at <= self.liveness_s for at in self.rx_at) and \
                not any(lim.over_temp for lim in self.limiter)
            if ok or clock() >= end:
                break
            self.check_interrupt("activating the C620 ESCs")
            self.poll(0.01, self._cycle)
        if not ok:
            now = self.clock()
            for i in range(4):
                self._judge(i, now)
            raise DriveError(f"C620 ESCs cannot be activated within {timeout_s:g} s: {self.health_text()}")
        self._unwrap_fault = [False] * 4
        self.lifecycle = "active"
        now = self.clock()
        for i in range(4):
            self._judge(i, now)
        self.on_event("info", "C620 ESCs active (no enable exists: current flows from the first command)")

    def deactivate(self) -> None:
        """Zero current in every group frame until every ESC's feedback confirms it (its current reads
        within ZERO_CONFIRM_A of 0 in a frame that came after the first zero frame), at least three
        times, for at most `shutdown_confirm_s`. The ESC keeps its last set-point and nothing else on
        the wire stops it: after a pulled cable the zero frames must still be going out when it is back.
        Unconfirmed ESCs are reported (event), never raised."""
        if self._deactivated or self.io is None:
            return
        self._deactivated = True
        self.lifecycle = "inactive"
        try:
            self._fb_current = [None] * 4

            def zeros(_: list[int]) -> bool:
                self.current_raw = [0, 0, 0, 0]
                return self._send([0, 0, 0, 0])

            def zero_current(i: int) -> bool:
                fb = self._fb_current[i]
                return fb is not None and abs(fb) <= ZERO_CONFIRM_A * RAW_PER_A

            # a zero frame every round, at least three; an ESC never heard from (a failed configure) cannot
            # confirm: it is sent the zeros only; 20 failed sends in a row: the bus is gone
            r = await_replies(self.rx_count, lambda: self.poll(0.005 if self.lockstep else 0.001, self._cycle),
                              self.cfg.opt("shutdown_confirm_s"), ok=zero_current, ask=zeros, ask_every_s=0.0,
                              min_asks=3, max_failed_in_row=20, wheels=[i for i in range(4) if self.rx_count[i]])
            sent, fails = r.asks, r.failed_in_row
            if not r.left and sent >= 3:
                self.shutdown_confirmed = True
            else:
                ids = [str(self.wheel_map.ids[i]) for i in r.left]
                self.on_event("error", f"shutdown: C620 ESC(s) {', '.join(ids)} did not confirm zero current "
                                       f"({sent} zero frames sent{', bus send failing' if fails else ''}); "
                                       "they keep their last set-point: check the robot")
                self.shutdown_confirmed = False
                self.not_safe = [f"C620 ESC {self.wheel_map.ids[i]} (wheel {i + 1}): zero current not confirmed "
                                 f"by its feedback ({sent} zero frames sent); it keeps its last set-point"
                                 for i in r.left]
            self.shutdown_frames = sent
        except Exception as e:  # the bus may be gone; nothing more we can do but say so
            self.not_safe = [f"C620 ESCs {', '.join(map(str, self.wheel_map.ids))}: could not send zero current ({e})"]
            self.on_event("error", f"shutdown: could not send zero current: {e}")

    def extra_counters(self) -> dict[str, Any]:
        return {
            "frames_rejected": sum(self.rejected.values()),
            "rejected_by": dict(self.rejected),
            "frames_lost": None,  # no counter: a lost frame shows only as a gap in arrival time
            "feedback_gaps": self.gaps,
            "max_gap_ms": round(self.max_gap_s * 1e3, 3),
            "unwrap": dict(self.unwrap_counts),
            "unmapped_esc_frames": dict(self.unmapped),
            "clamped": self.clamped,
            "non_finite": self.non_finite,
            "current_limited_cycles": list(self.limited_cycles),
            "zeroed_lost_cycles": self.zeroed_lost_cycles,
            "over_temp_stops": self.over_temp_stops,
            "shutdown_zero_frames": self.shutdown_frames,
            "shutdown_confirmed": self.shutdown_confirmed,
            "temperature_c": [lim.temperature_c for lim in self.limiter],
            "i_rms_a": [round(math.sqrt(lim.i2), 3) for lim in self.limiter],
        }
