"""The four motor drivers' state machines: enable/disable/e-stop, command watchdog, torque limit.

States (DriverStatus.State): DISABLED -> (enable) -> ENABLED; any fault -> FAULT (torque 0), which
latches until CLEAR_FAULTS, after which the driver is DISABLED and needs ENABLE again. An emergency
stop is a fault (ESTOP bit). The watchdog trips when an ENABLED driver has had no valid torque
command for `cmd_timeout_s`.
"""

from __future__ import annotations

from dataclasses import dataclass

from mwov_hil.protocol import Command, DriverFault, DriverState, FeedbackStatus


@dataclass
class Driver:
    node: int
    state: DriverState = DriverState.DISABLED
    faults: DriverFault = DriverFault(0)
    torque_cmd_nm: float = 0.0  # last valid command for this wheel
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
        """Torque the driver actually produces: zero unless enabled; clamped to the driver limit."""
        if self.state != DriverState.ENABLED:
            self.limited = False
            return 0.0
        t = self.torque_cmd_nm
        self.limited = abs(t) > limit_nm
        return max(-limit_nm, min(limit_nm, t))

    def feedback_status(self) -> FeedbackStatus:
        st = FeedbackStatus(0)
        if self.state == DriverState.ENABLED:
            st |= FeedbackStatus.ENABLED
        if self.state == DriverState.FAULT:
            st |= FeedbackStatus.FAULT
        if self.limited:
            st |= FeedbackStatus.TORQUE_LIMITED
        if self.faults & DriverFault.COMMAND_TIMEOUT:
            st |= FeedbackStatus.CMD_TIMEOUT
        return st
