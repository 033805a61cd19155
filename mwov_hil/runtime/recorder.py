"""What a run keeps: the streaming summary of its cycles and ground truth (constant memory),
every record to the run log, and, only when asked, a ring of the last N seconds of cycle rows.

Per cycle the row (one CYCLE_FIELDS tuple, also the log record) is copied into a small preallocated
block (`block` rows, default 200). A full block is handed to the one metrics path
(`metrics.accumulator.RunAccumulator`, the same code `mwov-hil analyze` runs on the log) through
`RunAccumulator.feed`, a generator of ~0.1-0.15 ms stages: `step()` (the node calls it once per cycle,
after the torques are sent) runs one stage, so a block is folded in over the slack of the next few
cycles instead of one 0.6 ms stall. The accumulator gets a copy of the block (it may hold the last
few rows until the truth that decides them arrives), so the block is reused at once.
Measured cost (bench/bench_recorder.py prints it): ~2 us per cycle amortised.

Ground truth is recorded only while the control loop runs (`recording`), stamped with the time of
the cycle in which it arrived: truth that arrives during startup or shutdown describes no control
cycle (~15 samples after the last cycle used to carry its time, and `analyze` then saw the
robot jump 0.5 m). A truth sample stamped with cycle k arrives before cycle k's row, so once a block
ending at cycle k is handed over, no truth at or before t_k can come: `feed(..., truth_until=t_k)`,
which keeps the accumulator's queue of undecided cycles short.
"""

from __future__ import annotations

import math
import struct
import sys
import time
from collections import deque
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np

from mwov_hil.metrics.accumulator import RunAccumulator
from mwov_hil.control.stack import ControlStack
from mwov_hil.drives.base import WheelState
from mwov_hil.records import CYCLE_FIELDS
from mwov_hil.log.sink import NullSink, RunSink

NF = len(CYCLE_FIELDS)
#: a cycle row as the float64s of a row of the block (native order, as numpy keeps them): one pack_into
#: fills the preallocated row, where numpy's row assignment converts the tuple field by field (~2x its cost)
_ROW = struct.Struct(f"@{NF}d")
#: cycles per block handed to the accumulator (1.7 us per cycle amortised at 200, 3.2 at 100; bench)
BLOCK = 200


class Recorder:
    """:param steps: cycles the run may have (sizes the optional ring, never the memory of a run).
    :param keep_s: keep the last `keep_s` seconds of cycle rows in memory (`cycles()`), e.g. for a plot
        or a test; None or 0 keeps none (the default: a run of any length holds constant memory);
        math.inf keeps every cycle (short runs only: 0.5 kB per cycle).
    :param has_nn: does the controller have a network (its nn_active column is a metric); default:
        the stack's inner controller says.
    :param block: rows per block handed to the accumulator.
    """

    def __init__(self, stack: ControlStack, steps: int, sink: RunSink | None = None, *,
                 keep_s: float | None = None, has_nn: bool | None = None, block: int = BLOCK) -> None:
        self.stack = stack
        self.dt = stack.dt
        self.sink: RunSink = sink if sink is not None else NullSink()
        # a sink that takes the cycle record as the row's packed float64s (log/process_logger.py): the row is packed
        # once, into the block, and the log ring's slot copies those bytes (native order is the log's little-endian)
        self._cycle_packed = getattr(self.sink, "cycle_packed", None) if sys.byteorder == "little" else None
        self._wheel_command = self.sink.wheel_command  # (bound once: every cycle, inside the cycle's compute time)
        self._feedback_values = getattr(self.sink, "wheel_feedback_values", None)
        self.acc = RunAccumulator(bool(stack.inner.has_nn if has_nn is None else has_nn))
        self.block = max(int(block), 1)
        self._cur = np.zeros((self.block, NF))
        self._cur_bytes = memoryview(self._cur.data).cast("B")  # (C-contiguous: row i starts at i * _ROW.size)
        self._nb = 0
        self._truth: list[tuple[float, float, float, float]] = []  # since the last block (~20 at 100 Hz)
        self._work: Iterator[None] | None = None
        self.n = 0  # cycles recorded
        self.truth_n = 0  # truth samples recorded
        steps = max(int(steps), 0)
        keep = 0 if not keep_s else steps if math.isinf(keep_s) else min(steps, math.ceil(keep_s / self.dt))
        self._ring = np.zeros((keep, NF))
        self.keep_s = float(keep_s or 0.0)
        self._truth_kept: deque[tuple[float, float, float, float]] = deque()  # truth of the kept window
        self.recording = False
        self.cycle = 0
        #: how far the trajectory's time lags the run's (operator stops: the node pauses the reference)
        self.t_offset_s = 0.0
        self._result: dict[str, Any] | None = None

    # -- the hot path -----------------------------------------------------------------------------
    def on_truth(self, x_m: float, y_m: float, phi_rad: float) -> None:
        """The ground-truth sideband (drives.truth.TruthTap); the frame itself is logged by FrameIO."""
        if not self.recording:
            return
        t_s = self.cycle * self.dt
        sample = (t_s, x_m, y_m, phi_rad)
        self._truth.append(sample)
        if self.keep_s:
            self._truth_kept.append(sample)
        self.truth_n += 1
        self.sink.truth(time.time_ns(), t_s, x_m, y_m, phi_rad)

    def command(self, u: Sequence[float], counter: int) -> None:
        self._wheel_command(time.time_ns(), u, counter)

    def cycle_row(self, k: int, wheels: Sequence[WheelState], u: Sequence[float], lateness_s: float,
                  compute_s: float, overrun: bool, hold: bool) -> None:
        st = self.stack
        inner = st.inner
        # In a hold the stack does not step, so st.ref is the last controlled cycle's reference; the
        # row records where the robot should be now, or the errors of a hold (against the truth)
        # would be measured against a reference that stopped with the controller.
        r, e = (st.traj.sample(k * self.dt - self.t_offset_s)[0] if hold else st.ref[0]), st.pose
        qd = st.q_d or [0.0] * 4
        w1, w2, w3, w4 = wheels
        row = (k, k * self.dt, r[0], r[1], r[2], e[0], e[1], e[2],
               w1.angle_rad, w2.angle_rad, w3.angle_rad, w4.angle_rad,
               w1.velocity_rad_s, w2.velocity_rad_s, w3.velocity_rad_s, w4.velocity_rad_s,
               *qd, *st.qd_dot, *st.qd_ddot, *u, *inner.s, *inner.f_hat,
               inner.w_norm, float(inner.nn_active), lateness_s * 1e6, compute_s * 1e6,
               float(overrun), float(hold))
        at = self._nb * _ROW.size
        _ROW.pack_into(self._cur_bytes, at, *row)
        packed = self._cur_bytes[at:at + _ROW.size]  # (the block's row stays as it is until the next cycle_row)
        self._nb += 1
        if len(self._ring):
            self._ring[self.n % len(self._ring)] = row
        self.n += 1
        if self._nb == self.block:
            self._hand_over()
        t_ns = time.time_ns()
        sink = self.sink
        if self._cycle_packed is not None:
            self._cycle_packed(t_ns, packed)
        else:
            sink.cycle(t_ns, row)
        fb = self._feedback_values
        if fb is not None:  # (the sink takes the values one by one: the same record, no tuples)
            l1, l2, l3, l4 = w1.last_cycle, w2.last_cycle, w3.last_cycle, w4.last_cycle
            fb(t_ns, row[8], row[9], row[10], row[11], row[12], row[13], row[14], row[15],
               w1.counter & 0xFF, w2.counter & 0xFF, w3.counter & 0xFF, w4.counter & 0xFF,
               w1.code & 0xFF, w2.code & 0xFF, w3.code & 0xFF, w4.code & 0xFF,
               -1 if l1 is None else k - l1, -1 if l2 is None else k - l2, -1 if l3 is None else k - l3,
               -1 if l4 is None else k - l4)  # (WheelState.age inline: k - last_cycle)
            return
        # (the four wheels written out, the angles and speeds taken from the row: this runs every cycle)
        sink.wheel_feedback(t_ns, row[8:12], row[12:16],
                            (w1.counter & 0xFF, w2.counter & 0xFF, w3.counter & 0xFF, w4.counter & 0xFF),
                            (w1.code & 0xFF, w2.code & 0xFF, w3.code & 0xFF, w4.code & 0xFF),
                            (w1.age(k) if w1.last_cycle is not None else -1,
                             w2.age(k) if w2.last_cycle is not None else -1,
                             w3.age(k) if w3.last_cycle is not None else -1,
                             w4.age(k) if w4.last_cycle is not None else -1))

    def step(self) -> None:
        """One stage of folding the last full block into the summary (~0.1-0.15 ms, or nothing)."""
        if self._work is not None:
            try:
                next(self._work)
            except StopIteration:
                self._work = None

    # -- blocks -----------------------------------------------------------------------------------
    def _finish_work(self) -> None:
        if self._work is not None:
            for _ in self._work:
                pass
            self._work = None

    def _hand_over(self) -> None:
        """The current block is full: fold a copy of it in (staged) and start filling it again."""
        self._finish_work()  # the previous block is long done (4 stages in 200 cycles); this is a guard
        rows = self._cur[:self._nb].copy()
        truth = np.array(self._truth, dtype=float).reshape(-1, 4)
        self._truth.clear()
        kept = self._truth_kept
        if kept and not math.isinf(self.keep_s) and len(rows):
            oldest = float(rows[-1, 1]) - self.keep_s
            while kept and kept[0][0] < oldest:
                kept.popleft()
        self._work = self.acc.feed(truth, rows, float(rows[-1, 1]) if len(rows) else None)
        self._nb = 0

    def finish(self) -> dict[str, Any]:
        """The summary of everything recorded: RunAccumulator.finish() (metrics, timing, pose source).
        Also folds in truth that arrived after the last cycle, as the log holds it (run_file.py)."""
        if self._result is None:
            self._finish_work()
            if self._nb or self._truth:
                self._hand_over()
                self._finish_work()
            self._result = self.acc.finish()
        return self._result

    # -- what is kept -----------------------------------------------------------------------------
    def cycles(self) -> np.ndarray:
        """The kept cycle rows, oldest first (the last keep_s seconds; empty when none are kept)."""
        m = len(self._ring)
        if not m or self.n <= m:
            return self._ring[:min(self.n, m)].copy()
        i = self.n % m
        return np.vstack([self._ring[i:], self._ring[:i]])

    @property
    def truth(self) -> list[tuple[float, float, float, float]]:
        """The kept truth samples (t_s, x, y, phi) of the kept window (empty when no cycles are kept)."""
        return list(self._truth_kept)

    def truth_array(self) -> np.ndarray:
        return np.array(self._truth_kept, dtype=float).reshape(-1, 4)

    @property
    def held_bytes(self) -> int:
        """What this recorder holds, whatever the run's length: the block and its copy, the ring, the accumulator's
        histograms (3 x 0.53 MB), not counting the accumulator's short queue of undecided cycles."""
        return 2 * self._cur.nbytes + self._ring.nbytes + accumulator_bytes()

    def event(self, level: str, text: str, **fields: Any) -> None:
        self.sink.event(time.time_ns(), level, text, **fields)


def accumulator_bytes() -> int:
    """The fixed memory of one RunAccumulator's two timing histograms plus a third for period error."""
    from mwov_hil.metrics.accumulator import TimingAccumulator as T

    return 3 * ((T.LIN_BINS + T._LOG_BINS) * 8 + T.PENDING * 8)
