"""The simulation study and the replay as library objects (sim/study.py, mwov_hil/replay/): the checks a
request makes before anything runs, the plan's order, progress, and the outcome's fields."""

from __future__ import annotations

import pytest

from mwov_hil.errors import EXIT_USAGE, MwovHilError
from mwov_hil.replay import Replay, ReplayError, ReplayRequest
from mwov_hil.sim.study import SimError, SimRequest, SimStudy


@pytest.mark.parametrize("fields, match", [
    ({"scenarios": []}, "empty scenario list"),
    ({"controllers": []}, "empty controller list"),
    ({"controllers": ["lqr"]}, "unknown controller 'lqr'"),
    ({"plants": ["moon"]}, "unknown plant 'moon'"),
    ({"outers": []}, "empty outer list"),
    ({"scenario_set": "holdout"}, "unknown scenario set 'holdout'"),
    ({"rate_hz": 0.0}, "--rate must be > 0"),
    ({"duration_s": 2e9}, "--duration must be at most"),
    ({"substeps": 0}, "--substeps must be >= 1"),
    ({"duration_s": 1e-6}, "less than one control period"),
    ({"scenarios": ["case9"]}, "unknown scenario 'case9'"),
])
def test_a_bad_request_fails_before_anything_runs_with_exit_2(fields, match):
    with pytest.raises(MwovHilError, match=match) as e:
        SimRequest(**{"controllers": ["pid"], **fields}).resolve()
    assert e.value.exit_code == EXIT_USAGE and "\n" not in str(e.value)


def test_the_plan_lists_every_scenario_plant_outer_and_controller_in_order():
    plan = SimRequest(scenarios=["case1", "case2"], controllers=["pid", "smc"], plants=["paper", "mismatch"],
                      outers=["paper", "fast"], duration_s=0.5, log=False).resolve()
    got = [(sc.name, sc.plant.kind, sc.outer_label, c) for sc, c in plan.jobs]
    assert got == [(s, p, o, c) for s in ("case1", "case2") for p in ("paper", "mismatch") for o in ("paper", "fast")
                   for c in ("pid", "smc")]
    assert plan.total_steps == 16 * 500 and plan.log_dir is None


def test_progress_reaches_the_whole_study_and_rows_match_results():
    seen = []
    # (on the reference loop: a compiled engine other than robust NNASMC's costs 20-30 s of CPU cold, and
    # the compiled path gives the reference loop's bits, tests/test_sim_backends.py)
    req = SimRequest(scenarios=["case2"], controllers=["pid", "nnasmc-robust"], duration_s=0.3, log=False,
                     backend="scalar")
    out = SimStudy(req, progress=lambda done, total, label: seen.append((done, total, label))).execute()
    assert seen[-1][:2] == (600, 600) and {s[2] for s in seen} == {"case2/paper/pid", "case2/paper/nnasmc-robust"}
    assert [r["controller"] for r in out.rows] == [r.controller for r in out.results] == ["pid", "nnasmc-robust"]
    assert out.rows[0]["rmse_pos_m"] == out.results[0].metrics["rmse_pos_m"] and out.exit_code == 0


def test_a_log_directory_that_cannot_exist_is_one_line(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(SimError, match="use --no-log") as e:
        SimStudy(SimRequest(controllers=["pid"], duration_s=0.1, log_dir=tmp_path / "file" / "sub")).execute()
    assert e.value.exit_code == EXIT_USAGE


def test_replay_of_a_missing_log_is_one_line_exit_2(tmp_path):
    with pytest.raises(ReplayError) as e:
        Replay(ReplayRequest(tmp_path / "none.mcap")).execute()
    assert e.value.exit_code == EXIT_USAGE and "no such file" in str(e.value)


def test_replay_with_another_controller_differs_and_names_the_first_cycle(sim_study, replay):
    (log,) = sim_study(scenarios=["case2"], controllers=["nnasmc-robust"], duration_s=1, log=True).logs
    same, other = replay(log), replay(log, "pid")
    assert same.identical and same.exit_code == 0 and same.first_difference_cycle is None
    assert not other.identical and other.exit_code == 1 and other.first_difference_cycle is not None
    assert other.logged_controller == "nnasmc-robust" and other.to_dict()["controller"] == "pid"
