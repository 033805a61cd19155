"""What the frames mean, as frozen dataclasses with units in the field names.

No bytes here (that is :mod:`codec`); these objects are what the runtime, the emulator and the log
exchange. Wheel/node numbering: node i = wheel i of eq (1) of the paper.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

__all__ = [
    "Command",
    "DriverState",
    "FeedbackStatus",
    "DriverFault",
    "HostCommand",
    "TorqueCommand",
    "WheelFeedback",
    "DriverStatus",
    "GroundTruthPose",
    "Message",
    "node_mask",
]


class Command(enum.IntEnum):
    """``HostCommand.Command`` value table."""

    NONE = 0
    ENABLE = 1
    DISABLE = 2
    EMERGENCY_STOP = 3
    CLEAR_FAULTS = 4


class DriverState(enum.IntEnum):
    """``DriverStatus.State`` value table."""

    DISABLED = 0
    ENABLED = 1
    FAULT = 2


class FeedbackStatus(enum.IntFlag):
    """``WheelFeedback.Status`` bits."""

    ENABLED = 1 << 0
    FAULT = 1 << 1
    TORQUE_LIMITED = 1 << 2
    CMD_TIMEOUT = 1 << 3


class DriverFault(enum.IntFlag):
    """``DriverStatus.Faults`` bits (latched until ``Command.CLEAR_FAULTS``)."""

    COMMAND_TIMEOUT = 1 << 0
    OVER_TEMPERATURE = 1 << 1
    CRC_ERRORS = 1 << 2
    OVER_CURRENT = 1 << 3
    DRIVER_RESET = 1 << 4
    PROTOCOL_MISMATCH = 1 << 5
    ESTOP = 1 << 6


def node_mask(*nodes: int) -> int:
    """NodeMask selecting ``nodes`` (1..4): bit i-1 = node i. ``node_mask(1, 2, 3, 4) == 0xF``."""
    mask = 0
    for n in nodes:
        if not 1 <= n <= 4:
            raise ValueError(f"node must be 1..4, got {n!r}")
        mask |= 1 << (n - 1)
    return mask


@dataclass(frozen=True, slots=True)
class HostCommand:
    """Host -> drivers command (0x010). ``counter`` is the 4-bit rolling counter (0..15)."""

    command: Command | int
    node_mask: int
    counter: int = 0


@dataclass(frozen=True, slots=True)
class TorqueCommand:
    """Host -> drivers wheel torques (0x100): ``torques_nm[i-1]`` for wheel i of eq (1), N·m."""

    torques_nm: tuple[float, float, float, float]
    counter: int = 0


@dataclass(frozen=True, slots=True)
class WheelFeedback:
    """Driver ``node`` -> host (0x200 + node).

    ``angle_rad`` is the angle *as transmitted*: wrapped modulo 2^24 counts of 1e-4 rad into
    [-838.8608, 838.8607] rad. Use :class:`~mwov_hil.protocol.unwrap.AngleUnwrapper` for the
    multi-turn angle. ``velocity_rad_s`` is the wheel angular velocity, rad/s.
    """

    node: int
    angle_rad: float
    velocity_rad_s: float
    status: FeedbackStatus
    counter: int = 0


@dataclass(frozen=True, slots=True)
class DriverStatus:
    """Driver ``node`` -> host 10 Hz heartbeat (0x700 + node)."""

    node: int
    state: DriverState | int
    faults: DriverFault
    temperature_c: int
    bus_voltage_v: float
    protocol_version: int
    rx_errors: int
    counter: int = 0


@dataclass(frozen=True, slots=True)
class GroundTruthPose:
    """Emulator -> host true pose (0x300), analysis only: x, y in frame O (m), heading in [-π, π)."""

    x_m: float
    y_m: float
    phi_rad: float
    counter: int = 0


#: Any decoded protocol message.
Message = HostCommand | TorqueCommand | WheelFeedback | DriverStatus | GroundTruthPose
