"""A turning intruder seen on the course its turn leads onto, and the resolution it gets.

:func:`fmu_src.mpc.turn_projection.project_turns` against the analytic collision course, and the
resolution layer (:func:`fmu_src.mpc.resolution.resolve`) against such an intruder from the right: the
give-way aircraft passes behind the line the intruder turns onto, not behind the one it is leaving; and
a resolution being flown is held as it is. NED world, SI units, rad.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from fmu_src.fmi.config import controller_config
from fmu_src.mpc.bands import BandSettings, crosses_ahead
from fmu_src.mpc.encounter import EncounterClass, OwnshipRole
from fmu_src.mpc.resolution import ResolutionKind, ResolutionSettings, ResolutionState, performance_from_limits, resolve
from fmu_src.mpc.turn_projection import project_turns

STEP = 2.0 * math.pi / 180  # the track grid's resolution
_C = controller_config({})
#: The controller's own performance model (as DaaStage builds it).
PERF = performance_from_limits(_C.limits, _C.mission.speed_cmd, _C.airframe.g)


def _collision_course(rel: np.ndarray, v_own: np.ndarray, speed: float) -> float:
    """The course (rad) on which an intruder at ``rel`` flying ``speed`` m/s meets an ownship flying ``v_own``:
    the relative velocity points from it to us, ``v_i = v_own - lam u`` with ``|v_i| = speed`` (the larger root)."""
    u = rel[:2] / np.linalg.norm(rel[:2])
    b = float(v_own[:2] @ u)
    lam = b + math.sqrt(b * b - float(v_own[:2] @ v_own[:2]) + speed * speed)
    v_i = v_own[:2] - lam * u
    return math.atan2(v_i[1], v_i[0])


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@pytest.mark.parametrize("side", [1.0, -1.0])
def test_an_intruder_turning_toward_us_rolls_out_on_the_collision_course(side: float) -> None:
    """From a parallel track 2 km to one side, turning toward us at 5 deg/s: projected onto the analytic
    collision course within one step; mirrored, the same course mirrored."""
    v_own = np.array([75.0, 0.0, 0.0])
    rel = np.array([3300.0, side * 2000.0, 0.0])
    v_i = 75.0 * np.array([math.cos(math.radians(186.0) * side), math.sin(math.radians(186.0) * side), 0.0])
    rate = np.array([math.radians(5.0) * side])  # to the right from the east (side 1), to the left mirrored
    got = project_turns(rel[None], v_i[None], rate, v_own, 90.0, STEP)[0]
    want = _collision_course(rel, v_own, 75.0)
    assert abs(_wrap(math.atan2(got[1], got[0]) - want)) <= STEP + 1e-9
    assert math.hypot(got[0], got[1]) == pytest.approx(75.0, rel=1e-12) and got[2] == v_i[2]


def test_an_intruder_turning_away_or_flying_straight_keeps_its_course() -> None:
    """A turn that takes it away (the miss distance grows at once), a zero rate and a stopped intruder: unchanged.
    A turn limited by the look-ahead stops where the rate takes it within it."""
    v_own = np.array([75.0, 0.0, 0.0])
    rel = np.array([[3300.0, 2000.0, 0.0], [3300.0, 2000.0, 0.0], [3000.0, 500.0, 0.0]])
    v_i = np.array([[-75.0, 0.0, 0.0], [-75.0, 0.0, 1.0], [0.0, 0.0, 0.0]])
    rates = np.array([-math.radians(5.0), 0.0, math.radians(3.0)])  # away (left, from the east), straight, stopped
    assert np.array_equal(project_turns(rel, v_i, rates, v_own, 90.0, STEP), v_i)
    # at 0.1 deg/s over 90 s at most 9 deg: short of the collision course (about 31 deg away)
    slow = project_turns(rel[:1], v_i[:1], np.array([math.radians(0.1)]), v_own, 90.0, STEP)[0]
    turned = _wrap(math.atan2(slow[1], slow[0]) - math.pi)
    assert 0.0 < turned <= math.radians(9.0) + 1e-9


def test_bad_turn_rates_are_named() -> None:
    with pytest.raises(ValueError, match="turn_rate has 2 values for 1 intruders"):
        project_turns(np.zeros((1, 3)), np.ones((1, 3)), np.zeros(2), np.ones(3), 90.0, STEP)
    with pytest.raises(ValueError, match=r"turn_rate_intr = \[nan\]: expected 1 finite numbers"):
        p_i, v_i = np.array([[3000.0, 2000.0, 0.0]]), np.array([[-75.0, 0.0, 0.0]])
        resolve(
            0.0, np.zeros(3), v_i[0], p_i, v_i, PERF, ResolutionSettings(), ResolutionState(), turn_rate_intr=[math.nan]
        )


def _turning_from_the_right():
    """The shipped turning_intruder 4.5 s after its turn began: 3.3 km ahead, 2 km to our right, course 186 deg
    and turning right at 3.2 deg/s toward a collision course (about 242 deg)."""
    v_own = np.array([75.0, 0.0, 0.0])
    p_i = np.array([[3301.2, 1999.9, 0.0]])
    v_i = np.array([[-74.65, -7.52, 0.0]])
    return v_own, p_i, v_i, np.array([math.radians(3.23)])


def test_the_give_way_aircraft_plans_behind_where_a_turning_intruder_is_going() -> None:
    """Converging from the right and turning toward us: on its present (straight) line the right turns cross ahead
    of it and the layer would go left, ahead of where it is going; with its turn projected the class is still
    converging from the right (we give way), and the resolution turns right, behind the projected line."""
    v_own, p_i, v_i, rate = _turning_from_the_right()
    perf = PERF
    settings = ResolutionSettings(bands=BandSettings())
    res, state = resolve(0.0, np.zeros(3), v_own, p_i, v_i, perf, settings, ResolutionState(), turn_rate_intr=rate)
    assert res.conflict and res.kind == ResolutionKind.HEADING and res.side == 1
    assert res.encounter_class == EncounterClass.CONVERGING_RIGHT and res.ownship_role == OwnshipRole.GIVE_WAY
    v_seen = project_turns(p_i, v_i, rate, v_own, settings.bands.look_ahead, STEP)
    k = int(np.argmin(np.abs(_wrap_arr(res.bands.track.values - res.track_ref))))
    assert not crosses_ahead(res.bands.track, p_i, v_seen, settings.bands.look_ahead)[k, 0]
    # on the straight line it is leaving, this sample shows no conflict at all (it passes 2 km to our right)
    straight, _ = resolve(0.0, np.zeros(3), v_own, p_i, v_i, perf, settings, ResolutionState())
    assert not straight.conflict


def _wrap_arr(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def test_a_give_way_heading_keeps_its_offset_and_a_stand_on_heading_is_held_straight() -> None:
    """The mission's track (the guidance's line of sight back to the leg) swings as the resolution carries us off
    the leg, and turns at a waypoint. Giving way (from the right), the heading being flown keeps its offset from
    that track (the grid point at the same offset: it relaxes toward the leg). Standing on (from the left, acting
    8 s before the loss of well clear against an intruder that does not give way), it stays the same number,
    also when the mission's track passes it, while the intruder still approaches."""
    v_own = np.array([75.0, 0.0, 0.0])
    cases = (
        ("give way", np.array([[4500.0, 4500.0, 0.0]]), np.array([[0.0, -75.0, 0.0]]), 2),
        ("stand on", np.array([[3450.0, -3450.0, 0.0]]), np.array([[0.0, 75.0, 0.0]]), 1),
    )
    for name, p_i, v_i, role in cases:
        first, state = resolve(0.0, np.zeros(3), v_own, p_i, v_i, PERF, ResolutionSettings(), ResolutionState())
        assert first.kind == ResolutionKind.HEADING and not first.recovery and first.ownship_role == role, name
        # deg, + right: giving way, the track moving less than half a grid step per sample (as the line of sight
        # does at 0.1 s samples); standing on, also jumps, and past the heading being flown
        shifts = (-0.3, -0.7, -1.5) if role == 2 else (-0.3, -0.7, -1.5, -40.0, 60.0)
        for k, shift in enumerate(shifts):
            chi = math.radians(shift)
            res, state = resolve(0.1 * (k + 1), np.zeros(3), v_own, p_i, v_i, PERF, ResolutionSettings(), state,
                                 track_ref=chi)  # fmt: skip
            assert res.kind == ResolutionKind.HEADING, (name, shift)
            if role == 2:
                assert res.track_ref == pytest.approx(_wrap(first.track_ref + chi), abs=1e-12), shift
            else:
                assert res.track_ref == first.track_ref, shift
        if role == 1:
            assert math.degrees(first.track_ref) < 60.0  # the last mission track was right of it


def test_closed_loop_against_the_turning_intruder_passes_behind_it() -> None:
    """The shipped ``turning_intruder`` at library level: the controller and the Python plant fly north at 75 m/s;
    the intruder, on a parallel track 2 km east flying south, turns right at 5 deg/s from t = 40 s onto the course
    that meets us (247.4 deg, of its second leg), then flies straight; it never avoids. The physical outcome:
    the give-way aircraft crosses the intruder's path only where the intruder has already been, is behind it
    along its track at the closest approach, never enters the keep-out cylinder (152.4 m by 152.4 m) and has no
    NMAC; in conflict, the outputs say converging from the right and give way. Flown from t = 25 s (straight
    before: nothing to resolve)."""
    from fmu_src.fmi.config import build_controller
    from fmu_src.mpc import well_clear as wc
    from plant.integrators import RigidBodyPlant
    from plant.params import AirframeParams

    ts, t0, t1 = 0.1, 25.0, 100.0
    ctrl = build_controller({"wp_count": 1, "wp00_n_x": 10000.0, "wp00_n_y": 0.0, "wp00_n_z": -1000.0})
    x0 = np.zeros(12)
    x0[0], x0[2], x0[3] = 75.0 * t0, -1000.0, 75.0
    plant = RigidBodyPlant(AirframeParams(), x0)
    x = plant.x
    final = math.atan2(-3000.0 - 2000.0, 4217.0 - 6300.0)  # its second leg's course
    p_i, chi = np.array([9300.0 - 75.0 * t0, 2000.0, -1000.0]), math.pi
    rows = []
    for k in range(int(round((t1 - t0) / ts))):
        t = t0 + ts * k
        v_i = 75.0 * np.array([math.cos(chi), math.sin(chi), 0.0])
        raw = np.zeros((8, 9))
        raw[0] = [1, 0, *p_i, *v_i, 0.0]
        res = ctrl.step(t, x, raw)
        x = plant.step(res.u, ts)
        p_i = p_i + v_i * ts
        if t >= 40.0 and _wrap(final - chi) > 0.0:
            chi = min(chi + math.radians(5.0) * ts, final + 2.0 * math.pi)
        rows.append((*x[0:3], *p_i, *v_i, res.status, res.encounter_class, res.ownship_role, res.daa_conflict))
    r = np.array(rows, float)
    own, intr, v_i = r[:, 0:3], r[:, 3:6], r[:, 6:9]
    assert np.all(np.isin(r[:, 9], (0, 1)))  # solved
    d = intr - own
    h, dz = np.hypot(d[:, 0], d[:, 1]), np.abs(d[:, 2])
    assert np.all((h >= 152.4) | (dz >= 152.4))  # the keep-out cylinder
    assert not np.any((h < wc.NMAC.horizontal) & (dz < wc.NMAC.vertical))
    c = r[:, 12] > 0.5
    assert c.any() and np.all(r[c, 10] == EncounterClass.CONVERGING_RIGHT) and np.all(r[c, 11] == OwnshipRole.GIVE_WAY)
    k = int(np.argmin(h))
    u = v_i[k, :2] / np.hypot(*v_i[k, :2])
    assert float(-d[k, :2] @ u) < 0.0  # behind it along its track at the closest approach
    # where our path crosses its path, it has been there before us
    crossings = 0
    for j in range(0, len(r) - 10, 10):
        a0, a1 = own[j, :2], own[j + 10, :2]
        for m in range(0, len(r) - 10, 10):
            b0, b1 = intr[m, :2], intr[m + 10, :2]
            den = (a1 - a0)[0] * (b1 - b0)[1] - (a1 - a0)[1] * (b1 - b0)[0]
            if den == 0.0:
                continue
            q = b0 - a0
            sa = (q[0] * (b1 - b0)[1] - q[1] * (b1 - b0)[0]) / den
            sb = (q[0] * (a1 - a0)[1] - q[1] * (a1 - a0)[0]) / den
            if 0.0 <= sa <= 1.0 and 0.0 <= sb <= 1.0:
                crossings += 1
                assert m + 10 * sb < j + 10 * sa, (j, m)  # the intruder's time there before ours
    assert crossings >= 1
