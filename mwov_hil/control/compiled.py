"""The inner controller of the 1 kHz loop through the sweeps' compiled kernel (control/batch/jit.py).

`compile_inner(inner)` wraps one scalar InnerController in `CompiledInner`, which steps it with its
numba kernel (the one `sim` and the sweeps use): the same arithmetic in the same order, so the
torques, s, f_hat, w_norm and nn_active are the scalar class's bit for bit
(tests/test_control_compiled.py steps both side by side, through soft start, a freeze and a
non-finite reset). The scalar object stays inside as the reference and for what the kernels do not
model: while `frozen` (an operator stop) the scalar object steps, with the kernel's state copied into
it first and back out after.

Every controller with a kernel is wrapped (`SYNC`: how its kernel state maps one to one onto the
scalar object's, and where its kernel reads the torque limit, which the soft start changes every
step); for any other controller (nnasmc's joint layout), without numba, or with
MWOV_HIL_CONTROL=python, `compile_inner` returns None and the loop runs the Python reference unchanged.

The call into the kernel goes through one small generated function per kernel, `cycle(buf, ...)`,
whose arguments are one float64 buffer and its offsets: numba unboxes each array argument on every
call (about 0.3 us each), so ten arrays would cost more than the arithmetic. Like the sweeps'
engines (sim/batch/compiled.py engine_for) it is written as a module into the kernel cache and
compiled with numba's on-disk cache, so only the first run after an install (or an edit) pays the
compile; `warm()` says whether it is cached, so the caller can say so once before it compiles.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from mwov_hil.control.base import InnerController, Vec4

@dataclass(frozen=True)
class Sync:
    """How a kernel's state row maps onto the scalar object, one to one: `to(state, inner)` writes the
    row into the scalar object, `from_(inner, state)` the scalar object into the row. `limit`: where the
    kernel's parameter row holds the torque limit (the observers' anti-windup and dob's applied torque
    read it), which the soft start changes every step; None for kernels that read no limit."""

    to: Callable[[np.ndarray, Any], None]
    from_: Callable[[Any, np.ndarray], None]
    limit: int | None = None


def _robust_to(st: np.ndarray, m: Any) -> None:
    pw = m.rbf.width
    m.w[:] = st[:4 * pw].reshape(4, pw)
    m.rbf.h[:] = st[4 * pw:8 * pw].reshape(4, pw)


def _robust_from(m: Any, st: np.ndarray) -> None:
    pw = m.rbf.width
    st[:4 * pw] = m.w.ravel()
    st[4 * pw:8 * pw] = m.rbf.h.ravel()


def _nnasmc_to(st: np.ndarray, m: Any) -> None:
    pr = m.w.shape[1]
    m.w[:] = st[:4 * pr].reshape(4, pr)
    m._s_prev = st[4 * pr:4 * pr + 4].tolist() if st[4 * pr + 4] == 1.0 else None
    m.rbf.h[:] = st[4 * pr + 5:8 * pr + 5].reshape(4, pr)


def _nnasmc_from(m: Any, st: np.ndarray) -> None:
    pr = m.w.shape[1]
    st[:4 * pr] = m.w.ravel()
    sp = m._s_prev
    st[4 * pr:4 * pr + 5] = [0.0] * 5 if sp is None else [*sp, 1.0]
    st[4 * pr + 5:8 * pr + 5] = m.rbf.h.ravel()


def _pid_to(st: np.ndarray, m: Any) -> None:
    m._i = st[:4].tolist()


def _pid_from(m: Any, st: np.ndarray) -> None:
    st[:4] = m._i


def _none(*_: Any) -> None:
    """A controller without state (SMC eq 13 integrates nothing)."""


def _rows(st: np.ndarray, o: int, n: int) -> list[list[float]]:
    """n rows of 4 from st[o:] (a scalar object's per-wheel lists)."""
    return [st[o + 4 * j:o + 4 * j + 4].tolist() for j in range(n)]


def _eso_to(st: np.ndarray, m: Any) -> None:
    """The observer block every ESO kernel starts with: z (4 rows of 4, n_ext + 1 used), started, a_prev."""
    m.eso.z = _rows(st, 0, m.eso.n)
    m.eso.started = bool(st[16] == 1.0)
    m._a = st[17:21].tolist()


def _eso_from(m: Any, st: np.ndarray) -> None:
    st[:16] = 0.0
    for j, row in enumerate(m.eso.z):
        st[4 * j:4 * j + 4] = row
    st[16] = float(m.eso.started)
    st[17:21] = m._a


def _dob_to(st: np.ndarray, m: Any) -> None:
    m.d_hat, m.x1, m.x2, yp, m.u_prev = _rows(st, 0, 5)
    m.y_prev = yp if st[20] == 1.0 else None


def _dob_from(m: Any, st: np.ndarray) -> None:
    yp = m.y_prev
    for j, row in enumerate((m.d_hat, m.x1, m.x2, [0.0] * 4 if yp is None else yp, m.u_prev)):
        st[4 * j:4 * j + 4] = row
    st[20] = 0.0 if yp is None else 1.0


def _eso_nn_to(st: np.ndarray, m: Any) -> None:
    _eso_to(st, m)
    m._f, m.lp1, m.lp2 = _rows(st, 21, 3)
    ns, nph = m.n_speed, m.n_phase
    o = 33 + 4 * ns
    m.ws = [st[33 + ns * i:33 + ns * (i + 1)].tolist() for i in range(4)]
    m.wp = [st[o + nph * i:o + nph * (i + 1)].tolist() for i in range(4)]
    # (the scalar `basis` is what the last step used, for figures only: no step reads it)


def _eso_nn_from(m: Any, st: np.ndarray) -> None:
    _eso_from(m, st)
    for j, row in enumerate((m._f, m.lp1, m.lp2)):
        st[21 + 4 * j:25 + 4 * j] = row
    ns, nph = m.n_speed, m.n_phase
    st[33:33 + 4 * ns] = [v for r in m.ws for v in r]
    st[33 + 4 * ns:33 + 4 * (ns + nph)] = [v for r in m.wp for v in r]


def _ripple_to(st: np.ndarray, m: Any) -> None:
    _eso_to(st, m)
    m.y_prev = st[21:25].tolist() if st[25] == 1.0 else None
    m.wsum, m.c, m.hc, knot, al, m.r1, m.r2, m.c1, m.c2 = _rows(st, 26, 9)
    m.basis = [(int(j), a) for j, a in zip(knot, al)]
    n = m.n_knots
    m.wq = [st[62 + n * i:62 + n * (i + 1)].tolist() for i in range(4)]


def _ripple_from(m: Any, st: np.ndarray) -> None:
    _eso_from(m, st)
    yp = m.y_prev
    st[21:25] = [0.0] * 4 if yp is None else yp
    st[25] = 0.0 if yp is None else 1.0
    rows = (m.wsum, m.c, m.hc, [float(j) for j, _ in m.basis], [a for _, a in m.basis], m.r1, m.r2, m.c1, m.c2)
    for j, row in enumerate(rows):
        st[26 + 4 * j:30 + 4 * j] = row
    st[62:62 + 4 * m.n_knots] = [v for r in m.wq for v in r]


#: controllers run compiled in the loop: every one whose kernel state is the scalar object's, one to one
#: (the state layouts are the kernels' own, in control/batch/<name>.py)
SYNC: dict[str, Sync] = {
    "nnasmc-robust": Sync(_robust_to, _robust_from),
    "nnasmc": Sync(_nnasmc_to, _nnasmc_from),  # the per-wheel layout (the joint one has no kernel: KernelUnavailable)
    "pid": Sync(_pid_to, _pid_from),
    "smc": Sync(_none, _none),
    "smc-sat": Sync(_none, _none),
    "smc-tanh": Sync(_none, _none),
    "smc-eso": Sync(_eso_to, _eso_from, limit=5),
    "adrc": Sync(_eso_to, _eso_from, limit=4),
    "dob": Sync(_dob_to, _dob_from, limit=3),
    "nnasmc-eso": Sync(_eso_nn_to, _eso_nn_from, limit=5),
    "nnasmc-ripple": Sync(_ripple_to, _ripple_from, limit=5),
}

def _kernel_for(name: str) -> Any:
    from mwov_hil.control.batch import BATCH_CONTROLLERS

    cls = BATCH_CONTROLLERS.get(name)
    return None if cls is None else cls.kernel


def available(name: str) -> bool:
    """Would `compile_inner` wrap a controller of this name here?"""
    if os.environ.get("MWOV_HIL_CONTROL", "").lower() == "python" or name not in SYNC:
        return False
    from mwov_hil.control.batch.jit import HAVE_NUMBA

    return HAVE_NUMBA and _kernel_for(name) is not None


def _cycle_source(step_mod: str, step_name: str, stack: bool) -> str:
    """`cycle(b, np_, ns)`: the inner kernel's step on the buffer's views (stack_kernel.py's io layout);
    with `stack`, ControlStack.step's arithmetic around it too (control/compiled_stack.py)."""
    from mwov_hil.control.stack_kernel import IO_N
    call = ("step(p, st, io[0:4], io[4:8], io[18:22], io[22:26], io[26:30], io[30:34], io[34:42], "
            "io[51:115])")
    body = (f"    stack_pre(k, io)\n    active = {call}\n    stack_guard(io, active)\n    return active\n"
            if stack else f"    return {call}\n")
    return (f'"""Generated by {__name__} for {step_mod} (do not edit)."""\n'
            "import numba\n"
            f"from {step_mod} import {step_name} as step\n"
            + ("from mwov_hil.control.stack_kernel import stack_guard, stack_pre\n" if stack else "")
            + "\n\n"
            "@numba.njit(cache=True, error_model='numpy')\n"
            "def cycle(b, np_, ns):\n"
            "    p = b[0:np_]\n"
            "    st = b[np_:np_ + ns]\n"
            "    o = np_ + ns\n"
            f"    io = b[o:o + {IO_N}]\n"
            f"    k = b[o + {IO_N}:]\n"
            + body)


def _sources_digest() -> str:
    """Of every module a generated cycle compiles in: numba's cache checks only the generated file itself,
    so an edit of a kernel or of a helper it inlines must give the cycle another name."""
    here = Path(__file__).parent
    h = hashlib.sha256()
    for f in sorted([*(here / "batch").glob("*.py"), here / "stack_kernel.py"]):
        h.update(f.read_bytes())
    return h.hexdigest()


_CYCLES: dict[tuple[int, bool], tuple[Callable[..., bool], Path]] = {}


def _cycle_fn(step: Any, stack: bool = False) -> tuple[Callable[..., bool], Path]:
    """The generated `cycle` for this kernel's step (with the stack around it, or not), and its module file."""
    key = (id(step), stack)
    if key in _CYCLES:
        return _CYCLES[key]
    from mwov_hil.control.batch.jit import JIT_DIGEST, NUMBA_VERSION, cache_dir, code_bytes, load_generated

    fn = getattr(step, "py_func", step)
    text = _cycle_source(fn.__module__, fn.__name__, stack)
    digest = hashlib.sha256(text.encode())
    digest.update(code_bytes(fn))
    digest.update(JIT_DIGEST.encode())
    digest.update(NUMBA_VERSION.encode())
    digest.update(_sources_digest().encode())
    kind = "stack" if stack else "cycle"
    name = f"mwov_{kind}_{fn.__module__.rsplit('.', 1)[-1]}_{digest.hexdigest()[:16]}"
    mod = load_generated(name, text)
    _CYCLES[key] = (mod.cycle, cache_dir() / f"{name}.py")
    return _CYCLES[key]


def whole_stack() -> bool:
    """Does the loop compile the whole ControlStack.step (the default) or only its inner controller
    (MWOV_HIL_CONTROL=inner, for comparisons)?"""
    return os.environ.get("MWOV_HIL_CONTROL", "").lower() != "inner"


def warm(name: str) -> bool:
    """Is the compiled loop kernel for this controller in the on-disk cache (no compile to pay)?"""
    kernel = _kernel_for(name)
    if kernel is None:
        return False
    try:
        fn, _ = _cycle_fn(kernel.step, whole_stack())
    except OSError:
        return False
    from mwov_hil.control.wnorm import KERNELS

    # numba's own index file for each kernel the loop calls (where NUMBA_CACHE_DIR puts it, if set):
    # the cycle, and |W| of the cycle row where it is compiled
    kernels = [fn] + ([KERNELS[kernel.w_norm]] if kernel.w_norm in KERNELS else [])
    try:
        return all(os.path.exists(k._cache._cache_file._index_path) for k in kernels)
    except AttributeError:  # (numba's cache layout is not public API: assume a compile)
        return False


class CompiledInner(InnerController):
    """`scalar` stepped by `kernel` (module docstring). Same interface and numbers as `scalar`.

    :raises KernelUnavailable: the kernel cannot reproduce the scalar arithmetic here (numpy's matrix
        product sums in an order the kernel does not know); use the scalar object then.
    :raises OSError: no writable kernel cache."""

    def __init__(self, scalar: InnerController, kernel: Any, sync: Sync, eager: bool = True) -> None:
        # (no super().__init__: every parameter lives in `scalar`; what the base class holds is read from it)
        self.scalar = scalar
        self.name = scalar.name
        self.has_nn = scalar.has_nn
        self.p, self.dt, self.m0, self.d0 = scalar.p, scalar.dt, scalar.m0, scalar.d0
        self._m0, self._m0inv, self._m0_flat = scalar._m0, scalar._m0inv, scalar._m0_flat
        self._kernel = kernel
        self._to, self._from, self._lim = sync.to, sync.from_, sync.limit
        from mwov_hil.control.stack_kernel import IO_N, IO_Q, IO_QD, IO_U, K_N

        P, S = kernel.pack([scalar])
        self.np_, self.ns = P.shape[1], S.shape[1]
        o = self.np_ + self.ns
        # one buffer: parameters, state, a cycle's numbers (stack_kernel.py's io) and the stack's block
        self._buf = np.zeros(o + IO_N + K_N)
        self._buf[:self.np_] = P[0]
        self._p = self._buf[:self.np_]
        self._st = self._buf[self.np_:o]
        self.io = self._buf[o:o + IO_N]
        self.k = self._buf[o + IO_N:]
        self._in_a, self._in_b = self.io[IO_Q:IO_Q + 8], self.io[IO_QD:IO_QD + 12]
        self._out = self.io[IO_U:IO_U + 12]
        self._from(scalar, self._st)
        self._cycle, _ = _cycle_fn(kernel.step)
        from mwov_hil.control.wnorm import COMPILED

        #: |W| for the cycle row: the compiled twin of the kernel's Python w_norm where there is one (wnorm.py)
        self._w_norm_fn = COMPILED.get(kernel.w_norm, kernel.w_norm)
        if eager:
            self.run(self._cycle, self._buf.copy())  # compile (or load) now, not in the first 1 ms cycle
        if self._w_norm_fn is not None:
            # |W| is its own kernel, called by the cycle row whether the whole stack is compiled or not
            # (eager False): loaded, or compiled once, now; a first run after an install that met it in
            # the first 1 ms cycle spent ~2 s there and the drivers stopped on their command timeout
            self._w_norm_fn(self._p, self._st)
        self._active = False
        self._frozen = False
        self.s = list(scalar.s)
        self.f_hat = list(scalar.f_hat)

    def __getattr__(self, name: str) -> Any:
        """Anything else is the scalar object's (its parameters; its state, brought up to date first)."""
        if name.startswith("__") or "scalar" not in self.__dict__:
            raise AttributeError(name)
        if not self._frozen:
            self._to(self._st, self.scalar)
        return getattr(self.scalar, name)

    @property
    def torque_limit_nm(self) -> float:
        return self.scalar.torque_limit_nm

    @torque_limit_nm.setter
    def torque_limit_nm(self, v: float) -> None:
        self.scalar.torque_limit_nm = v
        if self._lim is not None:
            self._p[self._lim] = v  # the kernel reads it from its parameter row (Sync.limit)

    @property
    def frozen(self) -> bool:
        return self._frozen

    @frozen.setter
    def frozen(self, value: bool) -> None:
        value = bool(value)
        if value and not self._frozen:
            self._to(self._st, self.scalar)  # the scalar object steps while frozen
            self.scalar.s, self.scalar.f_hat = list(self.s), list(self.f_hat)
        elif self._frozen and not value:
            self._from(self.scalar, self._st)
            self._active = self.scalar.nn_active
        self._frozen = value
        self.scalar.frozen = value

    def reset(self) -> None:
        self.scalar.reset()
        self._kernel.reset(self._p, self._st)
        self.s, self.f_hat = [0.0] * 4, [0.0] * 4

    @property
    def w_norm(self) -> float:
        if self._frozen:
            return self.scalar.w_norm
        wn = self._w_norm_fn
        return 0.0 if wn is None else float(wn(self._p, self._st))

    @property
    def nn_active(self) -> bool:
        return self.scalar.nn_active if self._frozen else self._active

    def update(self, q: Vec4, qdot: Vec4, q_d: Vec4, qd_dot: Vec4, qd_ddot: Vec4) -> list[float]:
        if self._frozen:
            u = self.scalar.update(q, qdot, q_d, qd_dot, qd_ddot)
            self.s, self.f_hat = list(self.scalar.s), list(self.scalar.f_hat)
            return u
        self._in_a[:] = (*q, *qdot)
        self._in_b[:] = (*q_d, *qd_dot, *qd_ddot)
        self._active = bool(self._cycle(self._buf, self.np_, self.ns))
        v = self._out.tolist()
        self.s, self.f_hat = v[4:8], v[8:12]
        return v[:4]

    def run(self, cycle: Callable[..., bool], buf: np.ndarray | None = None) -> bool:
        """One call of a generated cycle on this controller's buffer (or on `buf`, a copy of it)."""
        return bool(cycle(self._buf if buf is None else buf, self.np_, self.ns))

    def stepped(self, active: bool, s: list[float], f_hat: list[float]) -> None:
        """What a cycle that stepped the kernel from outside (control/compiled_stack.py) leaves behind."""
        self._active, self.s, self.f_hat = active, s, f_hat


def compile_inner(inner: InnerController, eager: bool = True) -> CompiledInner | None:
    """`inner` stepped by its compiled kernel, or None where that is not available (module docstring).
    eager: compile (or load) its cycle now rather than at the first `update`."""
    if isinstance(inner, CompiledInner) or not available(inner.name):
        return None
    from mwov_hil.control.batch.jit import KernelUnavailable

    try:
        return CompiledInner(inner, _kernel_for(inner.name), SYNC[inner.name], eager)
    except (KernelUnavailable, OSError):
        return None


def compile_stack(stack: Any, whole: bool | None = None) -> bool:
    """Put the compiled form of `stack`'s inner controller in its place (a ControlStack, before it
    first steps or at any point: the kernel takes over the scalar object's state), and with `whole`
    (default: whole_stack()) the rest of its step as well, in the same compiled call
    (control/compiled_stack.py). False: it stays on the Python reference."""
    whole = whole_stack() if whole is None else whole
    if stack.compiled is not None:
        return False
    c = compile_inner(stack.inner, eager=not whole)
    if c is None:
        return False
    c.torque_limit_nm = stack.inner.torque_limit_nm
    c.frozen = stack.inner.frozen
    stack.inner = c
    if whole:
        from mwov_hil.control.compiled_stack import CompiledStack

        stack.compiled = CompiledStack(stack, c, _cycle_fn(c._kernel.step, stack=True)[0])
    return True
