"""Scenario files: validation errors name file, field, value and what is allowed."""

from __future__ import annotations

import math

import numpy as np
import pytest

from orchestrator.master import World
from orchestrator.scenario import ScenarioError, load_scenario, parse_scenario, shipped_scenarios, wind_from


def _base(**over):
    d = {
        "name": "t",
        "aircraft": [{"name": "uav1", "position_ned": [0.0, 0.0, -1000.0], "waypoints_ned": [[5000.0, 0.0, -1000.0]]}],
    }
    d.update(over)
    return d


def _error(data) -> str:
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(data, "my.toml")
    return str(exc.value)


def test_every_shipped_scenario_loads():
    names = shipped_scenarios()
    assert len(names) >= 16
    for n in names:
        assert load_scenario(n).name == n


def test_default_scenario_is_a_real_mission():
    s = load_scenario("default")
    ac = s.aircraft[0]
    wps = np.array(ac.waypoints_ned)
    pts = np.vstack([ac.position_ned, wps])
    assert len(wps) >= 4
    assert np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1)) > 10_000.0
    assert len(set(wps[:, 2])) > 1  # an altitude change
    legs = np.diff(pts[:, :2], axis=0)
    courses = np.degrees(np.arctan2(legs[:, 1], legs[:, 0]))
    assert np.max(np.abs(np.diff(courses))) > 45.0  # turns
    assert ac.controller.get("speed_cmd", 75.0) == 75.0


def test_unknown_key_is_an_error():
    msg = _error(_base(simulaton={"step": 0.1}))
    assert "my.toml" in msg and "simulaton" in msg and "unknown key" in msg


def test_unknown_nested_key_names_the_path():
    d = _base()
    d["aircraft"][0]["controller"] = {"speed_cmdd": 70.0}
    msg = _error(d)
    assert "aircraft[0].controller.speed_cmdd" in msg


def test_out_of_range_parameter():
    d = _base()
    d["aircraft"][0]["controller"] = {"horizon_steps": 1}
    msg = _error(d)
    assert "aircraft[0].controller.horizon_steps" in msg and "range [2, 200]" in msg


def test_bad_values():
    assert "simulation.ordering" in _error(_base(simulation={"ordering": "random"}))
    assert "simulation.step" in _error(_base(simulation={"step": -0.1}))
    d = _base()
    d["aircraft"][0]["position_ned"] = [0.0, 0.0]
    assert "aircraft[0].position_ned" in _error(d)
    d = _base()
    d["aircraft"][0]["speed"] = float("nan")
    assert "finite" in _error(d)


def test_too_many_waypoints():
    d = _base()
    d["aircraft"][0]["waypoints_ned"] = [[1000.0 * (i + 1), 0.0, -1000.0] for i in range(17)]
    msg = _error(d)
    assert "waypoints_ned" in msg and "at most 16" in msg


def test_repeated_waypoint():
    d = _base()
    d["aircraft"][0]["waypoints_ned"] = [[1000.0, 0.0, -1000.0], [1000.0, 0.0, -1200.0]]
    assert "waypoints_ned[1]" in _error(d)


def test_obstacle_inside_the_safety_distance_is_an_error():
    d = _base(obstacle=[{"name": "tower", "kind": "cylinder", "position_ned": [100.0, 0.0, 0.0], "radius": 20.0}])
    msg = _error(d)
    assert "obstacle[0].position_ned" in msg and "inside the safety distance" in msg and "uav1" in msg


def test_the_start_check_is_the_keep_out_cylinder():
    """An intruder 100 m straight above: inside the default 152.4 m half-height, outside a 50 m one;
    one 160 m to the side at the same height is outside either way."""
    above = {"name": "i1", "position_ned": [0.0, 0.0, -1100.0], "velocity_ned": [0.0, 0.0, 0.0]}
    d = _base(intruder=[above])
    assert "intruder[0].position_ned" in _error(d) and "152.4 m vertically" in _error(d)
    d["simulation"] = {"safety_height": 50.0}
    scn = parse_scenario(d)
    assert scn.simulation.safety_height == 50.0
    assert scn.aircraft[0].controller_parameters()["safety_height"] == 50.0
    side = {"name": "i1", "position_ned": [0.0, 160.0, -1000.0], "velocity_ned": [0.0, 0.0, 0.0]}
    assert parse_scenario(_base(intruder=[side])).simulation.safety_height == 152.4


def test_aircraft_too_close_at_start():
    d = _base()
    d["aircraft"].append({"name": "uav2", "position_ned": [50.0, 0.0, -1000.0], "waypoints_ned": []})
    assert "aircraft[1].position_ned" in _error(d)


def test_unknown_name_in_wiring():
    d = _base()
    d["aircraft"][0]["sees"] = ["ghost"]
    msg = _error(d)
    assert "aircraft[0].sees" in msg and "ghost" in msg


def test_duplicate_names():
    d = _base(intruder=[{"name": "uav1", "position_ned": [5000.0, 0.0, -1000.0], "velocity_ned": [-75.0, 0, 0]}])
    assert "unique" in _error(d)


def test_missing_file_lists_shipped():
    with pytest.raises(ScenarioError) as exc:
        load_scenario("no_such_scenario")
    assert "head_on" in str(exc.value)


def test_world_gives_each_aircraft_its_nearest_objects():
    # 12 static spheres at increasing distance; the controller sees the 8 nearest, nearest first.
    obs = [
        {"name": f"o{i}", "kind": "sphere", "position_ned": [1000.0 + 300.0 * i, 0.0, -1000.0], "radius": 10.0}
        for i in range(12)
    ]
    scn = parse_scenario(_base(obstacle=obs), "w.toml")
    w = World(scn)
    y = np.zeros(16)
    y[2] = -1000.0
    w.update(0.0, [y], np.array([0, 1, 2]), np.array([12, 13, 14]))
    slots = w.slots(0).reshape(8, 9)
    assert np.all(slots[:, 0] == 1.0)
    np.testing.assert_allclose(slots[:, 2], 1000.0 + 300.0 * np.arange(8))
    assert math.isclose(slots[0, 8], 10.0)


def test_detection_range_hides_far_traffic_not_obstacles():
    """Traffic beyond the aircraft's detection range (3-D) gets no slot; a static obstacle at any range does."""
    d = _base(
        intruder=[{"name": "i1", "position_ned": [2500.0, 0.0, -1000.0], "velocity_ned": [-75.0, 0.0, 0.0]}],
        obstacle=[{"name": "o1", "kind": "cylinder", "position_ned": [9000.0, 0.0, 0.0], "radius": 10.0}],
    )
    d["aircraft"][0]["detection_range"] = 2000.0
    scn = parse_scenario(d, "w.toml")
    assert scn.aircraft[0].detection_range == 2000.0
    w = World(scn)
    y = np.zeros(16)
    y[2] = -1000.0
    w.update(0.0, [y], np.array([0, 1, 2]), np.array([12, 13, 14]))
    slots = w.slots(0).reshape(8, 9)
    assert slots[:, 0].sum() == 1.0 and slots[0, 1] == 1.0  # only the tower, 9 km away
    w.update(7.0, [y], np.array([0, 1, 2]), np.array([12, 13, 14]))  # the intruder at 1975 m
    slots = w.slots(0).reshape(8, 9)
    assert slots[:, 0].sum() == 2.0 and slots[0, 2] == 2500.0 - 7.0 * 75.0
    assert "detection_range" in _error({**d, "aircraft": [{**d["aircraft"][0], "detection_range": 0.0}]})
    assert math.isinf(parse_scenario(_base(), "w.toml").aircraft[0].detection_range)


def test_set_wind_is_the_meteorological_direction():
    """Wind from the north blows south: wind_n = (-V, 0, 0); from 090 (east) it blows west."""
    scn = parse_scenario(_base(aircraft=_base()["aircraft"] * 1), "w.toml")
    scn.set_wind(20.0, 0.0)
    p = scn.aircraft[0].plant
    np.testing.assert_allclose([p["wind_n_x"], p["wind_n_y"], p["wind_n_z"]], [-20.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(wind_from(10.0, 90.0), [0.0, -10.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(wind_from(10.0, 225.0), [10.0 / math.sqrt(2), 10.0 / math.sqrt(2), 0.0], atol=1e-12)
    with pytest.raises(ScenarioError, match="within"):
        scn.set_wind(-1.0, 0.0)


def test_scenario_name_is_a_plain_file_name():
    for bad in ("/tmp/x", "../x", "..", ".", "a/b", "a\\b", "a\0b", "x" * 65, ""):
        msg = _error(_base(name=bad))
        assert "my.toml" in msg and "'name'" in msg and "plain file name" in msg and "64" in msg
    assert parse_scenario(_base(name="head_on-2.v1"), "my.toml").name == "head_on-2.v1"


def test_speed_envelope_is_the_controllers_band():
    d = _base()
    d["aircraft"][0]["speed"] = 400.0
    assert "aircraft[0].speed" in _error(d) and "[50, 100]" in _error(d)
    d["aircraft"][0]["speed"] = 0.0
    assert "aircraft[0].speed" in _error(d)
    d["aircraft"][0].update(speed=120.0, controller={"speed_max": 150.0, "speed_cmd": 120.0})
    assert parse_scenario(d, "my.toml").aircraft[0].speed == 120.0  # the band moves with the controller
    d = _base(intruder=[{"name": "i", "position_ned": [5000.0, 0.0, -1000.0], "velocity_ned": [1e300, 0.0, 0.0]}])
    assert "intruder[0].velocity_ned[0]" in _error(d) and "300" in _error(d)


def test_time_grid_is_bounded():
    assert "at most 100000 steps" in _error(_base(simulation={"stop_time": 1e9, "step": 0.001}))
    assert "simulation.step" in _error(_base(simulation={"step": 1e-300}))
    assert "must be >= the step" in _error(_base(simulation={"stop_time": 0.05}))


def test_a_waypoint_table_chooses_fly_over():
    ac = {
        "name": "uav1",
        "position_ned": [0.0, 0.0, -1000.0],
        "waypoints_ned": [
            [4000.0, 0.0, -1000.0],
            {"position_ned": [4000.0, 4000.0, -1000.0], "fly_over": True},
            {"position_ned": [0.0, 4000.0, -1000.0]},
        ],
    }
    a = parse_scenario(_base(aircraft=[ac])).aircraft[0]
    assert a.waypoints_ned[1] == (4000.0, 4000.0, -1000.0) and a.fly_over == [False, True, False]
    v = a.controller_parameters()
    assert [v[f"wp{i:02d}_fly_over"] for i in range(3)] == [0, 1, 0]
    from fmu_src.fmi.config import controller_config

    assert controller_config(v).mission.fly_over == (False, True, False)
    bad = dict(ac, waypoints_ned=[{"position_ned": [4000.0, 0.0, -1000.0], "fly_over": 1}])
    assert "aircraft[0].waypoints_ned[0].fly_over" in _error(_base(aircraft=[bad]))
    bad = dict(ac, waypoints_ned=[{"fly_over": True}])
    assert "aircraft[0].waypoints_ned[0]" in _error(_base(aircraft=[bad]))
    bad = dict(ac, waypoints_ned=[{"position_ned": [4000.0, 0.0, -1000.0], "flyover": True}])
    assert "unknown key" in _error(_base(aircraft=[bad]))
    # the per-waypoint flags are the mission's: not settable as controller overrides
    assert "wp00_fly_over" in _error(_base(aircraft=[dict(ac, controller={"wp00_fly_over": 1})]))
