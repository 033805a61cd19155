"""Receive side: bytes from the bus -> checked message, or None. Never raises.

A receiver must survive anything a bus can deliver (other nodes' traffic, error frames turned into
garbage by a bad adapter, a firmware with the wrong DBC), so :meth:`FrameDecoder.decode` returns
None for every frame it does not accept and counts why. The counters always add up:

    received == accepted + bad_crc + stale + out_of_order + wrong_dlc + unknown_id

Check order: unknown ID, then length (DLC), then CRC, then counter.
"""

from __future__ import annotations

import operator
from collections.abc import Iterable
from typing import Any, Protocol
from dataclasses import asdict, dataclass

from .codec import frame_builders
from .crc import frame_crc
from .e2e import E2EChecker, E2EResult
from .messages import Message

__all__ = ["DecoderCounters", "FrameDecoder", "Frame"]


class Frame(Protocol):
    """What `FrameDecoder.decode_batch` reads of a frame (a python-can Message has both)."""

    arbitration_id: Any
    data: Any


@dataclass
class DecoderCounters:
    """Frame counts of a :class:`FrameDecoder` (``skipped`` is informational, not a frame count)."""

    received: int = 0
    accepted: int = 0
    bad_crc: int = 0
    stale: int = 0
    out_of_order: int = 0  # counter behind the last accepted one (a late, reordered frame)
    wrong_dlc: int = 0  # wrong length, or data that is not a bytes-like sequence of 0..255
    unknown_id: int = 0  # not one of the IDs this decoder accepts (incl. non-integer IDs)
    skipped: int = 0  # frames inferred lost from counter jumps

    def as_dict(self) -> dict[str, int]:
        """Counters as a plain dict (for logs)."""
        return asdict(self)

    @property
    def rejected(self) -> int:
        """All frames not accepted."""
        return self.bad_crc + self.stale + self.out_of_order + self.wrong_dlc + self.unknown_id


class FrameDecoder:
    """Checked decoding of protocol frames.

    ``ids``: the CAN IDs to accept (default: every message of the DBC). A host would pass the
    feedback, status and pose IDs; a driver its command IDs. Frames with other IDs count as
    ``unknown_id``.
    """

    def __init__(self, ids: Iterable[int] | None = None) -> None:
        table = frame_builders()
        wanted = set(table) if ids is None else set(ids)
        missing = wanted - set(table)
        if missing:
            raise ValueError(f"not protocol IDs: {sorted(hex(i) for i in missing)}")
        self._table = {i: table[i] for i in wanted}
        self._e2e = E2EChecker({i: table[i][0].counter_shift for i in wanted})
        self.counters = DecoderCounters()

    @property
    def e2e(self) -> E2EChecker:
        """The CRC/counter checker (per-ID skipped counts live in ``e2e.skipped``)."""
        return self._e2e

    def decode(self, can_id: object, data: object) -> Message | None:
        """Return the message carried by a valid frame, or None (counted) for anything else."""
        c = self.counters
        c.received += 1
        if type(can_id) is not int:
            try:  # numpy integers are fine; floats, strings, None are not IDs
                can_id = operator.index(can_id)  # type: ignore[arg-type]
            except TypeError:
                c.unknown_id += 1
                return None
        entry = self._table.get(can_id)
        if entry is None:
            c.unknown_id += 1
            return None
        fl, build = entry
        if type(data) is bytes:
            payload = data
        elif isinstance(data, (bytes, bytearray, memoryview, list, tuple)):
            try:  # a list/tuple must hold ints 0..255; anything else is not a frame payload
                payload = bytes(data)
            except (TypeError, ValueError):
                c.wrong_dlc += 1
                return None
        else:  # notably int: bytes(7) would silently make 7 zero bytes
            c.wrong_dlc += 1
            return None
        if len(payload) != fl.dlc:
            c.wrong_dlc += 1
            return None
        if frame_crc(can_id, payload[:-1]) != payload[-1]:
            c.bad_crc += 1
            return None
        v = int.from_bytes(payload, "little")
        e2e = self._e2e
        before = e2e.skipped_total
        res = e2e.check_counter(can_id, (v >> fl.counter_shift) & 0xF)
        if res is not E2EResult.OK:
            if res is E2EResult.STALE:
                c.stale += 1
            else:
                c.out_of_order += 1
            return None
        c.skipped += e2e.skipped_total - before
        c.accepted += 1
        return build(v)

    def decode_pairs(self, frames: Iterable[tuple[Any, Any]]) -> list[Message | None]:
        """`decode(can_id, data)` for each (CAN ID, data) pair, in order (one entry per frame, None where `decode`
        would return None; the same counters, in the same order).

        One call for a cycle's frames (drives/io.py FrameIO.recv_frames): the common case (an int ID in the
        table, bytes of the right length, a good CRC, the next counter) is written out here with the tables in
        locals; anything else goes through `decode` itself."""
        c, table, e2e, decode = self.counters, self._table, self._e2e, self.decode
        check, crc_of, from_bytes, ok = e2e.check_counter, frame_crc, int.from_bytes, E2EResult.OK
        out: list[Message | None] = []
        for can_id, data in frames:
            if type(data) is bytearray:
                data = bytes(data)
            entry = table.get(can_id) if type(can_id) is int else None
            if entry is None or type(data) is not bytes or len(data) != entry[0].dlc \
                    or crc_of(can_id, data[:-1]) != data[-1]:
                out.append(decode(can_id, data))  # (rejected or unusual: the general path counts it)
                continue
            fl, build = entry
            c.received += 1
            v = from_bytes(data, "little")
            before = e2e.skipped_total
            res = check(can_id, (v >> fl.counter_shift) & 0xF)
            if res is not ok:
                if res is E2EResult.STALE:
                    c.stale += 1
                else:
                    c.out_of_order += 1
                out.append(None)
                continue
            c.skipped += e2e.skipped_total - before
            c.accepted += 1
            out.append(build(v))
        return out

    def decode_batch(self, frames: Iterable[Frame]) -> list[Message | None]:
        """`decode(f.arbitration_id, f.data)` for each frame, in order (one entry per frame, None where
        `decode` would return None; the same counters, in the same order): `decode_pairs` of the frames."""
        return self.decode_pairs([(f.arbitration_id, f.data) for f in frames])
