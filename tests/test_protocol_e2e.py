"""E2E checks: bad CRC, stale (repeated) counter, skipped counters, wrap 15 -> 0."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from mwov_hil.protocol import codec
from mwov_hil.protocol.crc import CRC8_TABLE, crc8_j1850, frame_crc
from mwov_hil.protocol.dbc import WHEEL_TORQUE_CMD_ID
from mwov_hil.protocol.e2e import E2EChecker, E2EResult, RollingCounter
from mwov_hil.protocol.layout import layouts
from mwov_hil.protocol.messages import TorqueCommand


def _frame(counter: int, t1: float = 1.0) -> bytes:
    return codec.encode_torque_command(TorqueCommand((t1, 0.0, 0.0, 0.0), counter))


def _checker() -> E2EChecker:
    return E2EChecker({WHEEL_TORQUE_CMD_ID: layouts()["WheelTorqueCmd"].counter_shift})


def test_crc8_j1850_check_value_and_bitwise_reference() -> None:
    assert crc8_j1850(b"123456789") == 0x4B
    assert crc8_j1850(b"") == 0x00  # init 0xFF xor 0xFF

    def bitwise(data: bytes) -> int:  # independent of the table
        crc = 0xFF
        for b in data:
            crc ^= b
            for _ in range(8):
                crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        return crc ^ 0xFF

    assert all(bitwise(bytes([i])) == crc8_j1850(bytes([i])) for i in range(256))
    assert CRC8_TABLE[1] == 0x1D


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 0x7FF), st.binary(max_size=7))
def test_frame_crc_is_crc_over_id_le_then_payload(can_id: int, payload: bytes) -> None:
    assert frame_crc(can_id, payload) == crc8_j1850(can_id.to_bytes(2, "little") + payload)
    # flipping any single ID bit changes the CRC: a frame replayed under another ID is rejected
    for bit in range(11):
        assert frame_crc(can_id ^ (1 << bit), payload) != frame_crc(can_id, payload)


def test_bad_crc_is_rejected_and_leaves_the_state_alone() -> None:
    e = _checker()
    assert e.check(WHEEL_TORQUE_CMD_ID, _frame(0)) is E2EResult.OK
    bad = bytearray(_frame(1))
    bad[-1] ^= 0xFF
    assert e.check(WHEEL_TORQUE_CMD_ID, bytes(bad)) is E2EResult.BAD_CRC
    assert e.check(WHEEL_TORQUE_CMD_ID, _frame(1)) is E2EResult.OK  # 1 still expected next
    assert e.skipped_total == 0


def test_repeated_counter_is_rejected_as_stale_even_with_new_data() -> None:
    e = _checker()
    assert e.check(WHEEL_TORQUE_CMD_ID, _frame(5)) is E2EResult.OK
    assert e.check(WHEEL_TORQUE_CMD_ID, _frame(5)) is E2EResult.STALE
    assert e.check(WHEEL_TORQUE_CMD_ID, _frame(5, t1=2.0)) is E2EResult.STALE  # valid CRC, stuck counter
    assert e.check(WHEEL_TORQUE_CMD_ID, _frame(6)) is E2EResult.OK


def test_skipped_counters_are_counted_and_wrap_15_to_0_is_fine() -> None:
    e = _checker()
    results = [e.check(WHEEL_TORQUE_CMD_ID, _frame(c)) for c in (13, 14, 15, 0, 1, 4, 11, 1)]
    assert results == [E2EResult.OK] * 8
    # 15 -> 0 and 0 -> 1 are steps of 1; 1 -> 4 skips 2; 4 -> 11 skips 6; 11 -> 1 (mod 16: +6) skips 5
    assert e.skipped_total == 2 + 6 + 5 == e.skipped[WHEEL_TORQUE_CMD_ID]


def test_a_late_frame_is_rejected_as_out_of_order_not_counted_as_lost() -> None:
    e = _checker()
    got = [e.check(WHEEL_TORQUE_CMD_ID, _frame(c)) for c in (5, 7, 6, 8, 9)]
    # 6 arrives after 7 (jitter): jump 15 > MAX_DELTA, rejected; 8 follows 7 normally
    assert got == [E2EResult.OK, E2EResult.OK, E2EResult.OUT_OF_ORDER, E2EResult.OK, E2EResult.OK]
    assert e.skipped_total == 1  # 6 looked lost when 7 came; nothing else


def test_after_an_outage_the_receiver_resynchronises_losing_one_frame() -> None:
    e = _checker()
    for c in (1, 2, 3):
        e.check(WHEEL_TORQUE_CMD_ID, _frame(c))
    # 200 frames later the counter is at (3 + 200) % 16 = 11: jump 8, outside the window
    got = [e.check(WHEEL_TORQUE_CMD_ID, _frame(c % 16)) for c in (11, 12, 13)]
    assert got == [E2EResult.OUT_OF_ORDER, E2EResult.OK, E2EResult.OK]


def test_counter_restarting_at_zero_resynchronises() -> None:
    e = _checker()
    for c in (7, 8):
        e.check(WHEEL_TORQUE_CMD_ID, _frame(c))
    assert e.check(WHEEL_TORQUE_CMD_ID, _frame(0)) is E2EResult.OUT_OF_ORDER  # driver reset: 8 -> 0 is +8
    assert e.check(WHEEL_TORQUE_CMD_ID, _frame(1)) is E2EResult.OK  # the new sequence is taken up
    assert e.skipped_total == 0
    e.reset()
    assert e.check(WHEEL_TORQUE_CMD_ID, _frame(0)) is E2EResult.OK  # first frame after reset: no skip
    assert e.skipped_total == 0


def test_rolling_counter_wraps() -> None:
    rc = RollingCounter(start=14)
    assert [rc.next() for _ in range(5)] == [14, 15, 0, 1, 2]
