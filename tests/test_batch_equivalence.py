"""Each member of a batch equals the single-run simulation (the contract: 1e-9 in every metric).

For every registered controller and both batch backends (numpy arrays, compiled kernels) we run one
batch of randomly drawn members (plant errors, disturbance, uncertainty window, sensor noise and
delay, gains, outer gains, trajectories, durations, substeps, a run that diverges) and compare a
random sample of them, plus the special ones, with `simulate()`. The sums may differ by rounding
(the batch accumulates step by step, the single run reduces at the end); every maximum, count and
flag must be identical, which they are only if the two trajectories are the same bit for bit.

A controller registered in control.CONTROLLERS without a batched twin fails here by name: add
mwov_hil/control/batch/<name>.py (see mwov_hil/control/batch/base.py).
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np
import pytest

from mwov_hil.control import CONTROLLERS
from mwov_hil.control.batch import BATCH_CONTROLLERS, SCALAR_ONLY, NoBatchedController, jit
from mwov_hil.model.sensing import Sensing
from mwov_hil.scenarios.scenario import scenario_from_mapping
from mwov_hil.sim import simulate
from mwov_hil.sim.batch import simulate_batch
from mwov_hil.sim.runner import COLS

N_MEMBERS = 18
N_CHECKED = 3  # random members compared with the single run, besides the special ones
DURATION_S = 2.5
EXACT = ("max_pos_m", "max_x_m", "max_y_m", "max_phi_rad", "max_pos_all_m", "nn_activity", "diverged", "samples",
         "error_samples", "duration_s")

#: gains drawn per member (uniform ranges); controllers not listed run with their defaults
GAINS = {
    "pid": {"pole_rad_s": (8.0, 20.0)},
    "smc": {"k1": (10.0, 20.0), "k2": (5.0, 15.0), "lam": (10.0, 20.0)},
    "smc-sat": {"k2": (5.0, 15.0), "width": (0.2, 1.0)},
    "smc-tanh": {"k2": (5.0, 15.0), "width": (0.2, 1.0)},
    "nnasmc": {"gamma": (1.0, 50.0), "width": (5.0, 15.0)},
    "nnasmc-robust": {"gamma": (100.0, 1000.0), "boundary": (0.2, 1.0), "w_max": (50.0, 3000.0)},
    "adrc": {"omega_o": (50.0, 150.0), "omega_c": (10.0, 30.0)},
    "dob": {"g": (50.0, 150.0), "omega_c": (15.0, 40.0)},
    "smc-eso": {"k2": (1.0, 4.0), "omega_o": (50.0, 150.0), "boundary": (0.2, 1.0)},
    "nnasmc-eso": {"gamma": (1.0, 20.0), "omega_o": (50.0, 150.0), "w_max": (5.0, 200.0)},  # learning on
    "nnasmc-ripple": {"gamma": (20.0, 300.0), "gamma_c": (10.0, 100.0), "omega_o": (100.0, 300.0), "w_max": (0.5, 20.0),
                      "learn_rad_s": (0.0, 40.0)},
}
#: structural options tried on special members (their own batch groups), where the controller has them
OPTIONS = {"n_ext": (1, 3), "observer_speed": (False,), "predict": (False,)}


def _members(controller: str) -> list[dict]:
    """Scenario mappings (the TOML a user would write), drawn from a seeded generator."""
    rng = np.random.default_rng(sum(map(ord, controller)))
    out = []
    for j in range(N_MEMBERS):
        m: dict = {"base": "case2", "duration_s": DURATION_S,
                   "plant": {"mass_scale": rng.uniform(0.7, 1.3), "inertia_scale": rng.uniform(0.7, 1.3),
                             "friction_scale": rng.uniform(0.5, 3.0)},
                   "disturbance": {"amplitude_nm": rng.uniform(5, 30), "frequency_rad_s": rng.uniform(0.5, 5),
                                   "phase_rad": rng.uniform(0, 6.28)},
                   "sensing": {"angle_noise_rad": rng.choice([0.0, rng.uniform(0, 5e-4)]),
                               "speed_noise_rad_s": rng.choice([0.0, rng.uniform(0, 0.05)]),
                               "delay_samples": int(rng.integers(0, 4)), "seed": int(rng.integers(0, 2**40))},
                   "controller": {controller: {k: rng.uniform(*r) for k, r in GAINS.get(controller, {}).items()}}}
        if j % 2:  # delta(t) inside the run, with its own window and scale
            m["uncertainty"] = {
                "kind": ["case1", "case2"][j % 4 // 2],
                "start_s": rng.uniform(0.5, 1.5),
                "end_s": rng.uniform(1.8, 2.4),
                "scale": rng.uniform(0.5, 3),
                "mass_gain": rng.uniform(0, 2),
            }
        if j % 5 == 0:
            m["outer"] = {"kp": [rng.uniform(2, 5)] * 3, "ki": [rng.uniform(0, 1)] * 3}
        if j % 3 == 0:
            m["trajectory"] = {"kind": "lemniscate", "omega_rad_s": rng.uniform(0.2, 0.4)}
        if j % 4 == 1:  # state-dependent wheel torques
            m["friction"] = {"coulomb_nm": rng.uniform(0.5, 2.0), "ripple_nm": rng.uniform(0.2, 1.0),
                             "ripple_per_rev": int(rng.integers(4, 10))}
        if j % 3 == 2:  # a step on top of the sine
            m["disturbance"] = {**m["disturbance"], "step_nm": rng.uniform(-5, 5), "step_at_s": rng.uniform(0.5, 2)}
        if j % 4 == 3:
            m["sensing"]["actuation_delay_samples"] = int(rng.integers(1, 4))
        out.append(m)
    # the special members, always checked
    # out[0]: ideal sensing (set in _scenarios: a TOML file cannot say "no range")
    out[1] = {**out[1], "duration_s": 2.2}  # ends earlier than the rest
    out[2] = {**out[2], "start_pose": [0.0, 0.0, 0.0], "trajectory": {"kind": "s-curve", "speed_m_s": 30.0}}  # diverges
    out[3] = {**out[3], "plant": {**out[3]["plant"], "inertia_form": "printed"}}  # no Coriolis term
    out[4] = {**out[4], "trajectory": {"kind": "rectangle", "side_time_s": 1.0}, "start_pose": [0.0, 0.0, 0.0]}
    out[5] = {**out[5], "plant": {**out[5]["plant"], "substeps": 2}}  # its own group
    out[6] = {**out[6], "trajectory": {"kind": "circle-spin"}, "start_pose": [0.0, 0.0, 0.0]}
    # members 7.. try the controller's structural options (each its own batch group)
    import inspect

    params = inspect.signature(CONTROLLERS[controller]).parameters
    j = 7
    for opt, values in OPTIONS.items():
        if opt in params:
            for v in values:
                out[j]["controller"][controller][opt] = v
                j += 1
    return out


SPECIAL = 11


@functools.lru_cache(maxsize=None)
def _scenarios(controller: str) -> tuple:
    scs = [scenario_from_mapping(m, source=f"member {j}") for j, m in enumerate(_members(controller))]
    scs[0] = dataclasses.replace(scs[0], sensing=Sensing.ideal())
    return tuple(scs)


@functools.lru_cache(maxsize=None)
def _checked(controller: str) -> tuple[int, ...]:
    rng = np.random.default_rng(12)
    extra = rng.choice(np.arange(SPECIAL, N_MEMBERS), size=N_CHECKED, replace=False)
    return tuple(range(SPECIAL)) + tuple(int(i) for i in sorted(extra))


@functools.lru_cache(maxsize=None)
def _single(controller: str, j: int) -> dict:
    return simulate(_scenarios(controller)[j], controller).metrics


def _compare(controller: str, batch: list[dict]) -> None:
    worst = 0.0
    for j in _checked(controller):
        want, got = _single(controller, j), batch[j]
        assert set(got) == set(want)
        for k, w in want.items():
            g = got[k]
            if k in EXACT or not isinstance(w, float):
                assert g == w, f"member {j} {k}: batch {g!r} != single {w!r}"
            else:
                assert g == pytest.approx(w, rel=1e-9, abs=1e-12), f"member {j} {k}: batch {g!r} != single {w!r}"
                worst = max(worst, abs(g - w) / max(abs(w), 1e-300))
    assert batch[2]["diverged"] and batch[2]["samples"] < DURATION_S * 1000
    print(f"{controller}: {len(_checked(controller))} members checked, largest relative metric difference {worst:.1e}")


def _require_batched(controller: str) -> None:
    if controller in SCALAR_ONLY:
        pytest.skip(f"{controller!r} has no batched twin by declaration: {SCALAR_ONLY[controller]}")
    if controller not in BATCH_CONTROLLERS:
        pytest.fail(f"controller {controller!r} is registered in control.CONTROLLERS but has no batched "
                    f"implementation: add mwov_hil/control/batch/<file>.py with @register({controller!r}) on a "
                    "BatchInner subclass (see mwov_hil/control/batch/base.py); sweeps cannot run it")


def _tiered(controllers) -> list:
    """The shipped default controller in the fast lane, on both backends; every other one (the plain SMC
    included) in the slow tier (`pytest -m slow`, in .ci/run): each costs tens of seconds of simulation
    (the SMC's numpy batch: 54 s at load 15 in the fast lane) and its engine 25-45 s of CPU to compile cold
    (the plant, sensors and metrics are inlined in every engine: the SMC's 25.8 s, nnasmc-robust's 34.4 s)."""
    return [c if c in FAST_CONTROLLERS else pytest.param(c, marks=pytest.mark.slow) for c in controllers]


FAST_CONTROLLERS = ("nnasmc-robust",)


@pytest.mark.parametrize("controller", _tiered(CONTROLLERS))
def test_numpy_batch_members_equal_single_runs(controller):
    _require_batched(controller)
    _compare(controller, simulate_batch(list(_scenarios(controller)), controller, backend="numpy"))


@pytest.mark.parametrize("controller", _tiered(CONTROLLERS))
def test_compiled_batch_members_equal_single_runs(controller):
    _require_batched(controller)
    if not jit.HAVE_NUMBA:
        pytest.skip("numba is not installed (pip install -e '.[sweep]'): no compiled kernels")
    if BATCH_CONTROLLERS[controller].kernel is None:
        pytest.skip(f"{controller!r} has no compiled kernel: sweeps run it on the numpy backend")
    _compare(controller, simulate_batch(list(_scenarios(controller)), controller, backend="compiled"))


@pytest.mark.skipif(not jit.HAVE_NUMBA, reason="numba is not installed (pip install -e '.[sweep]')")
@pytest.mark.parametrize("controller", _tiered(["smc", "nnasmc-robust", "nnasmc-eso", "nnasmc-ripple"]))
def test_compiled_trajectory_is_the_single_run_bit_for_bit(controller):
    """Every logged state of every step (pose, estimate, wheel states, references, torques)."""
    from mwov_hil.scenarios.build import build_stack
    from mwov_hil.sim.batch.compiled import run_compiled

    sc = _scenarios(controller)[13]
    res = simulate(sc, controller)
    _, trace = run_compiled([sc], [build_stack(sc, controller)], BATCH_CONTROLLERS[controller].kernel,
                            BATCH_CONTROLLERS[controller].has_nn, trace_steps=sc.steps)
    n = len(res.data)
    assert COLS[:30] == ["t", "ref_x", "ref_y", "ref_phi", "est_x", "est_y", "est_phi", "true_x", "true_y", "true_phi",
                         *[f"{p}{i}" for p in ("q", "w", "qd", "wd", "u") for i in range(1, 5)]]
    np.testing.assert_array_equal(trace[:n, :30], res.data[:, :30])


@pytest.mark.parametrize("backend", ["numpy", pytest.param("auto", marks=pytest.mark.slow)])
def test_joint_layout_and_eq19_law_batch_exactly(backend):
    """Structural options split a batch into groups; the joint layout runs on numpy (no kernel). (`auto` runs
    the other groups on the plain nnasmc's kernel, compiled in the slow tier only.)"""
    base = {"base": "case2", "duration_s": 2.1}
    maps = [
        {**base, "controller": {"nnasmc": {"layout": "joint", "gamma": 5.0}}},
        {**base, "controller": {"nnasmc": {"law": "eq19"}}},
        {**base, "controller": {"nnasmc": {"layout": "joint", "gamma": 20.0}}, "disturbance": {"amplitude_nm": 8.0}},
    ]
    scs = [scenario_from_mapping(m) for m in maps]
    wants = [simulate(sc, "nnasmc").metrics for sc in scs]  # the single runs
    batch = simulate_batch(scs, "nnasmc", backend=backend)
    for want, got in zip(wants, batch):
        for k in EXACT:
            assert got[k] == want[k], (backend, k)
        assert got["rmse_pos_m"] == pytest.approx(want["rmse_pos_m"], rel=1e-9)


def test_a_controller_without_batched_twin_fails_by_name(monkeypatch):
    from mwov_hil.control.pid import PID

    monkeypatch.setitem(CONTROLLERS, "my-new-controller", PID)
    sc = scenario_from_mapping({"base": "case2", "duration_s": 0.01})
    with pytest.raises(NoBatchedController, match="my-new-controller.*no batched implementation"):
        simulate_batch([sc], "my-new-controller")
    from mwov_hil.control.batch import missing_batch_controllers

    assert missing_batch_controllers() == ["my-new-controller"]


def test_members_are_independent_of_their_batch():
    """A member's result does not depend on who else is in the batch (so chunking cannot change a sweep)."""
    scs = [dataclasses.replace(sc, duration_s=0.5) for sc in _scenarios("nnasmc-robust")[11:18]]
    alone = [simulate_batch([sc], "nnasmc-robust", backend="numpy")[0] for sc in scs[:3]]
    together = simulate_batch(scs, "nnasmc-robust", backend="numpy")[:3]
    assert alone == together
    assert all(math.isfinite(m["rmse_pos_m"]) for m in together)
