"""The native protocol's drivers (firmware_proto/mwov.dbc), device side: what the firmware built from
the DBC does.

State machine per driver (DriverStatus.State): DISABLED -> (ENABLE) -> ENABLED; any fault -> FAULT
(torque 0), latched until CLEAR_FAULTS, after which the driver is DISABLED and needs ENABLE again.
An emergency stop is a fault (ESTOP bit). The command watchdog trips when an ENABLED driver has had
no valid torque command for `cmd_timeout_s`. Feedback every plant period, heartbeats at the status
rate and at once after any state change. Frames the drivers cannot accept are counted (and raise
the DriverStatus rx_errors byte), never raised.
"""

from __future__ import annotations

from typing import Any, Sequence

import can
import numpy as np

from mwov_hil.protocol import (
    DRIVER_STATUS_IDS,
    HOST_COMMAND_ID,
    PROTOCOL_VERSION,
    WHEEL_FEEDBACK_IDS,
    WHEEL_TORQUE_CMD_ID,
    Command,
    DriverFault,
    DriverState,
    DriverStatus,
    FeedbackStatus,
    FrameDecoder,
    HostCommand,
    RollingCounter,
    TorqueCommand,
    encode_driver_status,
    feedback_encoder,
)
from plant_emulator.devices.base import DeviceSet
from mwov_hil.model.plant_compiled import HAVE_COMPILED
from mwov_hil.protocol.clamp import DEFAULT_CLAMP_STATS
from mwov_hil.protocol.crc import CRC8_INIT, CRC8_TABLE
from mwov_hil.protocol.layout import layouts
from plant_emulator.devices.native_compiled import (
    E2E_SKIPPED,
    FAULTS,
    LIMITED,
    RES_CLAMPED_V,
    RES_FALLBACK,
    RES_NONFINITE_A,
    RES_NONFINITE_V,
    RES_SIZE,
    RX_BAD_CRC,
    RX_ERRORS,
    RX_OK,
    RX_STALE,
    RX_WRONG_DLC,
    STATE,
    feedback_encode,
    period_native,
    period_step,
    torque_rx,
)


_ENABLED, _FAULT = int(FeedbackStatus.ENABLED), int(FeedbackStatus.FAULT)
_LIMITED, _TIMEOUT = int(FeedbackStatus.TORQUE_LIMITED), int(FeedbackStatus.CMD_TIMEOUT)
_DRV_TIMEOUT = int(DriverFault.COMMAND_TIMEOUT)
_STATUS = tuple(FeedbackStatus(i) for i in range((_ENABLED | _FAULT | _LIMITED | _TIMEOUT) + 1))


_STATES = tuple(DriverState)  # by value 0, 1, 2
_EN, _FL = int(DriverState.ENABLED), int(DriverState.FAULT)
_FAULTS = tuple(DriverFault(i) for i in range(int(sum(DriverFault)) + 1))


class NativeDriver:
    """One driver's state. Its fields are views of row `i` of the set's arrays (`ints`: state, faults, limited,
    rx_errors; `torques`: the last valid command, wire sign), which the compiled period (devices/native_compiled.py)
    reads and writes in place; alone (no arrays given) it has its own."""

    __slots__ = ("node", "_row", "_cmd", "_i")

    def __init__(self, node: int, ints: np.ndarray | None = None, torques: np.ndarray | None = None, i: int = 0,
                 ) -> None:
        if ints is None or torques is None:
            ints, torques, i = np.zeros((1, 4), np.int64), np.zeros(1), 0
        self.node = node
        self._row = ints[i]
        self._cmd = torques
        self._i = i

    @property
    def state(self) -> DriverState:
        return _STATES[self._row[STATE]]

    @state.setter
    def state(self, v: DriverState) -> None:
        self._row[STATE] = int(v)

    @property
    def faults(self) -> DriverFault:
        return _FAULTS[self._row[FAULTS]]

    @faults.setter
    def faults(self, v: DriverFault) -> None:
        self._row[FAULTS] = int(v)

    @property
    def torque_cmd_nm(self) -> float:
        """Last valid command for this wheel (wire sign)."""
        return float(self._cmd[self._i])

    @torque_cmd_nm.setter
    def torque_cmd_nm(self, v: float) -> None:
        self._cmd[self._i] = v

    @property
    def limited(self) -> bool:
        return bool(self._row[LIMITED])

    @limited.setter
    def limited(self, v: bool) -> None:
        self._row[LIMITED] = 1 if v else 0

    @property
    def rx_errors(self) -> int:
        return int(self._row[RX_ERRORS])

    @rx_errors.setter
    def rx_errors(self, v: int) -> None:
        self._row[RX_ERRORS] = v

    def __repr__(self) -> str:
        return (f"NativeDriver(node={self.node}, state={self.state!r}, faults={self.faults!r}, "
                f"torque_cmd_nm={self.torque_cmd_nm}, limited={self.limited}, rx_errors={self.rx_errors})")

    def command(self, cmd: int) -> str | None:
        """Apply a host command; return a short event text when the state changes."""
        before = self.state
        if cmd == Command.ENABLE:
            if self.state == DriverState.DISABLED:
                self.state = DriverState.ENABLED
                self.torque_cmd_nm = 0.0
        elif cmd == Command.DISABLE:
            if self.state == DriverState.ENABLED:
                self.state = DriverState.DISABLED
            self.torque_cmd_nm = 0.0
        elif cmd == Command.EMERGENCY_STOP:
            self.fault(DriverFault.ESTOP)
        elif cmd == Command.CLEAR_FAULTS:
            self.faults = DriverFault(0)
            if self.state == DriverState.FAULT:
                self.state = DriverState.DISABLED
        if self.state != before:
            return f"driver {self.node}: {before.name.lower()} -> {self.state.name.lower()}"
        return None

    def reset(self) -> None:
        """A power-on reset: disabled, torque 0, DRIVER_RESET flagged until CLEAR_FAULTS."""
        self.state = DriverState.DISABLED
        self.faults = DriverFault.DRIVER_RESET
        self.torque_cmd_nm = 0.0
        self.limited = False
        self.rx_errors = 0

    def fault(self, bit: DriverFault) -> None:
        self.faults |= bit
        self.state = DriverState.FAULT
        self.torque_cmd_nm = 0.0

    def applied_torque(self, limit_nm: float) -> float:
        """Torque the driver produces: zero unless enabled; clamped to the driver limit."""
        row = self._row  # (the array row itself: four property reads and writes cost ~1 us a wheel)
        if row[STATE] != _EN:
            row[LIMITED] = 0
            return 0.0
        t = float(self._cmd[self._i])
        row[LIMITED] = 1 if abs(t) > limit_nm else 0
        return max(-limit_nm, min(limit_nm, t))

    def feedback_status(self) -> FeedbackStatus:
        # Plain int arithmetic and a table: enum.Flag's | and & cost ~1-3 us each, and this runs for four
        # wheels every period (it was 13 us a call under load, 1.1 us now).
        state, faults, limited, _ = self._row.tolist()
        st = 0
        if state == _EN:
            st = _ENABLED
        elif state == _FL:
            st = _FAULT
        if limited:
            st |= _LIMITED
        if faults & _DRV_TIMEOUT:
            st |= _TIMEOUT
        return _STATUS[st]


class NativeDevices(DeviceSet):
    name = "native"
    feedback_every_period = True  # WheelFeedback at 1 kHz on the driver's own timer
    classic_only = True

    @classmethod
    def emulator_options(cls, cfg: Any) -> dict[str, Any]:
        return {"protocol_version": cfg.protocol_version, "temperature_c": cfg.temperature_c,
                "bus_voltage_v": cfg.bus_voltage_v}

    @classmethod
    def ready_note(cls, cfg: Any) -> str:
        return f", protocol 0x{cfg.protocol_version:04X}"

    def __init__(self, *a: Any, protocol_version: int = PROTOCOL_VERSION, temperature_c: float = 35.0,
                 bus_voltage_v: float = 24.0, **k: Any) -> None:
        super().__init__(*a, **k)
        m = self.wheel_map
        # the drivers' state, wheel order (NativeDriver's fields are views of these rows): the compiled period
        # reads and writes it in place
        self._ints = np.zeros((4, 4), np.int64)
        self._cmd = np.zeros(4)
        self.drivers = [NativeDriver(m.ids[i], self._ints, self._cmd, i) for i in range(4)]  # index = wheel
        self._wheel_of_node = {n: i for i, n in enumerate(m.ids)}
        self.decoder = FrameDecoder({HOST_COMMAND_ID, WHEEL_TORQUE_CMD_ID})
        self._fbc = np.zeros(4, np.int64)  # the feedback frames' rolling counters (RollingCounter's values)
        #: the compiled period is in use (`use_compiled`; set by the emulator before the first frame, never unset)
        self.compiled: _Compiled | None = None
        # encode_wheel_feedback per node with the layout's constants taken once (the same bytes): the four
        # feedback frames of every period were the emulator's largest cost
        self._fb_encode = [feedback_encoder(d.node) for d in self.drivers]
        self._fb_ids = [WHEEL_FEEDBACK_IDS[d.node - 1] for d in self.drivers]
        self.st_counters = [RollingCounter() for _ in range(4)]
        self.protocol_version = protocol_version
        self.temperature_c = temperature_c
        self.bus_voltage_v = bus_voltage_v
        self._running = False
        self.last_cmd_wall: float | None = None

    @property
    def running(self) -> bool:
        return self._running

    def ids(self) -> set[int]:
        return {HOST_COMMAND_ID, WHEEL_TORQUE_CMD_ID, *WHEEL_FEEDBACK_IDS, *DRIVER_STATUS_IDS}

    # -- receive --------------------------------------------------------------------------------
    def handle(self, msg: can.Message, now: float) -> bool:
        return self.handle_frame(msg.arbitration_id, bytes(msg.data), now, 0)

    def handle_frame(self, can_id: int, data: bytes, now: float, stamp_ns: int) -> bool:
        k = self.compiled
        if k is not None and can_id == WHEEL_TORQUE_CMD_ID and type(data) is bytes:
            return self._torque_compiled(k, data, now)
        m = self.decoder.decode(can_id, data)
        if m is None:
            self._rejected()
            return False
        if isinstance(m, TorqueCommand):
            ints, cmd, t = self._ints, self._cmd, m.torques_nm
            for i, d in enumerate(self.drivers):
                if ints[i, STATE] == _EN:
                    cmd[i] = t[d.node - 1]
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
                self.send_status()  # tell the host at once, not at the next heartbeat
            if int(m.command) == Command.ENABLE and any(d.state == DriverState.ENABLED for d in self.drivers):
                if not self._running:
                    self._running = True
                    self.on_event("plant clock started")
                self.last_cmd_wall = now  # the watchdog counts from the enable
        return False

    def _rejected(self) -> None:
        self.rx_rejected += 1
        for d in self.drivers:
            d.rx_errors = min(d.rx_errors + 1, 255)

    def _torque_compiled(self, k: _Compiled, data: bytes, now: float) -> bool:
        """`handle_frame` of a WheelTorqueCmd frame by the compiled checks (the decoder's counts, the same order)."""
        return self._counted(k, torque_rx(data, k.cmd_dlc, k.cmd_id_state, k.tbl, k.e2e, k.tp, k.cmd_scale, self._ints,
                                          k.nodes, self._cmd), now)

    def _counted(self, k: _Compiled, r: int, now: float) -> bool:
        """The decoder's counts and the watchdog's clock for a torque frame the kernels checked (`r`: RX_*)."""
        c = self.decoder.counters
        c.received += 1
        if r == RX_OK:
            c.accepted += 1
            lost = int(k.e2e[E2E_SKIPPED])
            if lost:
                c.skipped += lost
                e2e = self.decoder.e2e
                e2e.skipped[WHEEL_TORQUE_CMD_ID] += lost
                e2e.skipped_total += lost
            self.last_cmd_wall = now
            return True
        if r == RX_WRONG_DLC:
            c.wrong_dlc += 1
        elif r == RX_BAD_CRC:
            c.bad_crc += 1
        elif r == RX_STALE:
            c.stale += 1
        else:
            c.out_of_order += 1
        self._rejected()
        return False

    # -- time -----------------------------------------------------------------------------------
    def tick(self, now: float, k: int) -> None:
        if self.last_cmd_wall is None or now - self.last_cmd_wall <= self.limits.cmd_timeout_s:
            return
        tripped = False
        for d in self.drivers:
            if d.state == DriverState.ENABLED:
                d.fault(DriverFault.COMMAND_TIMEOUT)
                tripped = True
        if tripped:
            self.watchdog_trips += 1
            self.timeout_at_wall = now
            self.on_event(f"watchdog: no valid command for {(now - self.last_cmd_wall) * 1e3:.1f} ms, torque zeroed")

    def torques(self, w_rad_s: Sequence[float]) -> list[float]:
        lim, sign = self.limits.torque_limit_nm, self.wheel_map.sign
        return [sign[i] * d.applied_torque(lim) for i, d in enumerate(self.drivers)]

    # -- transmit -------------------------------------------------------------------------------
    def send_feedback(self, q_rad: Sequence[float], w_rad_s: Sequence[float], k: int,
                      glitch: dict[int, float] | None = None) -> None:
        self.send_many(self.feedback_frames(q_rad, w_rad_s, glitch))  # the four in one go (the emulator batches them)

    def feedback_frames(self, q_rad: Sequence[float], w_rad_s: Sequence[float],
                        glitch: dict[int, float] | None = None) -> list[tuple[int, bytes]]:
        """The four feedback frames (CAN ID, data) of this plant state, wheel order; their counters move on."""
        sign, enc, ids, counters = self.wheel_map.sign, self._fb_encode, self._fb_ids, self._fbc
        frames = []
        for i, d in enumerate(self.drivers):
            angle = sign[i] * q_rad[i]
            if glitch and i in glitch:
                angle += glitch[i]  # a wild value with a valid CRC
            c = int(counters[i])
            counters[i] = (c + 1) % 16
            frames.append((ids[i], enc[i](angle, sign[i] * w_rad_s[i], int(d.feedback_status()), c)))
        return frames

    # -- the compiled period (devices/native_compiled.py) ----------------------------------------
    def use_compiled(self) -> bool:
        """From now on take the compiled period: torque frames checked by `torque_rx`, `step_compiled` and
        `feedback_compiled` for the emulator. False (nothing changes) without numba or with a layout the kernels
        were not written for. Called before the first frame."""
        if self.compiled is None and HAVE_COMPILED:
            self.compiled = _Compiled.build(self.wheel_map.ids, self.wheel_map.sign, self.limits.torque_limit_nm)
        return self.compiled is not None

    def step_compiled(self, plant: Any, dt: float) -> bool:
        """`torques` and the CompiledPlant's `step` of one period in one compiled call; True when the four
        drivers' torques are all zero (what `torques(...) == [0.0] * 4` says)."""
        k = self.compiled
        assert k is not None
        return bool(plant.step_with(period_step, dt, self._ints, self._cmd, k.sign, k.drv_lim))

    def period_compiled(self, plant: Any, dt: float, data: bytes, now: float,
                        ) -> tuple[bool, list[tuple[int, bytes]]] | None:
        """A real-time period whose one frame is this torque command, in one compiled call: `handle_frame`, then (the
        watchdog cannot trip: the command is at `now`) `step_compiled` and `feedback_compiled`. Returns (the four
        torques are zero, the feedback frames); None when the checks rejected the frame (counted as `handle_frame`
        counts it; nothing stepped, nothing encoded)."""
        k = self.compiled
        assert k is not None
        r = plant.step_with(period_native, dt, data, k.ki, k.kf, k.tbl, k.e2e, self._ints, self._cmd, k.sign,
                            self._fbc, k.out, k.res)
        if r < 0:
            self._counted(k, -r, now)
            return None
        self._counted(k, RX_OK, now)
        if r & 2:  # (nothing encoded, no counter moved)
            st = plant.state
            return bool(r & 1), self.feedback_frames(st[0:4], st[4:8])
        if r & 4:
            k.count_clamps()
        b = k.out.tobytes()
        ids = self._fb_ids
        return bool(r & 1), [(ids[0], b[0:7]), (ids[1], b[7:14]), (ids[2], b[14:21]), (ids[3], b[21:28])]

    def feedback_compiled(self, state: Sequence[float]) -> list[tuple[int, bytes]]:
        """`feedback_frames(state[0:4], state[4:8])` by one compiled call (the same bytes and counts)."""
        k = self.compiled
        assert k is not None
        qw = k.qw
        qw[:] = state[0:8]
        r = feedback_encode(qw, self._ints, self._fbc, k.sign, k.pf, k.pi, k.fb_id_state, k.tbl, k.out, k.res)
        if r:
            if k.res[RES_FALLBACK]:  # (nothing encoded, no counter moved)
                return self.feedback_frames(state[0:4], state[4:8])
            k.count_clamps()
        b = k.out.tobytes()
        ids = self._fb_ids
        return [(ids[0], b[0:7]), (ids[1], b[7:14]), (ids[2], b[14:21]), (ids[3], b[21:28])]

    def send_status(self) -> None:
        for i, d in enumerate(self.drivers):
            msg = DriverStatus(d.node, d.state, d.faults, int(round(self.temperature_c)), self.bus_voltage_v,
                               self.protocol_version, d.rx_errors, self.st_counters[i].next())
            self.send(DRIVER_STATUS_IDS[d.node - 1], encode_driver_status(msg))

    def reset(self, i: int) -> None:
        self.drivers[i].reset()
        self._fbc[i] = 0
        self.st_counters[i] = RollingCounter()
        self.send_status()


def _id_state(can_id: int) -> int:
    """The CRC-8 register after a frame's 11-bit ID, its 2 little-endian bytes (protocol/crc.py `frame_crc`)."""
    crc = CRC8_TABLE[CRC8_INIT ^ (can_id & 0xFF)]
    return CRC8_TABLE[crc ^ ((can_id >> 8) & 0xFF)]


class _Compiled:
    """The constants and buffers of the compiled period: the layouts' plans, the CRC table, the E2E state of the
    torque command's ID (its only copy while the compiled period runs)."""

    nodes: np.ndarray
    sign: np.ndarray
    drv_lim: float
    pf: np.ndarray
    pi: np.ndarray
    fb_id_state: np.ndarray
    tp: np.ndarray
    cmd_scale: float
    cmd_dlc: int
    cmd_id_state: int
    ki: np.ndarray
    kf: np.ndarray

    def __init__(self) -> None:
        self.tbl = np.array(CRC8_TABLE, np.int64)
        self.e2e = np.array([-1, -1, 0], np.int64)
        self.qw = np.zeros(8)
        self.out = np.zeros(28, np.uint8)
        self.res = np.zeros(RES_SIZE, np.int64)
        self.keys: list[tuple[str, str]] = []

    @classmethod
    def build(cls, nodes: Sequence[int], sign: Sequence[int], drv_lim: float) -> _Compiled | None:
        k = cls()
        k.nodes = np.array(nodes, np.int64)
        k.sign = np.array([float(x) for x in sign])
        k.drv_lim = float(drv_lim)
        lays = layouts()
        plans = []
        for node in nodes:
            fl = lays[f"WheelFeedback{node}"]
            (ma, sa, mska, _, _, _, _, ka, keya), (mv, sv, mskv, lov, hiv, rlov, rhiv, kv, keyv), \
                (ms, ss, msks, _, _, rlos, rhis, _, _) = fl.encode_plan
            if (ma, mv, ms) != ("wrap", "clamp", "exact") or fl.dlc != 7 or (rlos, rhis) != (0, 15):
                return None
            plans.append(((float(ka), float(kv), float(lov), float(hiv)),
                          (sa, mska, sv, mskv, rlov, rhiv, ss, msks, fl.counter_shift)))
            k.keys.append((keya, keyv))
        if len(set(plans)) != 1:  # (one plan for the four: the DBC's)
            return None
        k.pf = np.array(plans[0][0])
        k.pi = np.array(plans[0][1], np.int64)
        k.fb_id_state = np.array([_id_state(WHEEL_FEEDBACK_IDS[n - 1]) for n in nodes], np.int64)
        fl = lays["WheelTorqueCmd"]
        sigs = [fl.signal(f"Torque{j}") for j in range(1, 5)]
        if len({(x.mask, x.sign_bit, x.scale) for x in sigs}) != 1 or fl.dlc != 8:
            return None
        k.tp = np.array([x.start for x in sigs] + [sigs[0].mask, sigs[0].sign_bit, fl.counter_shift], np.int64)
        k.cmd_scale = float(sigs[0].scale)
        k.cmd_dlc = fl.dlc
        k.cmd_id_state = _id_state(WHEEL_TORQUE_CMD_ID)
        k.ki = np.array([k.cmd_dlc, k.cmd_id_state, *k.tp, *k.nodes, *k.pi, *k.fb_id_state], np.int64)
        k.kf = np.array([k.cmd_scale, k.drv_lim, *k.pf])
        k._load()
        return k

    def _load(self) -> None:
        """Each kernel called once on scratch data, with the argument types of the run: compiled (or loaded from the
        cache) now, not in the first period."""
        ints, cmd, c = np.zeros((4, 4), np.int64), np.zeros(4), np.zeros(20)
        period_step(c, np.zeros(11), np.zeros(4), np.zeros(9), 0, 1e-3, 1.0, ints, cmd, self.sign, self.drv_lim)
        feedback_encode(self.qw, ints, np.zeros(4, np.int64), self.sign, self.pf, self.pi, self.fb_id_state, self.tbl,
                        np.zeros(28, np.uint8), np.zeros(RES_SIZE, np.int64))
        torque_rx(bytes(8), self.cmd_dlc, self.cmd_id_state, self.tbl, np.array([-1, -1, 0], np.int64), self.tp,
                  self.cmd_scale, ints, self.nodes, cmd)
        period_native(c, np.zeros(11), np.zeros(4), np.zeros(9), 0, 1e-3, 1.0, bytes(8), self.ki, self.kf, self.tbl,
                      np.array([-1, -1, 0], np.int64), ints, cmd, self.sign, np.zeros(4, np.int64),
                      np.zeros(28, np.uint8), np.zeros(RES_SIZE, np.int64))

    def count_clamps(self) -> None:
        """The kernel's clamp and NaN counts into ClampStats, as the feedback encoder counts them."""
        st, res = DEFAULT_CLAMP_STATS, self.res
        for i, (keya, keyv) in enumerate(self.keys):
            if res[RES_CLAMPED_V + i]:
                st.clamped[keyv] += int(res[RES_CLAMPED_V + i])
            if res[RES_NONFINITE_A + i]:
                st.non_finite[keya] += int(res[RES_NONFINITE_A + i])
            if res[RES_NONFINITE_V + i]:
                st.non_finite[keyv] += int(res[RES_NONFINITE_V + i])
