"""The loopback bus's wait on the ring's futex word, its own frames left behind as they are sent, `recv_frame`.

Real buses in a private base directory; the cross-process tests start a second Python process on the channel.
"""

from __future__ import annotations

import mmap
import os
import select
import shutil
import struct
import subprocess
import sys
import tempfile
import threading
import time

import can
import pytest

from mwov_hil.bus import futex
from mwov_hil.bus import loopback as lb
from mwov_hil.bus.loopback import LoopbackBus

PY = sys.executable
needs_futex = pytest.mark.skipif(not futex.AVAILABLE, reason="no futex on this platform")


@pytest.fixture
def base():
    d = tempfile.mkdtemp(prefix="lbw-")  # short: AF_UNIX paths are limited to 107 bytes
    yield d
    shutil.rmtree(d, ignore_errors=True)


@pytest.fixture
def bus_factory(base):
    opened: list[LoopbackBus] = []

    def make(channel: str = "ch", **kw) -> LoopbackBus:
        b = LoopbackBus(channel, base_dir=base, **kw)
        opened.append(b)
        return b

    yield make
    for b in opened:
        b.shutdown()


def msg(i: int, data: bytes = b"\x01\x02") -> can.Message:
    return can.Message(arbitration_id=i, data=data, is_extended_id=False)


def _doorbell_pending(b: LoopbackBus) -> bool:
    return bool(select.select([b._sock], [], [], 0)[0])


def _flags(b: LoopbackBus) -> int:
    return int(lb._MEMBER.unpack_from(b._mm, lb._MEMBERS_AT + b._row * lb._MEMBER.size)[4])


_SENDER = """
import sys, time, can
from mwov_hil.bus.loopback import LoopbackBus
b = LoopbackBus(sys.argv[1], base_dir=sys.argv[2])
print("joined", flush=True)
sys.stdin.readline()
time.sleep(0.1)
b.send(can.Message(arbitration_id=0x123, data=b"\\x07\\x08", is_extended_id=False))
b.send_classic_batch([(0x201 + i, bytes([i] * 7)) for i in range(4)])
sys.stdin.readline()
b.shutdown()
"""


@needs_futex
def test_a_wait_sleeps_on_the_futex_word_and_another_process_wakes_it(bus_factory, base):
    """The receiver waits in recv with a timeout: its row says so (_F_FUTEX), the sender in another process
    wakes the word instead of ringing the doorbell (nothing is left in the socket), and the frames arrive in
    order, each wait ending well before its timeout."""
    b = bus_factory()
    child = subprocess.Popen([PY, "-c", _SENDER, "ch", base], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                             text=True)
    try:
        assert child.stdout is not None and child.stdin is not None
        assert child.stdout.readline().strip() == "joined"
        assert b.recv(0.01) is None  # (reads from now on, and has waited once: on the word)
        assert b._futex_on and _flags(b) & lb._F_FUTEX
        child.stdin.write("go\n")
        child.stdin.flush()
        t0 = time.monotonic()
        first = b.recv(10.0)
        assert first is not None and (first.arbitration_id, bytes(first.data)) == (0x123, b"\x07\x08")
        got = [b.recv(10.0) for _ in range(4)]
        assert time.monotonic() - t0 < 5.0
        assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(0x201 + i, bytes([i] * 7)) for i in range(4)]
        assert not _doorbell_pending(b)  # woken on the word: no datagram
        child.stdin.write("done\n")
        child.stdin.flush()
        assert child.wait(10) == 0
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()


@needs_futex
def test_a_futex_wait_times_out_and_a_thread_wakes_it(bus_factory):
    a, b = bus_factory(), bus_factory()
    t0 = time.monotonic()
    assert b.recv(0.08) is None
    assert 0.07 <= time.monotonic() - t0 < 2.0
    got: list = []
    t = threading.Thread(target=lambda: got.append(b.recv(20.0)))
    t.start()
    time.sleep(0.05)
    t0 = time.monotonic()
    a.send_classic(0x321, b"\x01")
    t.join(10)
    assert not t.is_alive() and time.monotonic() - t0 < 5.0
    assert got[0] is not None and got[0].arbitration_id == 0x321


@needs_futex
def test_shutdown_wakes_a_thread_that_waits_without_timeout(bus_factory):
    bus_factory()
    b = bus_factory()
    assert b.recv(0.01) is None
    done = threading.Event()

    def waiter() -> None:
        try:
            b._recv_internal(None)
        except (can.CanError, ValueError, OSError):
            pass
        done.set()

    t = threading.Thread(target=waiter, daemon=True)
    t.start()
    time.sleep(0.05)
    b.shutdown()
    assert done.wait(5.0)  # at once, or one FUTEX_CHUNK_S later at the most


@needs_futex
def test_fileno_after_futex_waits_rings_the_doorbell_again(bus_factory):
    """A member that waited on the word and then hands out fileno() (a Notifier selects on it) is rung again, and
    a frame that reached the ring before (no doorbell was rung for it) makes the select return at once."""
    a, b = bus_factory(), bus_factory()
    assert b.recv(0.01) is None and b._futex_on
    a.send(msg(0x111))  # woken on the word: no doorbell
    assert not _doorbell_pending(b)
    fd = b.fileno()
    assert not b._futex_on and not _flags(b) & lb._F_FUTEX
    assert select.select([fd], [], [], 2.0)[0]  # the frame already there
    assert b.recv(0.0).arbitration_id == 0x111
    a.send(msg(0x112))
    assert select.select([fd], [], [], 2.0)[0]
    assert b.recv(0.0).arbitration_id == 0x112


def test_the_doorbell_wait_where_there_is_no_futex(bus_factory):
    """Without a futex (another OS, or MWOV_LOOPBACK_WAIT=select) a wait selects on the doorbell as before."""
    a, b = bus_factory(), bus_factory()
    b._waiter = None
    assert b.recv(0.01) is None and not b._futex_on
    threading.Timer(0.05, lambda: a.send(msg(0x222))).start()
    got = b.recv(5.0)
    assert got is not None and got.arbitration_id == 0x222


def test_the_select_setting_turns_the_futex_off(base):
    out = subprocess.run([PY, "-c", "from mwov_hil.bus import futex; print(futex.AVAILABLE)"],
                         env={**os.environ, "MWOV_LOOPBACK_WAIT": "select"}, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_a_ring_of_the_version_before_is_refused(base):
    """A member of version 1 could not wake a reader waiting on the word: the two never share a channel."""
    d = os.path.join(base, "old")
    os.mkdir(d, 0o700)
    ring = os.path.join(d, "bus")
    fd = os.open(ring, os.O_RDWR | os.O_CREAT, 0o600)
    try:
        os.ftruncate(fd, lb.RING_BYTES)
        with mmap.mmap(fd, lb.RING_BYTES) as mm:
            lb._RING_HEAD.pack_into(mm, 0, lb.RING_MAGIC, 1, lb.RING_SLOTS, lb._SLOT.size, lb.MAX_MEMBERS, 0, 0, 0)
    finally:
        os.close(fd)
    with pytest.raises(can.CanInitializationError, match="not a ring of this version"):
        LoopbackBus("old", base_dir=base)


def test_a_sender_leaves_its_own_frames_behind_as_it_sends(bus_factory):
    """A member that had read everything moves past its own frames as it sends them (it would copy them back
    at its next read only to leave them out): the same frames for everyone, in the same order."""
    a, b = bus_factory(), bus_factory()
    assert a.recv(0.0) is None and b.recv(0.0) is None
    seq = struct.unpack_from("<Q", a._mm, lb._SEQ_AT)[0]
    a.send_classic(0x101, b"\x01")
    a.send_classic_batch([(0x102, b"\x02"), (0x103, b"\x03")])
    a.send(msg(0x104))
    a.send_batch([msg(0x105), msg(0x106)])
    assert a._read_seq == seq + 6  # nothing left to copy back
    assert lb._U64.unpack_from(a._mm, lb._MEMBERS_AT + a._row * lb._MEMBER.size + 8)[0] == seq + 6
    assert a.recv(0.0) is None
    assert [m.arbitration_id for m in b.recv_batch(0.0)] == [0x101 + i for i in range(6)]
    # a frame of another member not read yet: our own are not skipped over it, and it arrives
    b.send_classic(0x201, b"\x09")
    a.send_classic(0x107, b"\x07")
    assert a._read_seq == seq + 6
    got = a.recv_batch(0.0)
    assert [m.arbitration_id for m in got] == [0x201]
    assert a._read_seq == seq + 8


def test_receive_own_messages_still_gets_its_own(bus_factory):
    a = bus_factory(receive_own_messages=True)
    assert a.recv(0.0) is None
    a.send_classic(0x101, b"\x01")
    a.send(msg(0x102))
    got = a.recv_batch(0.0)
    assert [(m.arbitration_id, m.is_rx) for m in got] == [(0x101, False), (0x102, False)]


def test_recv_frame_is_recv_without_the_message(bus_factory):
    """recv_frame: a plain classic frame as (stamp ns, ID, data), whose Message is recv's; any other frame the
    Message recv gives; None after the timeout."""
    a, b, c = bus_factory(), bus_factory(), bus_factory()
    assert b.recv_frame(0.0) is None and c.recv(0.0) is None
    frames = [msg(0x100, b"\x01\x02"), can.Message(arbitration_id=0x1ABCDE, data=b"\x03", is_extended_id=True),
              msg(0x101, b""), can.Message(arbitration_id=0x7, is_remote_frame=True, dlc=2, is_extended_id=False)]
    for m in frames:
        a.send(m)
    for _ in frames:
        want = c.recv(1.0)
        got = b.recv_frame(1.0)
        if type(got) is tuple:
            assert want.equals(b.frame_message(*got), timestamp_delta=None) and want.timestamp == got[0] / 1e9
        else:
            assert want.equals(got, timestamp_delta=None) and want.timestamp == got.timestamp
    t0 = time.monotonic()
    assert b.recv_frame(0.05) is None
    assert time.monotonic() - t0 >= 0.04

