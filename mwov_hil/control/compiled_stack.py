"""The whole ControlStack.step as one compiled call per cycle: odometry, outer PID, wheel reference,
inner controller and torque guard (control/stack_kernel.py around the inner controller's kernel),
with the Python stack's numbers bit for bit (tests/test_control_compiled.py compares every cycle).

What stays in Python, each cycle: the reference's sample (trajectories are Python objects; the resume
ramp retimes them), the soft start's limit, and copying the cycle's numbers in (one slice) and out
(one `tolist`) of the controller's buffer, into the attributes the recorder and the node read
(`pose`, `ref`, `q_d`, `qd_dot`, `qd_ddot`, `u`, `outer.error`, the guard's counts, the inner
controller's `s` and `f_hat`).

While `frozen` (an operator stop) the Python stack steps, as it does without numba: the odometry's
and the outer PID's state are copied out of the buffer before that step and back in after it
(`pull`, `push`), and the inner controller holds on its scalar object (control/compiled.py).
`ControlStack.reset()` pushes its fresh state.
"""

from __future__ import annotations

import struct
from typing import Any, Callable

from mwov_hil.control.compiled import CompiledInner
from mwov_hil.control.stack_kernel import (
    IO_OUT,
    IO_Q,
    IO_QD,
    K_HAS_QD,
    K_INTEG,
    K_LATCHED,
    K_PHI,
    K_QPREV,
    K_X,
    K_Y,
    constants,
)


class CompiledStack:
    """`stack.step` through `cycle` (compiled.compile_stack builds it and sets `stack.compiled`)."""

    def __init__(self, stack: Any, inner: CompiledInner, cycle: Callable[..., bool]) -> None:
        self.stack = stack
        self.inner = inner
        self._cycle = cycle
        io, k = inner.io, inner.k
        self._io, self._k = io, k
        for o, v in constants(stack):
            k[o] = v
        # q, q', the reference (9), the guard's limit: packed straight into the buffer (struct.pack_into
        # costs about half of a numpy slice assignment from a tuple of Python floats)
        self._pack_in: Callable[..., None] = struct.Struct("18d").pack_into
        self._in_at = (inner.np_ + inner.ns + IO_Q) * 8
        self._out = io[IO_QD:IO_OUT + 9]  # q_d, q_d', q_d'', u, s, f_hat, pose, outer error, ok, clamped, active
        self.push()
        inner.run(cycle, inner._buf.copy())  # compile (or load) now, not in the first 1 ms cycle

    def push(self) -> None:
        """The Python stack's odometry, outer PID and wheel reference into the buffer."""
        st, k, io = self.stack, self._k, self._io
        odom = st.odom
        k[K_X:K_PHI + 1] = (odom.x, odom.y, odom.phi)
        qp = odom._q_prev
        k[K_LATCHED] = 0.0 if qp is None else 1.0
        k[K_QPREV:K_QPREV + 4] = [0.0] * 4 if qp is None else qp
        k[K_INTEG:K_INTEG + 3] = st.outer.integ
        qd = st.q_d
        k[K_HAS_QD] = 0.0 if qd is None else 1.0
        io[IO_QD:IO_QD + 12] = (*([0.0] * 4 if qd is None else qd), *st.qd_dot, *st.qd_ddot)

    def pull(self) -> None:
        """The buffer's odometry, outer PID and wheel reference into the Python stack."""
        st, k = self.stack, self._k
        odom = st.odom
        kv = k.tolist()
        odom.x, odom.y, odom.phi = kv[K_X], kv[K_Y], kv[K_PHI]
        odom._q_prev = kv[K_QPREV:K_QPREV + 4] if kv[K_LATCHED] == 1.0 else None
        st.outer.integ = kv[K_INTEG:K_INTEG + 3]
        v = self._io[IO_QD:IO_QD + 12].tolist()
        st.q_d = v[0:4] if kv[K_HAS_QD] == 1.0 else None
        st.qd_dot, st.qd_ddot = v[4:8], v[8:12]

    def step(self, t: float, q: Any, qdot: Any) -> list[float]:
        """ControlStack.step (the stack calls this when it has been compiled)."""
        st = self.stack
        if st._frozen:
            self.pull()
            u: list[float] = st.step_python(t, q, qdot)
            self.push()
            return u
        ref = st._sample(t)
        st.ref = ref
        n = st.soft_start_steps
        if st._ramp_k < n:  # soft start: limit (k+1)/N of the full one at the k-th step
            st._ramp_k += 1
            st._set_limit(st.torque_limit_nm * st._ramp_k / n)
        r, v, a = ref
        inner = self.inner
        buf = inner._buf
        self._pack_in(buf, self._in_at, q[0], q[1], q[2], q[3], qdot[0], qdot[1], qdot[2], qdot[3],
                      r[0], r[1], r[2], v[0], v[1], v[2], a[0], a[1], a[2], st.guard.limit)
        self._cycle(buf, inner.np_, inner.ns)
        o = self._out.tolist()
        st.q_d, st.qd_dot, st.qd_ddot = o[0:4], o[4:8], o[8:12]
        u = o[12:16]
        st.pose = (o[24], o[25], o[26])
        st.outer.error = (o[27], o[28], o[29])
        inner.stepped(o[32] == 1.0, o[16:20], o[20:24])
        if o[31]:
            st.guard.saturated += int(o[31])
        if o[30] != 1.0:
            # Non-finite output: the controller's internal state cannot be trusted; start it afresh.
            st.guard.nonfinite += 1
            st.faults += 1
            inner.reset()
        st.u = u
        return u
