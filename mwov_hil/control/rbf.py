"""Gaussian radial basis layer, eq (16): h_j(x) = exp(-|x - c_j|^2 / (2 b_j^2)).

The 1 kHz hot path allocates no arrays and makes two numpy calls. |x - c|^2 is expanded as
|x|^2 - 2 x.c + |c|^2 and the scale -1/(2 b^2) is folded into the centre matrix, so for an augmented
input row [x, 1, |x|^2] one matrix product gives the exponent of every centre for every wheel:
    h = exp([x, 1, |x|^2] @ K),   K = [[-2 c^T], [|c|^2], [1]] * (-1 / (2 b^2))
With `bias=True` an extra all-zero column of K yields exp(0) = 1: a constant bias unit for free.
"""

from __future__ import annotations

import numpy as np

import mwov_hil.libm as libm


class RBFLayer:
    def __init__(self, centres: np.ndarray, width: float | np.ndarray, rows: int, bias: bool = False) -> None:
        c = np.asarray(centres, dtype=float)  # (p, n): p centres in an n-dimensional input space
        if c.ndim != 2:
            raise ValueError("centres must be a (p, n) array")
        b = np.broadcast_to(np.asarray(width, dtype=float), (c.shape[0],))
        if np.any(b <= 0):
            raise ValueError("RBF widths must be > 0")
        self.c = c
        self.p, self.n = c.shape
        scale = -1.0 / (2.0 * b * b)
        k = np.vstack([-2.0 * c.T, np.sum(c * c, axis=1)[None, :], np.ones((1, self.p))]) * scale[None, :]
        if bias:
            k = np.hstack([k, np.zeros((self.n + 2, 1))])
        self.k = np.ascontiguousarray(k)  # (n + 2, p [+1])
        self.width = self.k.shape[1]  # number of outputs per row, bias included
        self.xa = np.zeros((rows, self.n + 2))  # augmented inputs [x, 1, |x|^2]
        self.xa[:, self.n] = 1.0
        self.h = np.zeros((rows, self.width))
        # libm's exp decided (and, where numpy's is not libm's, its loop compiled or loaded) now, not in the
        # first 1 ms cycle of a HIL run on the Python reference (a compile there stops the drivers)
        libm.exp(np.zeros(1))

    def set_row(self, i: int, x: "list[float]") -> None:
        """Convenience (not hot path): write input row i."""
        self.xa[i, : self.n] = x
        self.xa[i, self.n + 1] = float(np.dot(x, x))

    def evaluate(self) -> np.ndarray:
        """h for the inputs currently in `self.xa`. Returns `self.h` (rows x width)."""
        np.matmul(self.xa, self.k, out=self.h)
        # Rounding can make a distance slightly negative (h a hair above 1): harmless, so no clamp.
        libm.exp(self.h, out=self.h)  # (libm's exp, as the compiled kernels': numpy's differs on AVX-512)
        return self.h
