"""Contract suite of the `loopback` bus (mwov_hil/bus/loopback.py): CAN semantics as SocketCAN on vcan.

Every test opens real buses through python-can's entry point (`can.Bus(interface="loopback")`) in a
private temporary base directory, and sends real frames between them; tool tests run python-can's own
`can.logger` / `can.player` as separate processes on the same channel.
"""

from __future__ import annotations

import os
import select
import shutil
import signal
import stat
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from proc_guard import python_m_with_sigint

from mwov_hil.bus import futex
from mwov_hil.bus.loopback import (
    CAN_MTU,
    CANFD_MTU,
    HEADER,
    QUIET_AFTER,
    LoopbackBus,
    pack_classic,
    pack_frame,
    unpack_frame,
)

PY = sys.executable


@pytest.fixture
def base():
    d = tempfile.mkdtemp(prefix="lb-")  # short: AF_UNIX paths are limited to 107 bytes
    yield d
    shutil.rmtree(d, ignore_errors=True)


@pytest.fixture
def bus_factory(base):
    opened: list[can.BusABC] = []

    def make(channel: str = "ch", **kw) -> can.BusABC:
        b = can.Bus(interface="loopback", channel=channel, base_dir=base, **kw)
        opened.append(b)
        return b

    yield make
    for b in opened:
        b.shutdown()


def msg(i: int, data: bytes = b"\x01\x02", **kw) -> can.Message:
    return can.Message(arbitration_id=i, data=data, is_extended_id=kw.pop("is_extended_id", False), **kw)


def drain(b: can.BusABC, timeout: float = 0.5) -> list[can.Message]:
    out = []
    m = b.recv(timeout)
    while m is not None:
        out.append(m)
        m = b.recv(0.05)
    return out


# -- registration -------------------------------------------------------------------------------
def test_registered_as_a_python_can_interface(base):
    assert "loopback" in can.interfaces.VALID_INTERFACES
    with can.Bus(interface="loopback", channel="x", base_dir=base) as b:
        assert isinstance(b, LoopbackBus) and b.channel_info == "loopback channel 'x'"
        assert b.protocol == can.CanProtocol.CAN_20


# -- broadcast, own messages ----------------------------------------------------------------------
def test_broadcast_reaches_every_other_member_not_the_sender(bus_factory):
    a, b, c = bus_factory(), bus_factory(), bus_factory()
    other = bus_factory("another-channel")
    a.send(msg(0x123, b"\xaa"))
    for r in (b, c):
        (m,) = drain(r)
        assert (m.arbitration_id, bytes(m.data), m.is_rx, m.channel) == (0x123, b"\xaa", True, "ch")
    assert a.recv(0.1) is None
    assert other.recv(0.1) is None  # channels are separate buses


def test_receive_own_messages(bus_factory):
    a, b = bus_factory(receive_own_messages=True), bus_factory()
    a.send(msg(0x10, b"\x01"))
    (own,) = drain(a)
    (other,) = drain(b)
    assert own.arbitration_id == other.arbitration_id == 0x10
    assert own.is_rx is False and other.is_rx is True


def test_a_member_that_joins_hears_the_next_frame_at_once(bus_factory):
    a = bus_factory()
    a.send(msg(1))  # a knows no one yet
    b = bus_factory()  # says hello; a learns of it when it next reads or rescans
    a.recv(0.0)
    a.send(msg(2))
    assert [m.arbitration_id for m in drain(b)] == [2]


# -- filters, timestamps --------------------------------------------------------------------------
def test_filters_as_python_can_defines_them(bus_factory):
    a = bus_factory()
    b = bus_factory(can_filters=[{"can_id": 0x100, "can_mask": 0x7F0, "extended": False},
                                 {"can_id": 0x1ABCDE00, "can_mask": 0x1FFFFF00, "extended": True}])
    ids = [(0x100, False), (0x10F, False), (0x110, False), (0x1ABCDE42, True), (0x100, True), (0x1ABCDF00, True)]
    for i, ext in ids:
        a.send(msg(i, is_extended_id=ext))
    got = [(m.arbitration_id, m.is_extended_id) for m in drain(b)]
    assert got == [(0x100, False), (0x10F, False), (0x1ABCDE42, True)]
    b.set_filters([{"can_id": 0x110, "can_mask": 0x7FF}])
    for i, ext in ids:
        a.send(msg(i, is_extended_id=ext))
    time.sleep(0.05)
    assert [(m.arbitration_id, m.is_extended_id) for m in b.recv_batch(0.5)] == [(0x110, False)]


def test_timestamps_are_the_kernels_send_times(bus_factory):
    a, b = bus_factory(), bus_factory()
    t0 = time.time()
    stamps = []
    for i in range(20):
        a.send(msg(i))
        time.sleep(0.002)
    t1 = time.time()
    got = drain(b)
    stamps = [m.timestamp for m in got]
    assert len(stamps) == 20 and stamps == sorted(stamps)
    assert t0 - 0.01 <= stamps[0] and stamps[-1] <= t1 + 0.01
    # stamped when sent, not when read: 20 frames 2 ms apart, read together afterwards
    assert stamps[-1] - stamps[0] >= 19 * 0.002 * 0.9


# -- frame kinds ------------------------------------------------------------------------------------
def test_11_and_29_bit_ids_and_their_ranges(bus_factory):
    a, b = bus_factory(), bus_factory()
    a.send(msg(0x7FF))
    a.send(msg(0x1FFFFFFF, is_extended_id=True))
    a.send(msg(0x000, is_extended_id=True))
    got = [(m.arbitration_id, m.is_extended_id) for m in drain(b)]
    assert got == [(0x7FF, False), (0x1FFFFFFF, True), (0x0, True)]
    with pytest.raises(can.CanOperationError):
        a.send(can.Message(arbitration_id=0x800, is_extended_id=False, check=False))
    with pytest.raises(can.CanOperationError):
        a.send(can.Message(arbitration_id=0x20000000, is_extended_id=True, check=False))


def test_classic_and_fd_frames_as_socketcan_carries_them(bus_factory):
    classic = bus_factory()
    fd1, fd2 = bus_factory(fd=True), bus_factory(fd=True)
    assert fd1.protocol == can.CanProtocol.CAN_FD
    data = bytes(range(64))
    fd1.send(can.Message(arbitration_id=0x55, data=data, is_fd=True, bitrate_switch=True, error_state_indicator=True,
                         is_extended_id=False))
    fd1.send(msg(0x56, b"\x09"))  # a classic frame from an FD member reaches everyone
    (f, c) = drain(fd2)
    assert f.is_fd and bytes(f.data) == data and f.dlc == 64 and f.bitrate_switch and f.error_state_indicator
    assert not c.is_fd and bytes(c.data) == b"\x09"
    # a classic socket never receives FD frames (CAN_RAW_FD_FRAMES off), and may not send them
    assert [m.arbitration_id for m in drain(classic)] == [0x56]
    with pytest.raises(can.CanOperationError):
        classic.send(can.Message(arbitration_id=1, data=b"\x00" * 12, is_fd=True, is_extended_id=False))
    with pytest.raises(can.CanOperationError):  # 13 bytes is no CAN FD length
        fd1.send(can.Message(arbitration_id=1, data=b"\x00" * 13, is_fd=True, is_extended_id=False, check=False))
    with pytest.raises(can.CanOperationError):  # classic frames carry at most 8
        fd1.send(can.Message(arbitration_id=1, data=b"\x00" * 9, is_extended_id=False, check=False))


def test_remote_frames_classic_only(bus_factory):
    a, b = bus_factory(fd=True), bus_factory()
    a.send(can.Message(arbitration_id=0x321, is_remote_frame=True, dlc=4, is_extended_id=False))
    (m,) = drain(b)
    assert m.is_remote_frame and m.dlc == 4 and bytes(m.data) == b""
    with pytest.raises(can.CanOperationError):  # CAN FD has no remote frames
        a.send(can.Message(arbitration_id=1, is_remote_frame=True, is_fd=True, is_extended_id=False, check=False))


def test_error_frames_carried_unless_ignored(bus_factory):
    a, b, quiet = bus_factory(), bus_factory(), bus_factory(ignore_rx_error_frames=True)
    filtered = bus_factory(can_filters=[{"can_id": 0x700, "can_mask": 0x7FF}])
    a.send(can.Message(arbitration_id=0x004, is_error_frame=True, data=bytes(8), is_extended_id=False))
    a.send(msg(0x7))
    (e, n) = drain(b)
    assert e.is_error_frame and e.arbitration_id == 0x004 and not n.is_error_frame
    assert [m.arbitration_id for m in drain(quiet)] == [0x7]
    # error frames pass by the error mask, not the ID filters (as on vcan: tests/test_vcan.py)
    assert [(m.arbitration_id, m.is_error_frame) for m in drain(filtered)] == [(0x004, True)]


# -- the wire -------------------------------------------------------------------------------------
def test_wire_layout_is_struct_can_frame_and_canfd_frame():
    m = can.Message(arbitration_id=0x1234567, data=b"\x11\x22\x33", is_extended_id=True)
    raw = pack_frame(m, False)
    assert len(raw) == CAN_MTU == 16
    # struct can_frame: u32 can_id (EFF flag), u8 len, u8 pad, u8 res0, u8 len8_dlc, u8 data[8] at offset 8
    assert raw == struct.pack("=IBBBB8s", 0x1234567 | 0x80000000, 3, 0, 0, 0, b"\x11\x22\x33")
    fd = can.Message(arbitration_id=0x7, data=bytes(range(12)), is_fd=True, bitrate_switch=True, is_extended_id=False)
    raw = pack_frame(fd, True)
    assert len(raw) == CANFD_MTU == 72
    assert raw == struct.pack("=IBBBB64s", 0x7, 12, 0x04 | 0x01, 0, 0, bytes(range(12)))  # FDF | BRS
    rtr = can.Message(arbitration_id=0x5, is_remote_frame=True, dlc=3, is_extended_id=False)
    assert HEADER.unpack_from(pack_frame(rtr, False)) == (0x5 | 0x40000000, 3, 0, 0, 0)
    err = can.Message(arbitration_id=0x2, is_error_frame=True, data=bytes(8), is_extended_id=False)
    assert HEADER.unpack_from(pack_frame(err, False))[0] == 0x2 | 0x20000000
    # python-can's own socketcan encoder produces the same bytes, except byte 7: it writes the DLC
    # into len8_dlc / __res1 always, where the kernel reads len8_dlc only for len 8 with DLC 9..15
    from can.interfaces.socketcan.socketcan import build_can_frame

    for x in (m, fd, rtr, err):
        ours, theirs = pack_frame(x, True), build_can_frame(x)
        assert ours[:7] + ours[8:] == theirs[:7] + theirs[8:]
    # and back
    back = unpack_frame(pack_frame(m, False), 1.5, True, "c")
    assert (back.arbitration_id, back.is_extended_id, bytes(back.data), back.timestamp) == (
        0x1234567,
        True,
        b"\x11\x22\x33",
        1.5,
    )
    with pytest.raises(ValueError):
        unpack_frame(b"\x00" * 15, 0.0, True, None)


def test_the_ring_holds_struct_can_frame_bytes(bus_factory, base):
    """What a member sends lies in the channel's ring exactly as SocketCAN's struct can_frame, beside its
    stamp and sender (a reader in another language maps the same file)."""
    import mmap

    from mwov_hil.bus import loopback as lb

    a = bus_factory()
    a.send(msg(0x42, b"\xde\xad"))
    with open(os.path.join(base, "ch", "bus"), "rb") as f:
        mm = mmap.mmap(f.fileno(), lb.RING_BYTES, access=mmap.ACCESS_READ)
        seq = struct.unpack_from("<Q", mm, 24)[0]
        s1, ts, token, size, frame = lb._SLOT.unpack_from(mm, lb._SLOTS_AT + (seq - 1) % lb.RING_SLOTS * lb._SLOT.size)
        mm.close()
    assert (s1, size, token) == (seq, 16, a._token) and abs(ts - time.time_ns()) < 5e9
    assert frame[:16] == struct.pack("=IBBBB8s", 0x42, 2, 0, 0, 0, b"\xde\xad")


# -- batch receive ------------------------------------------------------------------------------
def test_recv_batch_drains_everything_pending_in_order(bus_factory):
    a, b = bus_factory(), bus_factory(backlog=100)
    assert b.recv_batch(0.0) == []
    for i in range(8):
        a.send(msg(0x100 + i))
    time.sleep(0.05)
    got = b.recv_batch(0.0)
    assert [m.arbitration_id for m in got] == [0x100 + i for i in range(8)]
    t = threading.Timer(0.1, lambda: a.send(msg(0x1)))
    t.start()
    assert [m.arbitration_id for m in b.recv_batch(2.0)] == [0x1]  # waits for the first frame
    t.join()


def test_send_batch_is_the_frames_in_order_with_one_doorbell(bus_factory):
    a, b, c = bus_factory(), bus_factory(backlog=100), bus_factory(backlog=100)
    assert b.recv_batch(0.0) == [] and c.recv_batch(0.0) == []  # (both read: both get doorbells)
    batch = [msg(0x201 + i, bytes([i] * 8)) for i in range(4)]
    a.send_batch(batch)
    time.sleep(0.05)
    for r in (b, c):
        doorbells = 0
        try:
            while True:
                r._sock.recv(64)
                doorbells += 1
        except BlockingIOError:
            pass
        assert doorbells == 1  # one for the batch, not one per frame
        got = r.recv_batch(0.0)
        assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(0x201 + i, bytes([i] * 8)) for i in range(4)]
        stamps = [m.timestamp for m in got]
        assert stamps == sorted(stamps) and all(m.is_rx for m in got)
    assert a.stats()["sent"] == 4
    # one frame SocketCAN would refuse: none of the batch is sent
    with pytest.raises(can.CanOperationError):
        a.send_batch([msg(0x300), msg(0x301, bytes(9))])
    a.send(msg(0x302))
    assert [m.arbitration_id for m in drain(b, 0.5)] == [0x302]
    assert a.stats()["sent"] == 5


def _doorbell_waits(b: can.BusABC) -> can.BusABC:
    """`b` waits by select on its doorbell, as where there is no futex (another OS, MWOV_LOOPBACK_WAIT=select)."""
    b._waiter = None
    return b


def test_a_waiting_receive_drains_the_doorbells_only_after_it_woke(bus_factory):
    """Before its select a timed receive with nothing new in the ring leaves the doorbells to the select
    (one syscall fewer per cycle); after the wake it drains them, and a stale doorbell (for a frame already
    read) does not make the next wait spin. A receive with timeout 0 drains as before (fileno() users)."""
    a, b = bus_factory(), _doorbell_waits(bus_factory())
    assert b.recv(0.0) is None  # (b reads from now on: it gets doorbells)
    drains = [0]
    real = b._drain_doorbells

    def counting() -> None:
        drains[0] += 1
        real()

    b._drain_doorbells = counting
    threading.Timer(0.05, lambda: a.send(msg(0x123))).start()
    got = b.recv(2.0)
    assert got is not None and got.arbitration_id == 0x123
    assert drains[0] == 1  # after the wake only (it was 2: once before the select, once after)
    a.send(msg(0x124))
    assert b.recv(0.0).arbitration_id == 0x124  # timeout 0: drained, then read
    assert drains[0] == 2
    b._sock.setblocking(False)
    with pytest.raises(BlockingIOError):
        b._sock.recv(64)  # no doorbell left behind
    a.send(msg(0x125))  # read before its doorbell is drained: the doorbell goes stale
    while b._next() is None:
        b._fill()
    assert b.recv(0.2) is None
    # the stale doorbell wakes the select once and is drained; the wait goes on to its timeout (one more
    # look): a spinning wait would drain thousands of times in 0.2 s
    assert drains[0] == 4


def _doorbell_pending(b: can.BusABC) -> bool:
    return bool(select.select([b._sock], [], [], 0)[0])


@pytest.mark.parametrize("wait", ["futex", "select"])
def test_a_member_that_only_polls_is_not_rung_until_it_waits_again(bus_factory, wait):
    """A real-time loop reads at its own ticks (recv(0)): after QUIET_AFTER such polls its row is marked
    quiet and senders stop ringing its doorbell (a sendto nobody waits for, and two recv syscalls to drain
    it, every batch on each side) or waking the futex word. Every frame still arrives; a wait clears the mark
    first and is woken: by the futex word where it waits on it, else by its doorbell."""
    if wait == "futex" and not futex.AVAILABLE:
        pytest.skip("no futex on this platform")
    a, b = bus_factory(), bus_factory()
    if wait == "select":
        _doorbell_waits(b)
    rung: list[list[int]] = []
    woke: list[bool] = []
    real = a._ring

    def recording(ring):
        rung.append([row for row, _ in ring[0]])
        woke.append(ring[1])
        real(ring)

    a._ring = recording
    assert b.recv(0.0) is None  # (b reads from now on)
    if wait == "futex":
        assert b.recv(0.001) is None and b._futex_on  # (its row says so from its first wait on)
    for _ in range(QUIET_AFTER):
        assert b.recv(0.0) is None
    a.send(msg(0x123))
    a.send_batch([msg(0x124), msg(0x125)])
    assert rung == [[], []] and woke == [False, False]  # b was not rung...
    assert not _doorbell_pending(b)
    assert [m.arbitration_id for m in b.recv_batch(0.0)] == [0x123, 0x124, 0x125]  # ...and missed nothing
    got: list = []
    t = threading.Thread(target=lambda: got.append(b.recv(30.0)))
    t.start()
    try:
        while b._quiet:  # the wait clears the mark before it looks at the ring
            time.sleep(0.001)
        a.send(msg(0x126))
    finally:
        t.join()
    assert got[0] is not None and got[0].arbitration_id == 0x126
    if wait == "select":
        assert rung[-1] == [b._row] and not woke[-1]  # a waiting member is rung
    else:
        assert rung[-1] == [] and woke[-1]  # a waiting member is woken on the word, its doorbell left alone
        assert not _doorbell_pending(b)


def test_a_member_that_handed_out_fileno_is_always_rung(bus_factory):
    a, b = bus_factory(), bus_factory()
    b.fileno()  # a Notifier selects on it without calling recv first
    for _ in range(QUIET_AFTER + 2):
        assert b.recv(0.0) is None
    a.send(msg(0x123))
    assert _doorbell_pending(b)
    assert b.recv(0.0).arbitration_id == 0x123


def test_a_sender_that_rings_everyone_costs_a_quiet_member_nothing(bus_factory):
    """A sender that ignores the quiet mark and rings every reader: the quiet member's doorbells pile up unread
    while it polls (the queue's limit only makes the sender skip them), and its next wait drains them once."""
    a, b = bus_factory(), _doorbell_waits(bus_factory())
    for _ in range(QUIET_AFTER + 1):
        b.recv(0.0)
    a._to_ring = lambda: (list(a._peers.items()), False)  # rings every reader
    for i in range(50):
        a.send(msg(0x100 + i))
        assert b.recv(0.0).arbitration_id == 0x100 + i
    assert _doorbell_pending(b)
    assert b.recv(0.05) is None  # one spurious wake, drained, then the timeout
    assert not _doorbell_pending(b)


def test_a_drives_classic_frame_goes_out_without_a_message(bus_factory, monkeypatch):
    """FrameIO.send on the loopback bus packs the classic frame directly (no can.Message built and unpacked
    for the command every cycle): the same frame on the wire, the same log record, the same refusals."""
    from mwov_hil.drives import io as drive_io

    a, b = bus_factory(), bus_factory()
    logged: list[tuple] = []
    fio = drive_io.FrameIO(a, on_frame=lambda *rec: logged.append(rec[1:]))
    b.recv(0.0)

    def no_message(*args, **kw):
        raise AssertionError("a can.Message was built for a classic frame")

    monkeypatch.setattr(drive_io.can, "Message", no_message)
    assert fio.send(0x100, bytes(range(8)))
    assert fio.send(0x7FF, b"")
    assert not fio.send(0x800, b"\x01")  # an 11-bit ID out of range: refused, counted, not raised
    monkeypatch.undo()
    got = b.recv_batch(0.5)
    assert [(m.arbitration_id, bytes(m.data), m.dlc, m.is_extended_id, m.is_fd) for m in got] == [
        (0x100, bytes(range(8)), 8, False, False), (0x7FF, b"", 0, False, False)]
    assert logged == [(0x100, bytes(range(8)), True, None, 0, 8, "ch"), (0x7FF, b"", True, None, 0, 0, "ch")]
    assert fio.send_errors == 1 and fio.frames_tx == 2
    assert fio.send(0x12345, b"\x02", extended=True)  # a 29-bit frame goes the general way
    assert b.recv(0.5).arbitration_id == 0x12345


@settings(max_examples=300, deadline=None)
@given(st.integers(-5, 0x900), st.binary(max_size=12))
def test_pack_classic_is_pack_frame_of_the_classic_message(can_id: int, data: bytes) -> None:
    try:
        want: bytes | str = pack_frame(can.Message(arbitration_id=can_id, data=data, is_extended_id=False), False)
    except can.CanOperationError as e:
        want = str(e)
    try:
        got: bytes | str = pack_classic(can_id, data)
    except can.CanOperationError as e:
        got = str(e)
    assert got == want


def test_send_classic_batch_is_send_batch_without_the_messages(bus_factory):
    a, b = bus_factory(), bus_factory(backlog=100)
    assert b.recv_batch(0.0) == []
    frames = [(0x201 + i, bytes([i] * 7)) for i in range(4)] + [(0x701, bytes(8)), (0x10, b"")]
    a.send_classic_batch(frames)
    a.send_batch([msg(i, d) for i, d in frames])
    got = b.recv_batch(0.5)
    assert [(m.arbitration_id, bytes(m.data), m.dlc, m.is_extended_id) for m in got] == 2 * [
        (i, d, len(d), False) for i, d in frames]
    with pytest.raises(can.CanOperationError):  # one frame SocketCAN would refuse: none is sent
        a.send_classic_batch([(0x300, b"\x01"), (0x800, b"")])
    assert b.recv_batch(0.05) == [] and a.stats()["sent"] == 12


# -- bounded queues -------------------------------------------------------------------------------
def test_a_slow_member_never_blocks_a_sender_and_learns_what_it_lost(bus_factory):
    a = bus_factory()
    slow, fast = bus_factory(backlog=100), bus_factory()
    assert slow.recv(0) is None  # a reading member (one that never reads is not waited for, nor counted)
    n = 3000
    done = threading.Event()
    fast_got: list[int] = []

    def sender() -> None:
        for i in range(n):
            a.send(msg(0x100, i.to_bytes(2, "little")))
            if i % 5 == 0:
                fast_got.extend(int.from_bytes(m.data, "little") for m in fast.recv_batch(0.0))
        done.set()

    th = threading.Thread(target=sender)
    th.start()
    th.join(120)  # a liveness bound: a blocking send would hang here, not take 120 s
    assert done.is_set(), "send blocked on a member that does not read"
    fast_got.extend(int.from_bytes(m.data, "little") for m in drain(fast))
    assert fast_got == list(range(n))  # the reading member lost nothing
    seqs = [int.from_bytes(m.data, "little") for m in drain(slow, 1.0)]
    st = slow.stats()
    # the slow member reads the newest 100 frames, in order, and knows it lost the rest (receiver side)
    assert seqs == list(range(n - 100, n)) and st["dropped"] == n - 100 == slow.rx_dropped
    assert st["backlog_peak"] == n and a.stats()["members_dropped"] == n - 100


def test_send_with_a_timeout_waits_for_room_then_raises_enobufs(bus_factory):
    import errno

    a, slow = bus_factory(), bus_factory(backlog=5)
    slow.recv(0)  # it reads: senders that ask to wait for room wait for it
    for i in range(5):
        a.send(msg(0x100 + i), timeout=1.0)
    t0 = time.monotonic()
    with pytest.raises(can.CanOperationError) as e:
        a.send(msg(0x1FF), timeout=0.2)
    assert e.value.error_code == errno.ENOBUFS and time.monotonic() - t0 >= 0.2
    first: list[can.Message] = []
    th = threading.Timer(0.1, lambda: first.extend(slow.recv(1.0) for _ in range(5)))  # room comes
    th.start()
    a.send(msg(0x105), timeout=5.0)  # the waiting send goes through
    th.join()
    assert [m.arbitration_id for m in first] == [0x100 + i for i in range(5)]
    # nothing lost, nothing sent twice
    assert [m.arbitration_id for m in drain(slow)] == [0x105] and slow.rx_dropped == 0
    a.send(msg(0x106))  # no timeout: never waits (the ring has room for far more)
    assert [m.arbitration_id for m in drain(slow)] == [0x106]


def test_every_member_sees_two_senders_in_one_order(bus_factory):
    s1, s2 = bus_factory(), bus_factory()
    readers = [bus_factory(backlog=4000) for _ in range(3)]
    for r in readers:
        r.recv(0)

    def send(bus: can.BusABC, cid: int) -> None:
        for i in range(1500):
            bus.send(msg(cid, i.to_bytes(2, "little")))

    ts = [threading.Thread(target=send, args=(s1, 0x10)), threading.Thread(target=send, args=(s2, 0x20))]
    for t in ts:
        t.start()
    got = [[] for _ in readers]
    while any(t.is_alive() for t in ts):
        for k, r in enumerate(readers):
            got[k] += [(m.arbitration_id, bytes(m.data)) for m in r.recv_batch(0.0)]
    for t in ts:
        t.join()
    for k, r in enumerate(readers):
        got[k] += [(m.arbitration_id, bytes(m.data)) for m in drain(r, 0.2)]
    assert len(got[0]) == 3000 and got[0] == got[1] == got[2]  # one interleaving, seen by all
    assert len({x[0] for x in got[0][:1500]}) == 2  # the senders did interleave


def test_a_dead_member_is_forgotten_and_its_file_removed(bus_factory, base):
    code = ("import can, os, sys, time; b = can.Bus(interface='loopback', channel='ch', base_dir=sys.argv[1]); "
            "b.recv(0); print(b._path, flush=True); time.sleep(60)")
    p = subprocess.Popen([PY, "-c", code, base], stdout=subprocess.PIPE, text=True)
    path = p.stdout.readline().strip()
    a = bus_factory()
    assert os.path.exists(path) and a.stats()["peers"] == 1
    p.send_signal(signal.SIGKILL)  # no clean-up: its socket file stays behind
    p.wait()
    p.stdout.close()
    assert os.path.exists(path)
    a.send(msg(1))  # its doorbell is refused: forgotten, file removed, no error
    a.send(msg(2))
    st = a.stats()
    assert st["forgotten"] == 1 and st["peers"] == 0 and not os.path.exists(path)


def test_a_stopped_member_costs_the_sender_nothing(bus_factory, base):
    code = ("import can, sys, time; b = can.Bus(interface='loopback', channel='ch', base_dir=sys.argv[1], backlog=10); "
            "b.recv(0); print('ok', flush=True); time.sleep(60)")
    p = subprocess.Popen([PY, "-c", code, base], stdout=subprocess.PIPE, text=True)
    try:
        p.stdout.readline()
        os.kill(p.pid, signal.SIGSTOP)
        a, b = bus_factory(), bus_factory()
        got = []
        for i in range(500):
            a.send(msg(0x200, i.to_bytes(2, "little")))
            got += b.recv_batch(0.0)
        assert len(got + drain(b)) == 500
        assert a.stats()["peers"] == 2
        with pytest.raises(can.CanOperationError):  # asked to wait for room, it says there is none
            a.send(msg(0x201), timeout=0.05)
    finally:
        p.kill()
        p.wait()
        p.stdout.close()


# -- privacy ----------------------------------------------------------------------------------------
def test_directories_are_private_and_others_are_refused(base, monkeypatch):
    root = os.path.join(base, "can")
    with can.Bus(interface="loopback", channel="p", base_dir=root) as b:
        assert stat.S_IMODE(os.stat(root).st_mode) == 0o700
        assert stat.S_IMODE(os.stat(os.path.join(root, "p")).st_mode) == 0o700
        assert stat.S_IMODE(os.stat(b._path).st_mode) == 0o600
        assert stat.S_ISSOCK(os.stat(b._path).st_mode)
    open_dir = os.path.join(base, "open")
    os.mkdir(open_dir)
    os.chmod(open_dir, 0o755)
    with pytest.raises(can.CanInitializationError, match="0755"):
        can.Bus(interface="loopback", channel="p", base_dir=open_dir)
    link = os.path.join(base, "link")
    os.symlink(root, link)
    with pytest.raises(can.CanInitializationError, match="not a directory"):
        can.Bus(interface="loopback", channel="p", base_dir=link)
    for bad in ("../up", "a/b", "", "x" * 65, ".."):
        with pytest.raises(can.CanInitializationError, match="bad channel name"):
            can.Bus(interface="loopback", channel=bad, base_dir=root)
    monkeypatch.setenv("MWOV_CAN_DIR", root)
    from mwov_hil.bus.loopback import default_base_dir

    assert str(default_base_dir()) == root


def _mount_kind(path: str) -> str | None:
    with open("/proc/self/mounts") as f:
        kinds = [fields[2] for fields in (line.split() for line in f) if fields[1] == path]
    return kinds[-1] if kinds else None


def test_the_default_directory_is_in_memory_where_dev_shm_is(monkeypatch):
    """Without $MWOV_CAN_DIR and $XDG_RUNTIME_DIR the channels go to /dev/shm where it is a memory filesystem, not
    to /tmp (often a disk: a ring mapped from a disk stalls its writers when the disk is busy)."""
    from mwov_hil.bus.loopback import _memory_fs, default_base_dir

    monkeypatch.delenv("MWOV_CAN_DIR", raising=False)
    monkeypatch.delenv("XDG_RUNTIME_DIR", raising=False)
    uid = os.getuid()
    if _mount_kind("/dev/shm") in ("tmpfs", "ramfs") and os.access("/dev/shm", os.W_OK):
        assert default_base_dir() == Path("/dev/shm") / f"mwov-can-{uid}"
    else:
        assert default_base_dir() == Path("/tmp") / f"mwov-can-{uid}"
    assert _memory_fs("/no/such/mount") is False
    assert _memory_fs("/proc") is False  # a mount point, but not memory-backed storage
    monkeypatch.setenv("XDG_RUNTIME_DIR", "/no/such/dir")  # a missing runtime directory falls through
    assert default_base_dir().name == f"mwov-can-{uid}"


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to make a directory owned by another user")
def test_a_directory_of_another_user_is_refused(base):
    d = os.path.join(base, "theirs")
    os.mkdir(d, 0o700)
    os.chown(d, 65534, 65534)
    with pytest.raises(can.CanInitializationError, match="belongs to uid 65534"):
        can.Bus(interface="loopback", channel="p", base_dir=d)


def test_no_tcp_or_udp_socket_while_frames_flow(bus_factory):
    """Checked with `ss` (and /proc/net as a fallback): the process holds no inet socket, and the
    bus's sockets are Unix datagram sockets."""
    a, b = bus_factory(), bus_factory()
    for i in range(50):
        a.send(msg(i & 0x7FF))
    assert len(drain(b)) == 50
    pid = os.getpid()
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            link = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if link.startswith("socket:["):
            inodes.add(int(link[8:-1]))
    inet = set()
    for proto in ("tcp", "tcp6", "udp", "udp6", "raw", "raw6"):
        try:
            for ln in Path(f"/proc/net/{proto}").read_text().splitlines()[1:]:
                inet.add(int(ln.split()[9]))
        except OSError:
            pass
    assert not (inodes & inet), "the test process holds an inet socket"
    if shutil.which("ss"):
        out = subprocess.run(["ss", "-tuwanp"], capture_output=True, text=True).stdout
        assert f"pid={pid}," not in out, out
        unix = subprocess.run(["ss", "-xap"], capture_output=True, text=True).stdout
        ours = [ln for ln in unix.splitlines() if f"pid={pid}," in ln and a._path.rsplit("/", 1)[0] in ln]
        assert ours and all(ln.split()[0] == "u_dgr" for ln in ours), unix


# -- python-can's tools -----------------------------------------------------------------------------


def test_python_can_logger_and_player_work_on_it(tmp_path, base):
    env = dict(os.environ, MWOV_CAN_DIR=base, PYTHONUNBUFFERED="1")
    out = tmp_path / "seen.log"
    # can.logger stops (and closes its file) on KeyboardInterrupt only. A child inherits SIGINT ignored
    # from a shell's background job, and Python then installs no handler: set it in the child itself.
    logger = subprocess.Popen(python_m_with_sigint(PY, "can.logger", "-i", "loopback", "-c", "tools", "-f", str(out)),
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    try:
        with can.Bus(interface="loopback", channel="tools", base_dir=base) as b:
            deadline = time.monotonic() + 30
            while (b.stats()["peers"] == 0 or not out.exists()) and time.monotonic() < deadline:
                b.recv(0.05)  # until the logger joined and opened its file
            for i in range(5):
                b.send(can.Message(arbitration_id=0x300 + i, data=bytes([i]), is_extended_id=False))
            time.sleep(0.5)
    finally:
        logger.send_signal(signal.SIGINT)
        try:
            said = logger.communicate(timeout=30)[0]
        except subprocess.TimeoutExpired:
            logger.kill()
            said = logger.communicate()[0]
    assert logger.returncode == 0, said
    lines = out.read_text().splitlines()
    assert [ln.split()[2].split("#")[0] for ln in lines] == [f"{0x300 + i:03X}" for i in range(5)]
    # can.player replays that file onto the bus; a member receives every frame
    with can.Bus(interface="loopback", channel="tools", base_dir=base) as r:
        p = subprocess.run([PY, "-m", "can.player", "-i", "loopback", "-c", "tools", "--ignore-timestamps", str(out)],
                           capture_output=True, text=True, env=env, timeout=60)
        assert p.returncode == 0, p.stdout + p.stderr
        got = drain(r, 2.0)
    assert [m.arbitration_id for m in got] == [0x300 + i for i in range(5)]


def test_detect_available_configs_lists_live_channels(base, monkeypatch):
    monkeypatch.setenv("MWOV_CAN_DIR", base)
    with can.Bus(interface="loopback", channel="seen"):
        cfgs = can.detect_available_configs(interfaces=["loopback"])
    assert {"interface": "loopback", "channel": "seen"} in cfgs


def test_run_refuses_a_bad_channel_or_an_open_directory_with_one_line(tmp_path, base):
    open_dir = os.path.join(base, "open")
    os.mkdir(open_dir)
    os.chmod(open_dir, 0o755)
    for argv, env, want in (
        (["-i", "loopback", "-c", "../x", "--emulator"], {}, "bad channel name '../x'"),
        ([], {"MWOV_CAN_DIR": open_dir}, "has mode 0755"),
    ):
        p = subprocess.run([PY, "-m", "mwov_hil", "run", *argv, "--duration", "1", "--log-dir", str(tmp_path)],
                           capture_output=True, text=True, timeout=120, env=dict(os.environ, **env))
        lines = p.stderr.strip().splitlines()
        assert p.returncode == 2 and len(lines) == 1 and want in lines[0], p.stderr
    assert list(tmp_path.glob("*.mcap")) == []  # refused before anything started


def test_unknown_options_are_an_error_and_python_cans_generic_ones_are_not(base):
    with pytest.raises(can.CanInitializationError, match="local_loopback"):
        can.Bus(interface="loopback", channel="o", base_dir=base, local_loopback=False)
    with pytest.raises(can.CanInitializationError, match="receive_own_message"):
        can.Bus(interface="loopback", channel="o", base_dir=base, receive_own_message=True)  # a typo
    for bad in (0, 8192, "x"):
        with pytest.raises(can.CanInitializationError, match="backlog"):
            can.Bus(interface="loopback", channel="o", base_dir=base, backlog=bad)
    with can.Bus(interface="loopback", channel="o", base_dir=base, bitrate=500000, data_bitrate=2000000,
                 single_handle=True) as b:  # what python-can's own suite passes every interface
        assert b.stats()["backlog"] == 4096


def test_shutdown_follows_the_base_class(bus_factory, base):
    b = bus_factory()
    task = b.send_periodic(msg(0x7), 0.01)
    b.shutdown()
    assert b._is_shutdown and task not in b._periodic_tasks  # the base class stopped its periodic tasks
    b.shutdown()  # twice is fine
    with pytest.raises(can.CanOperationError):
        b.send(msg(1))
    assert not os.path.exists(os.path.join(base, "ch"))  # the last member removed the channel


def test_messages_carry_the_channel_as_it_was_opened(bus_factory):
    a, b = bus_factory(0), bus_factory(0)  # python-can's virtual bus gives 0 too, not '0'
    a.send(msg(0x1))
    (m,) = drain(b)
    assert m.channel == 0 and isinstance(m.channel, int)


def test_a_member_that_waits_on_fileno_before_any_recv_is_woken(tmp_path):
    """python-can's Notifier with an asyncio loop (moteus's transport) selects on fileno() and reads
    only when it is readable: the senders must ring such a member's doorbell from the start."""
    import select as _select

    a = can.Bus(interface="loopback", channel="wake", base_dir=str(tmp_path))
    b = can.Bus(interface="loopback", channel="wake", base_dir=str(tmp_path))
    try:
        fd = b.fileno()
        a.send(can.Message(arbitration_id=0x42, data=b"\x01", is_extended_id=False))
        ready = _select.select([fd], [], [], 2.0)[0]
        assert ready == [fd]
        m = b.recv(0.0)
        assert m is not None and m.arbitration_id == 0x42
    finally:
        a.shutdown()
        b.shutdown()


_SLOTS = [s for s in can.Message.__slots__ if s != "__weakref__"]


@settings(max_examples=200, deadline=None)
@given(st.floats(0, 2e9, allow_nan=False), st.integers(0, 0x7FF), st.booleans(), st.integers(0, 15),
       st.binary(max_size=8), st.sampled_from([None, "ch", 3]))
def test_classic_message_is_the_constructors_message(ts: float, can_id: int, is_rx: bool, dlc: int, data: bytes,
                                                     channel) -> None:
    from mwov_hil.bus.loopback import _classic_message_fast, _classic_message_init, classic_message

    assert classic_message is _classic_message_fast  # (python-can's slots are the ones this module knows)
    want = _classic_message_init(ts, can_id, is_rx, dlc, data, channel)
    got = classic_message(ts, can_id, is_rx, dlc, data, channel)
    assert type(got) is can.Message
    assert [getattr(got, s) for s in _SLOTS] == [getattr(want, s) for s in _SLOTS]
    assert type(got.data) is bytearray and got.data is not data


def test_a_received_classic_frame_is_unpack_frames_message(bus_factory):
    a, b = bus_factory(), bus_factory()
    b.recv(0.0)
    a.send(msg(0x123, b"\x01\x02\x03"))
    a.send(msg(0x7FF, b""))
    got = b.recv_batch(0.5)
    assert len(got) == 2
    for m, (i, d) in zip(got, [(0x123, b"\x01\x02\x03"), (0x7FF, b"")]):
        want = unpack_frame(HEADER.pack(i, len(d), 0, 0, 0) + d.ljust(8, b"\0"), m.timestamp, True, "ch")
        assert [getattr(m, s) for s in _SLOTS] == [getattr(want, s) for s in _SLOTS]


# -- the receive without Messages (recv_frames) ---------------------------------------------------
_ATTRS = ("timestamp", "arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame", "is_fd", "is_rx",
          "bitrate_switch", "error_state_indicator", "dlc", "data", "channel")


def _attrs(m: can.Message) -> tuple:
    return tuple(bytes(getattr(m, a)) if a == "data" else getattr(m, a) for a in _ATTRS)


def _mixed_frames() -> list[can.Message]:
    """Every kind a member can be handed: plain classic (empty too), 29-bit, remote, error, FD (with BRS), and a
    classic frame whose DLC is not its length (8 bytes, DLC 12)."""
    return [msg(0x201, bytes(7)), msg(0x202, b""), msg(0x1234567, b"\x01", is_extended_id=True),
            can.Message(arbitration_id=0x321, is_remote_frame=True, dlc=4, is_extended_id=False),
            can.Message(arbitration_id=0x5, is_error_frame=True, data=bytes(8), is_extended_id=False),
            msg(0x203, bytes(range(12)), is_fd=True, bitrate_switch=True),
            can.Message(arbitration_id=0x204, data=bytes(range(8)), dlc=12, is_extended_id=False, check=False),
            msg(0x7FF, bytes(range(8)))]


@pytest.mark.parametrize("kw", [dict(), dict(can_filters=[{"can_id": 0x200, "can_mask": 0x700}]),
                                dict(receive_own_messages=True)])
def test_recv_frames_is_recv_batch_without_the_messages(bus_factory, kw):
    """The same frames in the same order as recv_batch: a plain classic frame from another member (no filters
    set) as the tuple (stamp ns, CAN ID, data), whose `frame_message` is recv_batch's Message attribute for
    attribute; every other frame the very Message recv_batch gives."""
    a = bus_factory(fd=True)
    b1, b2 = bus_factory(fd=True, backlog=100, **kw), bus_factory(fd=True, backlog=100, **kw)
    assert b1.recv_batch(0.0) == [] and b2.recv_frames(0.0) == []
    frames = _mixed_frames()
    for m in frames:
        a.send(m)
    want = b1.recv_batch(0.5)
    got = b2.recv_frames(0.5)
    while len(got) < len(want):
        more = b2.recv_frames(0.2)
        assert more
        got += more
    assert len(got) == len(want) >= 5
    tuples = 0
    for g, w in zip(got, want):
        if type(g) is tuple:
            tuples += 1
            assert "can_filters" not in kw and w.is_rx
            assert not (w.is_extended_id or w.is_fd or w.is_remote_frame or w.is_error_frame)
            ts, cid, data = g
            assert type(data) is bytes and w.dlc == len(data)
            assert _attrs(b2.frame_message(ts, cid, data)) == _attrs(w)
        else:
            assert _attrs(g) == _attrs(w)
    # 0x202 (empty) and 0x7FF; 0x201 came after a wait (python-can's recv: a Message), the DLC-12 frame is one
    assert tuples == (0 if "can_filters" in kw else 2)
    assert b1.stats()["received"] == b2.stats()["received"]
    assert b2.recv_frames(0.0) == []
    if kw.get("receive_own_messages"):  # its own frame: the Message, is_rx False
        b2.send(msg(0x206, b"\x06"))
        (own,) = b2.recv_frames(0.0)
        assert isinstance(own, can.Message) and not own.is_rx and own.arbitration_id == 0x206


def test_recv_frames_waits_as_recv_batch_does(bus_factory):
    a, b = bus_factory(), bus_factory()
    assert b.recv_frames(0.0) == []
    t0 = time.monotonic()
    assert b.recv_frames(0.05) == []
    assert time.monotonic() - t0 >= 0.04
    threading.Timer(0.05, lambda: a.send_classic_batch([(0x201, b"\x01"), (0x202, b"\x02")])).start()
    got = b.recv_frames(2.0)
    while len(got) < 2:
        got += b.recv_frames(0.5)
    # after a wait the first frame is python-can's recv's Message, the rest tuples
    assert [(m.arbitration_id, bytes(m.data)) if isinstance(m, can.Message) else m[1:] for m in got] == [
        (0x201, b"\x01"), (0x202, b"\x02")]


def test_send_classic_is_send_classic_batch_of_one_frame(bus_factory):
    a, b = bus_factory(), bus_factory(backlog=100)
    assert b.recv_batch(0.0) == []
    for i, d in [(0x100, bytes(range(8))), (0x7FF, b""), (0x10, b"\x01\x02\x03")]:
        a.send_classic(i, d)
        a.send_classic_batch([(i, d)])
    got = b.recv_batch(0.5)
    assert [(m.arbitration_id, bytes(m.data), m.dlc, m.is_extended_id) for m in got] == [
        (i, d, len(d), False) for i, d in [(0x100, bytes(range(8))), (0x7FF, b""), (0x10, b"\x01\x02\x03")]
        for _ in range(2)]
    for bad in [(0x800, b""), (0x100, bytes(9))]:
        with pytest.raises(can.CanOperationError):
            a.send_classic(*bad)
    assert b.recv_batch(0.05) == [] and a.stats()["sent"] == 6
    a.shutdown()
    with pytest.raises(can.CanOperationError):
        a.send_classic(0x100, b"")


def _slot_bytes(bus) -> bytes:
    """The last slot written on `bus`'s ring: its bytes after the sequence and the stamp (token, size, frame)."""
    from mwov_hil.bus import loopback as lb

    seq = lb._U64.unpack_from(bus._mm, lb._SEQ_AT)[0]
    at = lb._SLOTS_AT + (seq - 1) % lb.RING_SLOTS * lb._SLOT.size
    return bytes(bus._mm[at + 16:at + lb._SLOT.size])


@pytest.mark.parametrize("can_id,data", [(0x100, bytes(range(8))), (0x7FF, b""), (0x10, b"\x01\x02\x03"),
                                         (0, bytearray(b"\xff" * 5))])
def test_send_classic_writes_the_slot_send_classic_batch_writes(bus_factory, can_id, data):
    """send_classic packs its slot with one struct: byte for byte the slot of send_classic_batch (pack_classic's
    frame, zero-padded), whatever was in the slot before."""
    from mwov_hil.bus import loopback as lb

    a, b = bus_factory(), bus_factory()
    assert b.recv_batch(0.0) == []
    a.send_classic_batch([(can_id, data)])
    want = _slot_bytes(a)
    for _ in range(lb.RING_SLOTS - 1):  # (the next send_classic reuses a slot that held an 8-byte frame)
        a._append(lb._U64.unpack_from(a._mm, lb._SEQ_AT)[0], [lb.pack_classic(0x7AB, b"\xee" * 8)])
    a.send_classic(can_id, data)
    assert _slot_bytes(a) == want


def test_a_read_whose_slots_a_writer_reused_during_the_copy_drops_and_counts_them(bus_factory, monkeypatch):
    """The receive copies the ring with no lock and checks the sequence after: a reader RING_SLOTS - 1 frames behind
    whose two oldest slots a writer reuses while it copies gets the frames after them, in order, and counts the two
    in `rx_dropped` (as a reader falling behind); the two new frames come with its next read."""
    from mwov_hil.bus import loopback as lb

    n = lb.RING_SLOTS - 1
    a, b = bus_factory(), bus_factory(backlog=n)
    assert b.recv_frames(0.0) == []
    for i in range(0, n, 512):
        a.send_classic_batch([(0x100, struct.pack("<I", j)) for j in range(i, min(i + 512, n))])
    real = lb._SLOT

    class WriterDuringCopy:  # the slot layout, with a writer taking its turn at the first slot copied
        size, pack_into = real.size, real.pack_into
        fired = False

        def unpack_from(self, mm, at):
            if not self.fired:
                self.fired = True
                a.send_classic_batch([(0x100, struct.pack("<I", n)), (0x100, struct.pack("<I", n + 1))])
            return real.unpack_from(mm, at)

    monkeypatch.setattr(lb, "_SLOT", WriterDuringCopy())
    got = b.recv_frames(0.0, limit=lb.RING_SLOTS)
    monkeypatch.setattr(lb, "_SLOT", real)
    more = b.recv_frames(0.0, limit=lb.RING_SLOTS)
    while more:  # (a read copies at most 4096 frames)
        got += more
        more = b.recv_frames(0.0, limit=lb.RING_SLOTS)
    assert [struct.unpack("<I", f[2])[0] for f in got] == list(range(2, n + 2))
    assert b.stats()["dropped"] == 2


def test_send_classic_batch_writes_the_slots_send_batch_writes(bus_factory):
    """send_classic_batch packs each slot with one struct: byte for byte the slots of send_batch of the Messages."""
    from mwov_hil.bus import loopback as lb

    a, b = bus_factory(), bus_factory()
    assert b.recv_batch(0.0) == []
    frames = [(0x201, bytes(range(8))), (0x7FF, b""), (0x10, bytearray(b"\x01\x02\x03")), (0, b"\xff")]

    def slots() -> list[bytes]:
        seq = lb._U64.unpack_from(a._mm, lb._SEQ_AT)[0]
        ats = [lb._SLOTS_AT + (k % lb.RING_SLOTS) * lb._SLOT.size for k in range(seq - len(frames), seq)]
        return [bytes(a._mm[at + 16:at + lb._SLOT.size]) for at in ats]

    a.send_batch([msg(i, bytes(d)) for i, d in frames])
    want = slots()
    for _ in range(lb.RING_SLOTS - len(frames)):  # (the batch reuses slots that held 8-byte frames)
        a._append(lb._U64.unpack_from(a._mm, lb._SEQ_AT)[0], [lb.pack_classic(0x7AB, b"\xee" * 8)])
    a.send_classic_batch(frames)
    assert slots() == want and a.stats()["sent"] == 2 * len(frames)
