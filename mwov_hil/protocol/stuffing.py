"""Exact bit count of a real classic CAN 2.0A data frame, stuff bits included.

`busload.frame_bits_worst_case` is the budget; this is the measurement: it serialises SOF, the
arbitration and control fields, the data and the CRC-15 (polynomial 0x4599) of an actual frame and
counts the stuff bits the controller would insert (one after every five equal bits, stuff bits
included in the next run), then adds the unstuffed tail (CRC delimiter, ACK, EOF, intermission).
"""

from __future__ import annotations

TAIL_BITS = 1 + 2 + 7 + 3  # CRC delimiter, ACK slot + delimiter, EOF, intermission


def _crc15(bits: list[int]) -> int:
    crc = 0
    for b in bits:
        nxt = b ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if nxt:
            crc ^= 0x4599
    return crc


def frame_bits_exact(can_id: int, data: bytes) -> int:
    """Bits on the wire for a standard-ID data frame carrying `data` (0..8 bytes)."""
    if not 0 <= can_id <= 0x7FF or len(data) > 8:
        raise ValueError("standard 11-bit ID and at most 8 data bytes")
    bits = [0]  # SOF
    bits += [(can_id >> (10 - i)) & 1 for i in range(11)]
    bits += [0, 0, 0]  # RTR (data frame), IDE (standard), r0
    dlc = len(data)
    bits += [(dlc >> (3 - i)) & 1 for i in range(4)]
    for byte in data:
        bits += [(byte >> (7 - i)) & 1 for i in range(8)]
    crc = _crc15(bits)
    bits += [(crc >> (14 - i)) & 1 for i in range(15)]
    stuffed, run, last = 0, 0, None
    for b in bits:
        if b == last:
            run += 1
        else:
            run, last = 1, b
        if run == 5:
            stuffed += 1
            last, run = 1 - b, 1  # the stuff bit is the complement and starts a new run
    return len(bits) + stuffed + TAIL_BITS
