"""End-to-end protection checks: CRC-8 over ID + payload and the 4-bit rolling counter.

Per CAN ID, the receiver remembers the counter of the last *accepted* frame:

- CRC mismatch -> ``BAD_CRC`` (state unchanged: a corrupted frame tells us nothing).
- counter == last accepted -> ``STALE`` (a repeated / replayed / stuck-sender frame).
- jump = counter - last (mod 16) in 1..MAX_DELTA (7) -> ``OK``; ``jump - 1`` frames are added to
  ``skipped`` (inferred lost).
- jump in 8..15 -> ``OUT_OF_ORDER``, rejected: most likely a frame that arrived late, behind newer ones
  (jitter, reordering); accepting it would hand the receiver older data as if it were new and report
  14 lost frames that were not lost. This is AUTOSAR E2E's MaxDeltaCounter check.
- Re-synchronisation: a frame whose counter follows the last *rejected* out-of-order counter by one
  starts a new sequence and is accepted. After a long outage (or a driver reset that restarts its
  counter) the receiver therefore loses at most one frame.

Limits: a 4-bit counter cannot tell "3 lost" from "19 lost". The first frame of an ID is accepted
without a skip count.
"""

from __future__ import annotations

import enum
from collections import Counter
from collections.abc import Mapping

from .crc import frame_crc

__all__ = ["E2EResult", "E2EChecker", "RollingCounter"]

COUNTER_MODULO = 16
MAX_DELTA = 7  # largest counter jump accepted (up to 6 frames lost in a row)


class E2EResult(enum.Enum):
    """Outcome of :meth:`E2EChecker.check`."""

    OK = "ok"
    BAD_CRC = "bad_crc"
    STALE = "stale"
    OUT_OF_ORDER = "out_of_order"


class E2EChecker:
    """CRC and rolling-counter check per CAN ID.

    ``counter_shifts`` maps each protected CAN ID to the bit position of its 4-bit counter in the
    little-endian payload integer (``FrameLayout.counter_shift``). Every frame ends with its CRC byte.
    """

    __slots__ = ("_shift", "_last", "_rejected", "skipped", "skipped_total")

    def __init__(self, counter_shifts: Mapping[int, int]) -> None:
        self._shift: dict[int, int] = dict(counter_shifts)
        self._last: dict[int, int] = {}
        self._rejected: dict[int, int] = {}  # counter of the last out-of-order frame, for re-sync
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
            if jump > MAX_DELTA:
                prev = self._rejected.get(can_id)
                if prev is None or (counter - prev) % COUNTER_MODULO != 1:
                    self._rejected[can_id] = counter
                    return E2EResult.OUT_OF_ORDER
                # two consecutive counters outside the window: a new sequence (outage, reset)
            elif jump > 1:
                self.skipped[can_id] += jump - 1
                self.skipped_total += jump - 1
        self._rejected.pop(can_id, None)
        self._last[can_id] = counter
        return E2EResult.OK

    def reset(self, can_id: int | None = None) -> None:
        """Forget the last counter of ``can_id`` (or of all IDs): the next frame is accepted as first."""
        if can_id is None:
            self._last.clear()
            self._rejected.clear()
        else:
            self._last.pop(can_id, None)
            self._rejected.pop(can_id, None)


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
