"""CRC-8 SAE J1850 and the E2E CRC of a frame.

SAE J1850 CRC-8: polynomial 0x1D (x^8 + x^4 + x^3 + x^2 + 1), init 0xFF, final XOR 0xFF, no
reflection; the check value of ASCII "123456789" is 0x4B. It is the CRC of AUTOSAR E2E profile 1.

Like E2E profile 1 with a data ID, the frame CRC covers the 11-bit CAN ID (as 2 little-endian bytes)
and then every payload byte except the CRC byte itself. Covering the ID means that a frame that is
replayed, or mis-routed, under another ID fails the check even if its payload is intact.
"""

from __future__ import annotations

__all__ = ["CRC8_POLY", "CRC8_INIT", "CRC8_XOROUT", "CRC8_TABLE", "crc8_j1850", "frame_crc"]

CRC8_POLY: int = 0x1D
CRC8_INIT: int = 0xFF
CRC8_XOROUT: int = 0xFF


def _make_table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


#: Byte-wise lookup table (MSB first) for polynomial 0x1D.
CRC8_TABLE: tuple[int, ...] = _make_table(CRC8_POLY)


def crc8_j1850(data: bytes | bytearray | memoryview, init: int = CRC8_INIT, xorout: int = CRC8_XOROUT) -> int:
    """CRC-8 SAE J1850 of ``data`` (``crc8_j1850(b"123456789") == 0x4B``)."""
    table = CRC8_TABLE
    crc = init
    for b in data:
        crc = table[crc ^ b]
    return crc ^ xorout


def _id_state(can_id: int) -> int:
    """CRC register after feeding the CAN ID as 2 little-endian bytes (before the payload)."""
    crc = CRC8_TABLE[CRC8_INIT ^ (can_id & 0xFF)]
    return CRC8_TABLE[crc ^ ((can_id >> 8) & 0xFF)]


# The register after the 2 ID bytes depends only on the ID: precompute it for all 2048 standard IDs,
# which saves two table steps per frame on the 1 kHz path.
_ID_STATE: tuple[int, ...] = tuple(_id_state(i) for i in range(2048))


def frame_crc(can_id: int, payload: bytes | bytearray | memoryview) -> int:
    """E2E CRC of a frame: CRC-8 J1850 over ``can_id`` (2 bytes LE) then ``payload``.

    ``payload`` is the frame data *without* the CRC byte (for our frames: ``data[:-1]``).
    ``can_id`` must be an 11-bit standard ID (0..0x7FF).
    """
    table = CRC8_TABLE
    crc = _ID_STATE[can_id]
    for b in payload:
        crc = table[crc ^ b]
    return crc ^ CRC8_XOROUT
