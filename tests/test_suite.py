"""A representative subset of the shipped encounter suite, through both FMUs and the fmpy master."""

from __future__ import annotations

import pytest

from orchestrator.master import run
from orchestrator.metrics import run_metrics, suite_row
from orchestrator.scenario import load_scenario

SUBSET = ["head_on", "crossing_right", "static_field", "two_intruders", "coop_2"]


@pytest.mark.parametrize("name", SUBSET)
def test_scenario_is_flown_collision_free(fmus, name):
    scn = load_scenario(name)
    m = run_metrics(run(scn, fmus["controller"], fmus["plant"], progress=False))
    safety = m["safety_distance"]
    for pair in m["pairs"]:
        if pair["avoiding"]:
            assert pair["min_separation"] >= safety, pair
            assert not pair["nmac"] and not pair["loss_of_separation"]
            if "class_a" in pair:  # traffic: remained well clear (DO-365) and kept the rules of the air
                assert pair["time_well_clear_violated"] == 0.0, pair
                assert pair["rule_followed"] is not False, pair["rule"]
    for name_ac, a in m["aircraft"].items():
        assert a["waypoints_reached"] == a["waypoints_total"], (name_ac, a["waypoint_miss"])
        man = a["speed_manoeuvre"]
        assert man["n"] > 0, f"{name_ac} never avoided: the scenario is no conflict"
        assert abs(man["mean"] - a["speed_cmd"]) <= 0.05 * a["speed_cmd"]
        assert a["speed_all"]["min"] >= 0.9 * a["speed_cmd"] and a["speed_all"]["max"] <= 1.1 * a["speed_cmd"]
        assert a["solver_failures"] == 0, a["status_counts"]
    assert suite_row(m, avoid=True)["pass"]


@pytest.mark.parametrize("name", ["head_on", "coop_2"])
def test_without_avoidance_the_scenario_is_a_conflict(fmus, name):
    scn = load_scenario(name)
    scn.set_avoidance(False)
    m = run_metrics(run(scn, fmus["controller"], fmus["plant"], progress=False))
    assert any(p["loss_of_separation"] and p["nmac"] for p in m["pairs"] if p["avoiding"])
    assert suite_row(m, avoid=False)["pass"]


def test_wind_variants_stretch_the_stop_time_by_the_headwind_ratio() -> None:
    """75 m/s into 20 m/s of headwind is 55 m/s over the ground: 160 s of mission need 160 * 75 / 55 = 218.2 s."""
    from orchestrator.commands.suite import headwind_stop_time

    assert headwind_stop_time(160.0, [75.0, 80.0], 20.0) == 219.0
    assert headwind_stop_time(160.0, [75.0], 0.0) == 160.0
    assert headwind_stop_time(160.0, [20.0], 25.0) == 160.0  # no ground speed into the wind: left alone


def test_a_headwind_near_the_airspeed_is_an_error_row_not_a_huge_run() -> None:
    """--wind 74.9 against 75 m/s would stretch head_on to 1.2e5 s (1.2e6 steps): the row says why, nothing is flown."""
    from orchestrator.commands.suite import _suite_one
    from orchestrator.scenario import shipped_scenarios

    row = _suite_one(("head_on", str(shipped_scenarios()["head_on"]), True, None, None, [], (74.9, 0.0)))
    assert row["pass"] is False and row["scenario"] == "head_on_wind74.9_from000"
    assert "--wind 74.9: the stretched stop time" in row["error"] and "at most 100000 steps" in row["error"]
