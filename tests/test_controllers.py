"""Controllers: equations, guards, and closed-loop behaviour on every scenario."""

import math

import numpy as np
import pytest

from mwov_hil.control import CONTROLLERS, make_inner
from mwov_hil.control.guard import TorqueGuard
from mwov_hil.control.nnasmc import NNASMC
from mwov_hil.control.nnasmc_robust import RobustNNASMC
from mwov_hil.control.rbf import RBFLayer
from mwov_hil.control.smc import SMC
from mwov_hil.model import VehicleParams, derived_m
from mwov_hil.scenarios import BUILTIN
from sim_cache import run

P = VehicleParams()
DT = 1e-3


def test_rbf_layer_equals_eq16():
    rng = np.random.default_rng(4)
    c = rng.normal(size=(7, 4))
    layer = RBFLayer(c, 1.7, rows=3)
    x = rng.normal(size=(3, 4))
    for i in range(3):
        layer.set_row(i, list(x[i]))
    h = layer.evaluate()
    direct = np.exp(-((x[:, None, :] - c[None, :, :]) ** 2).sum(-1) / (2 * 1.7**2))
    np.testing.assert_allclose(h, direct, rtol=1e-12, atol=1e-15)


def test_smc_is_eq13():
    smc = SMC(P, DT, switching="sgn")
    q, w = [0.1, -0.2, 0.3, 0.0], [1.0, 2.0, -1.0, 0.5]
    qd, wd, ad = [0.2, -0.1, 0.2, 0.1], [1.5, 1.0, -1.0, 0.0], [3.0, 0.0, -2.0, 1.0]
    u = np.array(smc.update(q, w, qd, wd, ad))
    e, de = np.subtract(qd, q), np.subtract(wd, w)
    s = de + 15 * e
    expect = derived_m(P) @ (15 * s + 10 * np.sign(s) + 15 * de + np.array(ad)) + 0.4 * np.array(w)
    np.testing.assert_allclose(u, expect, rtol=1e-12)


def test_paper_nnasmc_with_inactive_network_is_smc_without_feedforward():
    """Far from the centres h = 0, so eq (14) with f^ = W^T h reduces to M0 (k1 s + k2 sgn s)."""
    nn = NNASMC(P, DT)
    q = [200.0, -180.0, 210.0, -190.0]  # wheel angles after ~35 s of driving: far outside [-1.5, 1.5]
    w, qd, wd, ad = [5.0, -5.0, 5.0, -5.0], [200.1, -180.1, 210.0, -189.9], [5.2, -4.9, 5.0, -5.0], [9.0, 1.0, 2.0, 3.0]
    for _ in range(3):
        u = np.array(nn.update(q, w, qd, wd, ad))
    assert not nn.nn_active and nn.w_norm < 1e-30
    s = np.subtract(wd, w) + 15 * np.subtract(qd, q)
    np.testing.assert_allclose(u, derived_m(P) @ (15 * s + 10 * np.sign(s)), rtol=1e-12)


def test_paper_nnasmc_learns_by_eq21_when_active():
    nn = NNASMC(P, DT, gamma=10.0)
    z = [0.0] * 4
    nn.update(z, z, [0.01] * 4, z, z)  # s = 0.15 on every wheel, x_in near the centres
    h = nn.rbf.h.copy()
    nn.update(z, z, [0.01] * 4, z, z)
    assert nn.nn_active
    # after the first step W = dt * gamma * h * s (explicit Euler of eq 21)
    np.testing.assert_allclose(nn.w, 2 * DT * 10.0 * h * 0.15, rtol=1e-6)


def test_robust_weights_stay_bounded_under_persistent_excitation():
    ctl = RobustNNASMC(P, DT, w_max=50.0)
    z = [0.0] * 4
    for k in range(5000):
        ctl.update(z, [3.0 * math.sin(k * 1e-3)] * 4, [10.0] * 4, [30.0] * 4, z)  # |s| ~ 180 for 5 s
    norms = np.linalg.norm(ctl.w, axis=1)
    assert norms.max() <= 50.0 + 1e-9
    assert norms.min() > 49.0  # it did hit the bound: the projection is what kept it there


def test_robust_network_is_always_active_by_construction():
    # bounded inputs in [-1, 1]^2 and a 3x3 grid of width 0.5: every point is within 0.71 of a centre
    ctl = RobustNNASMC(P, DT)
    rng = np.random.default_rng(5)
    for _ in range(200):
        ctl.update(list(rng.normal(size=4) * 100), list(rng.normal(size=4) * 100), list(rng.normal(size=4) * 100),
                   list(rng.normal(size=4) * 100), [0.0] * 4)
        assert ctl.nn_active
        assert ctl.rbf.h[:, :-1].max() >= math.exp(-0.5 / (2 * 0.25)) - 1e-12


def test_guard_clamps_and_zeroes_nonfinite():
    g = TorqueGuard(10.0)
    assert g.apply([12.0, -15.0, 3.0, 0.0]) == ([10.0, -10.0, 3.0, 0.0], True)
    assert g.apply([1.0, float("nan"), 2.0, 3.0]) == ([0.0, 0.0, 0.0, 0.0], False)
    assert g.apply([1.0, 2.0, float("inf"), 3.0])[0] == [0.0] * 4
    assert g.saturated == 2 and g.nonfinite == 2


def test_stack_survives_nan_measurements_and_recovers():
    from mwov_hil.scenarios import load_scenario
    from mwov_hil.scenarios.build import build_stack

    stack = build_stack(load_scenario("case2"), "nnasmc-robust")
    stack.step(0.0, [0.0] * 4, [0.0] * 4)
    u = stack.step(0.001, [float("nan")] * 4, [0.0] * 4)
    assert u == [0.0] * 4 and stack.faults == 1
    assert all(math.isfinite(v) for v in stack.inner.w.ravel()) and stack.inner.w_norm == 0.0


@pytest.mark.parametrize("name", sorted(CONTROLLERS))
def test_every_controller_respects_the_torque_limit_where_it_binds(name):
    """gen-limit (a 21 N m limit): in its first 5 s every controller asks for more than the limit, so the
    guard must clamp (the largest torque is the limit exactly) and no logged torque exceeds it."""
    r = run("gen-limit", name, duration_s=5.0)
    limit = BUILTIN["gen-limit"].plant.torque_limit_nm
    u = np.abs(r.block("u", 4)).max()
    assert u <= limit and u == pytest.approx(limit, abs=1e-9)


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(CONTROLLERS))
def test_every_controller_respects_the_torque_limit(name):
    r = run("case2", name)
    assert np.abs(r.block("u", 4)).max() <= BUILTIN["case2"].plant.torque_limit_nm


def test_unknown_controller_and_bad_parameters():
    with pytest.raises(ValueError, match="unknown controller 'lqr'"):
        make_inner("lqr", P, DT)
    with pytest.raises(ValueError, match="bad parameters"):
        make_inner("smc", P, DT, gain=3)


#: an upper bound on position RMSE (t >= 2 s) that every controller must meet on every scenario
TRACK_BOUND_M = 0.15


#: the generalisation scenarios (gen-*) have their own bounds in test_new_controllers.py: gen-limit
#: (the torque limit binds) is beyond every controller's 0.15 m; the state-dependent class (ripple-*)
#: is bench/ripple_study.py's and test_nnasmc_ripple.py's
TRACKED = sorted(s for s in BUILTIN if not s.startswith(("gen-", "ripple-")))
TRACKING = ["pid", "smc", "smc-sat", "smc-tanh", "nnasmc", "nnasmc-robust"]
#: the fast lane's cells of the matrix: every controller on case2 (the runs the comparisons below share)
#: and the shipped default on every scenario; the whole matrix runs in the slow tier (30 s runs each)
LANE_CELLS = {("case2", c) for c in TRACKING} | {(s, "nnasmc-robust") for s in TRACKED}


@pytest.mark.parametrize("controller, scenario", [
    pytest.param(c, s, marks=() if (s, c) in LANE_CELLS else pytest.mark.slow) for s in TRACKED for c in TRACKING
])
def test_each_controller_tracks_each_scenario(scenario, controller):
    m = run(scenario, controller).metrics
    assert not m["diverged"]
    assert m["samples"] == BUILTIN[scenario].steps
    assert m["rmse_pos_m"] < TRACK_BOUND_M
    assert m["max_pos_m"] < 2 * TRACK_BOUND_M


@pytest.mark.parametrize("plant, scenario", [
    ("paper", "case2"),  # the lane's: the runs of the tracking cells above, already computed
    pytest.param("paper", "case1", marks=pytest.mark.slow),
    pytest.param("mismatch", "case1", marks=pytest.mark.slow),
    pytest.param("mismatch", "case2", marks=pytest.mark.slow),
])
def test_robust_nnasmc_beats_smc_and_pid(scenario, plant):
    rob = run(scenario, "nnasmc-robust", plant).metrics["rmse_pos_m"]
    smc = run(scenario, "smc", plant).metrics["rmse_pos_m"]
    pid = run(scenario, "pid", plant).metrics["rmse_pos_m"]
    paper = run(scenario, "nnasmc", plant).metrics["rmse_pos_m"]
    print(
        f"{scenario}/{plant}: SMC/robust = {smc / rob:.1f}x, PID/robust = {pid / rob:.2f}x, "
        f"paper-NNASMC/robust = {paper / rob:.1f}x"
    )
    # measured: SMC/robust ~31x, PID/robust ~2.4x; assert with margin so noise cannot flip it
    assert smc / rob > 10.0
    assert pid / rob > 1.5


@pytest.mark.slow  # the paper's two 30 s cases (case2's runs are the lane's; case1's would be two more)
def test_paper_nnasmc_is_no_better_than_smc_on_the_paper_cases():
    """The paper claims NNASMC < SMC in error; as specified, its network is mostly inactive (case 1)."""
    for scenario in ("case1", "case2"):
        nn, smc = run(scenario, "nnasmc").metrics, run(scenario, "smc").metrics
        assert nn["rmse_pos_m"] >= 0.98 * smc["rmse_pos_m"]
    assert run("case1", "nnasmc").metrics["nn_activity"] < 0.15
