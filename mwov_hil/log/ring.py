"""A single-producer single-consumer ring of fixed-size records in shared memory (an mmap'd file).

The control loop must not share a GIL with the MCAP writer: measured with the writer as a thread of
the controller process, the 1 kHz loop's p99 period error rose from ~70 us to ~650 us (the writer
thread holds the GIL while it builds chunks and is itself preempted by the hub and emulator:
priority inversion; a shorter switch interval did not help). So the writer runs in its own process
and the loop hands it records through this ring: one `struct.pack_into` per record, no syscall, no
lock, no second thread in the control process.

Protocol: slot i holds [commit u64][type u16][pad 6][payload]. The producer fills the payload, then
writes commit = seq + 1, then advances write_seq; the consumer takes slot seq only when its commit
equals seq + 1, and advances read_seq. A full ring drops the record and counts it.
"""

from __future__ import annotations

import mmap
import os
import struct
import tempfile
import uuid

MAGIC = 0x4D574F564C4F4731  # "MWOVLOG1"
HEADER = 64  # magic, slot size, slots, write_seq @24, read_seq @32, dropped @40
_HDR = struct.Struct("<QQQ")
_U64 = struct.Struct("<Q")
_SLOT_HDR = struct.Struct("<QH6x")
W_OFF, R_OFF, D_OFF = 24, 32, 40


def shm_dir() -> str:
    return "/dev/shm" if os.path.isdir("/dev/shm") else tempfile.gettempdir()


class Ring:
    def __init__(self, path: str, mm: mmap.mmap, slot_size: int, slots: int) -> None:
        self.path, self.mm, self.slot, self.n = path, mm, slot_size, slots
        self._w = _U64.unpack_from(mm, W_OFF)[0]
        self._r = _U64.unpack_from(mm, R_OFF)[0]

    @classmethod
    def create(cls, slot_size: int = 512, slots: int = 1 << 15) -> "Ring":
        path = os.path.join(shm_dir(), f"mwov-log-{uuid.uuid4().hex}")
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o600)
        try:
            os.ftruncate(fd, HEADER + slot_size * slots)
            mm = mmap.mmap(fd, HEADER + slot_size * slots)
        finally:
            os.close(fd)
        _HDR.pack_into(mm, 0, MAGIC, slot_size, slots)
        return cls(path, mm, slot_size, slots)

    @classmethod
    def attach(cls, path: str) -> "Ring":
        fd = os.open(path, os.O_RDWR)
        try:
            size = os.fstat(fd).st_size
            mm = mmap.mmap(fd, size)
        finally:
            os.close(fd)
        magic, slot, n = _HDR.unpack_from(mm, 0)
        if magic != MAGIC:
            raise ValueError(f"{path} is not a log ring")
        return cls(path, mm, slot, n)

    # -- producer ---------------------------------------------------------------------------------
    def put(self, rtype: int, fmt: struct.Struct, *values) -> bool:
        seq = self._w
        if seq - _U64.unpack_from(self.mm, R_OFF)[0] >= self.n:
            _U64.pack_into(self.mm, D_OFF, _U64.unpack_from(self.mm, D_OFF)[0] + 1)
            return False
        off = HEADER + (seq % self.n) * self.slot
        fmt.pack_into(self.mm, off + 16, *values)
        _SLOT_HDR.pack_into(self.mm, off, seq + 1, rtype)
        self._w = seq + 1
        _U64.pack_into(self.mm, W_OFF, seq + 1)
        return True

    def put_bytes(self, rtype: int, blob: bytes) -> bool:
        blob = blob[: self.slot - 18]
        return self.put(rtype, struct.Struct(f"<H{len(blob)}s"), len(blob), blob)

    # -- consumer ---------------------------------------------------------------------------------
    def take(self, limit: int = 10_000) -> list[tuple[int, int]]:
        """Up to `limit` committed records as (type, payload offset); call `release()` after use."""
        out = []
        w = _U64.unpack_from(self.mm, W_OFF)[0]
        r = self._r
        while r < w and len(out) < limit:
            off = HEADER + (r % self.n) * self.slot
            commit, rtype = _SLOT_HDR.unpack_from(self.mm, off)
            if commit != r + 1:
                break
            out.append((rtype, off + 16))
            r += 1
        self._pending = r
        return out

    def release(self) -> None:
        self._r = self._pending
        _U64.pack_into(self.mm, R_OFF, self._r)

    @property
    def dropped(self) -> int:
        return _U64.unpack_from(self.mm, D_OFF)[0]

    def read_bytes(self, off: int) -> bytes:
        (n,) = struct.unpack_from("<H", self.mm, off)
        return bytes(self.mm[off + 2 : off + 2 + n])

    def close(self, unlink: bool = False) -> None:
        try:
            self.mm.close()
        except (BufferError, ValueError):
            pass
        if unlink:
            try:
                os.unlink(self.path)
            except FileNotFoundError:
                pass
