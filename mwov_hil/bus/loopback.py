"""`loopback`: a binary CAN bus between processes of one user, with no hub and no network port.

A python-can interface (entry point `can.interface`: `can.Bus(interface="loopback", channel="x")`,
`python -m can.logger -i loopback -c x`, `can.viewer`, `can.player` all work). Why it exists: the
socketcand hub parses and re-serialises ASCII for every frame, twice, in a third process; here a
frame goes from one member's `send` into the channel's shared ring, once, in binary.

Design: a wire, not a mesh
  * The channel is a directory `<base>/<channel>/`. `<base>` is `$MWOV_CAN_DIR`, else
    `$XDG_RUNTIME_DIR/mwov-can`, else `/dev/shm/mwov-can-<uid>` (where /dev/shm is a memory filesystem: the
    ring must not live on a disk, see `default_base_dir`), else `/tmp/mwov-can-<uid>`; it and every channel
    directory are created with mode 0700 and refused if they are a symlink, belong to another user, or are
    readable by group or others. Access is file permission: only this user (and root) can join. No TCP, no UDP, no
    multicast, no abstract sockets.
  * The wire is one file, `<channel>/bus`, mapped by every member: a ring of `RING_SLOTS` frames with
    one write sequence. `send` takes the ring's lock (flock), stamps the frame (CLOCK_REALTIME, taken
    under the lock: stamps never go backwards along the ring), writes it into the next slot and moves
    the sequence on. So every member reads the same frames in the same order, as every node on a CAN
    bus sees one order; two members never see two senders interleaved differently. A reader takes no
    lock: it copies the slots below the published sequence, then reads the sequence again; a slot a
    writer may have reused meanwhile (a reader RING_SLOTS - 1 frames behind) is dropped and counted as
    a reader falling behind loses frames (below).
  * Each slot holds exactly Linux's `struct can_frame` (16 bytes) or `struct canfd_frame` (72 bytes),
    the layout SocketCAN reads and writes, beside its stamp and its sender.
  * Each member has a row in the ring's member table (pid, read position, how far behind it may fall,
    FD or not) and a Unix datagram socket bound in the channel directory. The socket is only a
    doorbell: after a frame, the sender sends one byte to every other member so a waiting `recv` (or
    `select` on `fileno()`) wakes. A full doorbell queue means a wake-up is already pending.
  * A member that waits in our own `recv` with a timeout (not on `fileno()`) on Linux does not sleep on its
    socket: it marks its row as waiting on the ring's futex word (the low 32 bits of the write sequence) and
    sleeps in FUTEX_WAIT until the sequence moves; a sender that finds such a reader after publishing its
    frames makes one FUTEX_WAKE for all of them instead of a datagram to each. Why: the datagram's wake-up is a
    select, the datagram's recv and a recv to find the queue empty on the reader's side, and the kernel's
    socket work on both; the futex is one syscall a side (tests and bench/bench_bus_hot.py show the two).
    The mark is set once, with the readers' lock taken after it (as the quiet mark is cleared, below), so a
    sender either sees it or published before the reader's next look at the ring. Elsewhere, and for a member
    that handed out `fileno()`, the doorbell is as below.
  * A member that only polls (`recv(0)`, three times in a row: a real-time loop that reads at its own
    ticks) is marked quiet in its row and is not rung: the doorbell would wake nobody, and its send
    and its drain were three syscalls per batch on each side. Before it waits again (`recv` with a
    timeout) it clears the mark and takes the readers' lock once: a sender publishes its frame and
    reads the marks under the writers' lock, so either the sender sees the mark cleared and rings, or
    the reader sees the frame before it selects. A member that hands out `fileno()` (a Notifier
    selects on it without calling us first) is never quiet. Members of an older version ignore the mark
    and ring everyone, which only costs the quiet member a spurious wake-up.
  * A reader that falls behind loses the oldest frames and is told: when it is more than `backlog`
    frames behind (at most RING_SLOTS - 1), its next read skips ahead to the newest `backlog` frames and
    adds the frames skipped to its own `rx_dropped` counter, as SocketCAN reports a socket's overflows
    (SO_RXQ_OVFL). `stats()` has it; mwov-hil's FrameIO turns a new count into a log event. A sender
    never waits for a slow reader unless it asks to: `send(msg, timeout)` with a timeout waits up to
    `timeout` s for every live reader to have room, then raises CanOperationError (errno ENOBUFS, as
    SocketCAN's full transmit queue) and sends nothing. `send(msg)` (timeout None) never waits: a
    stopped `can.logger` must not stall a control loop (SocketCAN on vcan does not wait for a slow
    reader either).
  * Membership: a member that dies is noticed when its doorbell is refused (its socket file stays,
    nobody reads it): its row is freed and its file removed. The last member to leave removes the
    ring and the channel directory.

CAN semantics follow python-can's `socketcan` interface on vcan: 11- and 29-bit IDs; remote frames
(classic only: CAN FD has none, refused with `CanOperationError`); error frames carried, and
received unless `ignore_rx_error_frames=True`, whatever the ID filters (SocketCAN's error mask); FD
frames only with `fd=True` (sending one on a classic bus is refused, a classic bus never receives
one: SocketCAN's CAN_RAW_FD_FRAMES); filters are applied in this process (python-can's definition:
`id & mask == can_id & mask`, optional `extended`). Options python-can passes to every interface
and that mean nothing on a software bus (`bitrate`, `data_bitrate`, `timing`, `single_handle`,
`app_name`, `sjw_abr`...) are accepted; any other unknown option is an error (a typo such as
`receive_own_message=True`, or SocketCAN's `local_loopback`, would otherwise pass silently).
"""

from __future__ import annotations

import errno
import fcntl
import mmap
import os
import re
import secrets
import select
import socket
import stat
import struct
import threading
import time
from pathlib import Path
from collections.abc import Sequence
from typing import Any

import can
from can import BusABC, CanInitializationError, CanOperationError, Message
from can.typechecking import AutoDetectedConfig, CanFilters
from can.util import CAN_FD_DLC

from mwov_hil.bus import futex

INTERFACE = "loopback"

# <linux/can.h>
CAN_EFF_FLAG = 0x80000000
CAN_RTR_FLAG = 0x40000000
CAN_ERR_FLAG = 0x20000000
CAN_EFF_MASK = 0x1FFFFFFF
CAN_SFF_MASK = 0x000007FF
CANFD_BRS, CANFD_ESI, CANFD_FDF = 0x01, 0x02, 0x04
CAN_MTU, CANFD_MTU = 16, 72
HEADER = struct.Struct("=IBBBB")  # can_id, len, __pad|flags, __res0, len8_dlc|__res1; data at offset 8
_CHANNEL_RE = re.compile(r"[A-Za-z0-9_.:-]{1,64}")
_FD_LENGTHS = frozenset(CAN_FD_DLC)
_SPECIAL = CAN_EFF_FLAG | CAN_RTR_FLAG | CAN_ERR_FLAG  # not a classic 11-bit data frame

# The ring file: a header, the member table, the slots (all little-endian, native alignment not needed)
RING_SLOTS = 8192  # ~1.6 s of the emulator's traffic at 1 kHz; the most any member may lag
MAX_MEMBERS = 64
#: version 2: readers may wait on the futex word instead of their doorbell (_F_FUTEX), which a sender of version 1
#: would not wake; the two cannot share a channel
RING_MAGIC, RING_VERSION = 0x424C574D, 2  # "MWLB"
_RING_HEAD = struct.Struct("<IIIIIIQQ")  # magic, version, slots, slot size, members, pad, write_seq, generation
_SEQ_AT = 24
_MEMBER = struct.Struct("<IIQII8x")  # pid (0: free), token, read_seq, max lag, flags (1: FD)
_MEMBERS_AT = 64
_SLOT = struct.Struct("<QqIH2x72s")  # seq + 1 once written, stamp ns, sender token, frame size, frame
_SLOTS_AT = _MEMBERS_AT + MAX_MEMBERS * _MEMBER.size
RING_BYTES = _SLOTS_AT + RING_SLOTS * _SLOT.size
_U64 = struct.Struct("<Q")
_SLOT_SIZE = _SLOT.size
#: `_SLOT` holding `pack_classic(can_id, data)`: can_id, len, 3 zero bytes, data zero-padded to 8, the rest of the
#: 72-byte frame field zero (struct writes pad bytes as zeros): one pack for `send_classic`
_CLASSIC_SLOT = struct.Struct("<QqIH2xIB3x8s56x")
assert _CLASSIC_SLOT.size == _SLOT.size
flock, LOCK_EX, LOCK_UN, time_ns = fcntl.flock, fcntl.LOCK_EX, fcntl.LOCK_UN, time.time_ns
_F_FD = 1
_F_READING = 2
_F_QUIET = 8  # polls at its own ticks: do not ring its doorbell (see the module docstring)
_F_FUTEX = 16  # waits on the ring's futex word: a sender wakes that word, not its doorbell (module docstring)
#: the longest one futex sleep (a wait goes on after it): a thread waiting with no timeout on a bus another thread
#: shuts down, which wakes the word first, still looks at the flag this often if the wake came too early
FUTEX_CHUNK_S = 0.25
_FLAGS_AT = 20  # the flags word in a member row (a u32: one aligned store through a memoryview)
#: zero-timeout receives in a row after which a member stops being rung
QUIET_AFTER = 3
#: options python-can hands every interface (its config file, `can.Bus` callers, the back2back suite)
#: that mean nothing on a software bus: accepted and ignored
IGNORED_OPTIONS = frozenset({"bitrate", "data_bitrate", "timing", "single_handle", "app_name", "serial",
                             "sjw_abr", "tseg1_abr", "tseg2_abr", "sjw_dbr", "tseg1_dbr", "tseg2_dbr",
                             "nom_brp", "data_brp", "f_clock", "f_clock_mhz", "auto_reset", "state",
                             "poll_interval", "context", "config_context"})


def _memory_fs(path: str = "/dev/shm") -> bool:
    """Whether `path` is a writable tmpfs/ramfs mount point (/proc/self/mounts; False where it is unreadable)."""
    try:
        with open("/proc/self/mounts", encoding="utf-8", errors="replace") as f:
            kinds = [fields[2] for fields in (line.split() for line in f) if len(fields) > 2 and fields[1] == path]
    except OSError:
        return False
    return bool(kinds) and kinds[-1] in ("tmpfs", "ramfs") and os.access(path, os.W_OK | os.X_OK)


def default_base_dir() -> Path:
    """Where channels live: $MWOV_CAN_DIR, else $XDG_RUNTIME_DIR/mwov-can, else /dev/shm/mwov-can-<uid> where
    /dev/shm is a memory filesystem, else /tmp/mwov-can-<uid>.

    Why memory: the ring is a shared mapping written every frame. On a disk filesystem (/tmp often is one) the
    kernel writes its dirty pages back (the flusher, or anyone's `sync`), and the next store into a cleaned page
    faults into the filesystem (ext4's page_mkwrite: a journal handle, the file's mtime), which can sleep behind a
    journal commit while the disk is busy. On tmpfs a store never waits on a disk (bench/bench_ring_stall.py
    shows both on a host)."""
    env = os.environ.get("MWOV_CAN_DIR")
    if env:
        return Path(env)
    xdg = os.environ.get("XDG_RUNTIME_DIR")
    if xdg and os.path.isdir(xdg):
        try:
            if os.stat(xdg).st_uid == os.getuid():
                return Path(xdg) / "mwov-can"
        except OSError:
            pass
    if _memory_fs():
        return Path("/dev/shm") / f"mwov-can-{os.getuid()}"
    return Path("/tmp") / f"mwov-can-{os.getuid()}"


def _private_dir(path: Path) -> None:
    """Create `path` with mode 0700 or check an existing one is ours and private (else refuse)."""
    try:
        os.mkdir(path, 0o700)
    except FileExistsError:
        pass
    except OSError as e:
        raise CanInitializationError(f"loopback bus: cannot create {path}: {e.strerror}") from None
    st = os.lstat(path)
    if stat.S_ISLNK(st.st_mode) or not stat.S_ISDIR(st.st_mode):
        raise CanInitializationError(f"loopback bus: {path} is not a directory (a symlink?); refusing it")
    if st.st_uid != os.getuid():
        raise CanInitializationError(f"loopback bus: {path} belongs to uid {st.st_uid}, not to us; refusing it")
    if st.st_mode & 0o077:
        raise CanInitializationError(f"loopback bus: {path} has mode {stat.S_IMODE(st.st_mode):04o}, "
                                     "readable by others; it must be 0700 (chmod 700 it or remove it)")


def check_channel(channel: str | None, base_dir: str | os.PathLike[str] | None = None) -> Path:
    """The channel's directory, after checking the name and that the base directory is private (made
    0700 if missing). CanInitializationError with one line otherwise: for a CLI to fail before it
    starts anything."""
    ch = "vcan0" if channel is None else str(channel)
    if not _CHANNEL_RE.fullmatch(ch) or ch in (".", ".."):
        raise CanInitializationError(f"loopback bus: bad channel name {ch!r} "
                                     "(letters, digits and _ . : - only, at most 64)")
    base = Path(base_dir) if base_dir is not None else default_base_dir()
    _private_dir(base)
    return base / ch


def pack_classic(can_id: int, data: bytes) -> bytes:
    """`pack_frame` of a classic 11-bit data frame (can.Message(arbitration_id=can_id, data=data,
    is_extended_id=False)), without building the Message: the same bytes, the same refusals."""
    if not 0 <= can_id <= CAN_SFF_MASK:
        raise CanOperationError(f"11-bit CAN ID out of range: 0x{can_id:X} (is_extended_id=False)")
    n = len(data)
    if n > 8:
        raise CanOperationError(f"classic CAN frame with {n} data bytes (max 8)", errno.EINVAL)
    return HEADER.pack(can_id, n, 0, 0, 0) + bytes(data).ljust(8, b"\0")


def pack_frame(msg: Message, fd_allowed: bool) -> bytes:
    """`struct can_frame` / `struct canfd_frame` bytes for `msg` (CanOperationError if SocketCAN would refuse it)."""
    data = bytes(msg.data)
    n = len(data)
    can_id = msg.arbitration_id
    if msg.is_extended_id:
        if not 0 <= can_id <= CAN_EFF_MASK:
            raise CanOperationError(f"29-bit CAN ID out of range: 0x{can_id:X}")
        can_id |= CAN_EFF_FLAG
    elif not 0 <= can_id <= CAN_SFF_MASK:
        raise CanOperationError(f"11-bit CAN ID out of range: 0x{can_id:X} (is_extended_id=False)")
    if msg.is_error_frame:
        can_id |= CAN_ERR_FLAG
    if msg.is_fd:
        if not fd_allowed:
            raise CanOperationError("CAN FD frame on a classic bus (open it with fd=True)", errno.EINVAL)
        if msg.is_remote_frame:
            raise CanOperationError("CAN FD has no remote frames", errno.EINVAL)
        if n not in _FD_LENGTHS:
            raise CanOperationError(f"CAN FD data length {n} is not one of {sorted(_FD_LENGTHS)}", errno.EINVAL)
        flags = CANFD_FDF | (CANFD_BRS if msg.bitrate_switch else 0) | (CANFD_ESI if msg.error_state_indicator else 0)
        return HEADER.pack(can_id, n, flags, 0, 0) + data.ljust(64, b"\0")
    if msg.is_remote_frame:
        can_id |= CAN_RTR_FLAG
        if not 0 <= msg.dlc <= 8:
            raise CanOperationError(f"remote frame DLC {msg.dlc} out of range 0..8", errno.EINVAL)
        return HEADER.pack(can_id, msg.dlc, 0, 0, 0) + bytes(8)
    if n > 8:
        raise CanOperationError(f"classic CAN frame with {n} data bytes (max 8)", errno.EINVAL)
    len8 = msg.dlc if n == 8 and 8 < msg.dlc <= 15 else 0
    return HEADER.pack(can_id, n, 0, 0, len8) + data.ljust(8, b"\0")


def unpack_frame(frame: bytes, timestamp: float, is_rx: bool, channel: Any) -> Message:
    """The Message for one `struct can_frame` / `canfd_frame` (ValueError if it is neither)."""
    size = len(frame)
    if size != CAN_MTU and size != CANFD_MTU:
        raise ValueError(f"not a CAN frame: {size} bytes")
    can_id, n, flags, _res0, len8 = HEADER.unpack_from(frame)
    fd = size == CANFD_MTU
    ext = bool(can_id & CAN_EFF_FLAG)
    rtr = bool(can_id & CAN_RTR_FLAG) and not fd
    if n > (64 if fd else 8):
        raise ValueError(f"CAN frame length {n} too long")
    dlc = len8 if (not fd and n == 8 and 8 < len8 <= 15) else n
    return Message(timestamp=timestamp, arbitration_id=can_id & (CAN_EFF_MASK if ext else CAN_SFF_MASK),
                   is_extended_id=ext, is_remote_frame=rtr, is_error_frame=bool(can_id & CAN_ERR_FLAG),
                   is_fd=fd, is_rx=is_rx, bitrate_switch=fd and bool(flags & CANFD_BRS),
                   error_state_indicator=fd and bool(flags & CANFD_ESI), dlc=dlc,
                   data=None if rtr else frame[8:8 + n], channel=channel, check=False)


#: can.Message's slots as this module knows them; where python-can has others, `classic_message` is the constructor
_MESSAGE_SLOTS = frozenset(("__weakref__", "arbitration_id", "bitrate_switch", "channel", "data", "dlc",
                            "error_state_indicator", "is_error_frame", "is_extended_id", "is_fd", "is_remote_frame",
                            "is_rx", "timestamp"))
_new_message = Message.__new__


def _classic_message_fast(timestamp: float, can_id: int, is_rx: bool, dlc: int, data: bytes, channel: Any) -> Message:
    m = _new_message(Message)
    m.timestamp = timestamp
    m.arbitration_id = can_id
    m.is_extended_id = m.is_remote_frame = m.is_error_frame = m.is_fd = False
    m.bitrate_switch = m.error_state_indicator = False
    m.channel = channel
    m.is_rx = is_rx
    m.data = bytearray(data)
    m.dlc = dlc
    return m


def _classic_message_init(timestamp: float, can_id: int, is_rx: bool, dlc: int, data: bytes, channel: Any) -> Message:
    return Message(timestamp=timestamp, arbitration_id=can_id, is_extended_id=False, is_rx=is_rx, dlc=dlc, data=data,
                   channel=channel, check=False)


#: `Message(timestamp=..., arbitration_id=can_id, is_extended_id=False, is_rx=..., dlc=..., data=..., channel=...,
#: check=False)`, every attribute the same (tests/test_bus_loopback.py compares them), with the slots stored
#: directly: the constructor's keyword handling was half the cost of a received frame (1.8 -> 0.6 us each)
classic_message = (_classic_message_fast if set(getattr(Message, "__slots__", ())) == _MESSAGE_SLOTS
                   and Message.__init__.__module__ == "can.message" else _classic_message_init)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process (cannot happen in a private directory): alive
        return True
    return True


class LoopbackBus(BusABC):
    """A member of a loopback CAN channel (see the module docstring for the design).

    Parameters:
        channel: the channel name (letters, digits, `_ . : -`, up to 64); members of the same channel
            of the same user see each other's frames.
        receive_own_messages: also receive what this member sends (`is_rx=False`).
        fd: allow sending and receiving CAN FD frames.
        ignore_rx_error_frames: do not receive error frames.
        can_filters: python-can filters (applied here, in software).
        backlog: how many frames this member may fall behind before it loses the oldest (1 ..
            RING_SLOTS - 1; default 4096). Those it loses are counted in `rx_dropped` (`stats()`).
            `mwov-hil run`'s own bus uses 256: more only makes a starved controller read older data
            (with 1024, a starved controller read 0.23 s old heartbeats and timed out enabling).
        base_dir: the private directory holding the channels (default: `default_base_dir()`).

    Raises:
        CanInitializationError: a bad channel name or option, a base directory that is not private to
            us, a channel that already has MAX_MEMBERS members.
        CanOperationError (from `send`): a frame SocketCAN would refuse (FD on a classic bus, FD remote
            frame, bad length or ID), no room for it within `timeout` (errno ENOBUFS), or a bus
            already shut down.
    """

    def __init__(self, channel: Any = "vcan0", can_filters: CanFilters | None = None,
                 receive_own_messages: bool = False, fd: bool = False, ignore_rx_error_frames: bool = False,
                 backlog: int = 4096, base_dir: str | os.PathLike[str] | None = None, **kwargs: object) -> None:
        self._ready = False
        unknown = sorted(set(kwargs) - IGNORED_OPTIONS)
        if unknown:
            raise CanInitializationError(
                f"loopback bus: unknown option(s) {', '.join(unknown)}; it takes channel, can_filters, "
                "receive_own_messages, fd, ignore_rx_error_frames, backlog, base_dir")
        ch = "vcan0" if channel is None else str(channel)
        self._dir = check_channel(ch, base_dir)
        try:
            lag = int(backlog)
        except (TypeError, ValueError):
            raise CanInitializationError(f"loopback bus: backlog must be an integer, got {backlog!r}") from None
        if not 1 <= lag <= RING_SLOTS - 1:
            raise CanInitializationError(f"loopback bus: backlog must be 1..{RING_SLOTS - 1}, got {backlog}")
        self.channel = ch
        # what received messages carry as Message.channel: the channel as the caller gave it (python-can's
        # virtual bus does the same: `can.Bus(0, ...)` gives 0, not the string '0')
        self._msg_channel: Any = ch if channel is None else channel
        self.channel_info = f"loopback channel '{ch}'"
        self.receive_own_messages = bool(receive_own_messages)
        self.fd = bool(fd)
        self.ignore_rx_error_frames = bool(ignore_rx_error_frames)
        self._max_lag = lag
        self._can_protocol = can.CanProtocol.CAN_FD if self.fd else can.CanProtocol.CAN_20
        self._token = secrets.randbits(32) | 1
        self._sent = self._received = self._rx_dropped = self._forgotten = self._lag_peak = self._skipped_first = 0
        self._send_lock = threading.Lock()  # one sender at a time per member (python-can buses are not thread-safe)
        self._recv_lock = threading.Lock()
        self._pending: list[tuple[int, int, bytes]] = []  # (stamp ns, sender token, frame) read, not yet returned
        self._pending_at = 0
        self._reading = False
        self._filled = False  # the first _fill skips what was sent before we began (see there)
        self._gen = -1
        self._peers: dict[int, tuple[int, socket.socket]] = {}  # member row -> (its token, our socket to it)
        self._quiet = False  # our row says: do not ring us (we only poll)
        self._pinned = False  # fileno() was handed out: always rung
        self._zero_polls = 0
        self._words: memoryview | None = None  # the map as u32 words (the flags: atomic stores and loads)
        self._futex_addr: Any = None  # the ring's futex word (the write sequence's low half) where futexes work
        self._futex_on = False  # our row says: wake the futex word for us, not the doorbell
        self._waiter = futex.Waiter() if futex.AVAILABLE else None
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self._wfd = self._rfd = -1
        try:
            self._join()
        except BaseException:
            self._close_files()
            raise
        self._ready = True
        super().__init__(channel=ch, can_filters=can_filters)

    # -- the ring file and the member table ------------------------------------------------------
    def _join(self) -> None:
        for _ in range(50):  # the channel may be removed by its last member leaving as we join
            try:
                _private_dir(self._dir)
            except FileNotFoundError:
                continue
            ring = self._dir / "bus"
            try:
                fd = os.open(ring, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o600)
            except FileNotFoundError:
                continue
            except OSError as e:
                raise CanInitializationError(f"loopback bus: cannot open {ring}: {e.strerror}") from None
            self._wfd = fd
            fcntl.flock(fd, fcntl.LOCK_EX)
            st = os.fstat(fd)
            if st.st_nlink == 0:  # removed by the last member leaving while we waited for the lock
                fcntl.flock(fd, fcntl.LOCK_UN)
                os.close(fd)
                self._wfd = -1
                continue
            try:
                self._setup(ring, st)
            finally:
                fcntl.flock(fd, fcntl.LOCK_UN)
            return
        raise CanInitializationError(f"loopback bus: could not join {self._dir}")

    def _setup(self, ring: Path, st: os.stat_result) -> None:
        """Map the ring (creating it if we are first), take a member row and bind our doorbell (under the lock)."""
        if not stat.S_ISREG(st.st_mode) or st.st_uid != os.getuid() or st.st_mode & 0o077:
            raise CanInitializationError(f"loopback bus: {ring} is not a private regular file of ours; refusing it")
        fresh = st.st_size == 0
        if fresh:
            os.ftruncate(self._wfd, RING_BYTES)
        elif st.st_size != RING_BYTES:
            raise CanInitializationError(f"loopback bus: {ring} is {st.st_size} bytes, not a ring of this version "
                                         f"({RING_BYTES}); a member of another mwov-hil version holds the channel?")
        self._mm = mm = mmap.mmap(self._wfd, RING_BYTES)
        self._words = memoryview(mm).cast("I")
        if futex.AVAILABLE:
            # (the word at _SEQ_AT changes whenever the sequence's low 32 bits do, whatever the byte order)
            self._futex_addr = futex.address(mm, _SEQ_AT)
        if fresh:
            _RING_HEAD.pack_into(mm, 0, RING_MAGIC, RING_VERSION, RING_SLOTS, _SLOT.size, MAX_MEMBERS, 0, 0, 0)
        else:
            magic, version, slots, size, members, *_ = _RING_HEAD.unpack_from(mm, 0)
            if (magic, version, slots, size, members) != (
                RING_MAGIC,
                RING_VERSION,
                RING_SLOTS,
                _SLOT.size,
                MAX_MEMBERS,
            ):
                raise CanInitializationError(f"loopback bus: {ring} is not a ring of this version")
        self._rfd = os.open(ring, os.O_RDWR | os.O_NOFOLLOW | os.O_CLOEXEC)  # readers' shared lock: its own OFD
        row = -1
        for i in range(MAX_MEMBERS):
            pid, token, *_ = _MEMBER.unpack_from(mm, _MEMBERS_AT + i * _MEMBER.size)
            if pid == 0 or not _alive(pid):
                if pid:  # a member that died without leaving: its row is free, its file stale
                    self._forgotten += 1
                    _unlink(self._dir / f"{pid}-{token:08x}")
                row = i
                break
        if row < 0:
            raise CanInitializationError(f"loopback bus: channel '{self.channel}' has {MAX_MEMBERS} members already")
        path = str(self._dir / f"{os.getpid()}-{self._token:08x}")
        if len(path.encode()) > 107:
            raise CanInitializationError(f"loopback bus: socket path too long for AF_UNIX: {path}")
        try:
            self._sock.bind(path)
        except OSError as e:
            raise CanInitializationError(f"loopback bus: cannot bind {path}: {e.strerror}") from None
        os.chmod(path, 0o600)
        self._path = path
        self._sock.setblocking(False)
        self._row = row
        self._read_seq = _U64.unpack_from(mm, _SEQ_AT)[0]  # a new member hears the next frame on
        self._write_row(0)
        self._bump()

    def _write_row(self, flags_extra: int) -> None:
        flags = (_F_FD if self.fd else 0) | flags_extra
        _MEMBER.pack_into(self._mm, _MEMBERS_AT + self._row * _MEMBER.size, os.getpid(), self._token,
                          self._read_seq, self._max_lag, flags)

    def _bump(self) -> None:
        """Membership changed (under the lock): senders re-read the table."""
        g = struct.unpack_from("<Q", self._mm, 32)[0]
        struct.pack_into("<Q", self._mm, 32, g + 1)

    def _refresh_peers(self) -> None:
        """Doorbell sockets to every other member that reads (under the lock, when the table changed)."""
        mm = self._mm
        g = struct.unpack_from("<Q", mm, 32)[0]
        if g == self._gen:
            return
        self._gen = g
        now: dict[int, tuple[int, socket.socket]] = {}
        dead: list[tuple[int, int]] = []
        for i in range(MAX_MEMBERS):
            if i == self._row:
                continue
            pid, token, _seq, _lag, flags = _MEMBER.unpack_from(mm, _MEMBERS_AT + i * _MEMBER.size)
            if pid == 0 or not flags & _F_READING:
                continue
            old = self._peers.pop(i, None)
            if old is not None and old[0] == token:
                now[i] = old
                continue
            if old is not None:
                old[1].close()
            s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
            s.setblocking(False)
            try:
                s.connect(str(self._dir / f"{pid}-{token:08x}"))
            except OSError as e:
                s.close()
                if isinstance(e, (ConnectionRefusedError, FileNotFoundError)):
                    dead.append((i, token))  # freed below if its process is gone
                continue
            now[i] = (token, s)
        for _t, s in self._peers.values():
            s.close()
        self._peers = now
        for row, token in dead:
            self._forget(row, token)

    def _forget(self, row: int, token: int) -> None:
        """A member whose doorbell was refused died: free its row, remove its file (under the lock)."""
        off = _MEMBERS_AT + row * _MEMBER.size
        pid, tok, *_ = _MEMBER.unpack_from(self._mm, off)
        if tok == token and pid and not _alive(pid):
            _MEMBER.pack_into(self._mm, off, 0, 0, 0, 0, 0)
            _unlink(self._dir / f"{pid}-{tok:08x}")
            self._forgotten += 1
            self._bump()

    def _no_room(self, seq: int, fd_frame: bool) -> bool:
        """Is a live reading member `backlog` frames behind (it would lose this frame)?"""
        mm = self._mm
        for i in range(MAX_MEMBERS):
            if i == self._row:
                continue
            pid, _token, rseq, lag, flags = _MEMBER.unpack_from(mm, _MEMBERS_AT + i * _MEMBER.size)
            if pid == 0 or not flags & 2 or (fd_frame and not flags & _F_FD):
                continue  # a member that never reads (can.player) or cannot take FD frames: no wait for it
            if seq - rseq >= lag and _alive(pid):
                return True
        return False

    # -- python-can API -----------------------------------------------------------------------
    def send(self, msg: Message, timeout: float | None = None) -> None:
        """Put `msg` on the channel. timeout None: never wait (a reader that is too far behind loses its
        oldest frames and is told); a number: wait up to that many seconds for every reading member to
        have room, else raise CanOperationError (errno ENOBUFS) and send nothing."""
        if self._is_shutdown:
            raise CanOperationError("loopback bus is shut down")
        frame = pack_frame(msg, self.fd)
        fd_frame = len(frame) == CANFD_MTU
        deadline = None if timeout is None else time.monotonic() + max(float(timeout), 0.0)
        mm, wfd = self._mm, self._wfd
        with self._send_lock:
            while True:
                if self._is_shutdown:
                    raise CanOperationError("loopback bus is shut down")
                fcntl.flock(wfd, fcntl.LOCK_EX)
                try:
                    seq = _U64.unpack_from(mm, _SEQ_AT)[0]
                    if deadline is not None and self._no_room(seq, fd_frame):
                        written = False
                    else:
                        self._append(seq, (frame,))
                        written = True
                    self._refresh_peers()
                    ring = self._to_ring()
                finally:
                    fcntl.flock(wfd, fcntl.LOCK_UN)
                if written:
                    break
                assert deadline is not None
                if time.monotonic() >= deadline:
                    raise CanOperationError(f"loopback bus: no room on channel '{self.channel}': a member is its "
                                            f"backlog behind (waited {timeout} s)", errno.ENOBUFS)
                time.sleep(0.0002)
            self._ring(ring)
        self._skip_own(seq, seq + 1)
        self._sent += 1

    def send_batch(self, msgs: list[Message]) -> None:
        """Put several frames on the channel at once, in order, as `send(msg)` (no timeout: never waits)
        one after the other would, at the cost of one: one lock, one doorbell per member. A member
        drains every frame the ring holds when it wakes, so one doorbell for the batch wakes it for all.
        Every frame is checked first: one SocketCAN would refuse raises CanOperationError and none is sent."""
        if self._is_shutdown:
            raise CanOperationError("loopback bus is shut down")
        self._send_packed([pack_frame(m, self.fd) for m in msgs])

    def send_classic_batch(self, frames: Sequence[tuple[int, bytes]]) -> None:
        """`send_batch` of classic 11-bit data frames given as (CAN ID, data): no Message built for them (the
        plant emulator's feedback and heartbeats, every period). The same checks first: one bad frame
        raises CanOperationError and none is sent."""
        if self._is_shutdown:
            raise CanOperationError("loopback bus is shut down")
        checked = []
        for i, d in frames:  # (all checked before any is sent; each slot then packed by one struct, as send_classic)
            if type(d) is not bytes:
                d = bytes(d)
            if not 0 <= i <= CAN_SFF_MASK or len(d) > 8:
                pack_classic(i, d)  # (raises its CanOperationError)
            checked.append((i, d))
        if not checked:
            return
        mm, wfd, token, size = self._mm, self._wfd, self._token, _SLOT_SIZE
        pack = _CLASSIC_SLOT.pack_into
        with self._send_lock:
            if self._is_shutdown:
                raise CanOperationError("loopback bus is shut down")
            flock(wfd, LOCK_EX)
            try:
                seq = first = _U64.unpack_from(mm, _SEQ_AT)[0]
                for i, d in checked:
                    pack(mm, _SLOTS_AT + (seq % RING_SLOTS) * size, seq + 1, time_ns(), token, CAN_MTU, i, len(d), d)
                    seq += 1
                _U64.pack_into(mm, _SEQ_AT, seq)  # (publish: as _append)
                if _U64.unpack_from(mm, 32)[0] != self._gen:
                    self._refresh_peers()
                ring = self._to_ring() if self._peers else None
            finally:
                flock(wfd, LOCK_UN)
            if ring is not None:
                self._ring(ring)
        self._skip_own(first, seq)
        self._sent += len(checked)

    def send_classic(self, can_id: int, data: bytes) -> None:
        """`send_classic_batch(((can_id, data),))`: one classic 11-bit data frame (the controller's command, every
        period), the same checks, the same slot and doorbells, with less Python on the way: the slot is packed
        by one struct (`_CLASSIC_SLOT`: `_SLOT` with `pack_classic`'s frame inside, the same bytes)."""
        if self._is_shutdown:
            raise CanOperationError("loopback bus is shut down")
        if type(data) is not bytes:
            data = bytes(data)
        n = len(data)
        if not 0 <= can_id <= CAN_SFF_MASK or n > 8:
            pack_classic(can_id, data)  # (raises its CanOperationError)
        mm, wfd, lock = self._mm, self._wfd, self._send_lock
        with lock:
            if self._is_shutdown:
                raise CanOperationError("loopback bus is shut down")
            flock(wfd, LOCK_EX)
            try:
                seq = _U64.unpack_from(mm, _SEQ_AT)[0]
                _CLASSIC_SLOT.pack_into(mm, _SLOTS_AT + (seq % RING_SLOTS) * _SLOT_SIZE, seq + 1, time_ns(),
                                        self._token, CAN_MTU, can_id, n, data)
                _U64.pack_into(mm, _SEQ_AT, seq + 1)  # (publish: as _append)
                if _U64.unpack_from(mm, 32)[0] != self._gen:
                    self._refresh_peers()
                ring = self._to_ring() if self._peers else None
            finally:
                flock(wfd, LOCK_UN)
            if ring is not None:
                self._ring(ring)
        self._skip_own(seq, seq + 1)
        self._sent += 1

    def _send_packed(self, frames: list[bytes]) -> None:
        if not frames:
            return
        mm, wfd = self._mm, self._wfd
        with self._send_lock:
            if self._is_shutdown:
                raise CanOperationError("loopback bus is shut down")
            fcntl.flock(wfd, fcntl.LOCK_EX)
            try:
                seq = _U64.unpack_from(mm, _SEQ_AT)[0]
                self._append(seq, frames)
                self._refresh_peers()
                ring = self._to_ring()
            finally:
                fcntl.flock(wfd, fcntl.LOCK_UN)
            self._ring(ring)
        self._skip_own(seq, seq + len(frames))
        self._sent += len(frames)

    def _skip_own(self, before: int, after: int) -> None:
        """Our own frames were just published at sequence numbers before .. after - 1: a reader that had read every
        frame up to them moves past them now instead of copying them back at its next read only to leave them out
        (the emulator's four to eight frames a period, the controller's command). Not with receive_own_messages,
        not before the first read (its start is decided there), not while our receive runs in another thread."""
        if self.receive_own_messages or self._read_seq != before or not self._filled:
            return
        lock = self._recv_lock
        if not lock.acquire(False):
            return
        try:
            if self._read_seq == before:
                self._read_seq = after
                _U64.pack_into(self._mm, _MEMBERS_AT + self._row * _MEMBER.size + 8, after)
        finally:
            lock.release()

    def _append(self, seq: int, frames: Sequence[bytes]) -> None:
        """Write `frames` into the slots from sequence number `seq` on, then publish the new sequence
        (under the ring's exclusive lock: a reader takes a slot only below the published sequence)."""
        mm, slot, token, clock = self._mm, _SLOT.pack_into, self._token, time.time_ns
        for frame in frames:
            slot(mm, _SLOTS_AT + (seq % RING_SLOTS) * _SLOT.size, seq + 1, clock(), token, len(frame), frame)
            seq += 1
        _U64.pack_into(mm, _SEQ_AT, seq)

    def _to_ring(self) -> tuple[list[tuple[int, tuple[int, socket.socket]]], bool]:
        """Whom to wake for a frame just published: the doorbells of every reader not marked quiet nor waiting on
        the futex word, and whether any reader not marked quiet waits on that word (read under the writers' lock,
        after the new sequence: see the module docstring for why no wake-up is lost)."""
        w = self._words
        assert w is not None
        at = (_MEMBERS_AT + _FLAGS_AT) >> 2
        step = _MEMBER.size >> 2
        out = []
        wake = False
        for p in self._peers.items():
            f = w[at + p[0] * step]
            if f & _F_QUIET:
                continue
            if f & _F_FUTEX:
                wake = True
            else:
                out.append(p)
        return out, wake

    def _ring(self, ring: tuple[list[tuple[int, tuple[int, socket.socket]]], bool]) -> None:
        """Wake whom `_to_ring` found (under the send lock, after the ring's lock is released)."""
        peers, wake = ring
        if peers:
            self._ring_doorbells(peers)
        if wake:
            futex.wake(self._futex_addr)

    def _set_futex(self, on: bool) -> None:
        """Mark our row as waiting on the futex word (senders wake the word, not our doorbell) or not, then take the
        readers' lock once as `_set_quiet` does: a sender that published before it is seen by the look at the ring
        that follows, one after it reads the new mark."""
        w = self._words
        assert w is not None
        self._start_reading()
        i = (_MEMBERS_AT + self._row * _MEMBER.size + _FLAGS_AT) >> 2
        w[i] = (w[i] | _F_FUTEX) if on else (w[i] & ~_F_FUTEX)
        self._futex_on = on
        fcntl.flock(self._rfd, fcntl.LOCK_SH)
        fcntl.flock(self._rfd, fcntl.LOCK_UN)
        if on:
            self._drain_doorbells()  # (rung before the mark: nobody selects on them now)

    def _set_quiet(self, quiet: bool) -> None:
        """Mark our row quiet (senders stop ringing us) or not. Clearing it is followed by the readers' lock: a
        frame published before it is seen by the look at the ring that follows, one published after it rings."""
        w = self._words
        assert w is not None
        i = (_MEMBERS_AT + self._row * _MEMBER.size + _FLAGS_AT) >> 2
        if quiet:
            w[i] = w[i] | _F_QUIET
            self._quiet = True
            return
        w[i] = w[i] & ~_F_QUIET
        self._quiet = False
        fcntl.flock(self._rfd, fcntl.LOCK_SH)
        fcntl.flock(self._rfd, fcntl.LOCK_UN)

    def _ring_doorbells(self, peers: list[tuple[int, tuple[int, socket.socket]]]) -> None:
        """Wake whoever waits in recv/select (under the send lock, after the ring's lock is released)."""
        dead = []
        for row, (token, s) in peers:
            try:
                s.send(b"\x01")
            except BlockingIOError:
                pass  # its queue is full of doorbells: it will wake anyway
            except ConnectionRefusedError:  # the file is there, nobody reads it: the member died
                dead.append((row, token))
            except OSError:
                pass
        if dead:
            fcntl.flock(self._wfd, fcntl.LOCK_EX)
            try:
                for row, token in dead:
                    self._forget(row, token)
            finally:
                fcntl.flock(self._wfd, fcntl.LOCK_UN)

    def _drain_doorbells(self) -> None:
        sock = self._sock
        try:
            while True:
                sock.recv(64)
        except BlockingIOError:
            pass
        except OSError:
            pass

    def _start_reading(self) -> None:
        """From now on senders ring our doorbell (and may wait for us)."""
        if self._reading:
            return
        fcntl.flock(self._wfd, fcntl.LOCK_EX)
        try:
            self._reading = True
            self._write_row(2)
            self._bump()
        finally:
            fcntl.flock(self._wfd, fcntl.LOCK_UN)

    def _fill(self, limit: int = 4096) -> None:
        """Copy the frames we have not read yet from the ring, with no lock: a seqlock's read (see `_copy`)."""
        mm = self._mm
        first = not self._filled
        self._filled = True
        self._start_reading()
        seq = _U64.unpack_from(mm, _SEQ_AT)[0]
        if not first and seq == self._read_seq:
            # Nothing new (an aligned 8-byte read: the writer moves the sequence on after the slot, under its
            # lock): a waiting recv goes on to select at once. A frame written after this read rings our
            # doorbell after it, so select wakes for it.
            return
        r = self._read_seq
        if first and seq - r > self._max_lag:
            # frames sent between opening the bus and its first read: not a reader falling behind (it
            # had not begun); it starts `backlog` frames back, and `stats()` counts what it skipped
            self._skipped_first = seq - self._max_lag - r
            r = seq - self._max_lag
        behind = seq - r
        if behind > self._lag_peak:
            self._lag_peak = behind
        if behind > self._max_lag:  # fell too far behind: lose the oldest, and know it (SO_RXQ_OVFL)
            self._rx_dropped += behind - self._max_lag
            r = seq - self._max_lag
        n = min(seq - r, limit)
        if n <= 0:
            return
        out = self._pending
        if self._pending_at:
            del out[:self._pending_at]
            self._pending_at = 0
        self._copy(r, n, out)
        r += n
        self._read_seq = r
        row = _MEMBERS_AT + self._row * _MEMBER.size
        _U64.pack_into(mm, row + 8, r)
        _U64.pack_into(mm, row + 24, self._rx_dropped)

    def _copy(self, r: int, n: int, out: list[tuple[int, int, bytes]]) -> None:
        """Append slots r .. r+n-1 (all published) to `out`, as (stamp ns, sender, frame), our own left out.

        Why no lock: the readers' shared flock cost a syscall pair per read, and a reader preempted while holding
        it stalled every sender, the controller's command included. A slot changes only when a writer reuses
        it for the frame RING_SLOTS later, and writers publish the sequence after the slot (one writer at a
        time, under the writers' lock). So after copying, the sequence is read again (x86 and the Python
        calls between keep the loads in order): slot k is intact if no writer can have begun frame
        k + RING_SLOTS, i.e. k + RING_SLOTS > seq_now. A slot that may have been overwritten is dropped and
        counted in `rx_dropped`, as a reader that fell behind loses its oldest frames (it can only happen to a
        reader RING_SLOTS - 1 frames behind while frames keep coming; `backlog` is at most that)."""
        mm, unpack, size = self._mm, _SLOT.unpack_from, _SLOT.size
        own = None if self.receive_own_messages else self._token
        while True:
            start = len(out)
            for k in range(r, r + n):
                _s, ts, token, ln, frame = unpack(mm, _SLOTS_AT + (k % RING_SLOTS) * size)
                if token != own:  # (our own frames are not copied, as _next would skip them: a sender reads its
                    out.append((ts, token, frame[:ln]))  # every frame back, the emulator 4-8 a period)
            safe = _U64.unpack_from(mm, _SEQ_AT)[0] - RING_SLOTS + 1  # the oldest slot no writer can have begun
            if r >= safe:
                return
            # (the rare case) the copies may be torn: drop them all, count the slots lost, copy the rest again
            del out[start:]
            lost = min(safe, r + n) - r
            self._rx_dropped += lost
            r, n = r + lost, n - lost
            if n <= 0:
                return

    def _next(self, raw: bool = False) -> Any:
        """The next acceptable frame among those copied, or None. `raw`: a classic 11-bit data frame from another
        member whose DLC is its length, with no filters set, as the tuple (stamp ns, CAN ID, data bytes) instead of
        a Message (`recv_frames`); every other frame as a Message."""
        own = self._token
        p = self._pending
        while self._pending_at < len(p):
            ts, token, frame = p[self._pending_at]
            self._pending_at += 1
            if token == own and not self.receive_own_messages:
                continue
            size = len(frame)
            if size == CAN_MTU:
                can_id, n, _fl, _r, len8 = HEADER.unpack_from(frame)
                if not can_id & _SPECIAL and n <= 8:
                    if raw and token != own and self._filters is None and not (n == 8 and 8 < len8 <= 15):
                        self._received += 1
                        return (ts, can_id, frame[8:8 + n])
                    # a classic 11-bit data frame, nearly every frame here: unpack_frame's result, built
                    # directly (the Message's other flags are their defaults)
                    msg = classic_message(ts / 1e9, can_id, token != own, len8 if n == 8 and 8 < len8 <= 15 else n,
                                          frame[8:8 + n], self._msg_channel)
                    if self._filters is not None and not self._matches_filters(msg):
                        continue
                    self._received += 1
                    return msg
            elif size == CANFD_MTU and not self.fd:
                continue  # SocketCAN delivers FD frames only to sockets that enabled them
            try:
                msg = unpack_frame(frame, ts / 1e9, token != own, self._msg_channel)
            except ValueError:
                continue
            if msg.is_error_frame:
                if self.ignore_rx_error_frames:
                    continue
            elif self._filters is not None and not self._matches_filters(msg):
                continue  # (error frames pass by the error mask, not the ID filters: as SocketCAN)
            self._received += 1
            return msg
        return None

    def _take(self, woken: bool = True, raw: bool = False) -> Any:
        """The next frame, from what was copied or from the ring. `woken=False` (a look before our own select):
        when the ring has nothing new (its sequence read without the lock, as `_fill` does) the doorbells
        are left for the select that follows, one recv syscall fewer per receive. After a wake-up they are
        always drained (a doorbell for frames already read would otherwise wake every select at once)."""
        msg = self._next(raw)
        if msg is None:
            if not woken and self._filled and _U64.unpack_from(self._mm, _SEQ_AT)[0] == self._read_seq:
                return None
            # (nobody rings a quiet member, nor one waiting on the futex word; a stale doorbell is drained after its
            # next wake) first: a doorbell rung after this is for a frame the ring now holds
            if not self._quiet and not self._futex_on:
                self._drain_doorbells()
            self._fill()
            msg = self._next(raw)
        return msg

    def _recv_internal(self, timeout: float | None, raw: bool = False) -> tuple[Any, bool]:
        if self._is_shutdown:
            raise CanOperationError("loopback bus is shut down")
        with self._recv_lock:
            if timeout == 0:
                if not self._quiet and not self._pinned and self._reading:
                    self._zero_polls += 1
                    if self._zero_polls >= QUIET_AFTER:
                        self._set_quiet(True)
            else:
                self._zero_polls = 0
                if self._quiet:
                    self._set_quiet(False)  # (before the look at the ring: see there)
            # (timeout 0: drain as before; whoever selects on fileno() (python-can's Notifier) relies on it)
            msg = self._take(timeout == 0, raw)
            if msg is not None or timeout == 0:
                return msg, True
            end = None if timeout is None else time.monotonic() + timeout
            if self._waiter is not None and not self._pinned:
                if not self._futex_on:
                    self._set_futex(True)
                return self._wait_futex(end, raw), True
            while not self._is_shutdown:
                left = None if end is None else end - time.monotonic()
                if left is not None and left <= 0:
                    return None, True
                try:
                    select.select([self._sock], [], [], left)
                except (OSError, ValueError):
                    if self._is_shutdown:
                        break
                    raise
                msg = self._take(True, raw)
                if msg is not None:
                    return msg, True
        return None, True

    def _wait_futex(self, end: float | None, raw: bool) -> Any:
        """`_recv_internal`'s wait on the futex word (under the receive lock): the next frame, or None at `end`."""
        words, at, mm, addr, waiter = self._words, _SEQ_AT >> 2, self._mm, self._futex_addr, self._waiter
        assert words is not None and waiter is not None
        clock = time.monotonic
        while not self._is_shutdown:
            if end is None:
                left = FUTEX_CHUNK_S
            else:
                left = end - clock()
                if left <= 0:
                    return None
                if left > FUTEX_CHUNK_S:
                    left = FUTEX_CHUNK_S
            expected = words[at]  # (before the look: a frame published after it changes the word, and the wait
            if _U64.unpack_from(mm, _SEQ_AT)[0] == self._read_seq:  # returns at once)
                waiter.wait(addr, expected, left)
            msg = self._take(True, raw)
            if msg is not None:
                return msg
        return None

    def recv_batch(self, timeout: float | None = 0.0, limit: int = 4096) -> list[Message]:
        """Every pending frame (after filters) in one call; waits up to `timeout` s for the first one."""
        first = self.recv(timeout) if timeout != 0 else self._recv_internal(0.0)[0]
        if first is None:
            return []
        out = [first]
        with self._recv_lock:
            while len(out) < limit:
                m = self._next()
                if m is None:
                    break
                out.append(m)
        return out

    def recv_frames(self, timeout: float | None = 0.0, limit: int = 4096) -> list[Any]:
        """`recv_batch` for a reader that wants the bytes, not Messages (mwov-hil's FrameIO, every control cycle):
        each classic 11-bit data frame from another member whose DLC is its length, with no filters set, is the
        tuple (stamp ns, CAN ID, data bytes); every other frame is the Message `recv_batch` returns. The same
        frames, in the same order, with the same counts; `Message(timestamp=stamp / 1e9, ...)` is what
        `recv_batch` would have given for a tuple (tests/test_bus_loopback.py)."""
        # (a wait goes through python-can's recv, as recv_batch's does: it passes over a frame with no data, a
        # Message being false when empty; then the first frame is a Message)
        first = self.recv(timeout) if timeout != 0 else self._recv_internal(0.0, True)[0]
        if first is None:
            return []
        out = [first]
        nxt = self._next
        with self._recv_lock:
            while len(out) < limit:
                m = nxt(True)
                if m is None:
                    break
                out.append(m)
        return out

    def recv_frame(self, timeout: float | None = 0.0) -> Any:
        """`recv(timeout)` for a reader that wants the bytes (the lockstep plant emulator, every command): a classic
        11-bit data frame from another member whose DLC is its length, with no filters set, is the tuple (stamp ns,
        CAN ID, data bytes), as `recv_frames` gives it; any other frame the Message `recv` returns; None when
        nothing came within `timeout`. The same frame, with the same counts, without python-can's `recv` around
        it (our receive applies the filters itself) nor a Message built."""
        return self._recv_internal(timeout, True)[0]

    def frame_message(self, stamp_ns: int, can_id: int, data: bytes) -> Message:
        """The Message `recv_batch` would have given for a `recv_frames` tuple (for a reader that needs one)."""
        return classic_message(stamp_ns / 1e9, can_id, True, len(data), data, self._msg_channel)

    @property
    def message_channel(self) -> Any:
        """What received Messages carry as `channel` (the channel as the caller gave it)."""
        return self._msg_channel

    def fileno(self) -> int:
        # whoever asks waits on it (select, asyncio's add_reader in python-can's Notifier) before any
        # recv: from now on senders ring our doorbell, as our first recv would have them do, and never stop
        self._start_reading()
        with self._recv_lock:
            self._pinned = True
            if self._quiet:
                self._set_quiet(False)
            if self._futex_on:
                self._set_futex(False)
            if self._pending_at < len(self._pending) or _U64.unpack_from(self._mm, _SEQ_AT)[0] != self._read_seq:
                try:  # frames no doorbell was rung for (we were quiet or on the futex word): wake the select
                    self._sock.sendto(b"\x01", self._path)
                except OSError:
                    pass
        return self._sock.fileno()

    @property
    def rx_dropped(self) -> int:
        """Frames this member lost by falling more than `backlog` frames behind (SocketCAN: SO_RXQ_OVFL)."""
        return self._rx_dropped

    def stats(self) -> dict[str, int]:
        """Counters: frames sent / received; `dropped`: frames this member lost by falling behind (rx side);
        `members_dropped`: what every member of the channel lost so; `forgotten`: dead members freed;
        `peers`: other members now; `backlog_peak`: the deepest this member fell behind;
        `before_first_read`: frames older than `backlog` when it first read (it had not begun reading);
        `wire`: frames put on the channel by every member since the channel was created."""
        peers = lost = 0
        if not self._is_shutdown:
            for i in range(MAX_MEMBERS):
                pid, _t, _s, _l, _f = _MEMBER.unpack_from(self._mm, _MEMBERS_AT + i * _MEMBER.size)
                if pid:
                    lost += _U64.unpack_from(self._mm, _MEMBERS_AT + i * _MEMBER.size + 24)[0]
                    peers += i != self._row
        wire = 0 if self._is_shutdown else _U64.unpack_from(self._mm, _SEQ_AT)[0]
        return {"sent": self._sent, "received": self._received, "dropped": self._rx_dropped, "wire": wire,
                "members_dropped": lost, "forgotten": self._forgotten, "peers": peers,
                "backlog_peak": self._lag_peak, "backlog": self._max_lag, "before_first_read": self._skipped_first}

    def shutdown(self) -> None:
        if self._is_shutdown or not getattr(self, "_ready", False):
            return
        super().shutdown()  # the base class first: it stops the periodic tasks, which send through us
        if self._futex_addr is not None:
            futex.wake(self._futex_addr)  # (a thread of ours waiting on the word looks at the flag; others wait on)
        with self._send_lock:
            try:
                fcntl.flock(self._wfd, fcntl.LOCK_EX)
                try:
                    mm = self._mm
                    _MEMBER.pack_into(mm, _MEMBERS_AT + self._row * _MEMBER.size, 0, 0, 0, 0, 0)
                    self._bump()
                    alive = any(_MEMBER.unpack_from(mm, _MEMBERS_AT + i * _MEMBER.size)[0]
                                and _alive(_MEMBER.unpack_from(mm, _MEMBERS_AT + i * _MEMBER.size)[0])
                                for i in range(MAX_MEMBERS))
                    _unlink(Path(self._path))
                    if not alive:  # the last member: remove the wire and the channel (a joiner retries)
                        _unlink(self._dir / "bus")
                        for n in os.listdir(self._dir):  # stale files of members that died
                            _unlink(self._dir / n)
                        try:
                            os.rmdir(self._dir)
                        except OSError:
                            pass
                finally:
                    fcntl.flock(self._wfd, fcntl.LOCK_UN)
            except OSError:
                pass
            self._close_files()

    def _close_files(self) -> None:
        for _t, s in getattr(self, "_peers", {}).values():
            s.close()
        self._peers = {}
        words = getattr(self, "_words", None)
        if words is not None:
            words.release()  # (an exported buffer would keep the map open)
            self._words = None
        mm = getattr(self, "_mm", None)
        if mm is not None:
            try:
                mm.close()
            except (BufferError, ValueError):
                pass
        for fd in (self._wfd, self._rfd):
            if fd >= 0:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._wfd = self._rfd = -1
        self._sock.close()

    @staticmethod
    def _detect_available_configs() -> list[AutoDetectedConfig]:
        base = default_base_dir()
        try:
            return [{"interface": INTERFACE, "channel": n} for n in sorted(os.listdir(base))
                    if os.path.isfile(base / n / "bus")]
        except OSError:
            return []


def wire_frames(channel: str, base_dir: str | os.PathLike[str] | None = None) -> int:
    """Frames every member has put on a live channel since it was created (its ring's write sequence)."""
    ring = (Path(base_dir) if base_dir is not None else default_base_dir()) / channel / "bus"
    with open(ring, "rb") as f:
        head = f.read(_SEQ_AT + 8)
    return int(_U64.unpack_from(head, _SEQ_AT)[0])


def _unlink(p: Path) -> None:
    try:
        os.unlink(p)
    except OSError:
        pass
