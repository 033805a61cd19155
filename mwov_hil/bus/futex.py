"""FUTEX_WAIT / FUTEX_WAKE on a word of a shared mapping (Linux), through libc's `syscall` by ctypes.

Why: the loopback bus's reader that waits for frames used to select on a Unix datagram socket that senders rang;
the wake-up then cost a select, the datagram's recv and one more recv to find the queue empty on the reader's side,
and the socket's send on the sender's. A futex on the ring's sequence word is one syscall on each side (the
kernel compares the word and sleeps atomically, so a wake-up is never lost between a reader's look at the ring and
its sleep). The word is in a MAP_SHARED file mapping, so the futex is a shared one (no FUTEX_PRIVATE_FLAG): it
works between processes that map the same file.

`AVAILABLE` is False where there is no such syscall (not Linux, an architecture whose number is not listed here,
no libc through ctypes); callers then keep their socket doorbell. `MWOV_LOOPBACK_WAIT=select` in the environment
makes it False too (the doorbell path, for comparison).
"""

from __future__ import annotations

import ctypes
import mmap
import os
import platform
import sys
from typing import Any

FUTEX_WAIT, FUTEX_WAKE = 0, 1
_INT_MAX = 0x7FFFFFFF
#: the futex syscall's number per machine (asm/unistd.h); others: no futex here
_NR = {"x86_64": 202, "amd64": 202, "aarch64": 98, "arm64": 98, "riscv64": 98, "ppc64le": 221, "ppc64": 221,
       "s390x": 238, "i386": 240, "i686": 240, "armv7l": 240}


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


def _load() -> tuple[Any, int] | None:
    if not sys.platform.startswith("linux") or os.environ.get("MWOV_LOOPBACK_WAIT", "").lower() == "select":
        return None
    nr = _NR.get(platform.machine().lower())
    if nr is None:
        return None
    try:
        fn = ctypes.CDLL(None, use_errno=True).syscall
    except (OSError, AttributeError):
        return None
    # (no argtypes: ctypes' conversion through them was half the call, 1.9 against 0.8 us; every argument is given
    # as what the C side reads: the address as a c_void_p, the timespec by pointer, ints that fit a C int)
    fn.restype = ctypes.c_long
    return fn, nr


_FN = _load()
AVAILABLE = _FN is not None


def address(mm: mmap.mmap, offset: int) -> ctypes.c_void_p:
    """The address of byte `offset` of the mapping, for `Waiter.wait` and `wake` (valid while it stays mapped; no
    buffer export is kept, so the mapping can still be closed)."""
    c = ctypes.c_char.from_buffer(mm, offset)
    try:
        return ctypes.c_void_p(ctypes.addressof(c))
    finally:
        del c


class Waiter:
    """One thread's FUTEX_WAIT, its timespec allocated once."""

    def __init__(self) -> None:
        self._ts = _Timespec()
        self._ref = ctypes.pointer(self._ts)

    def wait(self, addr: ctypes.c_void_p, expected: int, seconds: float) -> None:
        """Sleep until the u32 at `addr` is woken, `seconds` pass or a signal comes, unless it is no longer
        `expected` (then at once). What woke it is not told: the caller looks at what it waits for."""
        assert _FN is not None
        fn, nr = _FN
        ts = self._ts
        sec = int(seconds)
        ts.tv_sec = sec
        ts.tv_nsec = int((seconds - sec) * 1e9)
        # (the kernel compares 32 bits: a word of 2**31 or more goes as the C int of the same bits)
        fn(nr, addr, FUTEX_WAIT, expected - 0x100000000 if expected > _INT_MAX else expected, self._ref)


def wake(addr: ctypes.c_void_p) -> None:
    """Wake every thread waiting on the u32 at `addr` (in any process mapping it)."""
    assert _FN is not None
    fn, nr = _FN
    fn(nr, addr, FUTEX_WAKE, _INT_MAX)  # (FUTEX_WAKE reads no further argument)
