"""Inertia matrices (eq 5 vs the Lagrangian), RK4 plant accuracy, uncertainty profiles."""

import math

import numpy as np
import pytest

from mwov_hil.model import VehicleParams, derived_m, kinetic_energy, printed_m0, roller_null_mode
from mwov_hil.model.plant import Plant, PlantConfig
from mwov_hil.model.uncertainty import Disturbance, Uncertainty

P = VehicleParams()


def test_derived_m_is_symmetric_positive_definite():
    m = derived_m(P)
    np.testing.assert_allclose(m, m.T, atol=0)
    eig = np.linalg.eigvalsh(m)
    assert eig.min() > 0
    # the smallest eigenvalue is the roller null mode, which moves no body: only wheel inertia
    assert eig.min() == pytest.approx(P.wheel_inertia_kgm2, rel=1e-12)


def test_derived_m_gives_kinetic_energy_of_body_plus_wheels():
    m = derived_m(P)
    for w in np.random.default_rng(3).normal(scale=5.0, size=(100, 4)):
        assert 0.5 * w @ m @ w == pytest.approx(kinetic_energy(P, w), rel=1e-12)


def test_printed_m0_is_the_derived_matrix_under_another_wheel_numbering():
    mp, md = printed_m0(P), derived_m(P)
    assert not np.allclose(mp, md)
    # same diagonal, same spectrum...
    np.testing.assert_allclose(np.diag(mp), np.diag(md))
    np.testing.assert_allclose(np.linalg.eigvalsh(mp), np.linalg.eigvalsh(md), rtol=1e-12)
    # ...because printed = P M P^T for the wheel order (1, 4, 2, 3) of eq (1)
    perm = np.eye(4)[[0, 3, 1, 2]]
    np.testing.assert_allclose(perm @ md @ perm.T, mp, atol=1e-15)
    # with eq (1)'s numbering it gets the energy of the roller null mode wrong by +45 %
    n = roller_null_mode()
    ratio = (0.5 * n @ mp @ n) / kinetic_energy(P, n)
    assert ratio == pytest.approx(1.454, abs=0.001)


def _linear_exact(m, d, u, w0, t):
    """Exact solution of M w' = u - d w (no Coriolis) in the eigenbasis of the symmetric M."""
    lam, v = np.linalg.eigh(m)
    z0, zu = v.T @ w0, v.T @ u / d
    return v @ (zu + (z0 - zu) * np.exp(-d * t / lam))


def test_rk4_matches_exact_solution_and_converges_at_fourth_order():
    u = np.array([1.0, -0.5, 0.25, 2.0])
    w0 = np.array([3.0, -1.0, 0.5, 0.0])
    exact = _linear_exact(derived_m(P), P.wheel_friction_nms, u, w0, 1.0)
    errs = []
    for dt in (0.02, 0.01):
        pl = Plant(PlantConfig(coriolis=False))
        pl.state[4:8] = list(w0)
        for _ in range(int(round(1.0 / dt))):
            pl.step(u, dt)
        errs.append(np.abs(np.array(pl.qdot) - exact).max())
    assert errs[1] < 1e-8
    assert 14 < errs[0] / errs[1] < 19  # halving dt divides the error by ~2^4


def test_substeps_refine_the_same_step():
    u = [5.0, 1.0, -3.0, 2.0]
    a, b = Plant(PlantConfig()), Plant(PlantConfig(substeps=8))
    for _ in range(200):
        a.step(u, 0.01)
        b.step(u, 0.01)
    assert np.abs(np.array(a.qdot) - np.array(b.qdot)).max() < 1e-6


def test_coriolis_term_does_no_work():
    # no friction, no torque: the body-frame rotation term redistributes but conserves kinetic energy
    nominal = VehicleParams(wheel_friction_nms=0.0)
    pl = Plant(PlantConfig(nominal=nominal, coriolis=True))
    pl.state[4:8] = [4.0, -2.0, 6.0, 1.0]
    e0 = kinetic_energy(nominal, np.array(pl.qdot))
    w_before = np.array(pl.qdot)
    for _ in range(2000):
        pl.step([0.0] * 4, 1e-3)
    assert kinetic_energy(nominal, np.array(pl.qdot)) == pytest.approx(e0, rel=1e-9)
    assert np.abs(np.array(pl.qdot) - w_before).max() > 0.1  # and it does act


def test_torque_limit_and_nonfinite_commands():
    pl = Plant(PlantConfig(torque_limit_nm=5.0))
    assert pl.saturate([10.0, -10.0, float("nan"), 1.0]) == [5.0, -5.0, 0.0, 1.0]


def test_uncertainty_profiles_match_section_5():
    u1 = Uncertainty("case1")
    assert u1.delta(14.99) == 0.0 and u1.delta(17.01) == 0.0
    assert u1.delta(16.0) == pytest.approx(0.2 * math.sin(16.0))
    u2 = Uncertainty("case2")
    assert u2.delta(13.9) == 0.0 and u2.delta(18.1) == 0.0
    assert u2.delta(16.0) == pytest.approx(1 / math.sqrt(2 * math.pi) + 0.2 * math.sin(16.0))
    printed = Uncertainty("case2", gauss_form="printed")
    # as printed, the exponent is linear in t: delta jumps to 1.28 when the window opens at 14 s
    assert printed.delta(14.0) == pytest.approx(math.exp(1.0) / math.sqrt(2 * math.pi) + 0.2 * math.sin(14.0))
    assert printed.delta(14.0) > 1.2 > 4 * u2.delta(14.0)
    assert Disturbance(20.0).torque_nm(math.pi / 2) == pytest.approx(20.0)


def test_uncertainty_enters_as_documented():
    # delta scales M (and D): from rest, the same torque gives 1 / (1 + delta) times the acceleration
    u = [2.0, 2.0, 2.0, 2.0]
    base = Plant(PlantConfig(coriolis=False))
    unc = Plant(PlantConfig(coriolis=False, uncertainty=Uncertainty("case1", scale=5.0)))
    base.reset(t0=16.0)
    unc.reset(t0=16.0)
    base.step(u, 1e-6)
    unc.step(u, 1e-6)
    delta = 5.0 * 0.2 * math.sin(16.0)
    assert unc.qdot[0] / base.qdot[0] == pytest.approx(1.0 / (1.0 + delta), rel=1e-5)


def test_mismatch_plant_scales_inertia_and_friction():
    cfg = PlantConfig(kind="mismatch")
    tp = cfg.true_params
    assert tp.mass_kg == pytest.approx(1.3 * P.mass_kg)
    assert tp.wheel_inertia_kgm2 == pytest.approx(1.3 * P.wheel_inertia_kgm2)
    assert tp.wheel_friction_nms == pytest.approx(2 * P.wheel_friction_nms)
