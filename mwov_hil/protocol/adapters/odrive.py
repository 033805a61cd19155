"""ODrive CANSimple profile (one ODrive axis per wheel).

Arbitration ID = ``node_id << 5 | cmd_id`` (node_id 0..63, 11-bit standard IDs), little-endian:

- ``Set_Input_Torque`` (cmd 0x00E), host -> axis: float32 torque, N·m at the motor (DLC 4).
- ``Get_Encoder_Estimates`` (cmd 0x009), axis -> host: float32 position (turns, multi-turn) and
  float32 velocity (turns/s) at the motor (DLC 8).
- ``Heartbeat`` (cmd 0x001), axis -> host: uint32 axis_error, uint8 axis_state, ... (DLC 8).

CANSimple has **no CRC and no rolling counter**: a repeated or stale frame cannot be detected above
the CAN controller's own CRC-15. Configure the ODrive's axis watchdog so that a silent host stops
the motor, and send torques every cycle. The position is a float32: at 1000 motor turns its
resolution is ~6e-5 turns.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass

from ..clamp import ClampStats
from ..messages import FeedbackStatus
from .base import DriverProfile, Frame, WheelMeasurement, coerce_frame

__all__ = ["OdriveProfile", "PROFILE", "CMD_HEARTBEAT", "CMD_GET_ENCODER_ESTIMATES", "CMD_SET_INPUT_TORQUE", "AXIS_STATE_CLOSED_LOOP_CONTROL"]

CMD_HEARTBEAT = 0x001
CMD_GET_ENCODER_ESTIMATES = 0x009
CMD_SET_INPUT_TORQUE = 0x00E
#: ODrive AxisState value of closed-loop control (the only state in which torque commands act).
AXIS_STATE_CLOSED_LOOP_CONTROL = 8

_F32 = struct.Struct("<f")
_F32X2 = struct.Struct("<ff")
_HEARTBEAT = struct.Struct("<IB")  # axis_error, axis_state (the rest of the frame is not used)
_TWO_PI = 2.0 * math.pi


@dataclass
class OdriveCounters:
    """Receive accounting: ``received == accepted + heartbeats + ignored + malformed``."""

    received: int = 0
    accepted: int = 0  # encoder estimates turned into measurements
    heartbeats: int = 0
    ignored: int = 0  # other node or command, or not an 11-bit integer ID
    malformed: int = 0  # wrong length or non-finite floats


@dataclass
class _Heartbeat:
    axis_error: int = 0
    axis_state: int = 0


class OdriveProfile(DriverProfile):
    """Wheel i is the ODrive axis with CAN node ``node_ids[i-1]``.

    ``gear_ratio``: motor turns per wheel turn (torque at the motor = wheel torque / ratio).
    ``torque_limit_nm``: wheel torque magnitude the host will ever command (clamped, counted).
    """

    name = "odrive"
    has_e2e = False

    def __init__(
        self,
        node_ids: Sequence[int] = (1, 2, 3, 4),
        gear_ratio: float = 1.0,
        torque_limit_nm: float = 32.0,
    ) -> None:
        if len(node_ids) != 4 or len(set(node_ids)) != 4 or not all(0 <= n <= 63 for n in node_ids):
            raise ValueError(f"need 4 distinct ODrive node IDs in 0..63, got {node_ids!r}")
        if not gear_ratio > 0 or not torque_limit_nm > 0:
            raise ValueError("gear_ratio and torque_limit_nm must be > 0")
        self.node_ids = tuple(node_ids)
        self.gear_ratio = float(gear_ratio)
        self.torque_limit_nm = float(torque_limit_nm)
        self._wheel_of_node = {n: i + 1 for i, n in enumerate(self.node_ids)}
        self.clamp_stats = ClampStats()
        self.counters = OdriveCounters()
        self.heartbeats: dict[int, _Heartbeat] = {}  # wheel -> last heartbeat

    def encode_torques(self, torques_nm: Sequence[float]) -> list[Frame]:
        """Four Set_Input_Torque frames (motor-side N·m = wheel N·m / gear_ratio)."""
        if len(torques_nm) != 4:
            raise ValueError(f"need 4 torques, got {len(torques_nm)}")
        frames = []
        lim = self.torque_limit_nm
        for wheel, (node, t) in enumerate(zip(self.node_ids, torques_nm), start=1):
            t = float(t)
            if t != t:  # never put NaN on the wire: a float32 NaN torque is undefined behaviour on the drive
                self.clamp_stats.non_finite[f"odrive.torque{wheel}"] += 1
                t = 0.0
            elif abs(t) > lim:
                self.clamp_stats.clamped[f"odrive.torque{wheel}"] += 1
                t = math.copysign(lim, t)
            frames.append((node << 5 | CMD_SET_INPUT_TORQUE, _F32.pack(t / self.gear_ratio)))
        return frames

    def decode(self, can_id: int, data: bytes) -> WheelMeasurement | None:
        c = self.counters
        c.received += 1
        fid, payload = coerce_frame(can_id, data)
        if fid is None or not 0 <= fid <= 0x7FF:
            c.ignored += 1
            return None
        wheel = self._wheel_of_node.get(fid >> 5)
        cmd = fid & 0x1F
        if wheel is None or cmd not in (CMD_GET_ENCODER_ESTIMATES, CMD_HEARTBEAT):
            c.ignored += 1
            return None
        if payload is None or len(payload) != 8:
            c.malformed += 1
            return None
        if cmd == CMD_HEARTBEAT:
            err, state = _HEARTBEAT.unpack_from(payload)
            self.heartbeats[wheel] = _Heartbeat(err, state)
            c.heartbeats += 1
            return None
        pos_turns, vel_turns_s = _F32X2.unpack(payload)
        if not (math.isfinite(pos_turns) and math.isfinite(vel_turns_s)):
            c.malformed += 1
            return None
        c.accepted += 1
        k = _TWO_PI / self.gear_ratio
        return WheelMeasurement(wheel, pos_turns * k, vel_turns_s * k, self._status(wheel))

    def _status(self, wheel: int) -> FeedbackStatus | None:
        hb = self.heartbeats.get(wheel)
        if hb is None:
            return None
        s = FeedbackStatus(0)
        if hb.axis_state == AXIS_STATE_CLOSED_LOOP_CONTROL:
            s |= FeedbackStatus.ENABLED
        if hb.axis_error:
            s |= FeedbackStatus.FAULT
        return s

    def feedback_ids(self) -> tuple[int, ...]:
        return tuple(n << 5 | CMD_GET_ENCODER_ESTIMATES for n in self.node_ids)

    def reset(self) -> None:
        self.heartbeats.clear()


PROFILE = OdriveProfile
