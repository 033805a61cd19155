"""ODrive CANSimple, host side: one ODrive axis per wheel (firmware 0.6 by default, 0.5 as an option).

The frames and units are in `codec.py`, the options in `options.py`, the bus plan in `offline.py`.

Lifecycle:
- configure: wait for all four heartbeats (a heartbeat from a node no wheel uses is reported; silent
  wheels give one line naming every node seen: the usual "wrong node ID"); on 0.6 ask each node for
  `Get_Version` and refuse firmware other than 0.6.x; `Clear_Errors`; `Set_Controller_Mode(TORQUE,
  PASSTHROUGH)` (the default POSITION mode would make our torque a mere feed-forward of a position
  hold); `Set_Limits` with a velocity limit high enough that torque mode's `limitVel` roll-off
  (torque clamped to vel_gain * (vel_limit - |vel|)) and the overspeed error (|vel| > 1.2 vel_limit)
  stay out of the way (the default vel_limit is 2 turn/s [O4]).
- activate: `Set_Axis_State(CLOSED_LOOP_CONTROL)`, retried every 250 ms, feeding the axis watchdog
  with zero torque meanwhile (not in lockstep), until every heartbeat says axis_state == 8 with no
  error; then one `Get_Encoder_Estimates` request per axis, so the first control step has a sample
  taken in closed loop.
- cyclic: one Set_Input_Torque per axis per period. Encoder estimates arrive at the ODrive's
  configured `encoder_rate_ms` (not settable over CANSimple 0.5; odrivetool/USB). The ODrive default is
  10 ms: a 1 kHz loop then runs 9 of 10 cycles on a sample 1-9 ms old; 1 ms costs 54 % of a 1 Mbit/s
  bus (four axes, worst-case stuffing). `sample_interval_cycles` tells the supervisor how old data may be.
- deactivate: zero torque, `Set_Axis_State(IDLE)`, wait for heartbeats to confirm, repeat once.

Health per wheel: axis_error with WATCHDOG_TIMER_EXPIRED -> CMD_TIMEOUT; any other error bit -> FAULT
(named); 0.6's INITIALIZING alone (boot) -> INACTIVE, not FAULT; axis_state != 8 -> INACTIVE (left
closed loop, or not yet in it); no heartbeat for `heartbeat_timeout_s` -> LOST. Measurements are
gated: an estimate counts only while the newest heartbeat says CLOSED_LOOP_CONTROL with no error,
because 0.5 sends an unavailable estimate as 0.0 [O2 l.241-242] (M-O4). While that heartbeat is
older than `heartbeat_timeout_s`, and after an estimate the plausibility filter rejected, the newest
estimate is held until the next heartbeat confirms it (a rebooted ODrive restarts its position at 0
and sends estimates before its first heartbeat says IDLE; the node holds zero torque on the stale
wheel meanwhile, at most one heartbeat period; in lockstep the held sample is the step's sample).
A confirmed estimate still goes through the plausibility filter, judged over the time from the last
good sample to the cycle and bus stamp it arrived with: a heartbeat says the axis is in closed loop,
not that its position is right.
"""

from __future__ import annotations

import math
import time
from typing import Any, ClassVar, Sequence

from mwov_hil.drives.base import DriveConfigError, DriveError, DriveSystem, WheelHealth, WheelState
from mwov_hil.drives.config import DriveConfig, WheelMap
from mwov_hil.drives.dbc import ODRIVE_DBC
from mwov_hil.drives.float32 import TWO_PI, float32_sensing
from mwov_hil.drives.odrive import offline
from mwov_hil.drives.odrive.codec import (
    F32, F32X2, PAD4, AXIS_STATE_CLOSED_LOOP_CONTROL, AXIS_STATE_IDLE, CMD_CLEAR_ERRORS, CMD_GET_ENCODER_ESTIMATES,
    CMD_GET_VERSION, CMD_HEARTBEAT, CMD_SET_AXIS_STATE, CMD_SET_CONTROLLER_MODE, CMD_SET_INPUT_TORQUE, CMD_SET_LIMITS,
    CONTROL_MODE_TORQUE_CONTROL, INITIALIZING_06, INPUT_MODE_PASSTHROUGH, MAX_NODE_ID, WATCHDOG_TIMER_EXPIRED,
    Heartbeat, Version, can_id, decode_heartbeat, decode_version, encode_clear_errors, encode_set_axis_state,
    encode_set_controller_mode, encode_set_limits, error_names, state_name)
from mwov_hil.drives.odrive.options import OPTIONS as ODRIVE_OPTIONS
from mwov_hil.drives.plausibility import MAX_SPEED_RAD_S
from mwov_hil.model.sensing import Sensing
from mwov_hil.protocol.busload import ScheduledMessage

ENABLE_RETRY_S = 0.25
#: after an IDLE request, wait this long for a fresh heartbeat from each axis (3.5 heartbeats at the
#: shipped heartbeat_rate_ms of 100 ms; 0.5 answers no heartbeat request), then ask again once
IDLE_CONFIRM_S = 0.35
HEARTBEAT_ASK_S = 0.002  # while activating: ask each axis not yet confirmed in closed loop this often
#: magnitude (motor turns) at which `sensing()` takes the float32 spacing of the position: at 128 turns
#: it is 2^-16 turn (9.6e-5 rad at gear 1), about the native protocol's 1e-4 rad angle LSB.
POSITION_RANGE_TURNS = 128.0
_OPEN, _UNCONFIRMED, _CLOSED = object(), object(), object()  # the measurement gate (OdriveDrive._gate)


# -- the drive --------------------------------------------------------------------------------------
class OdriveDrive(DriveSystem):
    """Four ODrive axes over CANSimple. See the module docstring for frames, lifecycle and health.

    :raises DriveConfigError: node IDs outside 0..62 (0.6) / 0..63 (0.5), or an option out of range.
    """

    name = "odrive"
    summary = ("ODrive CANSimple (firmware 0.6, or 0.5): one axis per wheel, 8-byte Set_Input_Torque, "
               "float32 encoder estimates, heartbeat at 10 Hz")
    e2e = ("CANSimple carries no counter and no CRC beyond CAN's own CRC-15: staleness is judged from arrival "
           "time only (each sample's age in control periods, a heartbeat timeout); a lost frame cannot be "
           "counted (frames_lost is None); a duplicated, replayed or reordered frame cannot be detected and is "
           "taken as a new sample; only the plausibility filter catches a physically impossible value")
    DEFAULT_WHEELS: ClassVar[WheelMap] = WheelMap(ids=(0, 1, 2, 3))
    multi_bus = True
    #: the official DBC [O1], shipped under its MIT licence (dbc/LICENSE-odrive-cansimple.md): Axis0..Axis7,
    #: the 0.5 layouts (a 0.6 Get_Version or 1-byte Clear_Errors does not decode with it)
    dbc_path = str(ODRIVE_DBC)
    OPTIONS = ODRIVE_OPTIONS

    def __init__(self, *a: Any, **k: Any) -> None:
        super().__init__(*a, **k)
        cfg, m = self.cfg, self.wheel_map
        self.firmware: str = cfg.opt("firmware")
        self.torque_dlc: int = cfg.opt("torque_dlc")
        self.nodes = m.ids
        self._wheel_of_node = {n: i for i, n in enumerate(m.ids)}
        self._torque_ids = tuple(can_id(n, CMD_SET_INPUT_TORQUE) for n in m.ids)
        # wheel torque -> motor torque and motor turns -> wheel rad, per wheel (sign and gear ratio)
        self._t_scale = tuple(m.sign[i] / m.gear_ratio[i] for i in range(4))
        self._rad_per_turn = tuple(m.sign[i] * TWO_PI / m.gear_ratio[i] for i in range(4))
        self._pad = PAD4 if self.torque_dlc == 8 else b""
        self.hb: list[Heartbeat | None] = [None] * 4
        self.hb_at = [0.0] * 4
        self.heartbeats = [0] * 4
        self.versions: list[Version | None] = [None] * 4
        self.foreign_nodes: dict[int, int] = {}  # node ID no wheel uses -> heartbeats seen
        self.rejected = {"wrong DLC": 0, "non-finite": 0, "unknown ID": 0}
        self.gated = 0  # estimates received while the axis was not in closed loop without error
        self._suspect: list[int | None] = [None] * 4  # heartbeat count at an implausible jump
        # newest estimate awaiting a heartbeat: (pos, vel turns), the cycle it arrived in, its bus stamp,
        # the host's receive time
        self._pending: list[tuple[float, float, int, float | None, float] | None] = [None] * 4
        self.clamped = 0
        self.non_finite_cmd = 0
        self.activated = False  # reached closed loop (health then says "left closed loop")
        self._cl_requested = False
        self._deactivated = False
        self._cycle = 0
        self.sample_interval_cycles = max(1, math.ceil(cfg.opt("encoder_rate_ms") / 1000.0 / self.dt - 1e-9))

    # -- configuration ------------------------------------------------------------------------------
    @classmethod
    def validate(cls, config: DriveConfig) -> None:
        super().validate(config)
        fw = config.opt("firmware")
        hi = MAX_NODE_ID[fw]
        bad = [n for n in config.wheels.ids if not 0 <= n <= hi]
        if bad:
            extra = " (0x3F is the broadcast ID on 0.6)" if fw == "0.6" and 63 in bad else ""
            raise DriveConfigError(f"ODrive node IDs must be 0..{hi} on firmware {fw}{extra}, got "
                                   f"{', '.join(map(str, bad))}")

    @classmethod
    def sensing(cls, config: DriveConfig) -> Sensing:
        """The float32 wire at the wheel (`float32_sensing`), its angle at POSITION_RANGE_TURNS motor turns."""
        return float32_sensing(config, POSITION_RANGE_TURNS)

    @classmethod
    def schedule(cls, config: DriveConfig, rate_hz: float) -> tuple[ScheduledMessage, ...]:
        """Per axis: Set_Input_Torque every control period, Get_Encoder_Estimates at the ODrive's
        configured rate, Heartbeat at 10 Hz; on 0.6 also Get_Version at 0 Hz (configure only). (The
        emulator's ground-truth sideband is not on a real robot's bus and is left out.)"""
        return offline.schedule(config, rate_hz)

    def identity(self, wheel: int) -> dict[str, Any]:
        v, h = self.versions[wheel], self.hb[wheel]
        fw = v.describe() if v is not None else (f"CANSimple {self.firmware} (0.5 has no Get_Version)"
                                                  if self.firmware == "0.5" and h is not None else None)
        err = None if h is None else (self._hb_text(h) if h.axis_error or h.flags else "none")
        return {"firmware": fw, "errors": err}

    def fix_hint(self, code: str, wheel: int, **facts: Any) -> str:
        """In odrivetool's terms. On a two-axis board the axis is axis0 or axis1 of the board whose
        `axisN.config.can.node_id` is this node; 0.6 renamed the rate properties `*_msg_rate_ms`."""
        node = self.wheel_map.ids[wheel]
        ax = f"<axis with can.node_id {node}>"
        rate = "encoder_msg_rate_ms" if self.firmware == "0.6" else "encoder_rate_ms"
        save = "odrv.save_configuration()"
        if code == "feedback_period":
            need = facts.get("need_ms", 1.0)
            return (
                f"odrivetool: {ax}.config.can.{rate} = {need:g}; {save} (or declare the drive's rate with "
                f"--odrive-encoder-rate-ms {facts.get('measured_ms', 10.0):.0f}, and the controller runs "
                "on old samples)"
            )
        if code == "watchdog_off":
            return (f"odrivetool: {ax}.config.enable_watchdog = True; {ax}.config.watchdog_timeout = 0.05 (s, a few "
                    f"control periods above the longest host stall); {save}")
        if code == "missing":
            return (f"check node {node}: power, CAN wiring and termination, odrv.can.config.baud_rate (250 kbit/s as "
                    f"shipped; a 1 kHz loop needs 1 Mbit/s) and axisN.config.can.node_id = {node}")
        if code == "heartbeat_period":
            hb = "heartbeat_msg_rate_ms" if self.firmware == "0.6" else "heartbeat_rate_ms"
            return f"odrivetool: {ax}.config.can.{hb} = 100; {save}"
        return super().fix_hint(code, wheel, **facts)

    @classmethod
    def frame_address(cls, config: DriveConfig, can_id: int) -> int | None:
        """CANSimple: node ID = CAN ID >> 5 (every ODrive frame is one axis's)."""
        return can_id >> 5

    @classmethod
    def bus_advice(cls, config: DriveConfig, rate_hz: float, bitrate: int) -> list[str]:
        """Beyond a lower control rate: the same rate with the estimates slowed to match, two buses,
        estimates at the ODrive's default 10 ms, DLC-4 torque frames (figures from `fit_report`)."""
        return [line.strip() for line in offline.fit_report(config, rate_hz, bitrate)[1:]]

    # -- frames out -----------------------------------------------------------------------------------
    def _send_all(self, cmd: int, data: bytes, nodes: Sequence[int] | None = None) -> None:
        assert self.io is not None
        for n in self.nodes if nodes is None else nodes:
            self.io.send(can_id(n, cmd), data)

    def write(self, torques_nm: Sequence[float]) -> None:
        assert self.io is not None
        lim = self.cfg.opt("torque_limit_nm")
        send, pack, pad, ids, scale = self.io.send, F32.pack, self._pad, self._torque_ids, self._t_scale
        for i in range(4):
            t = torques_nm[i]
            if not math.isfinite(t):
                self.non_finite_cmd += 1  # never put NaN/inf on the wire
                t = 0.0
            elif t > lim or t < -lim:
                self.clamped += 1
                t = lim if t > 0 else -lim
            send(ids[i], pack(t * scale[i]) + pad)

    # -- frames in ------------------------------------------------------------------------------------
    def poll(self, timeout_s: float, cycle: int) -> int:
        assert self.io is not None
        self._cycle = cycle
        n = 0
        wheel_of, fw = self._wheel_of_node, self.firmware
        for msg in self.io.recv(timeout_s):
            cid = msg.arbitration_id
            node, cmd = cid >> 5, cid & 0x1F
            i = wheel_of.get(node)
            data = msg.data
            if i is None:
                if cmd == CMD_HEARTBEAT and len(data) == 8:
                    self.foreign_nodes[node] = self.foreign_nodes.get(node, 0) + 1
                    if self.foreign_nodes[node] == 1:
                        self.on_event("warning", f"heartbeat from ODrive node {node}, which no wheel uses "
                                                 f"(wheels: {', '.join(map(str, self.nodes))})")
                else:
                    self.rejected["unknown ID"] += 1
                continue
            if cmd == CMD_GET_ENCODER_ESTIMATES:
                if len(data) != 8:
                    self.rejected["wrong DLC"] += 1
                    continue
                pos, vel = F32X2.unpack(data)
                if not (math.isfinite(pos) and math.isfinite(vel)):
                    self.rejected["non-finite"] += 1
                    continue
                n += 1
                # the bus's receive time (SocketCAN's kernel stamp, the loopback hub's): after a host
                # stall it still spaces the estimates as they arrived; lockstep counts plant periods
                stamp = None if self.lockstep or not msg.timestamp else msg.timestamp
                gate = self._gate(i)
                if gate is not _OPEN:
                    self.gated += 1  # 0.5 sends an unavailable estimate as 0.0 (M-O4)
                    # not yet confirmed (heartbeat late, or after a jump): the next heartbeat decides
                    self._pending[i] = (pos, vel, cycle, stamp, self.clock()) if gate is _UNCONFIRMED else None
                    continue
                self._take(i, pos, vel, cycle, stamp, self.clock())
            elif cmd == CMD_HEARTBEAT:
                if len(data) != 8:
                    self.rejected["wrong DLC"] += 1
                    continue
                n += 1
                self.hb[i] = decode_heartbeat(bytes(data), fw)
                self.hb_at[i] = self.clock()
                self.heartbeats[i] += 1
                # the heartbeat after a jump says whether the axis is still in closed loop; it says
                # nothing about the position, so the held estimate still goes through the filter,
                # judged over the time since the last good sample (a reset filter would take any value)
                self._suspect[i] = None
                self._judge(i)
                held, self._pending[i] = self._pending[i], None
                if held is not None and self._gate(i) is _OPEN:  # the newest estimate, now confirmed
                    self._take(i, *held)
            elif cmd == CMD_GET_VERSION and fw == "0.6" and len(data) == 8:
                n += 1
                self.versions[i] = decode_version(bytes(data))
            else:
                self.rejected["unknown ID"] += 1
        return n

    def _take(self, i: int, pos: float, vel: float, cycle: int, stamp: float | None, rx_s: float) -> None:
        """An estimate the gate lets through (motor turns): into the filter, as of when it arrived."""
        k = self._rad_per_turn[i]
        if not self.accept_sample(i, pos * k, vel * k, cycle, stamp_s=rx_s,
                                  window_s=None if stamp is None else (stamp, stamp)):
            # A jump no wheel can make. A rebooted ODrive restarts its position at 0 and keeps
            # sending estimates before its first heartbeat says IDLE: take no estimate from this
            # axis until a newer heartbeat says whether it is still in closed loop.
            self._suspect[i] = self.heartbeats[i]

    def _gate(self, i: int) -> object:
        """_OPEN: take the estimate; _UNCONFIRMED: hold it for the next heartbeat (the newest one is
        late, or an implausible jump came before it); _CLOSED: drop it (not closed loop, or an error)."""
        hb = self.hb[i]
        if hb is None or hb.axis_state != AXIS_STATE_CLOSED_LOOP_CONTROL or hb.axis_error or hb.flags:
            return _CLOSED
        if self._suspect[i] is not None or self.clock() - self.hb_at[i] > self.cfg.opt("heartbeat_timeout_s"):
            return _UNCONFIRMED
        return _OPEN

    # -- health ---------------------------------------------------------------------------------------
    def _judge(self, i: int) -> None:
        w, hb, fw = self.wheels[i], self.hb[i], self.firmware
        if hb is None:
            w.health, w.detail, w.code = WheelHealth.LOST, "silent", 0
            return
        w.code = hb.axis_error | hb.axis_state << 32
        err = hb.axis_error
        if err & WATCHDOG_TIMER_EXPIRED[fw]:
            w.health, w.detail = (
                WheelHealth.CMD_TIMEOUT,
                f"axis error {error_names(err, fw)}, {state_name(hb.axis_state)}",
            )
        elif fw == "0.6" and err == INITIALIZING_06:
            w.health, w.detail = WheelHealth.INACTIVE, f"initializing, {state_name(hb.axis_state)}"
        elif err or hb.flags:
            flags = [f for b, f in ((1, "motor"), (2, "encoder"), (4, "controller")) if hb.flags & b]
            w.health = WheelHealth.FAULT
            w.detail = (f"axis error {error_names(err, fw)}" if err else "axis error NONE") \
                + (f", {'/'.join(flags)} error flag" if flags else "") + f", {state_name(hb.axis_state)}"
        elif hb.axis_state == AXIS_STATE_CLOSED_LOOP_CONTROL:
            w.health, w.detail = WheelHealth.OK, ""
        else:
            left = self.activated and not self._deactivated
            w.health = WheelHealth.INACTIVE
            w.detail = ("left closed loop: " if left else "") + state_name(hb.axis_state)

    def read(self, cycle: int) -> Sequence[WheelState]:
        now = self.clock()
        live = self.cfg.opt("heartbeat_timeout_s")
        for i, w in enumerate(self.wheels):
            if self.hb[i] is not None and self.heartbeat_missing(i, self.hb_at[i], now, cycle, live):
                w.health, w.detail = WheelHealth.LOST, f"no heartbeat for {now - self.hb_at[i]:.2f} s"
        return self.wheels

    # -- lifecycle ------------------------------------------------------------------------------------
    def _wait(self, end: float, done: Any, feed: bool = False) -> bool:
        """Poll until `done()` or the monotonic time `end`; feed the watchdog with zero torque if asked."""
        while not done():
            if time.monotonic() >= end:
                return False
            self.check_interrupt("waiting for the ODrives")
            self.poll(0.0 if feed else 0.01, self._cycle)
            if feed:
                self.write((0.0, 0.0, 0.0, 0.0))
                time.sleep(self.dt)
        return True

    def configure(self, timeout_s: float) -> None:
        end = time.monotonic() + timeout_s
        self._wait(end, lambda: all(h is not None for h in self.hb))
        silent = [self.nodes[i] for i in range(4) if self.hb[i] is None]
        if silent:
            seen = sorted({self.nodes[i] for i in range(4) if self.hb[i] is not None} | set(self.foreign_nodes))
            hint = (f"heartbeats seen from node(s) {', '.join(map(str, seen))}: wrong node ID? (--drive-ids, "
                    "the ODrive's axis.config.can.node_id)" if seen else
                    "no ODrive heartbeat at all: is the bus up at the ODrives' baud rate (default 250 kbit/s), "
                    "and are they powered?")
            raise DriveError(f"no heartbeat from ODrive node(s) {', '.join(map(str, silent))} within "
                             f"{timeout_s:g} s; {hint}")
        if self.firmware == "0.6":
            self._check_versions(max(end, time.monotonic() + 0.3))
        if not self.cfg.opt("watchdog"):
            self.on_event("warning", "the ODrives' axis watchdog is taken to be off (--odrive-watchdog false): "
                                     "a silent host leaves the last torque applied")
        self._send_all(CMD_CLEAR_ERRORS, encode_clear_errors(self.firmware))
        self._send_all(CMD_SET_CONTROLLER_MODE, encode_set_controller_mode(CONTROL_MODE_TORQUE_CONTROL,
                                                                           INPUT_MODE_PASSTHROUGH))
        if self.cfg.opt("set_limits"):
            self._send_all(
                CMD_SET_LIMITS, encode_set_limits(self.cfg.opt("vel_limit"), self.cfg.opt("current_limit_a"))
            )
        for text in self.torque_warnings():
            self.on_event("warning", text)
        self.lifecycle = "inactive"
        self.on_event("info", f"four ODrives present (nodes {', '.join(map(str, self.nodes))}, firmware "
                              f"{self.firmware}): errors cleared, torque control, passthrough")

    def _check_versions(self, end: float) -> None:
        assert self.io is not None
        next_req = 0.0
        while not all(v is not None for v in self.versions) and time.monotonic() < end:
            self.check_interrupt("asking the ODrives for their versions")
            if time.monotonic() >= next_req:  # a Get_ message is answered when requested by RTR [O7]
                for i, n in enumerate(self.nodes):
                    if self.versions[i] is None:
                        self.io.request(can_id(n, CMD_GET_VERSION), 8)
                next_req = time.monotonic() + 0.1
            self.poll(0.01, self._cycle)
        missing = [self.nodes[i] for i in range(4) if self.versions[i] is None]
        if missing:
            raise DriveError(f"ODrive node(s) {', '.join(map(str, missing))} did not answer Get_Version (0x000): "
                             "firmware 0.5? then pass --odrive-firmware 0.5", exit_code=2)
        wrong = [(self.nodes[i], v) for i, v in enumerate(self.versions) if v is not None and v.fw[:2] != (0, 6)]
        if wrong:
            desc = ", ".join(f"node {n} reports {v.describe()}" for n, v in wrong)
            raise DriveError(f"ODrive firmware mismatch: {desc}; this host speaks CANSimple 0.6 (or 0.5 with "
                             "--odrive-firmware 0.5); refusing to run", exit_code=2)
        self.on_event("info", "ODrive versions: " + "; ".join(f"node {n}: {v.describe()}" for n, v in
                                                             zip(self.nodes, self.versions) if v is not None))

    def torque_warnings(self) -> list[str]:
        """What in this configuration would silently take torque away at the wheel."""
        out = []
        m, o = self.wheel_map, self.cfg.opt
        lim = o("torque_limit_nm")
        vel_limit = o("vel_limit") if o("set_limits") else 2.0
        for i in range(4):
            g = m.gear_ratio[i]
            t_motor = lim / g
            # limitVel: |torque| <= vel_gain * (vel_limit - |vel|) (controller.cpp limitVel) [O4]
            start_turn_s = vel_limit - t_motor / o("vel_gain")
            start_rad_s = max(start_turn_s, 0.0) * TWO_PI / g
            if start_rad_s < MAX_SPEED_RAD_S:
                out.append(f"wheel {i + 1} (node {m.ids[i]}): torque mode rolls torque off above "
                           f"{start_rad_s:.1f} rad/s at the wheel (vel_limit {vel_limit:g} turn/s, vel_gain "
                           f"{o('vel_gain'):.3g}, {lim:g} N*m at the wheel): raise --odrive-vel-limit")
                break
        kt = m.torque_constant_nm_per_a
        if kt is not None and o("set_limits"):
            for i in range(4):
                wheel_max = o("current_limit_a") * kt[i] * m.gear_ratio[i]
                if wheel_max < lim:
                    out.append(f"wheel {i + 1}: current_limit_a {o('current_limit_a'):g} A x {kt[i]:g} N*m/A x "
                               f"gear {m.gear_ratio[i]:g} = {wheel_max:.2f} N*m at the wheel, below the "
                               f"{lim:g} N*m torque limit: torque is clamped there")
        return out

    def activate(self, timeout_s: float) -> None:
        assert self.io is not None
        self._deactivated = False
        self._cl_requested = True
        clock = time.monotonic
        end = clock() + timeout_s
        in_cl = self._all_closed_loop
        next_try = next_ask = 0.0
        while not in_cl() and clock() < end:
            self.check_interrupt("putting the ODrives in closed loop")
            waiting = [n for i, n in enumerate(self.nodes) if not self._in_cl(i)]
            if clock() >= next_try:  # a lost Set_Axis_State, or an axis still initializing, is retried
                self._send_all(CMD_SET_AXIS_STATE, encode_set_axis_state(AXIS_STATE_CLOSED_LOOP_CONTROL), waiting)
                next_try = clock() + ENABLE_RETRY_S
            if clock() >= next_ask:
                # Ask for the heartbeat instead of waiting for the cyclic one (heartbeat_rate_ms, 100 ms
                # by default): until the host knows, the axes sit in closed loop at zero torque and the
                # robot is not driven. Waiting cost up to 100 ms there; on the emulator, whose plant and
                # disturbance start at closed loop, the robot drifted 11.5 mm in that time.
                for n in waiting:
                    self.io.request(can_id(n, CMD_HEARTBEAT), 8)
                next_ask = clock() + HEARTBEAT_ASK_S
            # Real time: feed the axis watchdog (any frame to the axis feeds it [O2 l.60]) while it arms.
            # Lockstep: every torque set advances the plant one period, so send none until the run.
            self.poll(0.0 if not self.lockstep else 0.005, self._cycle)
            if not self.lockstep:
                self.write((0.0, 0.0, 0.0, 0.0))
                time.sleep(self.dt)
        if not in_cl():
            states = ", ".join(f"node {n}: {self._hb_text(h)}" for n, h in zip(self.nodes, self.hb))
            raise DriveError(f"ODrives did not enter CLOSED_LOOP_CONTROL within {timeout_s:g} s ({states})")
        # One estimate per axis taken in closed loop, so the first control step has fresh samples.
        for n in self.nodes:
            self.io.request(can_id(n, CMD_GET_ENCODER_ESTIMATES), 8)
        # lockstep: wait for them up to the activation's own deadline (a loaded host answers late, and no
        # torque is due before the first step); real time: take what has come, the first cycles poll on
        self._wait(end if self.lockstep else clock(), self.all_fresh, feed=False)
        self.activated = True
        for i in range(4):
            self._judge(i)
        self.lifecycle = "active"
        self.on_event("info", "ODrives in CLOSED_LOOP_CONTROL")

    def _hb_text(self, h: Heartbeat | None) -> str:
        """'IDLE (axis error NONE, controller error flag)': the state and whatever blocks closed loop,
        the 0.5 motor/encoder/controller error flags included (a request is refused while one is set)."""
        if h is None:
            return "silent"
        why = [error_names(h.axis_error, self.firmware)] if h.axis_error else []
        flags = [f for b, f in ((1, "motor"), (2, "encoder"), (4, "controller")) if h.flags & b]
        if flags:
            why.append(f"{'/'.join(flags)} error flag (odrv.axisN.{flags[0]}.error; clear_errors())")
        return state_name(h.axis_state) + (f" ({', '.join(why)})" if why else "")

    def _in_cl(self, i: int) -> bool:
        """In closed loop AND usable: the activation's test (an error or a 0.5 flag is not usable)."""
        h = self.hb[i]
        return h is not None and h.axis_state == AXIS_STATE_CLOSED_LOOP_CONTROL and h.axis_error == 0 and h.flags == 0

    def _still_enabled(self, i: int) -> bool:
        """The shutdown's test: the heartbeat still says CLOSED_LOOP_CONTROL, whatever its error bits
        or flags (an axis with an error bit set may still be driving its motor)."""
        h = self.hb[i]
        return h is not None and h.axis_state == AXIS_STATE_CLOSED_LOOP_CONTROL

    def _all_closed_loop(self) -> bool:
        return all(self._in_cl(i) for i in range(4))

    def _confirm_idle(self, window_s: float) -> list[int]:
        """Wait up to `window_s` for a heartbeat from every axis newer than now that says it left
        closed loop (asking for it by RTR on 0.6; 0.5 ignores that and sends its own every
        heartbeat_rate_ms). Returns the wheel indices not confirmed: still in closed loop, or silent."""
        from mwov_hil.drives.confirm import await_replies  # needed at shutdown only

        io = self.io
        assert io is not None

        def ask(left: list[int]) -> None:
            for i in left:
                io.request(can_id(self.nodes[i], CMD_HEARTBEAT), 8)

        return await_replies(self.heartbeats, lambda: self.poll(0.005, self._cycle), window_s,
                             ok=lambda i: not self._still_enabled(i), ask=ask if self.firmware == "0.6" else None,
                             ask_every_s=0.02).left

    def deactivate(self) -> None:
        """Zero torque, Set_Axis_State(IDLE), and the drive's own word for it: a heartbeat received
        after the request whose axis_state is not CLOSED_LOOP_CONTROL. An axis still in closed loop (or
        silent) is asked again; if it still is, `not_safe` names it (the run ends non-zero, loud)."""
        if self._deactivated or self.io is None:
            return
        self._deactivated = True
        try:
            self.write((0.0, 0.0, 0.0, 0.0))
            idle = encode_set_axis_state(AXIS_STATE_IDLE)
            self._send_all(CMD_SET_AXIS_STATE, idle)
            if self._cl_requested:
                window = IDLE_CONFIRM_S
                left = self._confirm_idle(window)
                if left:
                    nodes = [self.nodes[i] for i in left]
                    self.write((0.0, 0.0, 0.0, 0.0))
                    self._send_all(CMD_SET_AXIS_STATE, idle, nodes)
                    self.on_event("warning", f"ODrive node(s) {', '.join(map(str, nodes))} did not confirm IDLE "
                                             "after the request; asked again")
                    left = self._confirm_idle(window)
                self.not_safe = [f"ODrive node {self.nodes[i]} (wheel {i + 1}): "
                                 + ("still CLOSED_LOOP_CONTROL after two IDLE requests" if self._still_enabled(i)
                                    else "no heartbeat after the IDLE request: its state is unknown") for i in left]
                for text in self.not_safe:
                    self.on_event("error", f"shutdown: {text}")
        except Exception as e:  # the bus may be gone; say so, never raise
            self.not_safe = [f"ODrive nodes {', '.join(map(str, self.nodes))}: could not send zero torque / IDLE ({e})"]
            self.on_event("error", f"shutdown: could not send zero torque / IDLE: {e}")
        self.lifecycle = "inactive"

    def extra_counters(self) -> dict[str, Any]:
        return {
            "frames_rejected": sum(self.rejected.values()),
            "rejected_by": dict(self.rejected),
            "frames_lost": None,  # no counter: a lost frame cannot be told from a late one
            "clamped": self.clamped,
            "non_finite_commands": self.non_finite_cmd,
            "estimates_gated": self.gated,
            "heartbeats": list(self.heartbeats),
            "foreign_heartbeat_nodes": dict(self.foreign_nodes),
            "versions": [v.describe() if v else None for v in self.versions],
        }
