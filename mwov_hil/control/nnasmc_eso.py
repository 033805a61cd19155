"""ESO-NNASMC: the paper's adaptive-network idea where it can work. SMC + ESO (smc_eso.py) handles
whatever varies in *time*; a network learns what depends on the wheel's *state*, and feeds it forward
before the observer has to notice it.

Why this split. On the paper's cases the uncertainty is tau_d = 20 sin t, a function of time: no
approximator of the state can represent it, and the robust NNASMC reached it only by acting as an
adaptive integrator (its bias unit). An ESO is the better integrator. What an observer cannot do is
anticipate: it sees a disturbance only after the disturbance has moved the wheel, through a filter
of bandwidth omega_o that also passes sensor noise. A disturbance that is a fixed function of the
state (Coulomb friction against the wheel speed, the roller ripple against the wheel angle:
model/uncertainty.py WheelFriction) repeats whenever the state does; a network can learn it and
cancel it without the observer's lag.

Model per wheel (eso.py): q_i'' = a_i + f_i(x_i) + d_i(t), f^_i = W_i^T h(x_i) the network's part, d_i
the rest, which the observer estimates (its known input is a_i + f^_i). The network learns from the
observer's estimate d^_i of what is left, high-passed (two first-order sections at `learn_hp_rad_s`)
so that what varies as slowly as tau_d stays the observer's job and is not smeared over the state:

    W_i' = gamma h(x_i) HP[d^_i],  each weight clipped to |w| <= w_max                (cf. eq 21)
    s    = (q_d' - q'^) + Lambda (q_d - q)                                            (8)
    a    = k1 s + k2 sat(s/phi) + Lambda (q_d' - q'^) + q_d'' - d^ - f^               (14), f^ split
    u    = M0 a + D_w0 q'

The network: per wheel, two one-dimensional lattices of triangular basis functions (first-order
B-splines, the lattice networks of Brown & Harris, "Neurofuzzy adaptive modelling and control",
1994), additive, no bias unit (a bias would learn the time-varying part and fight the observer):
- `n_speed` knots on v = tanh(q_i' / speed_scale) over [-1, 1];
- `n_phase` knots around the roller phase theta = per_rev q_i (periodic; the roller count is the
  wheel's design, not a fitted number).
Exactly two basis functions of each lattice are non-zero and they sum to 1, so the network is active
by construction, f^ is bounded by 2 w_max, and a step costs a few operations per wheel instead of
an exponential per centre (Gaussian RBFs as in eq 16 cost 38 us per step here, over the 15 us budget).
Weights live in plain lists `ws[i][j]`, `wp[i][j]` (wheel i, knot j).
Defaults are the gains the grid of bench/tune_controllers.py chose (criterion in docs/paper-notes.md).
On the paper's cases that grid turns the network OFF (gamma = 0): they hold nothing state-dependent to
learn, and learning their time-varying residual costs accuracy and chattering. With gamma = 0 this
controller is smc-eso bit for bit. Set gamma (e.g. `[controller.nnasmc-eso] gamma = 5`) where the
robot has state-dependent friction; docs/paper-notes.md shows what it buys there (gen-friction).
"""

from __future__ import annotations

import math

from mwov_hil.control.base import Vec4, torque4
from mwov_hil.control.eso import applied_accel
from mwov_hil.control.phase_lattice import PhaseLatticeSMCESO
from mwov_hil.model.params import VehicleParams


class ESONNASMC(PhaseLatticeSMCESO):
    name = "nnasmc-eso"

    def __init__(
        self,
        nominal: VehicleParams,
        dt: float,
        inertia_form: str = "derived",
        k1: float = 20.0,
        k2: float = 2.0,
        lam: float = 20.0,
        boundary: float = 0.5,
        omega_o: float = 100.0,
        n_ext: int = 2,
        observer_speed: bool = True,
        predict: bool = True,
        gamma: float = 0.0,
        w_max: float = 200.0,
        n_speed: int = 9,
        speed_scale: float = 10.0,
        n_phase: int = 8,
        per_rev: int = 8,
        learn_hp_rad_s: float = 10.0,
    ) -> None:
        super().__init__(nominal, dt, inertia_form, k1, k2, lam, boundary, omega_o, n_ext, observer_speed, predict)
        if not (isinstance(n_speed, int) and n_speed >= 2 and isinstance(n_phase, int) and n_phase >= 2):
            raise ValueError(f"need integer n_speed >= 2 and n_phase >= 2, got {n_speed!r}, {n_phase!r}")
        if not (gamma >= 0 and w_max > 0 and speed_scale > 0 and learn_hp_rad_s >= 0):
            raise ValueError("need gamma >= 0, w_max > 0, speed_scale > 0, learn_hp_rad_s >= 0")
        self.gamma, self.w_max = float(gamma), float(w_max)
        self.inv_speed = 1.0 / float(speed_scale)
        self.n_speed, self.n_phase = n_speed, n_phase
        self._half_span = 0.5 * (n_speed - 1)  # v in [-1, 1] -> lattice coordinate in [0, n_speed - 1]
        self._phase_scale = self._setup_phase(per_rev, n_phase, learn_hp_rad_s)
        self._init_network()

    def _init_network(self) -> None:
        self.ws = [[0.0] * self.n_speed for _ in range(4)]
        self.wp = [[0.0] * self.n_phase for _ in range(4)]
        self.lp1 = [0.0] * 4  # high-pass sections of the learning signal
        self.lp2 = [0.0] * 4
        self.basis = [(0, 1.0, 0, 1.0)] * 4  # per wheel: (speed knot, its weight, phase knot, its weight)
        self._f = [0.0] * 4  # the network's acceleration in the last period's command

    @property
    def w_norm(self) -> float:
        return math.sqrt(sum(v * v for row in self.ws + self.wp for v in row))

    def step_finite(self, q: Vec4, qdot: Vec4, q_d: Vec4, qd_dot: Vec4, qd_ddot: Vec4) -> list[float]:
        A, F = self._a, self._f
        # the observer's model includes the network: its known input is a + f^
        eso = self.eso
        frozen = self.frozen
        w: Vec4
        if frozen:  # base.py: weights, learning filter and disturbance estimate hold; speed follows the wheel
            w, d = self.held(qdot)
        elif eso.n_ext == 2 and eso.started and self.fused:
            # eso.update with n_ext = 2, inlined (same arithmetic, same order: bit-identical)
            W, D, DD = eso.z
            dt, c2 = eso.dt, eso.c[2]
            g0, g1, g2 = eso.gain
            hp = self.h_pred
            d = [0.0, 0.0, 0.0, 0.0]
            for i in range(4):
                wp_ = W[i] + dt * (D[i] + (A[i] + F[i])) + c2 * DD[i]
                dp = D[i] + dt * DD[i]
                r = qdot[i] - wp_
                W[i] = wp_ + g0 * r
                dh = dp + g1 * r
                ddh = DD[i] + g2 * r
                D[i], DD[i] = dh, ddh
                d[i] = dh + hp * ddh if hp else dh
            w = W if self.observer_speed else qdot
        else:
            w, d = self.observe(qdot, [A[0] + F[0], A[1] + F[1], A[2] + F[2], A[3] + F[3]])
        lam, k1, k2, inv_phi = self.lam, self.k1, self.k2, self.inv_phi
        k = self.dt * self.gamma
        learn = k > 0.0 and not frozen
        al, bl = self._hp_a, 1.0 - self._hp_a
        wmax = self.w_max
        tanh, floor = math.tanh, math.floor
        inv_s, half, nsp1, ph_scale, nph = (
            self.inv_speed,
            self._half_span,
            self.n_speed - 2,
            self._phase_scale,
            self.n_phase,
        )
        WS, WP, L1, L2 = self.ws, self.wp, self.lp1, self.lp2
        s = self.s
        a = [0.0, 0.0, 0.0, 0.0]
        f = [0.0, 0.0, 0.0, 0.0]
        basis: list[tuple[int, float, int, float]] = []
        for i in range(4):
            # basis: two knots of the speed lattice, two of the (periodic) roller-phase lattice
            x = (tanh(qdot[i] * inv_s) + 1.0) * half
            j = int(x)
            if j > nsp1:
                j = nsp1
            al_s = x - j
            y = q[i] * ph_scale
            fl = floor(y)
            be = y - fl
            jp = int(fl) % nph
            jq = jp + 1 if jp + 1 < nph else 0
            ws, wp = WS[i], WP[i]
            fi = (1.0 - al_s) * ws[j] + al_s * ws[j + 1] + (1.0 - be) * wp[jp] + be * wp[jq]
            f[i] = fi
            basis.append((j, al_s, jp, be))
            if learn:
                # W += dt gamma h HP[d^]: learn what the observer still sees, minus its slow part
                di = d[i]
                l1 = al * L1[i] + bl * di
                x1 = di - l1
                l2 = al * L2[i] + bl * x1
                L1[i], L2[i] = l1, l2
                e = k * (x1 - l2)
                v = ws[j] + e * (1.0 - al_s)
                ws[j] = wmax if v > wmax else (-wmax if v < -wmax else v)
                v = ws[j + 1] + e * al_s
                ws[j + 1] = wmax if v > wmax else (-wmax if v < -wmax else v)
                v = wp[jp] + e * (1.0 - be)
                wp[jp] = wmax if v > wmax else (-wmax if v < -wmax else v)
                v = wp[jq] + e * be
                wp[jq] = wmax if v > wmax else (-wmax if v < -wmax else v)
            de = qd_dot[i] - w[i]
            si = de + lam * (q_d[i] - q[i])
            s[i] = si
            z = si * inv_phi
            sat = 1.0 if z > 1.0 else (-1.0 if z < -1.0 else z)
            a[i] = k1 * si + k2 * sat + lam * de + qd_ddot[i] - d[i] - fi
        self.basis = basis
        self.f_hat = f
        u = torque4(self._m0_flat, a, self.d0, qdot)
        if frozen:  # the owner sends zero torque: the observer's known input of the next step is that
            self._f = [0.0, 0.0, 0.0, 0.0]
            self._a = self.idle_accel(qdot)
        else:
            self._f = f
            self._a = applied_accel(self._m0inv, a, u, self.torque_limit_nm)
        return u
