"""Wind: the controller's wind input, airspeed hold and crabbing, against the plant's own drag in wind."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fmu_src.fmi.config import build_controller
from fmu_src.mpc.wind import body_wind, drag_in_wind
from orchestrator.master import run
from orchestrator.scenario import parse_scenario
from plant.dynamics import drag_force_b, rotation_nb
from plant.integrators import RigidBodyPlant
from plant.params import AirframeParams

P = AirframeParams()
V = 75.0


def test_body_wind_is_the_transposed_rotation() -> None:
    rng = np.random.default_rng(3)
    euler = rng.uniform([-1.0, -1.2, -3.1], [1.0, 1.2, 3.1], (50, 3))
    wind = rng.normal(0.0, 15.0, 3)
    expected = np.array([rotation_nb(*e).T @ wind for e in euler])
    np.testing.assert_allclose(body_wind(euler, wind), expected, rtol=0, atol=1e-12)


def test_sdc_drag_in_wind_is_the_plants_drag() -> None:
    """A_ii v_i + c_i of the prediction model equals the plant's drag on the air-relative velocity / m."""
    rng = np.random.default_rng(4)
    lin = np.zeros((40, 12))
    lin[:, 3:6] = rng.normal([75.0, 0.0, 0.0], [10.0, 5.0, 5.0], (40, 3))
    lin[:, 6:9] = rng.uniform([-0.8, -0.5, -3.1], [0.8, 0.5, 3.1], (40, 3))
    wind = np.array([12.0, -18.0, 2.0])
    diag, affine = drag_in_wind(lin, wind, P)
    model = diag * lin[:, 3:6] + affine
    plant = np.array([drag_force_b(x[3:6], rotation_nb(*x[6:9]), P, wind) for x in lin]) / P.mass
    np.testing.assert_allclose(model, plant, rtol=1e-12, atol=1e-12)


def _straight_leg(wind_n: np.ndarray, speed_mode: int, course: float = 0.0, seconds: float = 90.0) -> dict:
    """Library closed loop on a 30 km leg at ``course`` (rad) in a steady wind; the last 30 s."""
    far = 30000.0
    ctrl = build_controller(
        {
            "wp_count": 1,
            "wp00_n_x": far * math.cos(course),
            "wp00_n_y": far * math.sin(course),
            "wp00_n_z": -1000.0,
            "speed_mode": speed_mode,
        }
    )
    x0 = np.zeros(12)
    x0[2], x0[3], x0[8] = -1000.0, V, course
    plant = RigidBodyPlant(P, x0, wind_n=wind_n)
    x = plant.x
    rows = []
    for k in range(int(seconds / 0.1)):
        res = ctrl.step(0.1 * k, x, None, wind_n)
        assert res.status in (0, 1)
        x = plant.step(res.u, 0.1)
        R = rotation_nb(*x[6:9])
        v_n = R @ x[3:6]
        xtrack = -x[0] * math.sin(course) + x[1] * math.cos(course)
        rows.append([xtrack, np.linalg.norm(x[3:6] - R.T @ wind_n), np.hypot(*v_n[:2]), x[6], x[8]])
    a = np.array(rows)[-300:]
    return {"xtrack": a[:, 0], "airspeed": a[:, 1], "ground": a[:, 2], "bank": a[:, 3], "heading": a[:, 4]}


@pytest.mark.parametrize("wind_from_deg", [0.0, 90.0, 180.0, 270.0])
def test_airspeed_hold_and_crab_in_a_20_m_s_wind(wind_from_deg: float) -> None:
    """The leg runs north; the wind blows from each of four directions at 20 m/s."""
    to = math.radians(wind_from_deg) + math.pi
    wind = 20.0 * np.array([math.cos(to), math.sin(to), 0.0])
    r = _straight_leg(wind, speed_mode=0)
    assert np.max(np.abs(r["xtrack"])) <= 5.0  # the steady cross-track bound
    np.testing.assert_allclose(r["airspeed"], V, rtol=0.01)
    # The wind triangle: heading = course - asin(crosswind / airspeed); wings level.
    crab = -math.asin(wind[1] / V)
    np.testing.assert_allclose(r["heading"], crab, atol=math.radians(0.5))
    assert np.max(np.abs(r["bank"])) < math.radians(1.0)


def test_ground_speed_mode_holds_the_ground_speed() -> None:
    wind = np.array([-20.0, 0.0, 0.0])  # a 20 m/s headwind on the northbound leg
    r = _straight_leg(wind, speed_mode=1)
    np.testing.assert_allclose(r["ground"], V, rtol=0.01)
    np.testing.assert_allclose(r["airspeed"], V + 20.0, rtol=0.01)


def test_a_bad_wind_input_is_flown_as_calm_air_and_said() -> None:
    x = np.zeros(12)
    x[2], x[3] = -1000.0, V
    params = {"wp_count": 1, "wp00_n_x": 10000.0, "wp00_n_z": -1000.0}
    calm = build_controller(params).step(0.0, x)
    for bad in (np.array([np.nan, 0.0, 0.0]), np.array([0.0, 1e6, 0.0]), np.array([1.0, 2.0])):
        res = build_controller(params).step(0.0, x, None, bad)
        assert res.status == calm.status == 0
        np.testing.assert_array_equal(res.u, calm.u)
        assert any("wind_n" in m and "calm air" in m for m in res.messages), res.messages


def _scenario(wind_n: list[float], error: list[float]) -> dict:
    return {
        "name": "wind_fed",
        "simulation": {"stop_time": 60.0, "step": 0.1, "plant": "python"},
        "aircraft": [
            {
                "name": "uav1",
                "position_ned": [0.0, 0.0, -1000.0],
                "speed": V,
                "waypoints_ned": [[20000.0, 0.0, -1000.0]],
                "plant": {"wind_n_x": wind_n[0], "wind_n_y": wind_n[1], "wind_n_z": wind_n[2]},
                "wind_estimate_error_ned": error,
            }
        ],
    }


def test_the_master_feeds_the_plants_wind_and_the_estimate_error(fmus: dict) -> None:
    """Through the controller FMU: the wind reaches it; an estimate error of minus the wind is
    calm air to the controller, which then slips instead of crabbing."""
    known = run(parse_scenario(_scenario([0.0, 15.0, 0.0], [0.0, 0.0, 0.0])), fmus["controller"], None, False)
    unknown = run(parse_scenario(_scenario([0.0, 15.0, 0.0], [0.0, -15.0, 0.0])), fmus["controller"], None, False)
    for res, crab in ((known, -math.asin(15.0 / V)), (unknown, 0.0)):
        ac = res.aircraft[0]
        last = slice(-200, None)
        psi = ac.signal("psi")[last]
        np.testing.assert_allclose(psi, crab, atol=math.radians(1.0))
    air = known.aircraft[0].signal("airspeed")[-200:]
    np.testing.assert_allclose(air, V, rtol=0.01)
    assert np.max(np.abs(known.aircraft[0].signal("cross_track_error")[-200:])) <= 5.0


@pytest.mark.parametrize(
    "name, wind_from_deg", [("head_on", 0.0), ("head_on", 90.0), ("crossing_right", 180.0), ("crossing_right", 270.0)]
)
def test_encounters_in_a_20_m_s_wind_keep_the_safety_distance(fmus: dict, name: str, wind_from_deg: float) -> None:
    """Shipped encounters in a 20 m/s head wind, crosswind and tail wind (all 16 of head-on and
    crossing, 10 and 20 m/s, four directions: benchmarks/wind_encounters.py). The keep-out holds,
    and the airspeed stays within 5 % of the command on every sample after the first 5 s (measured:
    at most 1.6 %; 5.2 % in the head-on crosswind's avoidance turn before the references took the
    wind at the plan's attitudes), with no sample beyond a protection."""
    from orchestrator.metrics import run_metrics
    from orchestrator.scenario import load_scenario, shipped_scenarios

    scn = load_scenario(shipped_scenarios()[name])
    scn.simulation.plant = "python"
    scn.set_wind(20.0, wind_from_deg)
    res = run(scn, fmus["controller"], None, progress=False)
    m = run_metrics(res)
    pairs = m["pairs"]
    assert pairs and not any(p["loss_of_separation"] or p["nmac"] for p in pairs), pairs
    assert all(p["min_separation"] >= scn.simulation.safety_distance for p in pairs)
    air = res.aircraft[0].signal("airspeed")[50:]
    np.testing.assert_allclose(air, V, rtol=0.05)
    assert m["aircraft"]["uav1"]["limit_exceedances_total"] == 0


def test_a_wind_estimate_beyond_the_controller_input_range_is_a_scenario_error() -> None:
    from orchestrator.scenario import ScenarioError

    with pytest.raises(ScenarioError, match=r"aircraft\[0\]\.wind_estimate_error_ned.*within \+-150 m/s"):
        parse_scenario(_scenario([100.0, 0.0, 0.0], [100.0, 0.0, 0.0]))
    parse_scenario(_scenario([100.0, 0.0, 0.0], [-50.0, 0.0, 0.0]))  # 50 m/s: fine


@pytest.mark.parametrize("wind_from_deg", [0.0, 90.0, 180.0, 270.0])
def test_fly_by_turns_in_a_20_m_s_wind(fmus: dict, wind_from_deg: float) -> None:
    """A mission of two 90 deg right turns (north, east, south legs of 5 km) in a 20 m/s wind
    from each of four directions: the turns are sized for the wind, overshoot and counter-bank stay
    within 3 deg, every waypoint is passed within its allowance, the legs are tracked within 5 m."""
    from orchestrator.metrics import WAYPOINT_TOLERANCE, run_metrics

    to = math.radians(wind_from_deg) + math.pi
    wind = 20.0 * np.array([math.cos(to), math.sin(to), 0.0])
    data = {
        "name": "wind_turns",
        "simulation": {"stop_time": 215.0, "step": 0.1, "plant": "python"},
        "aircraft": [
            {
                "name": "uav1",
                "position_ned": [0.0, 0.0, -1000.0],
                "speed": V + float(wind[0]),  # body-x speed over ground: airspeed 75 m/s heading north
                "waypoints_ned": [[5000.0, 0.0, -1000.0], [5000.0, 5000.0, -1000.0], [0.0, 5000.0, -1000.0]],
                "plant": {"wind_n_x": float(wind[0]), "wind_n_y": float(wind[1]), "wind_n_z": 0.0},
            }
        ],
    }
    a = run_metrics(run(parse_scenario(data), fmus["controller"], None, progress=False))["aircraft"]["uav1"]
    assert len(a["turns"]) == 2 and a["mission_complete"]
    for x in a["turns"]:
        assert x["overshoot"] <= math.radians(3.0) and x["counter_bank"] <= math.radians(3.0), x
    # The 90 deg turns at 75 m/s in a 20 m/s wind: R = 75 * 95 / (g tan(0.75 bank_max)), passing
    # R (sqrt 2 - 1).
    R = 75.0 * 95.0 / (P.g * math.tan(0.75 * 0.7854))
    assert a["waypoint_allowance"][:2] == pytest.approx([R * (math.sqrt(2.0) - 1.0)] * 2, rel=1e-3)
    assert all(d <= x + WAYPOINT_TOLERANCE for d, x in zip(a["waypoint_miss"], a["waypoint_allowance"]))
    assert all(leg["steady"] is not None and leg["steady"] <= 5.0 for leg in a["legs"]), a["legs"]
    assert a["airspeed_max_dev_percent"] <= 5.0 and a["extra_path_percent"] <= 0.0
