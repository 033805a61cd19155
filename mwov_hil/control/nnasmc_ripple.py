"""Ripple-NNASMC: SMC + ESO (smc_eso.py) plus a network that learns each wheel's angle-indexed torque
(roller hand-over ripple) and its Coulomb friction, and feeds them forward.

Why. A torque that is a fixed map of the wheel angle is, at speed, a fast disturbance: 12 roller
hand-overs per revolution at 5 rad/s is 60 rad/s, close to the observer bandwidth (omega_o = 100), so
the ESO sees it late and small. It is the same map at every roller, so it can be *learned* and
cancelled without lag: ODrive's anticogging calibration does this offline with a table indexed by the
encoder position. This controller learns such a table online, on top of the ESO.

Model per wheel, in torque (eq 5: M0 q'' + D_w0 q' = u - tau_f(q, q') + E):

    tau^_i = P_i(per_rev q_i) + c_i tanh(q_d,i' / v_c)

- P_i: a periodic lattice of `n_knots` triangular basis functions (linear B-splines; Brown & Harris,
  "Neurofuzzy adaptive modelling and control", 1994) around the roller phase theta = per_rev q (the
  roller count is the wheel's design, counted, not fitted). Any bump shape is representable up to the
  resolution (24 knots: the L2 fit of a sine has ~0.1 % error). Zero mean by construction (a bias is the
  observer's job; the mean is carried as a running sum, O(1) per step). Two basis functions are
  non-zero at any angle, so a step costs the same for any resolution.
- c_i tanh(q_d'/v_c): Coulomb friction, on the *reference* speed: without the measurement's noise at a
  reversal, and the wheel follows its reference closely.
The network works in torque, not acceleration: M0^-1 couples the wheels, so in acceleration wheel i's
ripple would depend on every wheel's angle; in torque it is a map of wheel i's own angle.

The command adds the network's torque to smc-eso's and the observer's known input excludes it (the
network cancels what it models), so the observer estimates only what is left:

    s = (q_d' - q'^) + Lambda (q_d - q)                                                (8)
    a = k1 s + k2 sat(s/phi) + Lambda (q_d' - q'^) + q_d'' - d^                        (13) + ESO
    u = M0 a + D_w0 q' + tau^                                                          (14), f^ as torque

The teacher. The observer's d^ is a filtered, lagged copy of what the network misses: learning from it
learns a phase-shifted map (and nnasmc-eso does). The network learns instead from the torque the model
left unexplained over the last period, from the measured speeds,

    e_k = -M0 ((q'_k - q'_{k-1}) / dt - a_{k-1})   (= tau_f - tau^ - M0 d over the last period),

which has no lag: the basis is the one evaluated at the middle of that period, where tau^_{k-1} was
applied. Its noise is M0 times the speed LSB over dt. Its slow part (the paper's 20 sin t, the
mismatch plant's inertia error) is removed by a second-order high-pass at `learn_hp_rad_s`,
HP(s) = s^2 / (s + w_c)^2 (two first-order sections).

Update law (gradient on HP[e]; Ioannou & Sun, "Robust adaptive control", 1996, sec. 4.3 and 8.5):

    P_j' = gamma   h_j(theta) HP[e]     only while per_rev |q'| >= learn_rad_s (excitation), |P_j| <= w_max
    c'   = gamma_c HP[h_c]    HP[e]     h_c = tanh(q_d'/v_c), |c| <= c_max

Stability argument. For c the filtered regressor makes HP[e] = HP[h_c] (c - c^) + HP[rest] exactly (c
is constant, so HP commutes with it): the standard gradient law, V = (c - c^)^2 / (2 gamma_c)
non-increasing up to the HP[rest] term; the projection (clip to |c| <= c_max, a convex set holding the
true value) keeps c^ bounded whatever the rest does. For the lattice the regressor is not filtered
(that would cost two filter states per knot): at a harmonic k of the roller phase the regressor turns
at w = k per_rev |q'|, where the high-pass adds a phase lead of 2 atan(w_c / w); the excitation gate
(learn only while the roller phase turns at per_rev |q'| >= learn_rad_s, 15 rad/s by default, 1.5
w_c with w_c = 10) keeps that lead below 67 deg for every harmonic, where the update is a descent
direction. The box projection |P_j| <= w_max bounds the weights whatever the residual holds (sec. 8.5.2). Per step,
gamma dt (h_j^2 + h_{j+1}^2) <= gamma dt < 1 bounds the discrete update, which sees its effect one period later.

While `frozen` (a hold, an operator stop), nothing learned or integrated changes: weights, Coulomb
coefficients, filter states, and the observer's disturbance states; the observer's speed follows the
measurement so that nothing jumps on resume. The network's torque is still fed forward.
`f_hat` reports the network's torque tau^ (N m). Defaults (docs/paper-notes.md, "Learning what the
observer cannot", with the runs that chose them): the smc-eso law with k1 = 50, Lambda = 40 and
omega_o = 200 underneath (on the S-curve the position error left is the inner loop's lag behind the
outer loop's command, not friction: k1 = 30, Lambda = 20 sat at 1.33x the floor with or without
friction), gamma = 40, gamma_c = 40, high-pass 10 rad/s with its gate at 15 rad/s (so that slow
wheels learn too: with 20 / 30 rad/s the slowest wheel of ripple-circle never reached the gate),
24 knots per roller period. Why gamma = 40 and k1 = 50 (were 75 and 60): the chattering they add.
The lattice is a fast integrator of whatever its teacher holds at the knots it stands on, and the
teacher holds 1 / (1 + (w_c / w)^2) of every slow torque, the paper's 20 sin t included (1 %, 0.2 N m,
at w = 1 rad/s), so on a run with no ripple at all the map becomes a record of that leak along the
angle, swept at the wheel's speed; its per-step torque change grows as sqrt(gamma) (measured: 0.0026
-> 0.0018 N m from gamma 75 to 40). The law adds M0 (k1 Lambda) times the angle's LSB and (k1 + Lambda)
times the speed estimate's noise. Both are held so that on the paper's runs the command's rate stays
within 5 % of dob's.
"""

from __future__ import annotations

import math

from mwov_hil.control.base import Vec4, torque4
from mwov_hil.control.eso import applied_accel
from mwov_hil.control.phase_lattice import PhaseLatticeSMCESO
from mwov_hil.model.params import VehicleParams


class RippleNNASMC(PhaseLatticeSMCESO):
    name = "nnasmc-ripple"

    def __init__(
        self,
        nominal: VehicleParams,
        dt: float,
        inertia_form: str = "derived",
        k1: float = 50.0,
        k2: float = 2.0,
        lam: float = 40.0,
        boundary: float = 0.5,
        omega_o: float = 200.0,
        n_ext: int = 2,
        observer_speed: bool = True,
        predict: bool = True,
        gamma: float = 40.0,
        n_knots: int = 24,
        per_rev: int = 12,
        w_max: float = 20.0,
        learn_rad_s: float = 15.0,
        learn_hp_rad_s: float = 10.0,
        gamma_c: float = 40.0,
        coulomb_speed: float = 0.05,
        c_max: float = 20.0,
    ) -> None:
        super().__init__(nominal, dt, inertia_form, k1, k2, lam, boundary, omega_o, n_ext, observer_speed, predict)
        if not (isinstance(n_knots, int) and n_knots >= 3):
            raise ValueError(f"need an integer n_knots >= 3, got {n_knots!r}")
        if not (gamma >= 0 and gamma_c >= 0 and w_max > 0 and c_max >= 0 and learn_rad_s >= 0
                and learn_hp_rad_s > 0 and coulomb_speed > 0):
            raise ValueError(
                "need gamma, gamma_c, c_max, learn_rad_s >= 0 and w_max, learn_hp_rad_s, coulomb_speed > 0"
            )
        if not gamma * self.dt < 1.0:
            raise ValueError(f"gamma * dt must be < 1 (the discrete update's bound), got {gamma * self.dt:g}")
        self.gamma, self.gamma_c = float(gamma), float(gamma_c)
        self.w_max, self.c_max = float(w_max), float(c_max)
        self.n_knots = n_knots
        self.inv_vc = 1.0 / float(coulomb_speed)
        self._scale = self._setup_phase(per_rev, n_knots, learn_hp_rad_s)
        self.learn_rad_s = float(learn_rad_s)
        self.learn_speed = self.learn_rad_s / per_rev  # the wheel speed at which the roller phase turns that fast
        self._init_network()

    def _init_network(self) -> None:
        n = self.n_knots
        self.wq = [[0.0] * n for _ in range(4)]  # lattice weights (rad/s^2), wheel i, knot j
        self.wsum = [0.0] * 4  # sum of each wheel's weights (the map is wq - wsum / n)
        self.c = [0.0] * 4  # Coulomb coefficients (rad/s^2)
        self.hc = [0.0] * 4  # the Coulomb feature applied last period
        self.basis = [(0, 0.0) for _ in range(4)]  # per wheel, last period's (knot, weight of the next knot)
        self.y_prev: list[float] | None = None  # measured speeds of the last period
        self._f = [0.0] * 4  # the network's acceleration in the last period's command
        # high-pass states (two first-order sections): teacher r and Coulomb regressor h_c
        self.r1, self.r2, self.c1, self.c2 = [0.0] * 4, [0.0] * 4, [0.0] * 4, [0.0] * 4

    @property
    def w_norm(self) -> float:
        n = self.n_knots
        tot = 0.0
        for i in range(4):
            m = self.wsum[i] / n
            tot += sum((v - m) ** 2 for v in self.wq[i]) + self.c[i] ** 2
        return math.sqrt(tot)

    def angle_map(self, i: int, angles: "list[float]") -> list[float]:
        """The learned angle map P_i (rad/s^2) at the given wheel angles (for figures and tests)."""
        n, sc, w = self.n_knots, self._scale, self.wq[i]
        m = self.wsum[i] / n
        out = []
        for a in angles:
            y = a * sc
            fl = math.floor(y)
            al = y - fl
            j = int(fl) % n
            out.append((1.0 - al) * w[j] + al * w[(j + 1) % n] - m)
        return out

    def step_finite(self, q: Vec4, qdot: Vec4, q_d: Vec4, qd_dot: Vec4, qd_ddot: Vec4) -> list[float]:
        A = self._a
        eso = self.eso
        frozen = self.frozen
        fused = eso.n_ext == 2 and eso.started and self.fused and not frozen
        if frozen:
            w, d = self.held(qdot)
        elif not fused:
            # the network's torque cancels the friction it models, so the observer's known input is
            # the acceleration of the rest of the command, a (eso.py)
            w, d = self.observe(qdot, A)
        n = self.n_knots
        WQ, WS, C, HC, B = self.wq, self.wsum, self.c, self.hc, self.basis
        yp = self.y_prev
        learn = yp is not None and not frozen
        if learn:
            assert yp is not None
            # the torque the network still owes, over the last period: e = -M0 (q'' - a) (eq 5)
            inv_dt = 1.0 / self.dt
            b0 = (qdot[0] - yp[0]) * inv_dt - A[0]
            b1 = (qdot[1] - yp[1]) * inv_dt - A[1]
            b2 = (qdot[2] - yp[2]) * inv_dt - A[2]
            b3 = (qdot[3] - yp[3]) * inv_dt - A[3]
            m = self._m0_flat
            rt = (m[0] * b0 + m[1] * b1 + m[2] * b2 + m[3] * b3, m[4] * b0 + m[5] * b1 + m[6] * b2 + m[7] * b3,
                  m[8] * b0 + m[9] * b1 + m[10] * b2 + m[11] * b3, m[12] * b0 + m[13] * b1 + m[14] * b2 + m[15] * b3)
            ha, hb = self._hp_a, 1.0 - self._hp_a
            kq, kc = self.dt * self.gamma, self.dt * self.gamma_c
            wmax, cmax, vmin = self.w_max, self.c_max, self.learn_speed
            R1, R2, C1, C2 = self.r1, self.r2, self.c1, self.c2
        sc, inv_n, inv_vc = self._scale, 1.0 / n, self.inv_vc
        h = 0.5 * self.dt
        lam, k1, k2, inv_phi = self.lam, self.k1, self.k2, self.inv_phi
        floor, tanh = math.floor, math.tanh
        if fused:
            # eso.update with n_ext = 2 inlined into this loop (the arithmetic of smc_eso.py's fused step)
            W, D, DD = eso.z
            edt, c2 = eso.dt, eso.c[2]
            g0, g1, g2 = eso.gain
            hp, use_hat = self.h_pred, self.observer_speed
        s = self.s
        a = [0.0, 0.0, 0.0, 0.0]
        f = [0.0, 0.0, 0.0, 0.0]
        for i in range(4):
            wq = WQ[i]
            if learn:
                # the teacher, high-passed (two first-order sections)
                r = -rt[i]
                l1 = ha * R1[i] + hb * r
                x1 = r - l1
                l2 = ha * R2[i] + hb * x1
                R1[i], R2[i] = l1, l2
                e = x1 - l2
                # the Coulomb feature of the last period, through the same high-pass
                hcv = HC[i]
                m1 = ha * C1[i] + hb * hcv
                y1 = hcv - m1
                m2 = ha * C2[i] + hb * y1
                C1[i], C2[i] = m1, m2
                v = C[i] + kc * (y1 - m2) * e
                C[i] = cmax if v > cmax else (-cmax if v < -cmax else v)
                if kq > 0.0 and (qdot[i] >= vmin or qdot[i] <= -vmin):
                    j, al = B[i]
                    jn = j + 1 if j + 1 < n else 0
                    g = kq * e
                    old = wq[j] + wq[jn]
                    v = wq[j] + g * (1.0 - al)
                    wq[j] = wmax if v > wmax else (-wmax if v < -wmax else v)
                    v = wq[jn] + g * al
                    wq[jn] = wmax if v > wmax else (-wmax if v < -wmax else v)
                    WS[i] += wq[j] + wq[jn] - old
            if fused:
                y = qdot[i]
                wp = W[i] + edt * (D[i] + A[i]) + c2 * DD[i]
                dp = D[i] + edt * DD[i]
                res = y - wp
                wh = wp + g0 * res
                dh = dp + g1 * res
                ddh = DD[i] + g2 * res
                W[i], D[i], DD[i] = wh, dh, ddh
                di = dh + hp * ddh if hp else dh
                de = qd_dot[i] - (wh if use_hat else y)
            else:
                di = d[i]
                de = qd_dot[i] - w[i]
            # the network for the coming period, at its middle: angle q + q' dt / 2
            th = (q[i] + h * qdot[i]) * sc
            fl = floor(th)
            al = th - fl
            j = int(fl) % n
            B[i] = (j, al)
            hcv = tanh(qd_dot[i] * inv_vc)
            HC[i] = hcv
            f[i] = (1.0 - al) * wq[j] + al * wq[j + 1 if j + 1 < n else 0] - WS[i] * inv_n + C[i] * hcv
            si = de + lam * (q_d[i] - q[i])
            s[i] = si
            zz = si * inv_phi
            sat = 1.0 if zz > 1.0 else (-1.0 if zz < -1.0 else zz)
            a[i] = k1 * si + k2 * sat + lam * de + qd_ddot[i] - di
        self.y_prev = [qdot[0], qdot[1], qdot[2], qdot[3]]
        self.f_hat = f
        u = torque4(self._m0_flat, a, self.d0, qdot)
        u = [u[0] + f[0], u[1] + f[1], u[2] + f[2], u[3] + f[3]]
        self._a = applied_accel(self._m0inv, a, u, self.torque_limit_nm)
        return u
