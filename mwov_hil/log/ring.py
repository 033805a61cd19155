"""A single-producer single-consumer ring of fixed-size records in shared memory (an mmap'd file).

The control loop must not share a GIL with the MCAP writer: measured with the writer as a thread of
the controller process, the 1 kHz loop's p99 period error rose from ~70 us to ~650 us (the writer
thread holds the GIL while it builds chunks and is itself preempted by the hub and emulator:
priority inversion; a shorter switch interval did not help). So the writer runs in its own process
and the loop hands it records through this ring: one `struct.pack_into` per record, no syscall, no
lock, no second thread in the control process.

Protocol: slot i holds [commit u64][type u16][pad 6][payload]. The producer fills the payload and
the type, then stores commit = seq + 1, then advances write_seq; the consumer takes slot seq only
when its commit equals seq + 1, and advances read_seq. A full ring drops the record and counts it.
A byte record longer than one slot (an event with a long text) takes consecutive slots, all or none:
every slot but the last has the MORE bit set in its type, and the consumer joins them (`assemble`).

The memory is an anonymous memfd with every page allocated before the run (mwov_hil/fs.py): it has no
name in /dev/shm, so a controller that dies (even by SIGKILL) leaves nothing behind, and it cannot
SIGBUS mid-run when /dev/shm or memory is short: that is an error when the ring is created, before
anything is enabled. The writer process gets it as an inherited file descriptor.

The shared words (write_seq, read_seq, dropped, commit) are read and written through a memoryview
cast to 'Q': one aligned 8-byte store or load each. Not with `struct.pack_into`: CPython zero-fills
the target bytes before it writes the value, so the other process can read a transient 0 (measured:
a read_seq of 0 made the producer believe the ring was full and drop records).
"""

from __future__ import annotations

import mmap
import os
import struct
import sys
from typing import Any, Callable

from mwov_hil.fs import attach_shared_memory, shared_memory

MAGIC = 0x4D574F564C4F4731  # "MWOVLOG1"
HEADER = 64  # words: magic, slot size, slots, write_seq, read_seq, dropped
W, R, D = 3, 4, 5  # word indexes in the header
_TYPE = struct.Struct("<H")
_STAMP = struct.Struct("<q")
MORE = 0x8000  # type bit: this byte record continues in the next slot
#: the slot's type and its 6 pad bytes are one aligned word, the type its low bytes on a little-endian host: the
#: per-type writers store the word (one store, the pad bytes zero as they always are) instead of the 2-byte slice
_LITTLE = sys.byteorder == "little"


class Ring:
    """:param fd: the shared memory's file descriptor (hand it to the other process with pass_fds).
    :raises SharedMemoryError: from `create`, one line, when the memory cannot be allocated."""

    def __init__(self, fd: int, mm: mmap.mmap, slot_size: int, slots: int) -> None:
        if slot_size % 8 or slot_size < 24:
            raise ValueError("slot size must be a multiple of 8 and at least 24")
        self.fd, self.mm, self.slot, self.n = fd, mm, slot_size, slots
        self.q = memoryview(mm).cast("Q")  # the whole map as 8-byte words
        self._w = self.q[W]
        self._r = self.q[R]
        self._pending = self._r
        self.bad = 0  # records the producer could not pack (also counted in `dropped`)
        self._parts: list[bytes] = []  # consumer: the first slots of a byte record not yet complete

    @classmethod
    def create(cls, slot_size: int = 512, slots: int = 1 << 15) -> "Ring":
        fd, mm = shared_memory(HEADER + slot_size * slots, "mwov-log", "the log ring")
        ring = cls(fd, mm, slot_size, slots)
        ring.q[0], ring.q[1], ring.q[2] = MAGIC, slot_size, slots
        return ring

    @classmethod
    def attach(cls, fd: int) -> "Ring":
        """The ring behind an inherited file descriptor (the writer process's side)."""
        mm = attach_shared_memory(fd, "the log ring")
        magic, slot, n = struct.unpack_from("<QQQ", mm, 0)
        if magic != MAGIC:
            mm.close()
            raise ValueError(f"fd {fd} is not a log ring")
        return cls(fd, mm, slot, n)

    # -- producer ---------------------------------------------------------------------------------
    def put(self, rtype: int, fmt: struct.Struct, *values) -> bool:
        """Append one record (fmt.size must be <= slot size - 16; the callers' formats are checked
        at import). Returns False, and counts, when the ring is full."""
        q = self.q
        seq = self._w
        if seq - q[R] >= self.n:
            q[D] = q[D] + 1  # only the producer writes `dropped`
            return False
        off = 64 + (seq % self.n) * self.slot
        try:
            fmt.pack_into(self.mm, off + 16, *values)
        except (struct.error, TypeError, ValueError):
            # A record that does not fit its format must never raise into the control loop:
            # count it with the drops (the slot is not committed, so nothing half-written is read).
            self.bad += 1
            q[D] = q[D] + 1
            return False
        _TYPE.pack_into(self.mm, off + 8, rtype)
        q[off >> 3] = seq + 1  # commit: the consumer may take the slot from now on
        self._w = seq + 1
        q[W] = seq + 1
        return True

    def writer(self, rtype: int, fmt: struct.Struct) -> Callable[..., bool]:
        """`put(rtype, fmt, *values)` for one record type, with the ring's fields and the type's bytes
        bound once: the loop puts ~10 records a cycle, and the lookups were a third of each put.
        The same slot, the same order of stores (payload, type, commit, write_seq), the same drops."""
        q, mm, n, slot, pack, tbytes = self.q, self.mm, self.n, self.slot, fmt.pack_into, _TYPE.pack(rtype)
        le = _LITTLE
        if fmt.size > slot - 16:
            raise ValueError(f"a {fmt.size}-byte record does not fit a {slot}-byte slot")

        def put(*values: Any) -> bool:
            seq = self._w
            if seq - q[R] >= n:
                q[D] = q[D] + 1
                return False
            off = 64 + (seq % n) * slot
            try:
                pack(mm, off + 16, *values)
            except (struct.error, TypeError, ValueError):
                self.bad += 1
                q[D] = q[D] + 1
                return False
            if le:
                q[(off >> 3) + 1] = rtype
            else:
                mm[off + 8:off + 10] = tbytes
            q[off >> 3] = seq + 1
            self._w = seq + 1
            q[W] = seq + 1
            return True

        return put

    def stamped_copier(self, rtype: int, fmt: struct.Struct) -> Callable[[int, Any], bool]:
        """`writer(rtype, fmt)` for a format '<q' + fields whose fields arrive packed already: put(t_ns, payload),
        payload being the fields' fmt.size - 8 little-endian bytes (the recorder's cycle row, packed once into its
        block: a copy instead of a second pack of 50 fields). The same slot bytes as writer's put(t_ns, *fields),
        the same order of stores, the same drops (a payload of another length is one, counted in `bad`)."""
        if not fmt.format.startswith("<q"):
            raise ValueError(f"a stamped record starts with '<q', not {fmt.format!r}")
        q, mm, n, slot, tbytes = self.q, self.mm, self.n, self.slot, _TYPE.pack(rtype)
        le = _LITTLE
        size = fmt.size - 8
        if fmt.size > slot - 16:
            raise ValueError(f"a {fmt.size}-byte record does not fit a {slot}-byte slot")
        stamp = _STAMP.pack_into

        def put(t_ns: int, payload: Any) -> bool:
            seq = self._w
            if seq - q[R] >= n:
                q[D] = q[D] + 1
                return False
            off = 64 + (seq % n) * slot
            try:
                if len(payload) != size:
                    raise ValueError(payload)
                stamp(mm, off + 16, t_ns)
                mm[off + 24:off + 24 + size] = payload
            except (struct.error, TypeError, ValueError):
                self.bad += 1
                q[D] = q[D] + 1
                return False
            if le:
                q[(off >> 3) + 1] = rtype
            else:
                mm[off + 8:off + 10] = tbytes
            q[off >> 3] = seq + 1
            self._w = seq + 1
            q[W] = seq + 1
            return True

        return put

    def put_bytes(self, rtype: int, blob: bytes) -> bool:
        """Append a byte record of any length. It takes ceil(len / (slot size - 18)) consecutive
        slots; when the ring has not room for all of them, none is written and one drop is counted
        (the producer is the only writer, so room checked here cannot shrink before the last slot)."""
        cap = self.slot - 18  # 16 header bytes + the u16 length
        chunks = [blob[i : i + cap] for i in range(0, len(blob), cap)] or [b""]
        q = self.q
        if self._w + len(chunks) - q[R] > self.n:
            q[D] = q[D] + 1
            return False
        for c in chunks[:-1]:
            self.put(rtype | MORE, struct.Struct(f"<H{len(c)}s"), len(c), c)
        last = chunks[-1]
        return self.put(rtype, struct.Struct(f"<H{len(last)}s"), len(last), last)

    # -- consumer ---------------------------------------------------------------------------------
    def take(self, limit: int = 10_000) -> list[tuple[int, int]]:
        """Up to `limit` committed records as (type, payload offset); call `release()` after use.

        The slots' commit words and types are read with numpy, each an aligned 8- and 2-byte load as the loop
        of `_take_one_by_one` does, in the same order (every commit, then the types of the slots it found
        committed: a type is stored before its commit); the records stop at the first slot not committed."""
        import numpy as np

        q = self.q
        w = q[W]
        r = self._r
        k = min(w - r, limit)
        if k <= 0:
            self._pending = r
            return []
        if k < 8:  # (a few records: numpy's set-up costs more than the loop)
            return self._take_one_by_one(limit)
        n, slot = self.n, self.slot
        seq = np.arange(r, r + k, dtype=np.uint64)
        idx = (seq % np.uint64(n)).astype(np.int64)
        commits = np.ndarray((n,), dtype="<u8", buffer=self.mm, offset=64, strides=(slot,))
        types = np.ndarray((n,), dtype="<u2", buffer=self.mm, offset=72, strides=(slot,))
        try:
            ok = commits[idx] == seq + np.uint64(1)
            if not ok.all():
                k = int(np.argmin(ok))  # the first slot not committed
                idx = idx[:k]
            out = list(zip(types[idx].tolist(), (64 + 16 + idx * slot).tolist()))
        finally:
            del commits, types  # (no export of the map outlives the call: the ring can close)
        self._pending = r + k
        return out

    def _take_one_by_one(self, limit: int) -> list[tuple[int, int]]:
        q, mm = self.q, self.mm
        out: list[tuple[int, int]] = []
        w = q[W]
        r = self._r
        while r < w and len(out) < limit:
            off = 64 + (r % self.n) * self.slot
            if q[off >> 3] != r + 1:
                break
            out.append((_TYPE.unpack_from(mm, off + 8)[0], off + 16))
            r += 1
        self._pending = r
        return out

    def release(self) -> None:
        self._r = self._pending
        self.q[R] = self._r

    @property
    def dropped(self) -> int:
        return self.q[D]

    @property
    def backlog(self) -> int:
        """Records written and not yet released by the consumer."""
        return self.q[W] - self._r

    def read_bytes(self, off: int) -> bytes:
        (n,) = struct.unpack_from("<H", self.mm, off)
        return bytes(self.mm[off + 2 : off + 2 + n])

    def assemble(self, rtype: int, off: int) -> tuple[int, bytes] | None:
        """Consumer side of `put_bytes`: give it every byte record's slots in order (across `take`
        batches). Returns (type, the whole record) at its last slot, None before."""
        part = self.read_bytes(off)
        if rtype & MORE:
            self._parts.append(part)
            return None
        if self._parts:
            part, self._parts = b"".join(self._parts) + part, []
        return rtype, part

    def close_fd(self) -> None:
        """Close the file descriptor; the map stays valid (mmap holds its own reference)."""
        if self.fd >= 0:
            try:
                os.close(self.fd)
            except OSError:
                pass
            self.fd = -1

    def close(self) -> None:
        """Unmap and close (the memory is freed when the other process has closed it too)."""
        try:
            self.q.release()
            self.mm.close()
        except (BufferError, ValueError):
            pass
        self.close_fd()
