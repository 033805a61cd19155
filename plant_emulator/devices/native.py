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

from dataclasses import dataclass
from typing import Any, Sequence

import can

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


_ENABLED, _FAULT = int(FeedbackStatus.ENABLED), int(FeedbackStatus.FAULT)
_LIMITED, _TIMEOUT = int(FeedbackStatus.TORQUE_LIMITED), int(FeedbackStatus.CMD_TIMEOUT)
_DRV_TIMEOUT = int(DriverFault.COMMAND_TIMEOUT)
_STATUS = tuple(FeedbackStatus(i) for i in range((_ENABLED | _FAULT | _LIMITED | _TIMEOUT) + 1))


@dataclass
class NativeDriver:
    node: int
    state: DriverState = DriverState.DISABLED
    faults: DriverFault = DriverFault(0)
    torque_cmd_nm: float = 0.0  # last valid command for this wheel (wire sign)
    limited: bool = False
    rx_errors: int = 0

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
        if self.state != DriverState.ENABLED:
            self.limited = False
            return 0.0
        t = self.torque_cmd_nm
        self.limited = abs(t) > limit_nm
        return max(-limit_nm, min(limit_nm, t))

    def feedback_status(self) -> FeedbackStatus:
        # Plain int arithmetic and a table: enum.Flag's | and & cost ~1-3 us each, and this runs for four
        # wheels every period (it was 13 us a call under load, 1.1 us now).
        st = 0
        if self.state == DriverState.ENABLED:
            st = _ENABLED
        elif self.state == DriverState.FAULT:
            st = _FAULT
        if self.limited:
            st |= _LIMITED
        if int(self.faults) & _DRV_TIMEOUT:
            st |= _TIMEOUT
        return _STATUS[st]


class NativeDevices(DeviceSet):
    name = "native"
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
        self.drivers = [NativeDriver(m.ids[i]) for i in range(4)]  # index = wheel
        self._wheel_of_node = {n: i for i, n in enumerate(m.ids)}
        self.decoder = FrameDecoder({HOST_COMMAND_ID, WHEEL_TORQUE_CMD_ID})
        self.fb_counters = [RollingCounter() for _ in range(4)]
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
        m = self.decoder.decode(can_id, data)
        if m is None:
            self.rx_rejected += 1
            for d in self.drivers:
                d.rx_errors = min(d.rx_errors + 1, 255)
            return False
        if isinstance(m, TorqueCommand):
            for d in self.drivers:
                if d.state == DriverState.ENABLED:
                    d.torque_cmd_nm = m.torques_nm[d.node - 1]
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
        sign, enc, ids, counters = self.wheel_map.sign, self._fb_encode, self._fb_ids, self.fb_counters
        frames = []
        for i, d in enumerate(self.drivers):
            angle = sign[i] * q_rad[i]
            if glitch and i in glitch:
                angle += glitch[i]  # a wild value with a valid CRC
            frames.append((ids[i], enc[i](angle, sign[i] * w_rad_s[i], int(d.feedback_status()), counters[i].next())))
        self.send_many(frames)  # the four in one go (the emulator batches them for the bus)

    def send_status(self) -> None:
        for i, d in enumerate(self.drivers):
            msg = DriverStatus(d.node, d.state, d.faults, int(round(self.temperature_c)), self.bus_voltage_v,
                               self.protocol_version, d.rx_errors, self.st_counters[i].next())
            self.send(DRIVER_STATUS_IDS[d.node - 1], encode_driver_status(msg))

    def reset(self, i: int) -> None:
        self.drivers[i].reset()
        self.fb_counters[i] = RollingCounter()
        self.st_counters[i] = RollingCounter()
        self.send_status()
