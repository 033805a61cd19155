"""Optional real-time scheduling: SCHED_FIFO, CPU pinning, the CPUs' wake-up latency, the GC out of the loop.

Everything here is best effort with a clear message: a normal user cannot raise SCHED_FIFO, a
container may not allow pinning. Never spin at RT priority without yielding: RateLoop sleeps most
of each period and spins at most `spin_s`, well inside the kernel's RT throttling budget.
"""

from __future__ import annotations

import gc
import os
import struct
from dataclasses import dataclass, field


@dataclass
class RealtimeSetup:
    fifo_priority: int | None = None  # e.g. 50; None: normal scheduling
    cpu: int | None = None  # pin to this CPU
    messages: list[str] = field(default_factory=list)
    fifo_active: bool = False
    pinned: bool = False
    idle_latency_held: bool = False  # /dev/cpu_dma_latency held at 0 (see hold_cpu_wake_latency)


#: SCHED_FIFO priorities Linux accepts (sched_get_priority_min/max)
FIFO_MIN, FIFO_MAX = 1, 99
MAX_CPU = 4095  # CPU_SETSIZE is 1024 by default, 4096 on the largest kernels


def check_realtime_args(fifo_priority: int | None, cpu: int | None, flag_prio: str = "--rt",
                        flag_cpu: str = "--cpu") -> str | None:
    """The one-line error for a priority or CPU no kernel takes (a number beyond C long used to raise
    OverflowError with the drivers enabled), else None. Call it before anything starts."""
    if fifo_priority is not None and not FIFO_MIN <= fifo_priority <= FIFO_MAX:
        return f"{flag_prio} must be a SCHED_FIFO priority {FIFO_MIN}..{FIFO_MAX}, got {fifo_priority}"
    if cpu is not None:
        n = os.cpu_count() or 1
        if not 0 <= cpu <= MAX_CPU:
            return f"{flag_cpu} must be a CPU number 0..{n - 1}, got {cpu}"
        try:
            allowed = os.sched_getaffinity(0)
        except (OSError, AttributeError):
            allowed = set(range(n))
        if cpu not in allowed:
            return f"{flag_cpu} {cpu} is not a CPU this process may run on ({', '.join(map(str, sorted(allowed)))})"
    return None


#: the PM QoS device of the CPUs' wake-up latency (Documentation/power/pm_qos_interface.rst): while a process holds it
#: open with a value written, no CPU enters an idle state whose exit takes longer
CPU_LATENCY_DEV = "/dev/cpu_dma_latency"
#: set to "allow" (or "1"): a real-time process leaves the CPUs' idle states alone (a laptop, a shared host)
ALLOW_IDLE_ENV = "MWOV_HIL_ALLOW_CPU_IDLE"
_held_fd: int | None = None  # the open request: the kernel drops it when this process exits


def _held_line(path: str) -> str:
    return f"CPU wake-up latency held at 0 us ({path}): idle CPUs poll rather than halt"


def hold_cpu_wake_latency(path: str = CPU_LATENCY_DEV) -> tuple[bool, str]:
    """Ask the kernel to keep every CPU out of idle states slower than 0 us to leave, until this process exits:
    idle CPUs poll instead of halting. Returns (held, the one-line message for the run's log).

    Why: a frame's reader (the emulator, the controller) sleeps between frames, and the sender's wake-up lands on
    an idle CPU. Leaving a halt costs that wake-up tens of us (on a VM the halted vCPU is a host thread that
    must be scheduled again); a polling CPU sees the wake-up at once. Real-time Linux tools do the same
    (cyclictest holds this device at 0 unless told `--laptop`). It costs power: idle CPUs stay busy while the
    run lasts. Root (or a udev rule giving the device to the user) may write it; others get the message only."""
    global _held_fd
    if _held_fd is not None:
        return True, _held_line(path)
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CLOEXEC)
    except OSError as e:
        return False, (f"CPU idle states left as they are ({path}: {e.strerror}; root or a udev rule may hold it): "
                       "a wake-up on an idle CPU may cost tens of us")
    try:
        os.write(fd, struct.pack("=i", 0))  # (the device takes a binary s32 in us; the request lives while fd is open)
    except OSError as e:
        os.close(fd)
        return False, f"CPU idle states left as they are ({path}: {e.strerror})"
    _held_fd = fd
    return True, _held_line(path)


def hold_unless_allowed(path: str = CPU_LATENCY_DEV) -> tuple[bool, str]:
    """`hold_cpu_wake_latency`, unless the environment says MWOV_HIL_ALLOW_CPU_IDLE=allow (then nothing is held)."""
    if os.environ.get(ALLOW_IDLE_ENV, "").strip().lower() in ("allow", "1", "yes", "true"):
        return False, f"CPU idle states left as they are ({ALLOW_IDLE_ENV} is set)"
    return hold_cpu_wake_latency(path)


def release_cpu_wake_latency() -> None:
    """Drop the request of `hold_cpu_wake_latency` (the kernel also drops it when this process exits)."""
    global _held_fd
    if _held_fd is not None:
        fd, _held_fd = _held_fd, None
        os.close(fd)


def apply_realtime(fifo_priority: int | None = None, cpu: int | None = None,
                   latency_path: str = CPU_LATENCY_DEV) -> RealtimeSetup:
    """Try to apply the requested scheduling to the calling process; report what happened. With a SCHED_FIFO
    priority, the CPUs' wake-up latency is held at 0 too (`hold_cpu_wake_latency`) unless the environment says
    MWOV_HIL_ALLOW_CPU_IDLE=allow."""
    st = RealtimeSetup(fifo_priority, cpu)
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})
            st.pinned = True
            st.messages.append(f"pinned to CPU {cpu}")
        except (OSError, ValueError, AttributeError, OverflowError) as e:
            st.messages.append(f"cannot pin to CPU {cpu} ({e}); running unpinned")
    if fifo_priority is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(fifo_priority))
            st.fifo_active = True
            st.messages.append(f"SCHED_FIFO priority {fifo_priority}")
        except PermissionError:
            st.messages.append("SCHED_FIFO not permitted (needs root or CAP_SYS_NICE / rtprio limit); "
                               "running with normal scheduling")
        except (OSError, AttributeError, OverflowError, ValueError) as e:
            st.messages.append(f"SCHED_FIFO unavailable ({e}); running with normal scheduling")
        st.idle_latency_held, msg = hold_unless_allowed(latency_path)
        st.messages.append(msg)
    return st


PR_SET_TIMERSLACK = 29


def set_timer_slack(ns: int = 1) -> bool:
    """Set the calling thread's timer slack (Linux; default 50 us for normal scheduling).

    The kernel may fire a sleeping thread's timer up to `slack` late to batch wake-ups; at 1 kHz that
    is the median lateness of a plain sleep here (63 us with 50 us slack, 15 us with 1 ns, measured
    with load ~1.8), which RateLoop used to absorb by spinning 200 us per period. Unprivileged; False
    where not available."""
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        return libc.prctl(PR_SET_TIMERSLACK, int(ns), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


class GcPause:
    """Keep the cyclic garbage collector out of the loop: collect and freeze before, disable during.

    Reference counting still frees almost everything; a full collection runs after the loop.
    """

    def __enter__(self) -> "GcPause":
        self._was = gc.isenabled()
        gc.collect()
        gc.freeze()
        gc.disable()
        return self

    def __exit__(self, *exc: object) -> None:
        gc.unfreeze()
        if self._was:
            gc.enable()
        gc.collect()
