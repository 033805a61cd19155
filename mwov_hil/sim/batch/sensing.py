"""Batched model.sensing.SensorChain: noise, quantisation and delay of N runs' encoders and torques.

Noise must be exactly the single run's: each member draws from its own Mersenne Twister seeded as
Python's `random.Random(seed)` seeds it (init_by_array over the seed's 32-bit words, which numpy's
legacy RandomState does given the same words), and turns uniforms into normals as `random.gauss`
does (Box-Muller on random() pairs, the sine half kept for the next call). The single run draws 4
angle then 4 speed normals per period, so the stream is consumed in pairs and never straddles
periods; we generate it in blocks of periods for the whole batch.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

from mwov_hil.control.batch.base import Arr, Batched
import mwov_hil.libm as libm
from mwov_hil.control.batch.pymath import py_clamp
from mwov_hil.model.sensing import MAX_DELAY_SAMPLES, Sensing

TWOPI = 2.0 * math.pi
BLOCK_VALUES = 4_000_000  # normals generated per block for the whole batch (32 MB)
BLOCK_MAX_STEPS = 2000


def python_random_state(seed: int) -> np.random.RandomState:
    """A RandomState whose random_sample() stream equals random.Random(seed).random()'s."""
    n, key = abs(int(seed)), []
    while True:
        key.append(n & 0xFFFFFFFF)
        n >>= 32
        if not n:
            break
    return np.random.RandomState(key)


def gauss_stream(rs: np.random.RandomState, count: int) -> np.ndarray:
    """The next `count` (even) values of random.gauss(0, 1) for a generator in the same state."""
    u = rs.random_sample(count).reshape(-1, 2)
    x2pi = u[:, 0] * TWOPI
    g2rad = np.sqrt(-2.0 * libm.log(1.0 - u[:, 1]))  # (libm's, as random.gauss: numpy's differ on AVX-512)
    return np.stack([libm.cos(x2pi) * g2rad, libm.sin(x2pi) * g2rad], axis=1).reshape(-1)


def _quantise(x: Arr, lsb: Any, lo: Any, hi: Any, ranged: Any) -> Arr:
    """model.sensing.quantise: clamp to the range (members with one), then round(x / lsb) * lsb."""
    if ranged is not False:
        xc = py_clamp(x, lo, hi)
        x = xc if ranged is True else np.where(ranged, xc, x)
    if isinstance(lsb, float):
        return np.rint(x / lsb) * lsb if lsb > 0 else x
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(lsb > 0, np.rint(x / np.where(lsb > 0, lsb, 1.0)) * lsb, x)


class BatchSensors(Batched):
    """`measure(q, w)` once per period, then `actuate(u)`; member j equals SensorChain(sensings[j])."""

    def __init__(self, sensings: Sequence[Sensing]) -> None:
        self.n = len(sensings)
        for name in ("angle_lsb_rad", "speed_lsb_rad_s", "torque_lsb_nm", "angle_noise_rad", "speed_noise_rad_s"):
            self.shared(name, [getattr(s, name) for s in sensings])
        for name in ("speed_range_rad_s", "torque_range_nm"):
            has = np.array([getattr(s, name) is not None for s in sensings])
            self.shared(
                f"{name}_lo", [getattr(s, name)[0] if getattr(s, name) is not None else -math.inf for s in sensings]
            )
            self.shared(
                f"{name}_hi", [getattr(s, name)[1] if getattr(s, name) is not None else math.inf for s in sensings]
            )
            if (has == has[0]).all():
                setattr(self, f"{name}_flag", bool(has[0]))
            else:
                self.states({f"{name}_flag": has})  # per member (and kept in step by take)
        self.state(delay=np.array([s.delay_samples for s in sensings], dtype=np.int64),
                   noise_q=np.array([s.angle_noise_rad > 0 for s in sensings]),
                   noise_w=np.array([s.speed_noise_rad_s > 0 for s in sensings]))
        self.state(rngs=np.array([python_random_state(s.seed) if s.noisy else None for s in sensings], dtype=object))
        self.any_noise = bool(self.noise_q.any() or self.noise_w.any())
        self.any_delay = bool((self.delay > 0).any())
        self.k = 0
        self._block_start = 0
        self._block: tuple[Arr, Arr] | None = None
        self.state(axis=2, hist_q=np.zeros((MAX_DELAY_SAMPLES + 1, 4, self.n)),
                   hist_w=np.zeros((MAX_DELAY_SAMPLES + 1, 4, self.n)),
                   hist_u=np.zeros((MAX_DELAY_SAMPLES + 1, 4, self.n)))
        # actuation delay: the torque applied is the one computed that many periods ago (zeros before)
        self.state(act_delay=np.array([s.actuation_delay_samples for s in sensings], dtype=np.int64))
        self.any_act_delay = bool((self.act_delay > 0).any())
        self.ka = 0

    def take(self, idx: Arr) -> None:
        if self._block is not None:
            bq, bw = self._block
            self._block = (bq[:, :, idx], bw[:, :, idx])
        super().take(idx)

    def _noise(self) -> tuple[Arr, Arr]:
        """(angle, speed) standard normals (4, N) of this period, from the members' own streams."""
        steps = max(1, min(BLOCK_MAX_STEPS, BLOCK_VALUES // (8 * self.n)))
        if self._block is None or self.k - self._block_start >= self._block[0].shape[0]:
            bq = np.zeros((steps, 4, self.n))
            bw = np.zeros((steps, 4, self.n))
            for j in range(self.n):
                nq, nw = bool(self.noise_q[j]), bool(self.noise_w[j])
                per = 4 * (nq + nw)
                if per:
                    g = gauss_stream(self.rngs[j], steps * per).reshape(steps, per)
                    if nq:
                        bq[:, :, j] = g[:, 0:4]
                    if nw:
                        bw[:, :, j] = g[:, 4 * nq:4 * nq + 4]
            self._block, self._block_start = (bq, bw), self.k
        i = self.k - self._block_start
        return self._block[0][i], self._block[1][i]

    def measure(self, q: Arr, w: Arr) -> tuple[Arr, Arr]:
        """What the encoders report this period (4, N), delayed by each member's delay_samples."""
        if self.any_noise:
            gq, gw = self._noise()
            # random.gauss(0, sigma) = 0.0 + z * sigma, added to the true value
            q = np.where(self.noise_q, q + (0.0 + gq * self.angle_noise_rad), q)
            w = np.where(self.noise_w, w + (0.0 + gw * self.speed_noise_rad_s), w)
        qm = _quantise(q, self.angle_lsb_rad, None, None, False)
        wm = _quantise(w, self.speed_lsb_rad_s, self.speed_range_rad_s_lo, self.speed_range_rad_s_hi,
                       self.speed_range_rad_s_flag)
        k = self.k
        self.k += 1
        if not self.any_delay:
            return qm, wm
        slot = k % (MAX_DELAY_SAMPLES + 1)
        self.hist_q[slot] = qm
        self.hist_w[slot] = wm
        # until the line is full the controller keeps seeing the first sample: m[max(k - d, 0)]
        src = np.maximum(k - self.delay, 0) % (MAX_DELAY_SAMPLES + 1)
        cols = np.arange(self.n)
        return self.hist_q[src, :, cols].T, self.hist_w[src, :, cols].T

    def actuate(self, u: Arr) -> Arr:
        """The torque the drivers receive (the wire's LSB and range), actuation_delay_samples late."""
        out = _quantise(
            u, self.torque_lsb_nm, self.torque_range_nm_lo, self.torque_range_nm_hi, self.torque_range_nm_flag
        )
        if not self.any_act_delay:
            return out
        k = self.ka
        self.ka += 1
        slot = k % (MAX_DELAY_SAMPLES + 1)
        self.hist_u[slot] = out
        # SensorChain: a line pre-filled with d zero commands; out_k is applied at period k + d
        src = (k - self.act_delay) % (MAX_DELAY_SAMPLES + 1)
        cols = np.arange(self.n)
        late = self.hist_u[src, :, cols].T
        return np.where(self.act_delay == 0, out, np.where(k >= self.act_delay, late, 0.0))
