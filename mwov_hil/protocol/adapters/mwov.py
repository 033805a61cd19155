"""Native profile: the mwov DBC protocol (one 4-torque frame, CRC + counter, 24-bit wrapped angles)."""

from __future__ import annotations

from collections.abc import Sequence

from ..clamp import ClampStats
from ..codec import encode_torque_command
from ..dbc import DRIVER_STATUS_IDS, WHEEL_FEEDBACK_IDS, WHEEL_TORQUE_CMD_ID
from ..decoder import FrameDecoder
from ..e2e import RollingCounter
from ..messages import DriverStatus, TorqueCommand, WheelFeedback
from ..unwrap import AngleUnwrapper
from .base import DriverProfile, Frame, WheelMeasurement

__all__ = ["MwovProfile", "PROFILE"]


class MwovProfile(DriverProfile):
    """Host side of the native protocol.

    Encode: one WheelTorqueCmd per call, rolling counter advanced per frame, torques clamped and
    counted in :attr:`clamp_stats`. Decode: checked by a :class:`FrameDecoder` (its counters are in
    ``decoder.counters``); feedback angles are unwrapped per wheel; DriverStatus frames are kept in
    :attr:`last_status` (they carry no measurement, so decode returns None for them).
    """

    name = "mwov"
    has_e2e = True

    def __init__(self) -> None:
        self.clamp_stats = ClampStats()
        self.decoder = FrameDecoder(ids=WHEEL_FEEDBACK_IDS + DRIVER_STATUS_IDS)
        self._counter = RollingCounter()
        self._unwrap = [AngleUnwrapper() for _ in WHEEL_FEEDBACK_IDS]
        self.last_status: dict[int, DriverStatus] = {}

    def encode_torques(self, torques_nm: Sequence[float]) -> list[Frame]:
        """One WheelTorqueCmd (0x100) carrying the four torques, N·m."""
        msg = TorqueCommand(tuple(torques_nm), self._counter.next())  # type: ignore[arg-type]
        return [(WHEEL_TORQUE_CMD_ID, encode_torque_command(msg, self.clamp_stats))]

    def decode(self, can_id: int, data: bytes) -> WheelMeasurement | None:
        msg = self.decoder.decode(can_id, data)
        if isinstance(msg, WheelFeedback):
            angle = self._unwrap[msg.node - 1].update(msg.angle_rad)
            return WheelMeasurement(msg.node, angle, msg.velocity_rad_s, msg.status)
        if isinstance(msg, DriverStatus):
            self.last_status[msg.node] = msg
        return None

    def feedback_ids(self) -> tuple[int, ...]:
        return WHEEL_FEEDBACK_IDS

    def reset(self) -> None:
        for u in self._unwrap:
            u.reset()
        self.decoder.e2e.reset()
        self.last_status.clear()


PROFILE = MwovProfile
