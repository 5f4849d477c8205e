"""Flight-path quality (orchestrator/flight_path.py) on synthetic trajectories with hand-computed answers,
and in closed loop through the master: the default scenario and the shipped missions (fly-by turns),
and a waypoint inside an obstacle."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from fmu_src.fmi.variables import CONTROLLER_VARIABLES, PLANT_VARIABLES
from orchestrator import flight_path as fp
from orchestrator.master import AircraftRecord, RunResult, run
from orchestrator.metrics import (
    CONTROLLER_DEFAULTS,
    WAYPOINT_TOLERANCE,
    aircraft_metrics,
    controller_parameter_values,
    format_summary,
    run_metrics,
)
from orchestrator.scenario import load_scenario, parse_scenario

H = 0.1  # communication step, s
V = 75.0  # speed, m/s


def _grid(duration: float) -> np.ndarray:
    """Communication points ``k h`` as the master makes them."""
    return np.arange(int(round(duration / H)) + 1) * H


def _v_n(chi: np.ndarray, speed: float = V) -> np.ndarray:
    """Level ground velocity along the track ``chi``, NED."""
    return np.column_stack([speed * np.cos(chi), speed * np.sin(chi), np.zeros_like(chi)])


def _turn_case(direction: float, new_course_deg: float, peak_deg: float, e0: float = 100.0):
    """A turn at row 200 (t = 20 s) from course 0 to ``direction * new_course_deg``.

    The track turns at 10 deg/s from 0 to ``direction * peak_deg``, comes back at 2 deg/s to the new
    course and stays there. The bank is ``30 deg`` in the turn direction while turning in, ``2 deg``
    against it while coming back, 0 otherwise. The cross-track error on the new leg falls linearly
    from ``e0`` at 5 m/s (100 m: within 10 m from 18 s after the switch on), then stays 0.
    """
    t = _grid(120.0)
    ks = 200
    n = len(t)
    tau = t - t[ks]
    course = math.radians(new_course_deg)
    peak = math.radians(peak_deg)
    rate_in, rate_back = math.radians(10.0), math.radians(2.0)
    t_in = peak / rate_in
    t_back = t_in + (peak - course) / rate_back
    mag = np.where(
        tau < 0, 0.0, np.where(tau < t_in, rate_in * tau, np.maximum(peak - rate_back * (tau - t_in), course))
    )
    chi = direction * mag
    phi = direction * np.where((tau >= 0) & (tau < t_in), math.radians(30.0), 0.0)
    phi = np.where((tau >= t_in) & (tau < t_back), -direction * math.radians(2.0), phi)
    wp_index = np.where(np.arange(n) < ks, 0, 1)
    e = np.where(tau < 0, 0.0, np.maximum(e0 - 5.0 * tau, 0.0))
    start = np.array([0.0, 0.0, -1000.0])
    w0 = np.array([2000.0, 0.0, -1000.0])
    w1 = w0 + 2000.0 * np.array([math.cos(direction * course), math.sin(direction * course), 0.0])
    return t, wp_index, _v_n(chi), phi, e, fp.leg_courses(start, np.array([w0, w1]))


@pytest.mark.parametrize("direction", [1.0, -1.0], ids=["right", "left"])
def test_a_90_degree_turn_overshot_by_5_degrees(direction: float) -> None:
    t, wp, v_n, phi, e, courses = _turn_case(direction, 90.0, 95.0)
    np.testing.assert_allclose(courses, [0.0, direction * math.pi / 2], atol=1e-12)
    (turn,) = fp.turns(t, wp, fp.track_angle(v_n), phi, e, courses)
    assert turn.leg == 1 and turn.time == pytest.approx(20.0)
    assert turn.angle == pytest.approx(direction * math.pi / 2)
    assert turn.overshoot == pytest.approx(math.radians(5.0), abs=1e-9)
    assert turn.overshoot_time == pytest.approx(20.0 + 9.5, abs=H / 2)  # 95 deg at 10 deg/s
    assert turn.counter_bank == pytest.approx(math.radians(2.0), abs=1e-12)
    # |e| = 100 - 5 tau <= 10 from tau = 18 s on, and stays.
    assert turn.settling_time == pytest.approx(18.0, abs=1e-9)


def test_a_turn_through_180_degrees_is_not_taken_the_wrong_way_round() -> None:
    # New course 175 deg (right turn); the track goes on to 185 deg = -175 deg wrapped: 10 deg past,
    # 18.5 s after the switch (settled after 38 s).
    t, wp, v_n, phi, e, courses = _turn_case(1.0, 175.0, 185.0, e0=200.0)
    (turn,) = fp.turns(t, wp, fp.track_angle(v_n), phi, e, courses)
    assert turn.angle == pytest.approx(math.radians(175.0))
    assert turn.overshoot == pytest.approx(math.radians(10.0), abs=1e-9)
    # The same track 8 deg further left: at the switch it is 183 deg short of the new course
    # (wrapped: 177 deg past it), and peaks 2 deg past it.
    off = fp.track_angle(v_n) - math.radians(8.0)
    (turn,) = fp.turns(t, wp, off, phi, e, courses)
    assert turn.overshoot == pytest.approx(math.radians(2.0), abs=1e-9)


def test_a_turn_without_overshoot_has_none() -> None:
    t, wp, v_n, phi, e, courses = _turn_case(1.0, 90.0, 90.0)
    (turn,) = fp.turns(t, wp, fp.track_angle(v_n), phi, e, courses)
    assert turn.overshoot == 0.0 and turn.overshoot_time is None and turn.counter_bank == 0.0


def test_crabbing_in_a_crosswind_is_no_overshoot() -> None:
    """Right turn from north to east with 10 m/s of wind towards the north: to track east, the aircraft
    heads 7.66 deg past east (asin(10/75)). The heading overshoots; the track does not."""
    t = _grid(100.0)
    ks, wind = 200, np.array([10.0, 0.0])
    crab = math.asin(wind[0] / V)
    psi_end = math.pi / 2 + crab
    tau = t - t[ks]
    psi = np.clip(math.radians(10.0) * tau, 0.0, psi_end)  # the heading turns at 10 deg/s, then holds
    air = V * np.column_stack([np.cos(psi), np.sin(psi)])
    air[: ks + 1] = [V - wind[0], 0.0]  # before the turn: heading north, the wind along the track
    v_n = np.column_stack([air + wind, np.zeros(len(t))])
    phi = np.where((tau >= 0) & (psi < psi_end), math.radians(30.0), 0.0)
    e = np.where(tau < 0, 0.0, np.maximum(60.0 - 5.0 * tau, 0.0))
    wp = np.where(np.arange(len(t)) < ks, 0, 1)
    courses = np.array([0.0, math.pi / 2])
    track = fp.track_angle(v_n)
    assert np.degrees(psi.max() - math.pi / 2) == pytest.approx(7.66, abs=0.01)  # the heading is past east
    assert track[-1] == pytest.approx(math.pi / 2, abs=1e-12)  # the track is on east
    (turn,) = fp.turns(t, wp, track, phi, e, courses)
    assert turn.overshoot == pytest.approx(0.0, abs=1e-12)
    assert turn.counter_bank == 0.0
    assert turn.settling_time == pytest.approx(10.0, abs=1e-9)


def test_completing_the_mission_is_no_turn_and_no_leg() -> None:
    t, wp, v_n, phi, e, courses = _turn_case(1.0, 90.0, 95.0)
    wp = wp.copy()
    wp[900:] = 2  # both waypoints done at row 900
    e = np.where(np.arange(len(t)) >= 900, 0.0, e)
    assert len(fp.turns(t, wp, fp.track_angle(v_n), phi, e, courses)) == 1
    legs = fp.leg_cross_track(t, wp, e, len(courses))
    assert [(x.leg, x.start_time, x.end_time) for x in legs] == [
        (0, pytest.approx(0.1), pytest.approx(19.9)),
        (1, pytest.approx(20.0), pytest.approx(89.9)),
    ]


def test_cross_track_steady_and_max_of_a_known_profile() -> None:
    """One leg on rows 1 .. 1000: e rises from -50 m by 0.25 m a row to 0 at row 201 (|e| <= 10 m from
    row 161 on); then +3 m to row 600 and -1 m after. Settled at row 161 (t = 16.1 s): 840 rows, the
    second half rows 581 .. 1000: 20 rows of 3 m and 400 of 1 m: the median is 1 m."""
    t = _grid(100.0)
    k = np.arange(len(t))
    e = np.where(k <= 201, -50.0 + 0.25 * (k - 1), np.where(k <= 600, 3.0, -1.0))
    e[0] = 0.0  # row 0: the start value
    wp = np.zeros(len(t))
    assert fp.settle_row(t, e, 1, len(t)) == 161
    (leg,) = fp.leg_cross_track(t, wp, e, 1)
    assert leg.max == 50.0
    assert leg.settled_time == pytest.approx(16.1)
    assert leg.steady == 1.0


def test_a_leg_that_never_settles_has_no_steady_value() -> None:
    t = _grid(50.0)
    e = np.full(len(t), 20.0)
    (leg,) = fp.leg_cross_track(t, np.zeros(len(t)), e, 1)
    assert leg.max == 20.0 and leg.steady is None and leg.settled_time is None


def test_crossing_the_leg_is_not_settling() -> None:
    """|e| passes through the band for 0.4 s at 50 m/s (hold 10 s here), then stays in it from 30 s on."""
    t = _grid(60.0)
    e = np.where(t < 4.0, 100.0 - 50.0 * t, np.where(t < 30.0, -100.0, 0.0))
    assert np.any(np.abs(e[:41]) <= 10.0)  # it does pass through the band
    k = fp.settle_row(t, e, 0, len(t), hold=10.0)
    assert t[k] == pytest.approx(30.0)
    # Within the band to the end of the leg, but for less than the hold time: not settled.
    assert np.all(np.abs(e[18:22]) <= 10.0)
    assert fp.settle_row(t, e, 0, 22, hold=10.0) is None
    assert fp.settle_row(t, e, 0, 22, hold=0.3) == 18
    # The hold is complete on the last row of the leg: settled (row 300 at 30 s, row 400 at 40 s).
    assert fp.settle_row(t, e, 0, 401, hold=10.0) == 300
    assert fp.settle_row(t, e, 0, 400, hold=10.0) is None


def test_speed_band_after_5_s() -> None:
    t = _grid(60.0)
    airspeed = np.where(t < 5.0, 60.0, np.where(t < 30.0, 74.0, 77.0))
    v_n = np.tile([70.0, 0.0, 3.0], (len(t), 1))  # 70 m/s horizontally, climbing at 3 m/s
    b = fp.speed_band(t, airspeed, fp.ground_speed(v_n), 75.0)
    assert (b.airspeed_min, b.airspeed_max) == (74.0, 77.0)
    assert b.airspeed_max_dev_percent == pytest.approx(100.0 * 2.0 / 75.0)
    assert b.ground_speed_min == b.ground_speed_max == 70.0
    assert b.ground_speed_max_dev_percent == pytest.approx(100.0 * 5.0 / 75.0)
    assert fp.speed_band(t[:10], airspeed[:10], airspeed[:10], 75.0).airspeed_min is None


def test_a_bank_trace_beyond_the_limit_in_3_samples() -> None:
    n = 100
    phi = np.zeros(n)
    phi[[10, 11, 50]] = [0.80, 0.90, -0.85]
    phi[60] = 0.7854  # on the limit: not beyond it
    airspeed = np.full(n, 75.0)
    airspeed[70] = 49.0
    signals = {"phi": phi, "theta": np.full(n, 0.1), "airspeed": airspeed, "climb_rate": np.zeros(n)}
    params = {"bank_max": 0.7854, "pitch_max": 0.5236, "speed_min": 50.0, "speed_max": 100.0}
    checked, unchecked = fp.limit_exceedances(signals, params)
    got = {x.name: (x.samples, x.worst) for x in checked}
    assert got == {
        "bank": (3, 0.90),
        "pitch": (0, 0.1),
        "speed_low": (1, 49.0),
        "speed_high": (0, 75.0),
    }
    assert unchecked == ["stall", "climb_rate", "descent_rate"]  # no parameter given, or no signal


def test_a_new_limit_is_one_line_of_the_table() -> None:
    n = 50
    climb = np.zeros(n)
    climb[[3, 4]] = [6.0, 7.5]
    signals = {"airspeed": np.full(n, 60.0), "climb_rate": climb, "descent_rate": -climb}
    params = {"stall_speed": 62.0, "vs_climb_max": 5.0, "vs_descent_max": 4.0}
    checked, unchecked = fp.limit_exceedances(signals, params)
    got = {x.name: (x.samples, x.worst) for x in checked}
    assert got == {"stall": (n, 60.0), "climb_rate": (2, 7.5), "descent_rate": (0, 0.0)}
    assert unchecked == ["bank", "pitch", "speed_low", "speed_high"]
    table = [*fp.LIMITS, fp.Limit("sideways", "airspeed", "airspeed_cap", "above")]
    checked, _ = fp.limit_exceedances(signals, {**params, "airspeed_cap": 59.0}, table)
    assert checked[-1].name == "sideways" and checked[-1].samples == n
    with pytest.raises(ValueError, match="side"):
        fp.limit_exceedances(signals, params, [fp.Limit("x", "airspeed", "stall_speed", "beyond")])


def test_every_protection_of_the_controller_is_a_limit() -> None:
    """Each protection parameter of the controller's table is checked by a line of LIMITS."""
    names = {v.name for v in CONTROLLER_VARIABLES if v.causality == "parameter"}
    protections = {"bank_max", "pitch_max", "speed_min", "speed_max", "stall_speed", "vs_climb_max", "vs_descent_max"}
    assert protections <= names
    assert {lim.parameter for lim in fp.LIMITS} == protections


# --- through metrics.py ------------------------------------------------------------------------


def _record(t: np.ndarray, values: dict[str, np.ndarray], waypoints: np.ndarray, overrides: dict) -> AircraftRecord:
    """An AircraftRecord with every output of both FMUs: ``values`` where given, else 0."""
    pn = [v.name for v in PLANT_VARIABLES if v.causality == "output"]
    cn = [v.name for v in CONTROLLER_VARIABLES if v.causality == "output"]
    col = lambda n: np.broadcast_to(np.asarray(values.get(n, 0.0), float), t.shape)  # noqa: E731
    return AircraftRecord(
        "uav1",
        pn,
        cn,
        np.column_stack([col(n) for n in pn]),
        np.column_stack([col(n) for n in cn]),
        controller_parameters=overrides,
        waypoints_ned=waypoints,
    )


def test_aircraft_metrics_carry_the_flight_path_with_the_default_limits() -> None:
    t, wp, v_n, phi, e, _ = _turn_case(1.0, 90.0, 95.0)
    phi = phi.copy()
    phi[[300, 301, 302]] = 0.80  # beyond the default bank_max 0.7854, 3 samples
    values = {
        "wp_index": wp,
        "cross_track_error": e,
        "phi": phi,
        "v_n_x": v_n[:, 0],
        "v_n_y": v_n[:, 1],
        "v_n_z": v_n[:, 2],
        "v_b_x": V,
        "airspeed": V,
        # On the new (east-going) leg from (2000, 0) the distance right of its line is south: the
        # settling of the turn is measured on the positions, so they carry the same error.
        "p_n_x": np.where(wp == 1, 2000.0 - e, np.minimum(V * t, 2000.0)),
        "p_n_y": np.where(wp == 1, V * (t - 20.0), 0.0),
        "p_n_z": -1000.0,
    }
    ac = _record(t, values, np.array([[2000.0, 0.0, -1000.0], [2000.0, 2000.0, -1000.0]]), {"speed_cmd": 75.0})
    assert controller_parameter_values(ac)["bank_max"] == 0.7854  # the table's start value
    m = aircraft_metrics(ac, t)
    assert [x["leg"] for x in m["turns"]] == [1]
    assert m["turn_overshoot_max"] == pytest.approx(math.radians(5.0), abs=1e-9)
    assert m["turn_settling_time_max"] == pytest.approx(18.0) and m["turns_unsettled"] == 0
    assert [x["leg"] for x in m["legs"]] == [0, 1] and m["cross_track_max"] == 100.0
    assert m["limit_exceedances"]["bank"]["samples"] == 3 and m["limit_exceedances_total"] == 3
    assert m["airspeed_max_dev_percent"] == 0.0
    json.dumps(m, allow_nan=False)
    ac_strict = _record(t, values, ac.waypoints_ned, {"bank_max": 0.7})  # the recorded override wins
    assert aircraft_metrics(ac_strict, t)["limit_exceedances"]["bank"]["limit"] == 0.7


# --- closed loop -------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def default_run(fmus) -> RunResult:
    return run(load_scenario("default"), fmus["controller"], fmus["plant"], progress=False)


def test_default_scenario_flight_path_metrics(default_run: RunResult, tmp_path) -> None:
    """The keys are there, no limit is exceeded, every turn settles (the numbers: the fly-by tests below)."""
    m = run_metrics(default_run)
    a = m["aircraft"]["uav1"]
    assert a["limit_exceedances_total"] == 0
    assert set(a["limit_exceedances"]) == {lim.name for lim in fp.LIMITS} and a["limits_unchecked"] == []
    assert [x["leg"] for x in a["turns"]] == [1, 2, 3]  # the switch to "mission complete" is no turn
    assert [x["leg"] for x in a["legs"]] == [0, 1, 2, 3]
    assert all(x["overshoot"] >= 0.0 and x["counter_bank"] >= 0.0 for x in a["turns"])
    assert all(x["settling_time"] is None or x["settling_time"] > 0.0 for x in a["turns"])
    assert all(x["steady"] is None or 0.0 <= x["steady"] <= x["max"] for x in a["legs"])
    assert a["turn_overshoot_max"] == max(x["overshoot"] for x in a["turns"])
    assert 0.0 < a["airspeed_max_dev_percent"] < 5.0
    json.dumps(m, allow_nan=False)
    s = format_summary(m)
    assert "turns (track overshoot" in s and "limit exceedances 0" in s
    from orchestrator.plots import plot_flight_path

    assert plot_flight_path(default_run, default_run.aircraft[0], tmp_path / "fp.png").stat().st_size > 10_000


def test_a_short_run_without_turns_still_has_the_keys(fmus) -> None:
    scn = parse_scenario(
        {
            "name": "short",
            "simulation": {"stop_time": 3.0},
            "aircraft": [
                {
                    "name": "uav1",
                    "position_ned": [0.0, 0.0, -1000.0],
                    "speed": 75.0,
                    "heading": 0.0,
                    "waypoints_ned": [[3000.0, 0.0, -1000.0]],
                }
            ],
        }
    )
    a = run_metrics(run(scn, fmus["controller"], fmus["plant"], progress=False))["aircraft"]["uav1"]
    assert a["turns"] == [] and a["turn_overshoot_max"] is None and a["airspeed_min"] is None
    assert len(a["legs"]) == 1 and a["limit_exceedances_total"] == 0


# --- fly-by turns in closed loop (the acceptance numbers of the flight path) -----------------------

TURN_TOLERANCE = math.radians(3.0)


def _assert_fly_by_quality(a: dict, n_turns: int) -> None:
    """Overshoot and counter-bank within 3 deg in every turn flown without avoidance, every waypoint
    passed within its fly-by allowance plus the tolerance, no extra path, no limit exceeded."""
    clean = [x for x in a["turns"] if not x["avoiding"]]
    assert len(clean) == n_turns, a["turns"]
    for x in clean:
        assert x["overshoot"] <= TURN_TOLERANCE and x["counter_bank"] <= TURN_TOLERANCE, x
        assert x["settling_time"] is not None, x
    assert a["mission_complete"] and a["waypoints_reached"] == a["waypoints_total"]
    for miss, allow in zip(a["waypoint_miss"], a["waypoint_allowance"]):
        assert miss <= allow + WAYPOINT_TOLERANCE, (a["waypoint_miss"], a["waypoint_allowance"])
    assert all(x > 0.0 for x in a["waypoint_allowance"][:-1]) and a["waypoint_allowance"][-1] == 0.0
    assert a["extra_path_percent"] <= 0.0
    assert a["limit_exceedances_total"] == 0, a["limit_exceedances"]


def test_default_mission_flies_by_its_turns(default_run: RunResult) -> None:
    a = run_metrics(default_run)["aircraft"]["uav1"]
    _assert_fly_by_quality(a, 3)
    # The passing distance of each turn is the geometry's: 90, 63 and 90 deg at the reference bank.
    assert a["waypoint_allowance"][:3] == pytest.approx([355.6, 150.7, 355.6], abs=0.5)
    assert a["cross_track_max"] <= 10.0  # from the arcs as well as the legs


@pytest.mark.parametrize("name", ["mission_survey", "mission_triangle", "mission_climb"])
def test_shipped_missions_fly_by_their_turns(fmus, name: str) -> None:
    """Without avoidance (their obstacles are placed to be avoided, which is not a turn)."""
    scn = load_scenario(name)
    scn.set_avoidance(False)
    a = run_metrics(run(scn, fmus["controller"], fmus["plant"], progress=False))["aircraft"]["uav1"]
    _assert_fly_by_quality(a, len(scn.aircraft[0].waypoints_ned) - 1)


def test_a_waypoint_inside_an_obstacle_is_reached_at_the_keep_out_boundary(fmus) -> None:
    """A tower on a waypoint: the aircraft avoids it, the guidance sequences the waypoint as it
    passes abeam, the mission completes, and the metrics count the waypoint at the boundary."""
    scn = parse_scenario(
        {
            "name": "tower_on_waypoint",
            "simulation": {"stop_time": 95.0},
            "aircraft": [
                {
                    "name": "uav1",
                    "position_ned": [0.0, 0.0, -1000.0],
                    "heading": 0.0,
                    "waypoints_ned": [[3000.0, 0.0, -1000.0], [6500.0, 0.0, -1000.0]],
                }
            ],
            "obstacle": [{"name": "tower", "kind": "cylinder", "position_ned": [3000.0, 0.0, 0.0], "radius": 60.0}],
        }
    )
    m = run_metrics(run(scn, fmus["controller"], fmus["plant"], progress=False))
    a = m["aircraft"]["uav1"]
    keep_out = 60.0 + m["safety_distance"] + CONTROLLER_DEFAULTS["safety_margin"]
    assert a["waypoint_allowance"][0] == pytest.approx(keep_out)
    assert m["waypoint_tolerance"] + keep_out >= a["waypoint_miss"][0] >= 60.0 + m["safety_distance"]
    assert a["waypoints_reached"] == 2 and a["mission_complete"]
    assert all(p["min_separation"] >= m["safety_distance"] for p in m["pairs"])
