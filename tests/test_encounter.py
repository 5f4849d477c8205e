"""Encounter classification under the rules of the air (fmu_src/mpc/encounter.py): every class in
rotated, mirrored and swapped geometries, the band boundaries, the symmetry of the roles, wind; the
pair metrics (orchestrator/metrics.py) on synthetic records with hand-computed answers."""

from __future__ import annotations

import json
import math
import zlib

import numpy as np
import pytest

from fmu_src.fmi.variables import CONTROLLER_VARIABLES, PLANT_VARIABLES
from fmu_src.mpc import encounter as enc
from fmu_src.mpc.encounter import EncounterClass as C
from fmu_src.mpc.encounter import OwnshipRole as R
from orchestrator.master import AircraftRecord, ObjectRecord, RunResult, run
from orchestrator.metrics import encounter_metrics, format_suite, format_summary, run_metrics, suite_row
from orchestrator.scenario import load_scenario, parse_scenario

V = 75.0
ALT = -1000.0  # NED z of the encounters, m


def _e(deg: float) -> np.ndarray:
    """Unit horizontal vector along the track ``deg`` (NED)."""
    a = math.radians(deg)
    return np.array([math.cos(a), math.sin(a), 0.0])


def _collision(chi_o: float, v_o: float, chi_i: float, v_i: float, t_c: float = 60.0, miss=(0.0, 0.0)):
    """Ownship at (0, 0, ALT) on track ``chi_o`` (deg) at ``v_o``; the intruder on ``chi_i`` at ``v_i``
    placed to meet it at ``t_c`` s, shifted by ``miss`` (north, east) m. Returns p_o, v_o, p_i, v_i."""
    p_o = np.array([0.0, 0.0, ALT])
    vo, vi = v_o * _e(chi_o), v_i * _e(chi_i)
    p_i = p_o + (vo - vi) * t_c + np.array([miss[0], miss[1], 0.0])
    return p_o, vo, p_i, vi


def _classify(g, **kw) -> C:
    return C(int(enc.classify(*g, **kw)))


def _rotate(g, theta: float, shift=(0.0, 0.0, 0.0), mirror: bool = False):
    """The whole encounter rotated by ``theta`` (rad) about the vertical, shifted, optionally mirrored
    east to west (before the rotation)."""
    c, s = math.cos(theta), math.sin(theta)
    m = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ np.diag([1.0, -1.0 if mirror else 1.0, 1.0])
    p_o, v_o, p_i, v_i = g
    return m @ p_o + shift, m @ v_o, m @ p_i + shift, m @ v_i


def _swap(g):
    p_o, v_o, p_i, v_i = g
    return p_i, v_i, p_o, v_o


# Geometries whose class follows from the rules by hand (ownship on track 0, north).
CASES = {
    "head-on, exact": (_collision(0, V, 180, V), C.HEAD_ON),
    "head-on, 10 deg off reciprocal": (_collision(0, V, 190, V), C.HEAD_ON),
    "head-on, 8 deg off, slow intruder": (_collision(0, V, 172, 40), C.HEAD_ON),
    "head-on, passing 300 m apart": (_collision(0, V, 180, V, miss=(0.0, 300.0)), C.HEAD_ON),
    "crossing at 90 deg from the right": (_collision(0, V, 270, V), C.CONVERGING_RIGHT),
    "oblique from the right (track 225)": (_collision(0, V, 225, V), C.CONVERGING_RIGHT),
    "from the right, slower (track 300)": (_collision(0, V, 300, 60), C.CONVERGING_RIGHT),
    "crossing at 90 deg from the left": (_collision(0, V, 90, V), C.CONVERGING_LEFT),
    "oblique from the left (track 135)": (_collision(0, V, 135, V), C.CONVERGING_LEFT),
    # Ahead-left, slower, on track 60: it approaches from 49 deg left; we come from 71 deg off its nose.
    "from the left, slower (track 60)": (_collision(0, V, 60, 60), C.CONVERGING_LEFT),
    "overtaking on the same track": (_collision(0, V, 0, 40), C.OVERTAKING),
    # A 40 m/s intruder on track 30: we come from 124 deg off its nose, within 70 deg of its tail.
    "overtaking, 30 deg off its track": (_collision(0, V, 30, 40), C.OVERTAKING),
    "overtaken on the same track": (_collision(0, 40, 0, V), C.OVERTAKEN),
    "overtaken from 30 deg off our track": (_swap(_collision(0, V, 30, 40)), C.OVERTAKEN),
    "diverging behind us": ((np.array([0, 0, ALT]), V * _e(0), np.array([-2000, 0, ALT]), V * _e(180)), C.NO_CONFLICT),
    "head-on passing 2 km apart": (_collision(0, V, 180, V, miss=(0.0, 2000.0)), C.NO_CONFLICT),
    "head-on, CPA in 200 s": (_collision(0, V, 180, V, t_c=200.0), C.NO_CONFLICT),
    "ahead on our track, faster": (_collision(0, 40, 0, V, t_c=-30.0), C.NO_CONFLICT),
}
CASES["head-on, 300 m above"] = (
    tuple(x + d for x, d in zip(_collision(0, V, 180, V), ([0, 0, 0], 0, [0, 0, -300.0], 0))),
    C.NO_CONFLICT,
)


@pytest.mark.parametrize("name", list(CASES))
def test_each_class_is_invariant_under_rotation_translation_and_mirroring(name: str) -> None:
    g, want = CASES[name]
    assert _classify(g) == want
    assert int(enc.role(int(want))) == want.role
    rng = np.random.default_rng(zlib.crc32(name.encode()))
    mirror = {C.CONVERGING_RIGHT: C.CONVERGING_LEFT, C.CONVERGING_LEFT: C.CONVERGING_RIGHT}
    for _ in range(25):
        theta = rng.uniform(-math.pi, math.pi)
        shift = np.array([*rng.uniform(-5e4, 5e4, 2), rng.uniform(-500.0, 500.0)])
        assert _classify(_rotate(g, theta, shift)) == want
        # East and west exchanged: left and right exchange, nothing else.
        assert _classify(_rotate(g, theta, shift, mirror=True)) == mirror.get(want, want)
        # The intruder's view of the same encounter.
        assert _classify(_swap(_rotate(g, theta, shift))) == want.mirrored


def test_the_mirrored_class_and_the_roles() -> None:
    assert {c: c.mirrored.mirrored for c in C} == {c: c for c in C}
    assert C.HEAD_ON.role == R.TURN_RIGHT and C.HEAD_ON.mirrored == C.HEAD_ON
    assert (C.CONVERGING_RIGHT.role, C.CONVERGING_LEFT.role) == (R.GIVE_WAY, R.STAND_ON)
    assert (C.OVERTAKING.role, C.OVERTAKEN.role) == (R.GIVE_WAY, R.STAND_ON)
    assert C.NO_CONFLICT.role == R.NONE
    assert all(c.description and r.description for c in C for r in R)
    np.testing.assert_array_equal(enc.role(np.array([int(c) for c in C])), [int(c.role) for c in C])


def test_random_encounters_give_exactly_one_give_way_aircraft_when_converging() -> None:
    """Near collision courses with random tracks, speeds and miss distances, classified by both aircraft."""
    rng = np.random.default_rng(2024)
    n = 4000
    chi = rng.uniform(-180.0, 180.0, (n, 2))
    speed = rng.uniform(30.0, 95.0, (n, 2))
    geoms = [
        _collision(chi[k, 0], speed[k, 0], chi[k, 1], speed[k, 1], rng.uniform(20.0, 150.0), rng.uniform(-400, 400, 2))
        for k in range(n)
    ]
    p_o, v_o, p_i, v_i = (np.array(x) for x in zip(*geoms))
    a = enc.classify(p_o, v_o, p_i, v_i)  # vectorised over the n encounters
    b = enc.classify(p_i, v_i, p_o, v_o)
    assert [C(int(x)).mirrored for x in a] == [C(int(x)) for x in b]
    ra, rb = enc.role(a), enc.role(b)
    converging = np.isin(a, [C.CONVERGING_RIGHT, C.CONVERGING_LEFT])
    assert np.all((ra[converging] == R.GIVE_WAY) != (rb[converging] == R.GIVE_WAY))
    assert np.all((ra == R.TURN_RIGHT) == (rb == R.TURN_RIGHT))
    overtake = np.isin(a, [C.OVERTAKING, C.OVERTAKEN])
    assert np.all((ra[overtake] == R.GIVE_WAY) != (rb[overtake] == R.GIVE_WAY))
    # Every class occurs among them, and the scalar calls agree with the vectorised one.
    assert set(np.unique(a)) == {int(c) for c in C}
    assert all(_classify(geoms[k]) == a[k] for k in range(0, n, 97))


@pytest.mark.parametrize("side", [1.0, -1.0], ids=["left", "right"])
def test_the_head_on_band_is_15_degrees_off_reciprocal(side: float) -> None:
    inside = _classify(_collision(0, V, 180.0 - side * 14.9, V))
    outside = _classify(_collision(0, V, 180.0 - side * 15.1, V))
    assert inside == C.HEAD_ON
    # Track 164.9 deg (south-south-east) comes from the left, 195.1 deg from the right.
    assert outside == (C.CONVERGING_LEFT if side > 0 else C.CONVERGING_RIGHT)
    wide = enc.RulesOfTheAir(head_on_band=math.radians(20.0))
    assert _classify(_collision(0, V, 180.0 - side * 15.1, V), rules=wide) == C.HEAD_ON


@pytest.mark.parametrize("offset_deg", [0.1, -0.1])
def test_the_overtaking_sector_is_70_degrees_about_the_tail(offset_deg: float) -> None:
    """The intruder on track 0 at 40 m/s; we approach it on a collision course from 110 deg +- 0.1 deg off
    its nose (on its right side): built from the relative velocity ``v_i - v_o = 50 e(110 + offset)``."""
    v_i = 40.0 * _e(0.0)
    v_o = v_i - 50.0 * _e(110.0 + offset_deg)
    p_i = np.array([3000.0, 1000.0, ALT])
    p_o = p_i - 60.0 * (v_o - v_i)  # meets it in 60 s
    seen_by_intruder = math.degrees(float(enc.approach_bearing(v_i, v_o, 0.0)))
    assert seen_by_intruder == pytest.approx(110.0 + offset_deg)
    ours = _classify((p_o, v_o, p_i, v_i))
    theirs = _classify((p_i, v_i, p_o, v_o))
    if offset_deg > 0:
        assert (ours, theirs) == (C.OVERTAKING, C.OVERTAKEN)
    else:
        # Just ahead of the sector: converging; we are on its right, so it gives way and we stand on.
        assert (ours, theirs) == (C.CONVERGING_LEFT, C.CONVERGING_RIGHT)


def test_the_conflict_test() -> None:
    s = np.array([[9000.0, 0.0, 0.0], [9000.0, 1219.0, 0.0], [9000.0, 1220.0, 0.0], [-9000.0, 0.0, 0.0]])
    v = np.array([-150.0, 0.0, 0.0])
    # Closing with the CPA in 60 s and a miss of 0, 1219 m, 1220 m (HMD* 1219.2 m); the last is behind, opening.
    assert enc.in_conflict(s, v).tolist() == [True, True, False, False]
    short = enc.RulesOfTheAir(look_ahead=59.0)
    assert not enc.in_conflict(s[0], v, short)
    # Vertical: 200 m apart now, closing at 3 m/s: 20 m at the CPA in 60 s (within 450 ft); level at 200 m is not.
    assert enc.in_conflict(np.array([9000.0, 0.0, -200.0]), np.array([-150.0, 0.0, 3.0]))
    assert not enc.in_conflict(np.array([9000.0, 0.0, -200.0]), v)
    with pytest.raises(ValueError, match="head_on_band"):
        enc.RulesOfTheAir(head_on_band=2.0)


def test_a_head_on_in_a_20_m_s_crosswind_is_head_on_from_the_tracks() -> None:
    """Both aircraft crab into a 20 m/s wind from the west to hold reciprocal legs: the tracks are reciprocal,
    the headings 31 deg off reciprocal. Classified from the tracks it stays head-on; from the headings it
    would be a crossing."""
    wind = np.array([0.0, 20.0, 0.0])
    g = _collision(0, math.sqrt(V**2 - 20.0**2), 180, math.sqrt(V**2 - 20.0**2))
    p_o, v_o, p_i, v_i = g
    heading = [math.atan2(*(v - wind)[1::-1]) for v in (v_o, v_i)]
    crab = math.degrees(math.asin(20.0 / V))
    assert [math.degrees(h) for h in heading] == pytest.approx([-crab, -180.0 + crab])
    assert _classify(g) == _classify(_swap(g)) == C.HEAD_ON
    by_heading = _classify(g, course_own=heading[0], course_intr=heading[1])
    assert by_heading != C.HEAD_ON and by_heading.role != R.TURN_RIGHT


def test_classified_by_headings_a_uniform_wind_changes_nothing() -> None:
    """With the air velocities' directions as the references, a uniform wind added to both ground
    velocities leaves every class as in still air (the encounter in the air mass is the same)."""
    rng = np.random.default_rng(7)
    for name, (g, want) in CASES.items():
        for _ in range(10):
            w = np.array([*rng.uniform(-20.0, 20.0, 2), 0.0])
            p_o, v_o, p_i, v_i = g
            headings = {"course_own": enc.track(v_o), "course_intr": enc.track(v_i)}  # still air: heading = track
            assert _classify((p_o, v_o + w, p_i, v_i + w), **headings) == want, name


# --- pair metrics on synthetic records (orchestrator/metrics.py) ----------------------------------

H = 0.1  # communication step, s


def _grid(duration: float) -> np.ndarray:
    return np.arange(int(round(duration / H)) + 1) * H


def _record(name: str, t: np.ndarray, p_n: np.ndarray, v_n: np.ndarray, cross_track: np.ndarray) -> AircraftRecord:
    """An AircraftRecord with every output of both FMUs: positions, ground velocities, cross-track error, else 0."""
    pn = [v.name for v in PLANT_VARIABLES if v.causality == "output"]
    cn = [v.name for v in CONTROLLER_VARIABLES if v.causality == "output"]
    values = {f"p_n_{a}": p_n[:, j] for j, a in enumerate("xyz")} | {f"v_n_{a}": v_n[:, j] for j, a in enumerate("xyz")}
    values |= {"cross_track_error": cross_track, "v_b_x": np.hypot(v_n[:, 0], v_n[:, 1]), "airspeed": V}
    col = lambda n: np.broadcast_to(np.asarray(values.get(n, 0.0), float), t.shape)  # noqa: E731
    return AircraftRecord(name, pn, cn, np.column_stack([col(n) for n in pn]), np.column_stack([col(n) for n in cn]))


def _result(t: np.ndarray, aircraft: list[AircraftRecord], objects: list[ObjectRecord]) -> RunResult:
    scn = parse_scenario(
        {
            "name": "synthetic",
            "simulation": {"stop_time": float(t[-1]), "step": H, "plant": "python"},
            "aircraft": [
                {
                    "name": ac.name,
                    "position_ned": [1e4 * k, 0.0, -1000.0],
                    "heading": 0.0,
                    "waypoints_ned": [[1e4 * k + 5e3, 0.0, -1000.0]],
                }
                for k, ac in enumerate(aircraft)
            ],
        }
    )
    return RunResult(scenario=scn, time=t, aircraft=aircraft, wall_time=1.0, objects=objects)


def _straight(t: np.ndarray, p0, v) -> tuple[np.ndarray, np.ndarray]:
    p0, v = np.asarray(p0, float), np.asarray(v, float)
    return p0 + t[:, None] * v, np.tile(v, (len(t), 1))


def _ramp(t: np.ndarray, t0: float, t1: float, to: float) -> tuple[np.ndarray, np.ndarray]:
    """A lateral offset rising linearly from 0 at ``t0`` to ``to`` at ``t1``, and its rate."""
    rate = to / (t1 - t0)
    return np.clip((t - t0) * rate, min(0.0, to), max(0.0, to)), np.where((t >= t0) & (t < t1), rate, 0.0)


def test_a_straight_head_on_with_an_intruder_by_hand() -> None:
    """uav1 north at 75 m/s, the intruder south at 75 m/s from 9 km: they meet at t = 60 s. The DO-365 volume
    is entered when tau_mod reaches 35 s (range 5519.3 m, 36.80 s before the CPA) and left when the range
    exceeds DMOD (8.13 s after): 44.93 s."""
    t = _grid(120.0)
    p, v = _straight(t, [0.0, 0.0, -1000.0], [V, 0.0, 0.0])
    q, _ = _straight(t, [9000.0, 0.0, -1000.0], [-V, 0.0, 0.0])
    res = _result(t, [_record("uav1", t, p, v, 0.0 * t)], [ObjectRecord("intruder1", "sphere", "intruder", 0.0, q)])
    (pr,) = encounter_metrics(res)
    assert pr["kind"] == "intruder" and pr["min_separation"] == pytest.approx(0.0, abs=1e-9)
    assert pr["loss_of_separation"] and pr["nmac"]
    c = 35.0 * 150.0
    r_in = (c + math.sqrt(c * c + 4.0 * 1219.2**2)) / 2.0
    assert pr["time_well_clear_violated"] == pytest.approx(r_in / 150.0 + 1219.2 / 150.0, abs=H)
    assert pr["min_tau_mod"] == 0.0
    assert pr["horizontal_miss_distance"] == pytest.approx(0.0, abs=1e-9) and pr["time_of_horizontal_cpa"] == 60.0
    assert pr["detection_time"] == 0.0  # the CPA 60 s ahead, within the 180 s look-ahead from the start
    assert (pr["class_a"], pr["class_b"], pr["role_a"]) == ("HEAD_ON", "HEAD_ON", "TURN_RIGHT")
    assert pr["deviation_a"] == pr["deviation_b"] == 0.0 and pr["gave_way"] == []


def test_a_crossing_where_the_aircraft_on_the_left_gives_way_behind() -> None:
    """uav2 flies west from (4500, 4500) and would meet uav1 (north from the origin) at t = 60 s. From 30 s on
    uav1 sidesteps east at 15 m/s (to 600 m at 70 s). The relative position is then (4500 - 75 t,
    4950 - 90 t): closest at t = 783000 / 13725 = 57.05 s, 288.1 m apart, uav1 behind uav2 (east of it)."""
    t = _grid(120.0)
    p1, v1 = _straight(t, [0.0, 0.0, -1000.0], [V, 0.0, 0.0])
    e, e_dot = _ramp(t, 30.0, 70.0, 600.0)
    p1[:, 1] += e
    v1[:, 1] += e_dot
    p2, v2 = _straight(t, [4500.0, 4500.0, -1000.0], [0.0, -V, 0.0])
    res = _result(t, [_record("uav1", t, p1, v1, e), _record("uav2", t, p2, v2, 0.0 * t)], [])
    (pr,) = encounter_metrics(res)
    t_cpa = 783000.0 / 13725.0
    assert pr["time_of_horizontal_cpa"] == pytest.approx(t_cpa, abs=H / 2)
    rel = np.array([4500.0 - 75.0 * t_cpa, 4950.0 - 90.0 * t_cpa])
    assert pr["horizontal_miss_distance"] == pytest.approx(float(np.hypot(*rel)), abs=0.5)  # 288.1 m
    assert pr["vertical_separation_at_horizontal_cpa"] == 0.0 and not pr["nmac"] and not pr["loss_of_separation"]
    assert (pr["class_a"], pr["class_b"]) == ("CONVERGING_RIGHT", "CONVERGING_LEFT")
    assert (pr["role_a"], pr["role_b"]) == ("GIVE_WAY", "STAND_ON")
    # Deviations up to the horizontal CPA: 15 m/s for 27.05 s.
    assert pr["deviation_a"] == pytest.approx(15.0 * (t_cpa - 30.0), abs=15.0 * H) and pr["deviation_b"] == 0.0
    assert pr["gave_way"] == ["uav1"] and pr["passer"] == "uav1" and pr["passed"] == "behind"


def test_both_aircraft_of_a_head_on_turn_right() -> None:
    """Head-on from 9 km; from 10 s to 40 s uav1 moves 200 m to its right (east) and uav2 180 m to its right
    (west): at the CPA (t = 60 s) 380 m apart, uav1 on uav2's left."""
    t = _grid(120.0)
    p1, v1 = _straight(t, [0.0, 0.0, -1000.0], [V, 0.0, 0.0])
    p2, v2 = _straight(t, [9000.0, 0.0, -1000.0], [-V, 0.0, 0.0])
    e1, r1 = _ramp(t, 10.0, 40.0, 200.0)
    e2, r2 = _ramp(t, 10.0, 40.0, 180.0)
    p1[:, 1] += e1
    v1[:, 1] += r1
    p2[:, 1] -= e2
    v2[:, 1] -= r2
    res = _result(t, [_record("uav1", t, p1, v1, e1), _record("uav2", t, p2, v2, e2)], [])
    (pr,) = encounter_metrics(res)
    assert pr["horizontal_miss_distance"] == pytest.approx(380.0) and pr["time_of_horizontal_cpa"] == 60.0
    assert pr["class_a"] == pr["class_b"] == "HEAD_ON"
    assert pr["gave_way"] == ["uav1", "uav2"] and pr["passed"] == "left"
    assert (pr["deviation_a"], pr["deviation_b"]) == (pytest.approx(200.0), pytest.approx(180.0))


def test_overtaking_100_m_below_and_a_tower() -> None:
    """uav1 (75 m/s) overtakes an intruder (40 m/s, 100 m higher) on the same track, 2100 m ahead: horizontally
    level at t = 60 s, 100 m apart. Closing at 35 m/s, tau_mod reaches 35 s at r = 1976.9 m (56.48 s before)
    and the range exceeds DMOD 34.83 s after: 91.3 s out of well clear (100 m < 450 ft). A tower of radius
    100 m stands 500 m east of the track at 1000 m north."""
    t = _grid(130.0)
    p, v = _straight(t, [0.0, 0.0, -1000.0], [V, 0.0, 0.0])
    q, _ = _straight(t, [2100.0, 0.0, -1100.0], [40.0, 0.0, 0.0])
    tower = np.tile([1000.0, 500.0, 0.0], (len(t), 1))
    objects = [
        ObjectRecord("intruder1", "sphere", "intruder", 0.0, q),
        ObjectRecord("tower", "cylinder", "obstacle", 100.0, tower),
    ]
    res = _result(t, [_record("uav1", t, p, v, 0.0 * t)], objects)
    intruder, obstacle = encounter_metrics(res)
    c = 35.0 * 35.0
    r_in = (c + math.sqrt(c * c + 4.0 * 1219.2**2)) / 2.0
    assert r_in == pytest.approx(1976.9, abs=0.1)
    assert intruder["time_well_clear_violated"] == pytest.approx(r_in / 35.0 + 1219.2 / 35.0, abs=H)
    assert intruder["time_of_closest_approach"] == pytest.approx(60.0)
    assert intruder["horizontal_separation_at_cpa"] == pytest.approx(0.0, abs=1e-9)
    assert intruder["vertical_separation_at_cpa"] == pytest.approx(100.0)
    assert intruder["loss_of_separation"] and not intruder["nmac"]  # 100 m: below 150 m, above 100 ft
    assert (intruder["class_a"], intruder["role_a"], intruder["class_b"]) == ("OVERTAKING", "GIVE_WAY", "OVERTAKEN")
    assert intruder["gave_way"] == []
    # The tower: the closest approach abeam at t = 13.3 s, 400 m from its surface; no well clear for it.
    # Sampled every 0.1 s, the abeam point (t = 13.33 s) falls between two rows: 400.006 m.
    assert obstacle["min_separation"] == pytest.approx(400.0, abs=0.01)
    assert obstacle["time_of_closest_approach"] == pytest.approx(1000.0 / V, abs=H)
    assert obstacle["horizontal_separation_at_cpa"] == pytest.approx(400.0, abs=0.01)
    assert obstacle["vertical_separation_at_cpa"] == 0.0
    assert "class_a" not in obstacle and "time_well_clear_violated" not in obstacle


def test_the_summary_and_the_suite_table_show_the_pairs() -> None:
    t = _grid(120.0)
    p, v = _straight(t, [0.0, 0.0, -1000.0], [V, 0.0, 0.0])
    q, _ = _straight(t, [9000.0, 0.0, -1000.0], [-V, 0.0, 0.0])
    res = _result(t, [_record("uav1", t, p, v, 0.0 * t)], [ObjectRecord("intruder1", "sphere", "intruder", 0.0, q)])
    m = run_metrics(res)
    json.dumps(m, allow_nan=False)
    s = format_summary(m)
    assert "well clear (DO-365) violated 44.9 s, min tau_mod 0.0 s" in s
    assert "head-on for uav1 (turn right)" in s and "nobody gave way" in s
    row = suite_row(m, avoid=True)
    assert row["well_clear_violated_max"] == pytest.approx(44.9, abs=H) and row["min_tau_mod"] == 0.0
    assert row["min_horizontal_miss"] == 0.0 and (row["cpa_horizontal"], row["cpa_vertical"]) == (0.0, 0.0)
    assert row["encounters"] == ["uav1-intruder1 head-on: nobody"]
    assert row["rules"] == "1/1" and "rules of the air: head-on: nobody turned" in s  # a collision, by no left turn
    table = format_suite([row], avoid=True)
    head, rule, line = table.splitlines()[:3]
    assert head.count("|") == rule.count("|") == line.count("|") == 19
    assert "| 44.9 | 0.0 | 0.0 | 0/0 |" in line and "uav1-intruder1 head-on: nobody" in line


# --- closed loop ----------------------------------------------------------------------------------


def test_the_shipped_head_on_through_both_fmus(fmus) -> None:
    """Today's controller turns right in the head-on: the metrics see a head-on, detected at the start,
    and uav1 passing on the intruder's left; the miss distance is that of the recorded positions."""
    res = run(load_scenario("head_on"), fmus["controller"], fmus["plant"], progress=False)
    (pr,) = encounter_metrics(res)
    assert (pr["class_a"], pr["role_a"], pr["class_b"]) == ("HEAD_ON", "TURN_RIGHT", "HEAD_ON")
    assert pr["detection_time"] == 0.0
    assert pr["gave_way"] == ["uav1"] and pr["passed"] == "left" and pr["deviation_b"] == 0.0
    ac = res.aircraft[0]
    h = np.hypot(ac.signal("p_n_x") - res.objects[0].position[:, 0], ac.signal("p_n_y") - res.objects[0].position[:, 1])
    assert pr["horizontal_miss_distance"] == pytest.approx(h.min())
    assert h.min() >= res.scenario.simulation.safety_distance
    assert pr["deviation_a"] == pytest.approx(np.max(np.abs(ac.signal("cross_track_error")[: int(np.argmin(h)) + 1])))
    assert not pr["nmac"] and 0.0 <= pr["time_well_clear_violated"] <= res.time[-1]


def test_a_crabbed_head_on_in_a_20_m_s_crosswind_stays_head_on(fmus) -> None:
    """The shipped head-on with a 20 m/s wind from the east: uav1 crabs into it, and the crab does not
    change the class. The controller reports a head-on (turn right) over the whole conflict, the metrics classify
    the recorded tracks at detection as head-on, uav1 passes left of the intruder (it turned right) and keeps the
    rule; while it flies the resolution wings level, it crabs into the wind by the wind triangle."""
    scn = load_scenario("head_on")
    scn.simulation.plant = "python"
    for ac in scn.aircraft:
        ac.plant.update(wind_n_x=0.0, wind_n_y=-20.0, wind_n_z=0.0)
    res = run(scn, fmus["controller"], None, progress=False)
    ac = res.aircraft[0]
    v = np.column_stack([ac.signal(n) for n in ("v_n_x", "v_n_y", "v_n_z")])
    conflict = np.nonzero(ac.signal("daa_conflict") > 0.5)[0]
    assert conflict.size > 100
    assert np.all(ac.signal("encounter_class")[conflict] == C.HEAD_ON)
    assert np.all(ac.signal("ownship_role")[conflict] == R.TURN_RIGHT)
    # Wings level while the resolution is flown: the aircraft holds a track and crabs.
    psi, phi = ac.signal("psi"), ac.signal("phi")
    held = [k for k in conflict if res.time[k] >= 15.0 and abs(phi[k]) < math.radians(2.0)]
    crab = np.degrees(enc.wrap_angle(psi[held] - enc.track(v[held])))
    # The wind triangle: the wind's component to the left of the track, 20 cos(chi), over the airspeed.
    expected = np.degrees(np.arcsin(20.0 * np.cos(enc.track(v[held])) / ac.signal("airspeed")[held]))
    np.testing.assert_allclose(crab, expected, atol=0.3)  # heading east of the track
    pair = encounter_metrics(res)[0]
    assert pair["class_a"] == "HEAD_ON" and pair["passed"] == "left" and pair["rule_followed"], pair["rule"]


def _pixels_near(img: np.ndarray, rgb: tuple[int, int, int], tol: int = 12) -> int:
    return int(np.count_nonzero(np.all(np.abs(img[..., :3].astype(int) - rgb) <= tol, axis=-1)))


def test_the_trajectory_figure_draws_the_intruder_the_obstacle_and_the_well_clear_circle(tmp_path) -> None:
    from PIL import Image

    from orchestrator.plots import plot_trajectory

    t = _grid(120.0)
    p, v = _straight(t, [0.0, 0.0, -1000.0], [V, 0.0, 0.0])
    q, _ = _straight(t, [9000.0, 300.0, -1000.0], [-V, 0.0, 0.0])
    tower = np.tile([2000.0, 600.0, 0.0], (len(t), 1))
    objects = [
        ObjectRecord("intruder1", "sphere", "intruder", 0.0, q),
        ObjectRecord("tower", "cylinder", "obstacle", 200.0, tower),
    ]
    res = _result(t, [_record("uav1", t, p, v, 0.0 * t)], objects)
    img = np.asarray(Image.open(plot_trajectory(res, tmp_path / "trajectory.png")))
    alone = _result(t, [_record("uav1", t, p, v, 0.0 * t)], [])
    img_alone = np.asarray(Image.open(plot_trajectory(alone, tmp_path / "alone.png")))
    assert img.shape[1] > 1.4 * img_alone.shape[1]  # a third panel: the closest approach, zoomed
    purple, red = (148, 103, 189), (214, 39, 40)  # matplotlib's tab:purple (well clear) and tab:red (intruders)
    assert _pixels_near(img, purple) > 500 and _pixels_near(img_alone, purple) == 0
    assert _pixels_near(img, red) > 500 and _pixels_near(img_alone, red) == 0
    # The obstacle's fill: grey 0.45 at opacity 0.35 over white.
    fill = (round(255 * (1 - 0.35 * (1 - 0.45))),) * 3
    assert _pixels_near(img, fill, tol=3) > 300 + _pixels_near(img_alone, fill, tol=3)
