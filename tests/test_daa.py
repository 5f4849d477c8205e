"""Remain well clear in the controller: the resolution layer flown in closed loop (library level).

The library controller and the Python plant, against a non-manoeuvring intruder handed over 60 s
before the closest approach (the detection range DO-365's alerting needs). Asserted against
definitions independent of the controller (:mod:`fmu_src.mpc.well_clear` on the flown relative
tracks): the well-clear volume is never entered where the rules let the aircraft act in time,
the side the rules of the air ask for, the speed band, the return to the mission, and the
outputs that report it. NED world, FRD body, SI units.
"""

from __future__ import annotations

import numpy as np
import pytest

from fmu_src.fmi.config import build_controller
from fmu_src.mpc import well_clear as wc
from fmu_src.mpc.daa import DaaStage, traffic
from fmu_src.mpc.encounter import EncounterClass, OwnshipRole
from fmu_src.mpc.resolution import ResolutionKind
from fmu_src.mpc.settings import DaaSettings
from plant.dynamics import rotation_nb
from plant.integrators import RigidBodyPlant
from plant.params import AirframeParams

TS = 0.1


def _fly(course_deg: float, t_meet: float = 60.0, v_int: float = 75.0, after: float = 60.0, daa: int = 1) -> dict:
    """Own aircraft north at 75 m/s on a 20 km leg; an intruder on course ``course_deg`` meets it at ``t_meet``."""
    ctrl = build_controller(
        {"wp_count": 1, "wp00_n_x": 20000.0, "wp00_n_y": 0.0, "wp00_n_z": -1000.0, "daa_enabled": daa}
    )
    x0 = np.zeros(12)
    x0[2], x0[3] = -1000.0, 75.0
    plant = RigidBodyPlant(AirframeParams(), x0)
    a = np.radians(course_deg)
    vi = v_int * np.array([np.cos(a), np.sin(a), 0.0])
    pi0 = np.array([75.0 * t_meet, 0.0, -1000.0]) - vi * t_meet
    x = plant.x
    rows = []
    for k in range(int((t_meet + after) / TS)):
        t = TS * k
        raw = np.zeros((8, 9))
        raw[0] = [1, 0, *(pi0 + vi * t), *vi, 0.0]
        res = ctrl.step(t, x, raw)
        x = plant.step(res.u, TS)
        v_n = rotation_nb(*x[6:9]) @ x[3:6]
        rows.append(
            (*(pi0 + vi * (t + TS) - x[0:3]), *(vi - v_n), x[1], np.linalg.norm(x[3:6]), -x[2], res.status,
             res.daa_kind, res.encounter_class, res.ownship_role, res.daa_conflict)
        )
    r = np.array(rows, float)
    s, v = r[:, 0:3], r[:, 3:6]
    return {
        "viol": TS * np.count_nonzero(wc.well_clear_violation(s, v)),
        "h": np.hypot(s[:, 0], s[:, 1]),
        "east": r[:, 6],
        "speed": r[:, 7],
        "alt": r[:, 8],
        "status": r[:, 9],
        "kind": r[:, 10].astype(int),
        "cls": r[:, 11].astype(int),
        "role": r[:, 12].astype(int),
        "conflict": r[:, 13] > 0.5,
        "rel": s,
    }


def _common(f: dict) -> None:
    assert np.all(np.isin(f["status"], (0, 1)))
    assert np.all(np.abs(f["speed"] - 75.0) <= 0.05 * 75.0)  # the speed band, throughout
    assert np.all(np.abs(f["alt"] - 1000.0) <= 50.0)  # a horizontal resolution


def test_head_on_turns_right_and_never_loses_well_clear() -> None:
    f = _fly(180.0)
    _common(f)
    assert f["viol"] == 0.0
    assert f["h"].min() >= wc.DO365_WELL_CLEAR.hmd  # measured 1254.7 m
    assert f["east"].min() > -5.0 and f["east"].max() > 500.0  # right, never left
    assert abs(f["east"][-1]) < 20.0  # back on the mission leg
    c = f["conflict"]
    assert c.any() and np.all(f["cls"][c] == EncounterClass.HEAD_ON) and np.all(f["role"][c] == OwnshipRole.TURN_RIGHT)
    assert ResolutionKind.HEADING in set(f["kind"])


def test_crossing_from_the_right_gives_way_behind_and_keeps_well_clear() -> None:
    """The intruder comes from the right (east, flying west): we give way and cross its track behind it."""
    f = _fly(270.0)
    _common(f)
    assert f["viol"] == 0.0
    assert f["east"].max() > 500.0 and f["east"].min() > -5.0  # turned right, towards its tail
    # we crossed the intruder's track (its north-south position) behind it: when our east position
    # equals its, it is already west of us, i.e. relative east < 0 ... it passed ahead of us first
    rel = f["rel"]
    k = int(np.argmin(np.abs(rel[:, 0])))  # abeam along its track: the relative north ~ 0
    assert rel[k, 1] < 0.0  # at that moment the intruder is west of us: it crossed ahead of us, we behind it
    c = f["conflict"]
    assert np.all(f["cls"][c] == EncounterClass.CONVERGING_RIGHT) and np.all(f["role"][c] == OwnshipRole.GIVE_WAY)


def test_crossing_from_the_left_stands_on_until_the_other_fails_to_give_way() -> None:
    """With the right of way we hold course and speed; the intruder (not cooperative) does not
    give way, so the stand-on aircraft acts only late, and still stays out of the keep-out."""
    f = _fly(90.0)
    _common(f)
    c = f["conflict"]
    first = int(np.argmax(c))
    assert np.all(f["role"][c] == OwnshipRole.STAND_ON)
    # it held its course for the first part of the conflict
    held = np.flatnonzero(c)[: int(10.0 / TS)]
    assert np.all(np.abs(f["east"][held] - f["east"][first]) < 5.0)
    assert np.all(f["h"] >= 152.4)


def test_without_the_layer_the_head_on_loses_well_clear() -> None:
    """The same head-on with daa_enabled = 0: the keep-out alone lets the well-clear volume be entered."""
    f = _fly(180.0, daa=0, after=20.0)
    assert f["viol"] > 10.0 and f["h"].min() < wc.DO365_WELL_CLEAR.hmd
    assert not f["conflict"].any() and np.all(f["kind"] == ResolutionKind.NONE)


def test_traffic_is_the_moving_spheres_only() -> None:
    """Static spheres and cylinders are obstacles: kept out of, not resolved against."""
    from fmu_src.mpc.avoidance import parse_obstacles

    raw = np.zeros((8, 9))
    raw[0] = [1, 0, 1000, 0, -1000, -75, 0, 0, 0]  # a moving intruder
    raw[1] = [1, 0, 2000, 0, -1000, 0, 0, 0, 50]  # a balloon
    raw[2] = [1, 1, 3000, 0, 0, 5, 0, 0, 20]  # a moving cylinder (a front)
    raw[3] = [1, 0, 4000, 0, -1000, 0.5, 0, 0, 0]  # an aircraft slower than TRAFFIC_SPEED_MIN
    obs, _ = parse_obstacles(raw, np.zeros(3))
    assert traffic(obs).tolist() == [0]


def test_a_non_finite_traffic_input_flies_the_mission_and_says_so() -> None:
    """A NaN position that reaches the stage (the slots' own checks come first in the controller)
    must not raise: the mission's commands are flown and a message says why."""
    from fmu_src.mpc.avoidance import Obstacles

    stage = DaaStage(DaaSettings(), build_controller({}).config.limits, 75.0, True, 9.80665)
    obs = Obstacles(np.array([0]), np.array([False]), np.array([[np.nan, 0.0, 0.0]]), np.array([[-75.0, 0.0, 0.0]]),
                    np.array([0.0]))
    out = stage.step(1.0, np.array([75.0, 0.0, 0.0]), 0.0, 0.3, -1000.0, -1000.0, obs, None)
    assert out.psi_cmd == 0.3 and out.z_target == -1000.0 and out.kind == ResolutionKind.NONE
    assert out.messages and "detect and avoid skipped" in out.messages[0]


def test_the_held_class_ends_when_the_traffic_is_gone() -> None:
    """The class is held over a conflict; when the traffic leaves the slots the conflict is over: a new one
    reports its own class, not the one held from before."""
    from fmu_src.mpc.avoidance import Obstacles

    def slot(p, v):
        return Obstacles(np.array([0]), np.array([False]), np.array([p], float), np.array([v], float), np.array([0.0]))

    stage = DaaStage(DaaSettings(), build_controller({}).config.limits, 75.0, True, 9.80665)
    own = np.array([75.0, 0.0, 0.0])
    head_on = slot([6000.0, 0.0, 0.0], [-75.0, 0.0, 0.0])
    out = stage.step(0.0, own, 0.0, 0.0, -1000.0, -1000.0, head_on, None)
    assert out.conflict and out.encounter_class == EncounterClass.HEAD_ON
    empty = Obstacles(np.zeros(0, int), np.zeros(0, bool), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0))
    out = stage.step(0.1, own, 0.0, 0.0, -1000.0, -1000.0, empty, None)
    assert not out.conflict and out.encounter_class == EncounterClass.NO_CONFLICT
    assert stage.get_state()["held"] is None
    # From the right, 90 deg, meeting 60 s ahead.
    right = slot([4500.0, 4500.0, 0.0], [0.0, -75.0, 0.0])
    out = stage.step(0.2, own, 0.0, 0.0, -1000.0, -1000.0, right, None)
    assert out.conflict and out.encounter_class == EncounterClass.CONVERGING_RIGHT
    assert out.ownship_role == OwnshipRole.GIVE_WAY


@pytest.mark.parametrize("wind", [None, np.array([0.0, -20.0, 0.0])], ids=["calm", "20 m/s from the east"])
def test_the_stage_state_round_trip_repeats_the_commands(wind) -> None:
    """Saving and restoring the controller mid-resolution repeats the next commands bit for bit."""
    ctrl = build_controller({"wp_count": 1, "wp00_n_x": 20000.0, "wp00_n_y": 0.0, "wp00_n_z": -1000.0})
    x0 = np.zeros(12)
    x0[2], x0[3] = -1000.0, 75.0
    plant = RigidBodyPlant(AirframeParams(), x0)
    vi = np.array([-75.0, 0.0, 0.0])
    pi0 = np.array([4500.0, 0.0, -1000.0]) - vi * 60.0
    x = plant.x
    for k in range(150):
        raw = np.zeros((8, 9))
        raw[0] = [1, 0, *(pi0 + vi * TS * k), *vi, 0.0]
        res = ctrl.step(TS * k, x, raw, wind)
        x = plant.step(res.u, TS)
    assert res.daa_kind == ResolutionKind.HEADING
    saved = ctrl.get_state()
    raw[0] = [1, 0, *(pi0 + vi * TS * 150), *vi, 0.0]
    a = ctrl.step(TS * 150, x, raw, wind)
    ctrl.set_state(saved)
    b = ctrl.step(TS * 150, x, raw, wind)
    assert np.array_equal(a.u, b.u) and a.heading_ref == b.heading_ref and a.daa_kind == b.daa_kind


def test_in_a_cooperative_crossing_exactly_one_aircraft_gives_way() -> None:
    """Two controllers that both resolve, 90 deg crossing (the shipped ``coop_2_crossing``): uav1 has uav2 on its
    right and gives way, passing behind it; uav2 has the right of way and holds course and speed, although
    uav1's turn toward its tail closes the straight line of uav1's velocity (its time to loss of well clear
    fell from 21.6 s to 9.9 s in 5.7 s, and uav2 turned 286 m before it judged the turn). Each sees the other in
    a slot that moves every sample. Measured: uav2 off its track by 3 m at most, uav1 by about 1.4 km, the
    smallest horizontal separation 1253 m, no well-clear violation."""

    def make(p0, psi, wp):
        ctrl = build_controller({"wp_count": 1, "wp00_n_x": wp[0], "wp00_n_y": wp[1], "wp00_n_z": -1000.0})
        x0 = np.zeros(12)
        x0[0:3], x0[3], x0[8] = p0, 75.0, psi
        return ctrl, RigidBodyPlant(AirframeParams(), x0)

    pairs = [
        make([0.0, 0.0, -1000.0], 0.0, [10000.0, 0.0]),
        make([4500.0, 4500.0, -1000.0], -np.pi / 2, [4500.0, -5500.0]),
    ]
    xs = [plant.x for _, plant in pairs]
    rows = []
    for k in range(int(56.0 / TS)):  # the closest approach is at 50 s
        v_n = [rotation_nb(*x[6:9]) @ x[3:6] for x in xs]
        out = []
        for i, (ctrl, _) in enumerate(pairs):
            raw = np.zeros((8, 9))
            raw[(3 * k + i) % 8] = [1, 0, *xs[1 - i][0:3], *v_n[1 - i], 0.0]  # the slot moves every sample
            out.append(ctrl.step(TS * k, xs[i], raw))
        xs = [plant.step(r.u, TS) for r, (_, plant) in zip(out, pairs)]
        v_n = [rotation_nb(*x[6:9]) @ x[3:6] for x in xs]
        rows.append([*xs[0][0:3], *xs[1][0:3], *v_n[0], *v_n[1], *(np.linalg.norm(x[3:6]) for x in xs),
                     *(r.status for r in out), *(r.daa_kind for r in out), *(r.ownship_role for r in out),
                     *(r.daa_conflict for r in out)])  # fmt: skip
    r = np.array(rows, float)
    p1, p2, v1, v2 = r[:, 0:3], r[:, 3:6], r[:, 6:9], r[:, 9:12]
    s, v = p2 - p1, v2 - v1
    assert np.all(np.isin(r[:, 14:16], (0, 1)))  # solved
    assert np.all(np.abs(r[:, 12:14] - 75.0) <= 0.05 * 75.0)  # the speed band, both
    assert TS * np.count_nonzero(wc.well_clear_violation(s, v)) == 0.0
    assert np.hypot(s[:, 0], s[:, 1]).min() >= wc.DO365_WELL_CLEAR.hmd  # measured 1253 m
    # exactly one gave way: uav2 (stand on) held its track (north 4500 m), uav1 turned right, toward uav2's tail
    assert np.abs(p2[:, 0] - 4500.0).max() < 50.0  # measured 3 m (the suite's give-way deviation is 50 m)
    assert np.all(r[:, 17] == ResolutionKind.NONE)
    assert p1[:, 1].max() > 1000.0 and p1[:, 1].min() > -5.0
    c1, c2 = r[:, 20] > 0.5, r[:, 21] > 0.5
    assert c1.any() and np.all(r[c1, 18] == OwnshipRole.GIVE_WAY)
    assert c2.any() and np.all(r[c2, 19] == OwnshipRole.STAND_ON)
    # the pass behind: at the closest approach uav1 is behind uav2 along uav2's track (west), and closing on it
    k = int(np.argmin(np.hypot(s[:, 0], s[:, 1])))
    assert 40.0 < TS * k < 55.0
    u2 = v2[k, :2] / np.hypot(*v2[k, :2])
    assert float(-s[k, :2] @ u2) < -0.5 * wc.DO365_WELL_CLEAR.hmd  # measured: about 1250 m behind
