"""The 1 kHz paths written out: the same bytes, results and counts as the general code they replace.

- `feedback_encoder` / `torque_command_encoder` against `encode_wheel_feedback` / `encode_torque_command`
  (clamps, NaN, inf, multi-turn angles, numpy scalars; the ClampStats counts too);
- `FrameDecoder.decode_batch` against `decode` frame by frame (corrupt, stale, reordered, unknown,
  wrong-length, bytearray and non-int frames: the same messages and the same counters);
- `Ring.writer` against `Ring.put` (the same slot bytes, the same drops when full or unpackable).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mwov_hil.log.ring import Ring
from mwov_hil.protocol import ClampStats, FeedbackStatus, TorqueCommand, WheelFeedback
from mwov_hil.protocol.codec import (
    encode_torque_command,
    encode_wheel_feedback,
    feedback_encoder,
    torque_command_encoder,
)
from mwov_hil.protocol.crc import frame_crc
from mwov_hil.protocol.decoder import FrameDecoder
from mwov_hil.protocol.layout import layout_by_id

EDGES = [0.0, -0.0, math.nan, math.inf, -math.inf, 1e308, -1e308, 65.534, 65.535, 65.536, -65.536, -65.537,
         31.9921875, 31.99609375, 32.0, -32.0, -32.00390625, 0.00390625, -0.00390625, 0.001, 0.0005, 838.8607,
         838.86075, -838.8608, 1e4, -1e4, 5e-5, 1.5e-4]
floats = st.one_of(st.sampled_from(EDGES), st.floats(allow_nan=True, allow_infinity=True),
                   st.floats(-100, 100), st.floats(-1e4, 1e4))


def _same_stats(a: ClampStats, b: ClampStats) -> bool:
    return dict(a.clamped) == dict(b.clamped) and dict(a.non_finite) == dict(b.non_finite)


@settings(max_examples=400, deadline=None)
@given(st.integers(1, 4), floats, floats, st.integers(0, 15), st.integers(-40, 40))
def test_feedback_encoder_is_encode_wheel_feedback(node: int, angle: float, vel: float, status: int,
                                                   counter: int) -> None:
    s_ref, s_new = ClampStats(), ClampStats()
    ref = encode_wheel_feedback(WheelFeedback(node, angle, vel, FeedbackStatus(status), counter), s_ref)
    assert feedback_encoder(node, s_new)(angle, vel, status, counter) == ref
    assert _same_stats(s_ref, s_new)


def test_feedback_encoder_takes_numpy_scalars_and_refuses_what_the_general_one_refuses() -> None:
    enc = feedback_encoder(2, ClampStats())
    ref = encode_wheel_feedback(WheelFeedback(2, 1.25, -3.5, FeedbackStatus(3), 7), ClampStats())
    assert enc(np.float64(1.25), np.float32(-3.5), np.int64(3), np.int8(7)) == ref
    with pytest.raises(ValueError, match="Status"):
        enc(0.0, 0.0, 16, 0)
    with pytest.raises(TypeError, match="Status"):
        enc(0.0, 0.0, 1.0, 0)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="node"):
        feedback_encoder(5)


@settings(max_examples=400, deadline=None)
@given(st.lists(floats, min_size=4, max_size=4), st.integers(-40, 40))
def test_torque_encoder_is_encode_torque_command(t: list[float], counter: int) -> None:
    s_ref, s_new = ClampStats(), ClampStats()
    ref = encode_torque_command(TorqueCommand((t[0], t[1], t[2], t[3]), counter), s_ref)
    assert torque_command_encoder(s_new)(t[0], t[1], t[2], t[3], counter) == ref
    assert _same_stats(s_ref, s_new)


def test_torque_encoder_takes_ints_and_numpy_scalars() -> None:
    ref = encode_torque_command(TorqueCommand((1, 2.5, -3, 0.0), 3), ClampStats())
    assert torque_command_encoder(ClampStats())(1, np.float64(2.5), np.int32(-3), np.float32(0.0), 3) == ref


@dataclass
class _Frame:
    arbitration_id: Any
    data: Any


IDS = sorted(layout_by_id())


@st.composite
def frames(draw: st.DrawFn) -> _Frame:
    """Mostly valid frames with small counter steps (accepted, skipped, stale, out of order), plus
    corrupt, unknown, wrong-length, bytearray, list, int-data and numpy-ID frames."""
    can_id = draw(st.sampled_from(IDS))
    fl = layout_by_id()[can_id]
    kind = draw(st.sampled_from(["ok", "ok", "ok", "ok", "badcrc", "unknown", "short", "bytearray", "list",
                                 "int", "npid", "str"]))
    payload = bytearray(draw(st.binary(min_size=fl.dlc - 1, max_size=fl.dlc - 1)))
    c = draw(st.integers(0, 15))
    v = int.from_bytes(payload, "little") & ~(0xF << fl.counter_shift) | (c << fl.counter_shift)
    p = v.to_bytes(fl.dlc - 1, "little")
    data = p + bytes([frame_crc(can_id, p)])
    if kind == "badcrc":
        return _Frame(can_id, data[:-1] + bytes([data[-1] ^ 0x5A]))
    if kind == "unknown":
        return _Frame(0x555, data)
    if kind == "short":
        return _Frame(can_id, data[:-1])
    if kind == "bytearray":
        return _Frame(can_id, bytearray(data))
    if kind == "list":
        return _Frame(can_id, list(data))
    if kind == "int":
        return _Frame(can_id, 7)
    if kind == "npid":
        return _Frame(np.int64(can_id), data)
    if kind == "str":
        return _Frame(str(can_id), data)
    return _Frame(can_id, data)


@settings(max_examples=300, deadline=None)
@given(st.lists(frames(), max_size=60), st.integers(1, 7))
def test_decode_batch_is_decode_frame_by_frame(fs: list[_Frame], cut: int) -> None:
    one, batch = FrameDecoder(), FrameDecoder()
    want = [one.decode(f.arbitration_id, f.data) for f in fs]
    got: list[Any] = []
    for i in range(0, len(fs), cut):  # (in cycles of `cut` frames: the counter state carries over)
        got += batch.decode_batch(fs[i:i + cut])
    assert got == want
    assert batch.counters == one.counters
    assert batch.e2e.skipped == one.e2e.skipped and batch.e2e.skipped_total == one.e2e.skipped_total
    pairs = FrameDecoder()  # the same as (CAN ID, data) pairs (drives/io.py FrameIO.recv_frames)
    got = []
    for i in range(0, len(fs), cut):
        got += pairs.decode_pairs([(f.arbitration_id, f.data) for f in fs[i:i + cut]])
    assert got == want and pairs.counters == one.counters and pairs.e2e.skipped == one.e2e.skipped


F = struct.Struct("<qId8s")


def _slots(r: Ring) -> bytes:
    return bytes(r.mm[64:64 + r.slot * r.n])


def test_ring_writer_writes_the_slots_put_writes_and_drops_alike() -> None:
    a, b = Ring.create(slot_size=64, slots=8), Ring.create(slot_size=64, slots=8)
    try:
        put_b = b.writer(7, F)
        recs: list[tuple[Any, ...]] = [(i, i * 3, i / 7, b"x" * (i % 9)) for i in range(6)]
        recs.append((1, -1, 0.0, b""))  # an unsigned field out of range: not packable, counted as a drop
        recs.append((2, 2, "no", b""))  # a wrong type: the same
        recs += [(i, i, 1.0, b"y") for i in range(5)]  # the ring fills: drops
        for rec in recs:
            assert a.put(7, F, *rec) == put_b(*rec)
        assert _slots(a) == _slots(b)
        assert (a.q[3], a.dropped, a.bad) == (b.q[3], b.dropped, b.bad) == (8, 5, 2)  # 3 for a full ring, 2 unpackable
        assert [t for t, _ in b.take()] == [7] * 8
    finally:
        a.close()
        b.close()


def test_ring_writer_refuses_a_record_larger_than_a_slot() -> None:
    r = Ring.create(slot_size=64, slots=4)
    try:
        with pytest.raises(ValueError, match="does not fit"):
            r.writer(1, struct.Struct("<60s"))
    finally:
        r.close()


@settings(max_examples=100, deadline=None)
@given(st.lists(st.lists(st.floats(allow_nan=True, allow_infinity=True) | st.integers(-(2 ** 53), 2 ** 53),
                         min_size=3, max_size=3), max_size=12), st.integers(0, 3))
def test_ring_stamped_copier_writes_the_slots_writer_writes(rows: list[list[Any]], bad_at: int) -> None:
    """The cycle record copied from the recorder's packed row (native float64s) is the record writer packs from
    the values: the same slot bytes (NaN payloads, -0.0, ints as doubles), the same drops."""
    fmt = struct.Struct("<q3d")
    a, b = Ring.create(slot_size=64, slots=8), Ring.create(slot_size=64, slots=8)
    try:
        put_a, put_b = a.writer(2, fmt), b.stamped_copier(2, fmt)
        row = struct.Struct("@3d")
        for i, r in enumerate(rows):
            if i == bad_at:  # a payload of another length: a drop, counted as unpackable
                assert not put_b(i, b"\0" * 23)
                assert not put_a(i, 0.0, 0.0, "x")
            assert put_a(i, *r) == put_b(i, memoryview(row.pack(*r)))
        assert _slots(a) == _slots(b)
        assert (a.q[3], a.dropped, a.bad) == (b.q[3], b.dropped, b.bad)
        with pytest.raises(ValueError, match="starts with"):
            a.stamped_copier(2, struct.Struct("<3d"))
    finally:
        a.close()
        b.close()
