"""Inertia matrices of eq (3)-(5): the paper's printed M0 and the one derived from the Lagrangian.

Derivation (docs/paper-notes.md has it in full). With the rollers massless (Assumption 5) and the
body velocity given by eq (2), v = J2 q', the kinetic energy of body plus wheels is

    T = 1/2 m (vx^2 + vy^2) + 1/2 I_z vw^2 + 1/2 I_w sum(q_i'^2) = 1/2 q'^T M q'
    M = J2^T diag(m, m, I_z) J2 + I_w I_4

which, with A = m R^2 / 8 and J = I_z R^2 / (16 (W+L)^2), is

    [[A+J+Iw,  J,     A-J,   -J    ],
     [ J,     A+J+Iw, -J,    A-J   ],
     [ A-J,   -J,     A+J+Iw, J    ],
     [-J,      A-J,   J,     A+J+Iw]]

The printed M0 has the same diagonal but puts A-B on the (1,4)/(2,3) pairs and flips the sign of
every J term: it belongs to a different wheel numbering than eq (1). B is never defined in the paper;
we read B = J.
"""

from __future__ import annotations

import numpy as np

from mwov_hil.model.kinematics import forward_kinematics_matrix
from mwov_hil.model.params import VehicleParams

INERTIA_FORMS = ("derived", "printed")


def _a_j(p: VehicleParams) -> tuple[float, float]:
    a = p.mass_kg * p.wheel_radius_m**2 / 8.0
    j = p.body_inertia_kgm2 * p.wheel_radius_m**2 / (16.0 * p.lw_m**2)
    return a, j


def printed_m0(p: VehicleParams) -> np.ndarray:
    """M0 exactly as printed under eq (5), with the undefined B read as J."""
    a, b = _a_j(p)
    d = a + b + p.wheel_inertia_kgm2
    return np.array(
        [
            [d, -b, b, a - b],
            [-b, d, a - b, b],
            [b, a - b, d, -b],
            [a - b, b, -b, d],
        ]
    )


def derived_m(p: VehicleParams) -> np.ndarray:
    """M from the Lagrangian of the body plus wheels, consistent with eq (1)/(2)."""
    j2 = forward_kinematics_matrix(p)
    body = np.diag([p.mass_kg, p.mass_kg, p.body_inertia_kgm2])
    return j2.T @ body @ j2 + p.wheel_inertia_kgm2 * np.eye(4)


def inertia_matrix(p: VehicleParams, form: str) -> np.ndarray:
    if form == "derived":
        return derived_m(p)
    if form == "printed":
        return printed_m0(p)
    raise ValueError(f"unknown inertia form {form!r}; choose one of {', '.join(INERTIA_FORMS)}")


def kinetic_energy(p: VehicleParams, omega: np.ndarray) -> float:
    """Kinetic energy (J) of body plus wheels for wheel speeds omega, computed from first principles."""
    v = forward_kinematics_matrix(p) @ np.asarray(omega, dtype=float)
    body = 0.5 * p.mass_kg * (v[0] ** 2 + v[1] ** 2) + 0.5 * p.body_inertia_kgm2 * v[2] ** 2
    return float(body + 0.5 * p.wheel_inertia_kgm2 * float(np.dot(omega, omega)))
