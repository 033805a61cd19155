"""The new controllers through the console script: sim --outer / --set, scenario keys, and replay of every new
controller bit for bit."""

import subprocess
import sys

import pytest

from mwov_hil.model.plant import Plant, PlantConfig
from mwov_hil.model.uncertainty import Disturbance, WheelFriction
from mwov_hil.scenarios import BUILTIN, SCENARIO_SETS, ScenarioError
from mwov_hil.scenarios.scenario import scenario_from_mapping

PY = sys.executable


def sh(*args, cwd=None):
    return subprocess.run([PY, "-m", "mwov_hil", *args], capture_output=True, text=True, timeout=600, cwd=cwd)


#: the log written by the scalar loop (the reference) in the fast lane; by sim's default backend (the
#: controller's compiled kernel, bit for bit the scalar loop's: tests/test_batch_equivalence.py) in the slow
#: tier: a kernel compiles on its first use in a process, ~40 s of CPU each on a cold machine
_LOGGED_BY = ["scalar", pytest.param("auto", marks=pytest.mark.slow)]


@pytest.mark.parametrize("backend", _LOGGED_BY)
@pytest.mark.parametrize("controller", ["adrc", "dob", "smc-eso", "nnasmc-eso"])
def test_replay_of_each_new_controller_with_the_fast_outer_loop_is_bit_identical(controller, backend, sim_study,
                                                                                 replay):
    out = sim_study(scenarios=["case2"], controllers=[controller], outers=["fast"], plants=["mismatch"],
                    duration_s=2, log=True, backend=backend)
    (log,) = out.logs
    res = replay(log)
    assert res.exit_code == 0, res
    assert res.identical and res.replayed == 2000 and res.controller == controller


def test_sim_outer_flag_runs_every_controller_with_each_loop(sim_study):
    # (the scalar loop: what is checked here is the study's plan and its table, not the arithmetic)
    out = sim_study(scenarios=["case1"], controllers=["adrc", "pid"], outers=["paper", "fast"], duration_s=3,
                    backend="scalar")
    assert [(r["outer"], r["controller"]) for r in out.rows] == [
        ("paper", "adrc"),
        ("paper", "pid"),
        ("fast", "adrc"),
        ("fast", "pid"),
    ]
    assert [r.scenario.outer_label for r in out.results] == ["paper", "paper", "fast", "fast"]
    # the table shows the outer column when an outer loop is asked for (the command's own printing)
    t = sh("sim", "--scenario", "case1", "--controller", "adrc", "--outer", "fast", "--duration", "1", "--no-log",
           "--backend", "scalar")
    assert t.returncode == 0 and "outer" in t.stdout.splitlines()[0] and " fast " in t.stdout


def test_sim_set_runs_the_named_set_on_both_plants(sim_study):
    # (the reference loop: the set, not pid's compiled engine, is the subject; that one costs ~25 s of CPU cold)
    out = sim_study(scenarios=["case1"], scenario_set="generalisation", controllers=["pid"], duration_s=0.5,
                    backend="scalar")
    assert [r["scenario"] for r in out.rows[::2]] == list(SCENARIO_SETS["generalisation"])
    assert {r["plant"] for r in out.rows} == {"paper", "mismatch"}
    assert out.logs == [] and len(out.plan.jobs) == 2 * len(SCENARIO_SETS["generalisation"])


@pytest.mark.parametrize("args, match", [
    (["--outer", "slow"], "unknown outer-loop preset 'slow'"),
    (["--set", "holdout"], "unknown scenario set 'holdout'"),
])
def test_sim_bad_outer_or_set_is_one_line_and_exit_2(args, match):
    p = sh("sim", *args, "--no-log")
    assert p.returncode == 2 and match in p.stderr and len(p.stderr.strip().splitlines()) == 1


def test_scenario_outer_preset_friction_and_step_keys():
    sc = scenario_from_mapping({"base": "case2", "outer": {"preset": "fast", "kp": [5.0, 5.0, 5.0]},
                                "friction": {"coulomb_nm": 1.0, "ripple_nm": 0.5, "ripple_per_rev": 12},
                                "disturbance": {"step_nm": 5.0, "step_at_s": 3.0}})
    assert sc.outer == {"preset": "fast", "kp": (5.0, 5.0, 5.0)} and sc.outer_label == "fast+"
    assert sc.plant.friction == WheelFriction(coulomb_nm=1.0, ripple_nm=0.5, ripple_per_rev=12)
    assert sc.plant.disturbance.torque_nm(2.9) == pytest.approx(20 * __import__("math").sin(2.9))
    assert sc.plant.disturbance.torque_nm(3.0) == pytest.approx(20 * __import__("math").sin(3.0) + 5.0)
    for bad, match in [({"outer": {"preset": "slow"}}, "preset must be one of"),
                       ({"friction": {"coulomb_speed_rad_s": 0.0}}, "coulomb_speed_rad_s"),
                       ({"friction": {"viscous": 1.0}}, "unknown key")]:
        with pytest.raises(ScenarioError, match=match):
            scenario_from_mapping({"base": "case2", **bad})


def test_wheel_friction_off_leaves_the_plant_bit_identical_and_on_it_is_the_formula():
    a, b = Plant(PlantConfig()), Plant(PlantConfig(friction=WheelFriction()))
    for _ in range(50):
        a.step([1.0, 2.0, -1.0, 0.5], 1e-3)
        b.step([1.0, 2.0, -1.0, 0.5], 1e-3)
    assert a.state == b.state
    # one wheel torque balanced exactly by Coulomb friction at speed >> its smoothing: no acceleration
    fr = WheelFriction(coulomb_nm=2.0, coulomb_speed_rad_s=1e-3)
    pl = Plant(PlantConfig(nominal=PlantConfig().nominal, coriolis=False, friction=fr))
    pl.state[4:8] = [5.0] * 4
    d = pl.cfg.true_params.wheel_friction_nms
    pl.step([2.0 + d * 5.0] * 4, 1e-3)
    assert max(abs(w - 5.0) for w in pl.state[4:8]) < 1e-9


def test_generalisation_scenarios_change_one_thing_each():
    assert BUILTIN["gen-step"].plant.disturbance == Disturbance(amplitude_nm=15.0, step_nm=5.0, step_at_s=10.0)
    assert BUILTIN["gen-limit"].plant.torque_limit_nm == 21.0
    assert BUILTIN["gen-coarse"].sensing.delay_samples == 1
    assert BUILTIN["gen-friction"].plant.friction.active
    assert set(SCENARIO_SETS["generalisation"]) == {s for s in BUILTIN if s.startswith("gen-")}
