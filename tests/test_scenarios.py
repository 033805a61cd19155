"""Scenario TOML loading and its one-line errors."""

import pytest

from mwov_hil.scenarios import BUILTIN, ScenarioError, load_scenario


def test_builtins_have_the_papers_start_poses():
    assert BUILTIN["case1"].start_pose == (0.0, 0.0, 0.0)
    assert BUILTIN["case2"].start_pose == (0.0, 1.0, 0.0)
    assert BUILTIN["case1"].plant.disturbance.amplitude_nm == 20.0
    assert BUILTIN["case2"].plant.uncertainty.kind == "case2"


def test_toml_with_base_overrides_and_csv(tmp_path):
    (tmp_path / "wp.csv").write_text("t,x,y,phi\n0,0,0,0\n2,1,0,0\n4,1,1,0.5\n")
    f = tmp_path / "my.toml"
    f.write_text(
        'base = "case2"\nname = "mine"\nduration_s = 4\nrate_hz = 500\nstart_pose = [0, 0, 0]\n'
        '[trajectory]\nkind = "csv"\npath = "wp.csv"\n'
        '[disturbance]\namplitude_nm = 5.0\n[plant]\nkind = "mismatch"\ntorque_limit_nm = 12.0\n'
        '[vehicle]\nmass_kg = 2.0\n[controller.nnasmc-robust]\ngamma = 100.0\n'
    )
    sc = load_scenario(str(f))
    assert (sc.name, sc.duration_s, sc.rate_hz, sc.steps) == ("mine", 4.0, 500.0, 2000)
    assert sc.plant.kind == "mismatch" and sc.plant.torque_limit_nm == 12.0
    assert sc.plant.disturbance.amplitude_nm == 5.0 and sc.plant.uncertainty.kind == "case2"
    assert sc.plant.nominal.mass_kg == 2.0 and sc.plant.true_params.mass_kg == pytest.approx(2.6)
    tr = sc.make_trajectory()
    assert tr.pose(4.0) == pytest.approx((1.0, 1.0, 0.5))
    assert tr.sample(1.0)[1][0] > 0  # moving in +x between the first two waypoints
    from mwov_hil.sim import simulate

    r = simulate(sc, "nnasmc-robust")
    assert not r.diverged and r.metrics["samples"] == 2000


@pytest.mark.parametrize(
    "text, match",
    [
        ("duration_s = -1", "duration_s must be > 0"),
        ("rate_hz = 0", "rate_hz must be > 0"),
        ("colour = 3", "unknown top-level key"),
        ("[plant]\nkind = 'moon'", "unknown plant 'moon'"),
        ("[uncertainty]\nkind = 'case9'", "unknown uncertainty kind"),
        ("[vehicle]\nmass_kg = -2", "mass_kg must be > 0"),
        ("[vehicle]\nmas_kg = 2", "unknown vehicle parameter"),
        ("[trajectory]\nkind = 'spiral'", "unknown trajectory 'spiral'"),
        ("[trajectory]\nkind = 'csv'\npath = 'nope.csv'", "cannot read waypoint file"),
        ("start_pose = [1, 2]", "start_pose must be a list"),
        ("this is = = not toml", "not valid TOML"),
    ],
)
def test_bad_scenarios_give_one_line_errors(tmp_path, text, match):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ScenarioError, match=match) as e:
        load_scenario(str(f))
    assert "\n" not in str(e.value)


def test_unknown_name_and_missing_file():
    with pytest.raises(ScenarioError, match="unknown scenario 'case7'"):
        load_scenario("case7")
    with pytest.raises(ScenarioError, match="cannot read scenario file"):
        load_scenario("/nonexistent/x.toml")
