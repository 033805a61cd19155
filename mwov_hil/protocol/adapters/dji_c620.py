"""DJI RoboMaster C620 ESC + M3508 motor profile (ESC IDs 1..4 = wheels 1..4).

- Command 0x200, host -> ESCs 1..4, DLC 8: four big-endian int16 current set-points, ESC i in bytes
  2(i-1)..2(i-1)+1; -16384..16384 maps to -20..20 A.
- Feedback 0x200 + i, ESC i -> host (1 kHz), DLC 8, big-endian: rotor angle uint16 0..8191 (one
  rotor turn), rotor speed int16 rpm, torque current int16 (same scale as the command),
  temperature uint8 °C, byte 7 unused.

The protocol has **no CRC and no rolling counter**, and the rotor angle is single-turn: the profile
unwraps it (13-bit) and divides by the gearbox. Unwrapping is unambiguous while the rotor turns less
than half a turn between two frames: at ~9,000 rpm and 1 kHz that is 0.15 turn, so up to ~3 ms of
lost feedback at top speed. Torque -> current uses the M3508's output torque constant (datasheet
0.3 N·m/A, including its 3591/187 gearbox): check it for your motor.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass

from ..clamp import ClampStats
from ..unwrap import AngleUnwrapper
from .base import DriverProfile, Frame, WheelMeasurement, coerce_frame

__all__ = ["DjiC620Profile", "PROFILE", "COMMAND_ID", "FEEDBACK_IDS", "CURRENT_RAW_PER_A", "CURRENT_RAW_LIMIT"]

#: Command frame for ESC IDs 1..4 (0x1FF addresses 5..8; not used here).
COMMAND_ID = 0x200
FEEDBACK_IDS: tuple[int, int, int, int] = (0x201, 0x202, 0x203, 0x204)
#: ±16384 raw = ±20 A.
CURRENT_RAW_LIMIT = 16384
CURRENT_RAW_PER_A = CURRENT_RAW_LIMIT / 20.0
#: Rotor angle counts per rotor turn.
ROTOR_COUNTS = 8192
M3508_GEAR_RATIO = 3591 / 187  # ≈ 19.203 rotor turns per output turn
M3508_TORQUE_CONSTANT_NM_PER_A = 0.3  # at the output shaft (datasheet)

_CMD = struct.Struct(">4h")
_FB = struct.Struct(">HhhB")


@dataclass
class DjiCounters:
    """Receive accounting: ``received == accepted + ignored + malformed``."""

    received: int = 0
    accepted: int = 0
    ignored: int = 0  # not a feedback ID of ESCs 1..4
    malformed: int = 0  # wrong length or angle > 8191


class DjiC620Profile(DriverProfile):
    """Wheel i = C620 ESC ID i. ``gear_ratio``: rotor turns per wheel turn; ``kt``: N·m per A at the wheel."""

    name = "dji_c620"
    has_e2e = False

    def __init__(
        self,
        gear_ratio: float = M3508_GEAR_RATIO,
        torque_constant_nm_per_a: float = M3508_TORQUE_CONSTANT_NM_PER_A,
    ) -> None:
        if not gear_ratio > 0 or not torque_constant_nm_per_a > 0:
            raise ValueError("gear_ratio and torque_constant_nm_per_a must be > 0")
        self.gear_ratio = float(gear_ratio)
        self.kt = float(torque_constant_nm_per_a)
        self.clamp_stats = ClampStats()
        self.counters = DjiCounters()
        self._unwrap = [AngleUnwrapper(bits=13, lsb_rad=2.0 * math.pi / ROTOR_COUNTS) for _ in FEEDBACK_IDS]

    def current_raw(self, torque_nm: float, wheel: int) -> int:
        """Wheel torque (N·m) -> C620 current set-point, clamped to ±16384 (counted), NaN -> 0."""
        t = float(torque_nm)
        if t != t:
            self.clamp_stats.non_finite[f"dji_c620.current{wheel}"] += 1
            return 0
        raw = t / self.kt * CURRENT_RAW_PER_A
        if abs(raw) > CURRENT_RAW_LIMIT:
            self.clamp_stats.clamped[f"dji_c620.current{wheel}"] += 1
            return int(math.copysign(CURRENT_RAW_LIMIT, raw))
        return round(raw)

    def encode_torques(self, torques_nm: Sequence[float]) -> list[Frame]:
        """One 0x200 frame with the four currents (big-endian int16)."""
        if len(torques_nm) != 4:
            raise ValueError(f"need 4 torques, got {len(torques_nm)}")
        return [(COMMAND_ID, _CMD.pack(*(self.current_raw(t, i) for i, t in enumerate(torques_nm, start=1))))]

    def decode(self, can_id: int, data: bytes) -> WheelMeasurement | None:
        c = self.counters
        c.received += 1
        fid, payload = coerce_frame(can_id, data)
        if fid not in FEEDBACK_IDS:
            c.ignored += 1
            return None
        if payload is None or len(payload) != 8:
            c.malformed += 1
            return None
        angle, rpm, current, temp = _FB.unpack_from(payload)
        if angle >= ROTOR_COUNTS:
            c.malformed += 1
            return None
        wheel = fid - 0x200
        c.accepted += 1
        rotor_rad = self._unwrap[wheel - 1].update_counts(angle)
        return WheelMeasurement(
            wheel=wheel,
            angle_rad=rotor_rad / self.gear_ratio,
            velocity_rad_s=rpm * (2.0 * math.pi / 60.0) / self.gear_ratio,
            status=None,
            torque_nm=current / CURRENT_RAW_PER_A * self.kt,
            temperature_c=float(temp),
        )

    def feedback_ids(self) -> tuple[int, ...]:
        return FEEDBACK_IDS

    def reset(self) -> None:
        for u in self._unwrap:
            u.reset()


PROFILE = DjiC620Profile
