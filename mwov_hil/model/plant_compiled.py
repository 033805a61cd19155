"""Plant.step's RK4 compiled (numba), for the plant emulator's 1 kHz step.

`CompiledPlant` is a Plant whose `step` runs the arithmetic of Plant.step (eq (4) accelerations, eq (2)
pose rates, classic RK4) in one compiled call, expression for expression in the same order; numba
calls the same libm as CPython's `math` and fuses no multiply-add (fastmath off), so the state is
Plant.step's bit for bit (tests/test_plant_compiled.py). What is not arithmetic on the state stays
in Python and is passed in: the environment (disturbance torque, inertia factor, friction) at the
stage times, from the same `_env` as Plant.step. A plant with state-dependent friction
(WheelFriction active) steps in Python.

Where delta(t) is 0 at every stage time of a step (no uncertainty, or outside its window) the environment is
compiled too (`env_stages`: the disturbance's sin is libm's, as math.sin is); inside the window it is Python's
(the Gaussian's `x ** 2` is libm's pow, which compiled code would not reproduce bit for bit).

`make_plant(cfg, pose0)` gives a CompiledPlant where numba is installed (and MWOV_HIL_PLANT is not
"python"), else a Plant. The kernel is compiled once into numba's on-disk cache beside this file.
"""

from __future__ import annotations

import math
import os
from typing import Any

import numpy as np

from mwov_hil.model.plant import Plant, PlantConfig

try:  # pragma: no cover - depends on the environment
    if os.environ.get("MWOV_HIL_NO_NUMBA") or os.environ.get("MWOV_HIL_PLANT", "").lower() == "python":
        raise ImportError("the Python plant was asked for")
    import numba

    _njit: Any = numba.njit(cache=True, error_model="numpy")
    HAVE_COMPILED = True
except ImportError:  # pragma: no cover
    HAVE_COMPILED = False

    def _njit(fn: Any) -> Any:
        return fn


@_njit
def _acc(c: np.ndarray, w1: float, w2: float, w3: float, w4: float, ua: np.ndarray, tau: float, gm: float,
         d: float) -> tuple[float, float, float, float]:
    """Plant._acc without state-dependent torques; c = [minv (16), m, r4, r4k, coriolis]."""
    r1 = ua[0] - tau - d * w1
    r2 = ua[1] - tau - d * w2
    r3 = ua[2] - tau - d * w3
    r4_ = ua[3] - tau - d * w4
    if c[19] == 1.0:  # body-frame rotation term c = J2^T [-m vw vy, m vw vx, 0]
        r4 = c[17]
        vx = r4 * (-w1 + w2 - w3 + w4)
        vy = r4 * (w1 + w2 + w3 + w4)
        vw = c[18] * (-w1 - w2 + w3 + w4)
        fx = -c[16] * gm * vw * vy
        fy = c[16] * gm * vw * vx
        a, b = r4 * (-fx + fy), r4 * (fx + fy)
        r1 -= a
        r2 -= b
        r3 -= a
        r4_ -= b
    inv = 1.0 / gm
    return (inv * (c[0] * r1 + c[1] * r2 + c[2] * r3 + c[3] * r4_),
            inv * (c[4] * r1 + c[5] * r2 + c[6] * r3 + c[7] * r4_),
            inv * (c[8] * r1 + c[9] * r2 + c[10] * r3 + c[11] * r4_),
            inv * (c[12] * r1 + c[13] * r2 + c[14] * r3 + c[15] * r4_))


@_njit
def _vel(c: np.ndarray, w1: float, w2: float, w3: float, w4: float, phi: float) -> tuple[float, float, float]:
    r4 = c[17]
    vx = r4 * (-w1 + w2 - w3 + w4)
    vy = r4 * (w1 + w2 + w3 + w4)
    cs, sn = math.cos(phi), math.sin(phi)
    return cs * vx - sn * vy, sn * vx + cs * vy, c[18] * (-w1 - w2 + w3 + w4)


@_njit
def rk4(c: np.ndarray, s: np.ndarray, ua: np.ndarray, env: np.ndarray, n: int, h: float) -> None:
    """Plant.step's loop on the state s (11 floats, in place); env[3 * j: 3 * j + 3] is the environment
    at t, then per substep at t + h/2 and t + h."""
    hh, h6 = 0.5 * h, h / 6.0
    q1, q2, q3, q4, w1, w2, w3, w4, x, y, phi = s[0], s[1], s[2], s[3], s[4], s[5], s[6], s[7], s[8], s[9], s[10]
    e0 = 0
    for i in range(n):
        em, e1 = 3 + 6 * i, 6 + 6 * i
        a1 = _acc(c, w1, w2, w3, w4, ua, env[e0], env[e0 + 1], env[e0 + 2])
        v1 = _vel(c, w1, w2, w3, w4, phi)
        b1, b2, b3, b4 = w1 + hh * a1[0], w2 + hh * a1[1], w3 + hh * a1[2], w4 + hh * a1[3]
        a2 = _acc(c, b1, b2, b3, b4, ua, env[em], env[em + 1], env[em + 2])
        v2 = _vel(c, b1, b2, b3, b4, phi + hh * v1[2])
        c1, c2, c3, c4 = w1 + hh * a2[0], w2 + hh * a2[1], w3 + hh * a2[2], w4 + hh * a2[3]
        a3 = _acc(c, c1, c2, c3, c4, ua, env[em], env[em + 1], env[em + 2])
        v3 = _vel(c, c1, c2, c3, c4, phi + hh * v2[2])
        d1, d2, d3, d4 = w1 + h * a3[0], w2 + h * a3[1], w3 + h * a3[2], w4 + h * a3[3]
        a4 = _acc(c, d1, d2, d3, d4, ua, env[e1], env[e1 + 1], env[e1 + 2])
        v4 = _vel(c, d1, d2, d3, d4, phi + h * v3[2])
        q1 += h6 * (w1 + 2.0 * (b1 + c1) + d1)
        q2 += h6 * (w2 + 2.0 * (b2 + c2) + d2)
        q3 += h6 * (w3 + 2.0 * (b3 + c3) + d3)
        q4 += h6 * (w4 + 2.0 * (b4 + c4) + d4)
        w1 += h6 * (a1[0] + 2.0 * (a2[0] + a3[0]) + a4[0])
        w2 += h6 * (a1[1] + 2.0 * (a2[1] + a3[1]) + a4[1])
        w3 += h6 * (a1[2] + 2.0 * (a2[2] + a3[2]) + a4[2])
        w4 += h6 * (a1[3] + 2.0 * (a2[3] + a3[3]) + a4[3])
        x += h6 * (v1[0] + 2.0 * (v2[0] + v3[0]) + v4[0])
        y += h6 * (v1[1] + 2.0 * (v2[1] + v3[1]) + v4[1])
        phi += h6 * (v1[2] + 2.0 * (v2[2] + v3[2]) + v4[2])
        e0 = e1
    s[0], s[1], s[2], s[3], s[4], s[5], s[6], s[7], s[8], s[9], s[10] = q1, q2, q3, q4, w1, w2, w3, w4, x, y, phi


@_njit
def _env_zero(p: np.ndarray, t: float, env: np.ndarray, j: int) -> None:
    """Plant._env at t where delta(t) is 0 (outside the uncertainty window, or none), into env[j: j + 3];
    p = (amplitude, frequency, phase, step, step time, friction, additive, mass gain, friction gain). The
    disturbance's sin is libm's, as math.sin is (the batched simulator's kernels compute it so too)."""
    step = p[3] if (p[3] != 0.0 and t >= p[4]) else 0.0  # Disturbance.torque_nm
    tau = step if p[0] == 0.0 else p[0] * math.sin(p[1] * t + p[2]) + step
    delta = 0.0
    env[j] = tau + p[6] * delta
    env[j + 1] = 1.0 + p[7] * delta
    env[j + 2] = p[5] * (1.0 + p[8] * delta)


@_njit
def env_stages(p: np.ndarray, t: float, n: int, h: float, env: np.ndarray) -> float:
    """CompiledPlant._stage's environment (delta 0 at every stage time) into env; returns the time after the step."""
    hh = 0.5 * h
    _env_zero(p, t, env, 0)
    for i in range(n):  # the same stage times as Plant.step computes them
        _env_zero(p, t + hh, env, 3 + 6 * i)
        _env_zero(p, t + h, env, 6 + 6 * i)
        t += h
    return t


class CompiledPlant(Plant):
    """A Plant whose `step` is compiled (module docstring); the same state, bit for bit."""

    def __init__(self, cfg: PlantConfig, pose0: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> None:
        super().__init__(cfg, pose0)
        self._c = np.array([v for row in self._minv for v in row] + [self._m, self._r4, self._r4k, float(self._cor)])
        n = cfg.substeps
        self._env_buf = np.empty(3 * (1 + 2 * n))
        self._s = np.empty(11)
        self._ua = np.empty(4)
        self._lim_f = float(self._lim)
        # the environment compiled where delta(t) is 0 (`_stage`): the whole run without uncertainty, else outside
        # its window (its Gaussian's `x ** 2` is libm's pow, which compiled code would not reproduce bit for bit)
        dist, unc = cfg.disturbance, cfg.uncertainty
        self._envp = np.array([dist.amplitude_nm, dist.frequency_rad_s, dist.phase_rad, dist.step_nm, dist.step_at_s,
                               self._d, unc.additive_nm, unc.mass_gain, unc.friction_gain], dtype=float)
        none = unc.kind == "none"
        self._w0 = math.inf if none else float(unc.start_s)  # type: ignore[arg-type]
        self._w1 = -math.inf if none else float(unc.end_s)  # type: ignore[arg-type]
        env_stages(self._envp, 0.0, 0, 1e-3, self._env_buf.copy())  # compile (or load) now
        rk4(self._c, self._s.copy(), self._ua, self._env_buf.copy(), 0, 1e-3)  # compile (or load) now

    def step(self, u: Any, dt: float) -> None:
        if self._fric is not None:  # state-dependent friction: the Python loop
            super().step(u, dt)
            return
        ua = self.saturate(u)
        self.applied = ua
        self._ua[:] = ua
        n, h, t = self._stage(dt)
        rk4(self._c, self._s, self._ua, self._env_buf, n, h)
        self.state = self._s.tolist()
        self.t = t

    def _stage(self, dt: float) -> tuple[int, float, float]:
        """The environment at Plant.step's stage times into the env buffer and the state into the state buffer;
        (substeps, substep, the time after the step)."""
        n = self.cfg.substeps
        h = dt / n
        t = self.t
        if t > self._w1 or t + 2.0 * dt < self._w0:  # delta is 0 at every stage time (the stage times are in t..t+dt)
            t = env_stages(self._envp, t, n, h, self._env_buf)
            self._s[:] = self.state
            return n, h, t
        hh = 0.5 * h
        env = self._env
        e = [*env(t)]
        for _ in range(n):  # the same stage times as Plant.step computes them
            e += env(t + hh)
            e += env(t + h)
            t += h
        self._env_buf[:] = e
        self._s[:] = self.state
        return n, h, t

    def step_with(self, kernel: Any, dt: float, *args: Any) -> Any:
        """`step(u, dt)` with u and the saturation computed by a compiled `kernel(c, s, ua, env, n, h, limit, *args)`
        that fills ua as `saturate` does and then calls `rk4(c, s, ua, env, n, h)` (the plant emulator's drivers'
        torques and this step in one call, plant_emulator/devices/native_compiled.py); returns what kernel
        returns. A negative integer from it: it stepped nothing, and the plant stays as it was. Only without
        state-dependent friction (`compiled_step`)."""
        n, h, t = self._stage(dt)
        r = kernel(self._c, self._s, self._ua, self._env_buf, n, h, self._lim_f, *args)
        if r < 0:
            return r
        self.applied = self._ua.tolist()
        self.state = self._s.tolist()
        self.t = t
        return r

    @property
    def compiled_step(self) -> bool:
        """Does `step` run the compiled RK4 (no state-dependent friction)? (Then `step_with` may be used.)"""
        return self._fric is None


def make_plant(cfg: PlantConfig, pose0: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> Plant:
    """A CompiledPlant where numba is installed, else a Plant (module docstring)."""
    return CompiledPlant(cfg, pose0) if HAVE_COMPILED else Plant(cfg, pose0)


def warm() -> bool:
    """Is the compiled step in numba's on-disk cache (no compile to pay)? True without numba."""
    if not HAVE_COMPILED:
        return True
    try:
        return all(os.path.exists(k._cache._cache_file._index_path) for k in (rk4, env_stages))
    except AttributeError:  # (numba's cache layout is not public API: assume a compile)
        return False
