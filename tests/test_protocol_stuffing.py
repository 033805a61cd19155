"""Exact stuffed frame length against the closed-form bounds of busload."""

from hypothesis import given, settings
from hypothesis import strategies as st

from mwov_hil.protocol.busload import frame_bits, frame_bits_worst_case
from mwov_hil.protocol.stuffing import _crc15, frame_bits_exact


@settings(max_examples=2000, deadline=None)
@given(st.integers(0, 0x7FF), st.binary(min_size=0, max_size=8))
def test_exact_bits_lie_between_nominal_and_worst_case(can_id, data):
    n = frame_bits_exact(can_id, data)
    assert frame_bits(len(data)) <= n <= frame_bits_worst_case(len(data))


def test_known_frames():
    # an all-zero ID and payload stuffs heavily; an alternating payload stuffs little
    assert frame_bits_exact(0x000, bytes(8)) > frame_bits_exact(0x555, b"\x55" * 8)
    assert frame_bits_exact(0x555, b"\x55" * 8) - frame_bits(8) <= 3
    # CRC-15 check value of the CAN polynomial for a single 1 bit is the polynomial itself
    assert _crc15([1]) == 0x4599
