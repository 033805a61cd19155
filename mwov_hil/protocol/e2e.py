"""End-to-end protection checks: CRC-8 over ID + payload and the 4-bit rolling counter.

Per CAN ID, the receiver remembers the counter of the last *accepted* frame:

- CRC mismatch -> ``BAD_CRC`` (state unchanged: a corrupted frame tells us nothing).
- counter == last accepted -> ``STALE`` (a repeated / replayed / stuck-sender frame).
- counter == last + 1 (mod 16) -> ``OK``.
- any other counter -> ``OK``, and ``(jump - 1)`` frames are added to ``skipped`` (jump taken mod 16).
  A counter that restarts at 0 (driver reset) is just such a jump.

Limits (by design, as in AUTOSAR E2E profile 1): a 4-bit counter cannot tell "3 lost" from "19 lost",
and an old frame replayed with a counter other than the last one is accepted as a jump. The first
frame of an ID is accepted without a skip count.
"""

from __future__ import annotations

import enum
from collections import Counter
from collections.abc import Mapping

from .crc import frame_crc

__all__ = ["E2EResult", "E2EChecker", "RollingCounter"]

COUNTER_MODULO = 16


class E2EResult(enum.Enum):
    """Outcome of :meth:`E2EChecker.check`."""

    OK = "ok"
    BAD_CRC = "bad_crc"
    STALE = "stale"


class E2EChecker:
    """CRC and rolling-counter check per CAN ID.

    ``counter_shifts`` maps each protected CAN ID to the bit position of its 4-bit counter in the
    little-endian payload integer (``FrameLayout.counter_shift``). Every frame ends with its CRC byte.
    """

    __slots__ = ("_shift", "_last", "skipped", "skipped_total")

    def __init__(self, counter_shifts: Mapping[int, int]) -> None:
        self._shift: dict[int, int] = dict(counter_shifts)
        self._last: dict[int, int] = {}
        #: Frames inferred lost from counter jumps, per CAN ID.
        self.skipped: Counter[int] = Counter()
        #: Sum of :attr:`skipped` over all IDs.
        self.skipped_total: int = 0

    def check(self, can_id: int, data: bytes) -> E2EResult:
        """Check one frame whose length is already known to be right for ``can_id``.

        Raises KeyError for an ID that was not given at construction (callers filter first).
        """
        shift = self._shift[can_id]
        if frame_crc(can_id, data[:-1]) != data[-1]:
            return E2EResult.BAD_CRC
        return self.check_counter(can_id, (int.from_bytes(data, "little") >> shift) & 0xF)

    def check_counter(self, can_id: int, counter: int) -> E2EResult:
        """Counter part of :meth:`check`, for a frame whose CRC is already verified."""
        last = self._last.get(can_id)
        if last is not None:
            jump = (counter - last) % COUNTER_MODULO
            if jump == 0:
                return E2EResult.STALE
            if jump > 1:
                self.skipped[can_id] += jump - 1
                self.skipped_total += jump - 1
        self._last[can_id] = counter
        return E2EResult.OK

    def reset(self, can_id: int | None = None) -> None:
        """Forget the last counter of ``can_id`` (or of all IDs): the next frame is accepted as first."""
        if can_id is None:
            self._last.clear()
        else:
            self._last.pop(can_id, None)


class RollingCounter:
    """Sender side: 0, 1, ..., 15, 0, ... (one instance per transmitted CAN ID)."""

    __slots__ = ("value",)

    def __init__(self, start: int = 0) -> None:
        self.value = start % COUNTER_MODULO

    def next(self) -> int:
        """Return the current counter and advance it (wraps 15 -> 0)."""
        v = self.value
        self.value = (v + 1) % COUNTER_MODULO
        return v
