"""The driver-profile interface: wheel torques in, wheel measurements out, frames in between.

Like python-can's ``BusABC``: one small base class, one module per profile, found by name
(:func:`mwov_hil.protocol.adapters.get_profile`). The controller side (runtime) sees only
:class:`WheelMeasurement` and torque tuples, so swapping the native protocol for an ODrive or DJI
bus is a new file here, not a rewrite.
"""

from __future__ import annotations

import abc
import operator
from collections.abc import Sequence
from dataclasses import dataclass
from typing import ClassVar

from ..messages import FeedbackStatus

__all__ = ["DriverProfile", "WheelMeasurement", "Frame", "coerce_frame"]

#: (CAN ID, payload) as sent on the bus.
Frame = tuple[int, bytes]


@dataclass(frozen=True, slots=True)
class WheelMeasurement:
    """One wheel's state as the controller needs it, whatever the driver protocol.

    ``angle_rad`` is the continuous multi-turn wheel angle (the profile unwraps encoder counts),
    ``velocity_rad_s`` the wheel angular velocity; both at the wheel, after any gearbox.
    ``status`` is None when the driver protocol does not report it in this frame.
    """

    wheel: int  # 1..4, wheel i of eq (1)
    angle_rad: float
    velocity_rad_s: float
    status: FeedbackStatus | None = None
    torque_nm: float | None = None  # measured torque, if the protocol reports current
    temperature_c: float | None = None


class DriverProfile(abc.ABC):
    """Encode four wheel torques into frames; decode driver frames into measurements.

    Subclasses set :attr:`name` and :attr:`has_e2e` (whether frames carry counter + CRC).
    """

    name: ClassVar[str]
    #: True if the profile's frames carry a rolling counter and CRC checked on receive.
    has_e2e: ClassVar[bool]

    @abc.abstractmethod
    def encode_torques(self, torques_nm: Sequence[float]) -> list[Frame]:
        """Frames commanding ``torques_nm[i-1]`` (N·m at the wheel) to wheel i, i = 1..4."""

    @abc.abstractmethod
    def decode(self, can_id: int, data: bytes) -> WheelMeasurement | None:
        """Measurement carried by a frame, or None (not feedback, not ours, or rejected). Never raises."""

    @abc.abstractmethod
    def feedback_ids(self) -> tuple[int, ...]:
        """CAN IDs of the frames :meth:`decode` turns into measurements (for bus filters)."""

    def reset(self) -> None:
        """Forget receive state (angle unwrapping, counters). Default: nothing to forget."""


def coerce_frame(can_id: object, data: object) -> tuple[int | None, bytes | None]:
    """Normalise what a bus handed us: (int ID or None, bytes payload or None). Never raises.

    Integers (incl. numpy) are IDs; bytes-likes and lists/tuples of 0..255 are payloads. An ``int``
    payload is rejected on purpose: ``bytes(7)`` would silently make seven zero bytes.
    """
    try:
        fid: int | None = operator.index(can_id)  # type: ignore[arg-type]
    except TypeError:
        fid = None
    payload: bytes | None
    if type(data) is bytes:
        payload = data
    elif isinstance(data, (bytes, bytearray, memoryview, list, tuple)):
        try:
            payload = bytes(data)
        except (TypeError, ValueError):
            payload = None
    else:
        payload = None
    return fid, payload
