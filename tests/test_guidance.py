"""Tests of the waypoint guidance (``fmu_src.mpc.guidance``) against independent answers.

NED world (x north, y east, z down). Expected values come from plane geometry done
by hand in the tests, and from a fine forward-Euler integration of the reference ODE.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from fmu_src.mpc.guidance import (
    GuidanceConfig,
    WaypointGuidance,
    rate_limited_response,
    turn_geometry,
    turn_radius,
    wrap_angle,
)
from plant.dynamics import euler_rate_matrix
from plant.state import I_PHI, I_PSI, I_THETA, I_U, I_ZD, N_X

G0 = 9.80665
CFG = GuidanceConfig(
    speed_cmd=75.0,
    acceptance_radius=150.0,
    los_distance=800.0,
    bank_turn=0.6,
    climb_angle_max=0.0873,
    g=G0,
)


def _euler_integrate(delta: float, gain: float, rate_max: float, t_end: float, dt: float = 1e-4):
    """Forward Euler of y' = clip(gain (delta - y), -rate_max, rate_max), y(0) = 0."""
    n = int(round(t_end / dt))
    t = np.arange(n + 1) * dt
    y = np.zeros(n + 1)
    for k in range(n):
        y[k + 1] = y[k] + dt * min(max(gain * (delta - y[k]), -rate_max), rate_max)
    ydot = np.clip(gain * (delta - y), -rate_max, rate_max)
    return t, y, ydot


# --- wrap_angle ----------------------------------------------------------------------------


def test_wrap_angle_known_values() -> None:
    cases = {
        0.0: 0.0,
        math.pi: math.pi,
        -math.pi: math.pi,
        3 * math.pi: math.pi,
        -3 * math.pi: math.pi,
        2 * math.pi: 0.0,
        1.5 * math.pi: -0.5 * math.pi,
        -1.5 * math.pi: 0.5 * math.pi,
        0.3: 0.3,
        -0.3: -0.3,
        7.0: 7.0 - 2 * math.pi,
        -100.0: -100.0 + 32 * math.pi,
    }
    for a, expected in cases.items():
        assert float(wrap_angle(a)) == pytest.approx(expected, abs=1e-12), a


def test_wrap_angle_random_interval_and_congruence() -> None:
    rng = np.random.default_rng(0)
    a = np.concatenate([rng.uniform(-1e3, 1e3, 5000), rng.uniform(-4.0, 4.0, 5000)])
    w = wrap_angle(a)
    assert w.shape == a.shape
    assert np.all(w > -math.pi) and np.all(w <= math.pi)
    turns = (a - w) / (2 * math.pi)
    np.testing.assert_allclose(turns, np.round(turns), atol=1e-9)
    # independent: Python's IEEE remainder gives the same angle (up to the +-pi tie)
    ref = np.array([math.remainder(v, 2 * math.pi) for v in a])
    np.testing.assert_allclose(np.cos(w), np.cos(ref), atol=1e-12)
    np.testing.assert_allclose(np.sin(w), np.sin(ref), atol=1e-12)


@pytest.mark.parametrize(
    "a",
    [
        np.nextafter(math.pi, 4.0),
        np.nextafter(-math.pi, -4.0),
        np.nextafter(-math.pi, 0.0),
        np.nextafter(math.pi, 0.0),
        np.nextafter(3 * math.pi, 10.0),
    ],
)
def test_wrap_angle_interval_at_the_cut(a: float) -> None:
    """The documented range (-pi, pi] must hold one ulp either side of the cut too."""
    w = float(wrap_angle(a))
    assert -math.pi < w <= math.pi, f"wrap_angle({a!r}) = {w!r}"
    assert abs(math.remainder(a - w, 2 * math.pi)) < 1e-12


# --- rate_limited_response -------------------------------------------------------------------


@pytest.mark.parametrize(
    "delta, gain, rate_max",
    [
        (1.5, 0.4, 0.1),
        (-1.5, 0.4, 0.1),
        (0.1, 0.4, 0.1),
        (-0.05, 0.4, 0.1),
        (0.0, 0.4, 0.1),
        (300.0, 0.08, 6.5),
        (-40.0, 0.08, 6.5),
        (0.25, 0.4, 0.1),
    ],
)
def test_rate_limited_response_matches_integration(delta: float, gain: float, rate_max: float) -> None:
    t_end = 2.0 * abs(delta) / rate_max + 6.0 / gain
    dt = 1e-4 if t_end < 50 else 1e-3
    t, y_ref, ydot_ref = _euler_integrate(delta, gain, rate_max, t_end, dt)
    idx = np.linspace(0, len(t) - 1, 400).astype(int)
    y, ydot = rate_limited_response(delta, t[idx], gain, rate_max)
    # forward-Euler global error is O(gain * dt * |delta|)
    tol = 5.0 * gain * dt * max(abs(delta), 1e-12) + 1e-12
    np.testing.assert_allclose(y, y_ref[idx], atol=tol)
    np.testing.assert_allclose(ydot, ydot_ref[idx], atol=tol * gain + 1e-12)
    # properties that do not depend on the reference
    assert np.all(np.abs(ydot) <= rate_max * (1 + 1e-12))
    assert np.all(np.abs(y) <= abs(delta) * (1 + 1e-12))
    assert y[0] == 0.0


def test_rate_limited_response_converges_to_step() -> None:
    y, ydot = rate_limited_response(2.0, np.array([0.0, 1.0, 1e3]), 0.5, 0.2)
    assert y[-1] == pytest.approx(2.0, abs=1e-9)
    assert ydot[-1] == pytest.approx(0.0, abs=1e-9)
    assert ydot[0] == pytest.approx(0.2)  # saturated at the start (gain * delta = 1 > 0.2)
    assert y[1] == pytest.approx(0.2)  # still on the rate limit after 1 s


# --- waypoint switching ---------------------------------------------------------------------


def _mission(fly_over: bool = True) -> WaypointGuidance:
    """Two 90-degree right turns; flown over (the switching rules of fly-over waypoints)."""
    wps = np.array([[2000.0, 0.0, -1000.0], [2000.0, 2500.0, -1000.0], [0.0, 2500.0, -1000.0]])
    return WaypointGuidance(wps, CFG, np.array([0.0, 0.0, -1000.0]), 0.0, [fly_over] * 3)


def test_no_switch_before_arrival() -> None:
    g = _mission()
    for p in ([0.0, 0.0, -1000.0], [1000.0, 300.0, -1000.0], [1849.0, 0.0, -1000.0], [1800.0, -120.0, -1000.0]):
        g.update(np.array(p))
        assert g.index == 0 and not g.complete, p


def test_switch_within_acceptance_radius() -> None:
    g = _mission()
    # 140 m short of the waypoint and 30 m to the side: inside the 150 m radius, before the normal plane
    g.update(np.array([2000.0 - 140.0, 30.0, -1000.0]))
    assert g.index == 1
    np.testing.assert_array_equal(g.leg_start, [2000.0, 0.0, -1000.0])
    # 151 m short of the next one along the new (eastward) leg: not yet
    g.update(np.array([2000.0, 2500.0 - 151.0, -1000.0]))
    assert g.index == 1


def test_switch_on_passing_normal_plane() -> None:
    """Past the plane through wp0 normal to the leg: passed when within half a turn radius of the leg; far
    to the side (1 km, where an avoidance may leave it) it is flown to directly instead of skipped."""
    half_r = 0.5 * turn_radius(CFG.speed_cmd, 0.0, CFG.bank_turn, CFG.g)
    g = _mission()
    g.update(np.array([2001.0, -(half_r - 1.0), -1000.0]))
    assert g.index == 1
    g2 = _mission()
    g2.update(np.array([1999.0, -(half_r - 1.0), -1000.0]))
    assert g2.index == 0
    g3 = _mission()
    p = np.array([2001.0, -1000.0, -1000.0])
    g3.update(p)
    assert g3.index == 0 and g3.direct_to(p)


def test_several_switches_in_one_update() -> None:
    wps = np.array([[1000.0, 0.0, -1000.0], [2000.0, 0.0, -1100.0], [3000.0, 0.0, -1200.0]])
    g = WaypointGuidance(wps, CFG, np.array([0.0, 0.0, -1000.0]), 0.0)
    g.update(np.array([2500.0, 400.0, -1000.0]))  # beyond the planes of wp0 and wp1
    assert g.index == 2 and not g.complete
    np.testing.assert_array_equal(g.leg_start, wps[1])
    g.update(np.array([3100.0, -400.0, -1000.0]))
    assert g.complete and g.index == 3


def test_mission_complete_after_last_waypoint() -> None:
    g = _mission()
    for p in ([1900.0, 0.0], [2010.0, 100.0], [2000.0, 2400.0], [1000.0, 2510.0], [100.0, 2500.0]):
        g.update(np.array([p[0], p[1], -1000.0]))
    assert g.complete and g.index == 3
    p = np.array([-300.0, 2600.0, -1010.0])
    psi_cmd, z_t, e = g.commands(p, np.array([-75.0, 0.0, 0.0]), math.pi)
    # course of the last leg (wp1 -> wp2): due south, whatever the position
    assert float(wrap_angle(psi_cmd - math.pi)) == pytest.approx(0.0, abs=1e-12)
    assert z_t == -1000.0
    assert e == 0.0
    # stays complete
    g.update(np.array([0.0, 0.0, -1000.0]))
    assert g.complete and g.index == 3


def test_empty_mission_holds_heading_and_altitude() -> None:
    g = WaypointGuidance(np.zeros((0, 3)), CFG, np.array([10.0, 20.0, -750.0]), 1.1)
    assert g.complete
    v_n = 75.0 * np.array([math.cos(1.1), math.sin(1.1), 0.0])
    psi_cmd, z_t, e = g.commands(np.array([500.0, 500.0, -700.0]), v_n, 1.1)
    assert psi_cmd == pytest.approx(1.1, abs=1e-12)
    assert z_t == -750.0 and e == 0.0


# --- lateral law ------------------------------------------------------------------------------


def _velocity(psi: float, V: float = 75.0) -> np.ndarray:
    return V * np.array([math.cos(psi), math.sin(psi), 0.0])


@pytest.mark.parametrize("offset", [-600.0, -100.0, -1.0, 0.0, 1.0, 100.0, 600.0, 5000.0])
def test_cross_track_sign_and_los_points_back(offset: float) -> None:
    """Leg from (0, 0) towards north-east at 30 deg; aircraft displaced perpendicular to it."""
    chi_leg = math.radians(30.0)
    t = np.array([math.cos(chi_leg), math.sin(chi_leg)])
    right = np.array([-t[1], t[0]])  # right-hand normal in NED (x north, y east)
    wp = np.array([4000.0 * t[0], 4000.0 * t[1], -1000.0])
    g = WaypointGuidance(wp[None], CFG, np.array([0.0, 0.0, -1000.0]), chi_leg)
    along = 1500.0
    p2 = along * t + offset * right
    p = np.array([p2[0], p2[1], -1000.0])
    psi = chi_leg
    psi_cmd, z_t, e = g.commands(p, _velocity(psi), psi)
    assert e == pytest.approx(offset, abs=1e-9)
    assert z_t == -1000.0
    # independent LOS geometry: aim at the point L ahead of the projection on the leg
    target = (along + CFG.los_distance) * t
    aim = target - p2
    expected = math.atan2(aim[1], aim[0])
    assert float(wrap_angle(psi_cmd - expected)) == pytest.approx(0.0, abs=1e-12)
    # the command reduces |e|: its component along the right normal opposes the offset
    d = np.array([math.cos(psi_cmd), math.sin(psi_cmd)])
    if offset != 0.0:
        assert np.sign(d @ right) == -np.sign(offset)
    else:
        assert d @ right == pytest.approx(0.0, abs=1e-12)
    assert d @ t > 0.0  # and keeps going along the leg


def test_cross_track_of_east_going_leg_right_is_south() -> None:
    wps = np.array([[0.0, 3000.0, -1000.0]])
    g = WaypointGuidance(wps, CFG, np.array([0.0, 0.0, -1000.0]), math.pi / 2)
    # 200 m south of an eastward leg is right of it
    _, _, e = g.commands(np.array([-200.0, 1000.0, -1000.0]), _velocity(math.pi / 2), math.pi / 2)
    assert e == pytest.approx(200.0)
    _, _, e = g.commands(np.array([200.0, 1000.0, -1000.0]), _velocity(math.pi / 2), math.pi / 2)
    assert e == pytest.approx(-200.0)


def test_crab_correction_makes_course_follow_leg() -> None:
    """With a ground track 0.1 rad right of the heading, the heading command is 0.1 rad left."""
    g = WaypointGuidance(np.array([[5000.0, 0.0, -1000.0]]), CFG, np.zeros(3), 0.0)
    psi = 0.05
    v_n = _velocity(psi + 0.1)  # the wind pushes the track to the right
    psi_cmd, _, e = g.commands(np.array([1000.0, 0.0, -1000.0]), v_n, psi)
    assert e == 0.0
    assert psi_cmd == pytest.approx(-0.1, abs=1e-12)
    # slow ground speed: no crab estimate
    psi_cmd, _, _ = g.commands(np.array([1000.0, 0.0, -1000.0]), 0.5 * v_n / 75.0, psi)
    assert psi_cmd == pytest.approx(0.0, abs=1e-12)


def test_altitude_target_is_held_on_equal_altitude_legs() -> None:
    g = _mission()
    rng = np.random.default_rng(2)
    path = [np.array([0.0, 0.0]), np.array([2000.0, 0.0]), np.array([2000.0, 2500.0]), np.array([0.0, 2500.0])]
    targets = []
    for leg in range(3):
        a, b = path[leg], path[leg + 1]
        for s in np.linspace(0.0, 1.0, 25):
            p2 = a + s * (b - a) + rng.normal(0.0, 30.0, 2)
            p = np.array([p2[0], p2[1], -1000.0 + rng.normal(0.0, 50.0)])
            g.update(p)
            targets.append(g.commands(p, _velocity(0.0), 0.0)[1])
    assert g.complete
    assert np.all(np.array(targets) == -1000.0)


def test_altitude_target_is_active_waypoint_altitude() -> None:
    wps = np.array([[2000.0, 0.0, -1200.0], [4000.0, 0.0, -800.0]])
    g = WaypointGuidance(wps, CFG, np.array([0.0, 0.0, -1000.0]), 0.0)
    assert g.commands(np.array([100.0, 0.0, -1000.0]), _velocity(0.0), 0.0)[1] == -1200.0
    g.update(np.array([2100.0, 0.0, -1200.0]))
    assert g.commands(np.array([2100.0, 0.0, -1200.0]), _velocity(0.0), 0.0)[1] == -800.0


# --- references ----------------------------------------------------------------------------


def _x0(psi: float, z: float = -1000.0) -> np.ndarray:
    x = np.zeros(N_X)
    x[I_ZD] = z
    x[I_U] = 75.0
    x[I_PSI] = psi
    return x


@pytest.mark.parametrize("psi0, psi_cmd", [(0.0, 1.2), (0.5, -1.0), (3.0, -3.0), (-3.0, 3.0), (0.2, 0.25)])
def test_heading_reference_rate_limited_and_converging(psi0: float, psi_cmd: float) -> None:
    g = WaypointGuidance(np.zeros((0, 3)), CFG, np.array([0.0, 0.0, -1000.0]), psi0)
    tau = np.linspace(0.0, 60.0, 6001)
    ref = g.references(_x0(psi0), psi_cmd, -1000.0, tau)
    psi = ref[:, I_PSI]
    r_max = G0 * math.tan(CFG.bank_turn) / CFG.speed_cmd
    shortest = math.remainder(psi_cmd - psi0, 2 * math.pi)  # independent wrapping
    assert psi[0] == pytest.approx(psi0, abs=1e-12)
    assert psi[-1] == pytest.approx(psi0 + shortest, abs=1e-6)  # unwrapped around psi0
    rate = np.diff(psi) / np.diff(tau)
    assert np.max(np.abs(rate)) <= r_max * (1 + 1e-9)
    assert np.all(np.sign(rate[np.abs(rate) > 1e-12]) == np.sign(shortest))  # monotone, shortest way
    if abs(shortest) * CFG.heading_gain > r_max:
        assert np.max(np.abs(rate)) == pytest.approx(r_max, rel=1e-3)  # the rate limit is reached
    # bank of a coordinated turn at that rate, never beyond bank_turn
    phi = ref[:, I_PHI]
    assert np.max(np.abs(phi)) <= CFG.bank_turn + 1e-12
    psi_dot = np.gradient(psi, tau)
    np.testing.assert_allclose(np.tan(phi[1:-1]), psi_dot[1:-1] * CFG.speed_cmd / G0, atol=2e-3)
    # the body rates are those of the coordinated turn: Euler-rate psi' = (W omega)[2]
    for k in range(0, len(tau), 500):
        W = euler_rate_matrix(ref[k, I_PHI], ref[k, I_THETA])
        assert (W @ ref[k, 9:12])[2] == pytest.approx(psi_dot[k], abs=2e-3)
    # other references: speed command, level
    assert np.all(ref[:, I_U] == CFG.speed_cmd)
    assert np.all(ref[:, I_ZD] == -1000.0)
    assert np.all(ref[:, I_THETA] == 0.0)
    assert np.all(ref[:, 0:2] == 0.0)


@pytest.mark.parametrize("z0, z_t", [(-1000.0, -1300.0), (-1000.0, -700.0), (-1000.0, -1010.0)])
def test_altitude_reference_climb_limited(z0: float, z_t: float) -> None:
    g = WaypointGuidance(np.zeros((0, 3)), CFG, np.array([0.0, 0.0, z0]), 0.0)
    tau = np.linspace(0.0, 200.0, 4001)
    ref = g.references(_x0(0.0, z0), 0.0, z_t, tau)
    z = ref[:, I_ZD]
    climb_max = CFG.speed_cmd * math.sin(CFG.climb_angle_max)
    assert z[0] == pytest.approx(z0)
    assert z[-1] == pytest.approx(z_t, abs=1e-3)
    zdot = np.diff(z) / np.diff(tau)
    assert np.max(np.abs(zdot)) <= climb_max * (1 + 1e-9)
    # pitch follows the flight path: climbing (z decreasing) is nose up
    theta = ref[:, I_THETA]
    zdot_c = np.gradient(z, tau)
    np.testing.assert_allclose(np.sin(theta[1:-1]), -zdot_c[1:-1] / CFG.speed_cmd, atol=1e-3)
    assert np.max(np.abs(theta)) <= CFG.climb_angle_max + 1e-12
    if z_t < z0:
        assert np.max(theta) > 0.0
    # compare with an independent integration of the reference ODE
    t, y_ref, _ = _euler_integrate(z_t - z0, CFG.altitude_gain, climb_max, 200.0, 1e-3)
    np.testing.assert_allclose(z - z0, y_ref[::50], atol=5 * CFG.altitude_gain * 1e-3 * abs(z_t - z0) + 1e-9)


def test_guidance_state_round_trip() -> None:
    g = _mission()
    g.update(np.array([2100.0, 100.0, -1000.0]))
    s = g.get_state()
    h = _mission()
    h.set_state(s)
    assert h.index == g.index == 1
    np.testing.assert_array_equal(h.leg_start, g.leg_start)
    p = np.array([2050.0, 1200.0, -990.0])
    assert h.commands(p, _velocity(1.5), 1.5) == g.commands(p, _velocity(1.5), 1.5)


def test_rate_limited_responses_in_one_call_equal_the_single_ones() -> None:
    tau = np.cumsum(np.full(30, 0.4))
    delta, gain, rate = np.array([1.2, -300.0]), np.array([0.4, 0.08]), np.array([0.1, 6.5])
    y, ydot = rate_limited_response(delta, tau, gain, rate)
    assert y.shape == ydot.shape == (2, 30)
    for i in range(2):
        yi, ydi = rate_limited_response(float(delta[i]), tau, float(gain[i]), float(rate[i]))
        assert yi.shape == (30,)
        np.testing.assert_array_equal(y[i], yi)
        np.testing.assert_array_equal(ydot[i], ydi)


# --- fly-by turns -------------------------------------------------------------------------------

V_CMD = CFG.speed_cmd
R_CALM = V_CMD * V_CMD / (G0 * math.tan(CFG.bank_turn))


@pytest.mark.parametrize("angle_deg", [-115.0, -90.0, -30.0, 10.0, 63.0, 90.0, 119.0])
def test_fly_by_arc_is_tangent_to_both_legs(angle_deg: float) -> None:
    """The arc's centre, from the guidance's own entry point and radius, is R from both leg lines,
    and the passing distance is the centre's distance from the waypoint minus R (plane geometry)."""
    a = math.radians(angle_deg)
    wp = np.array([5000.0, 1000.0])
    prev = wp - 5000.0 * np.array([1.0, 0.0])  # incoming leg due north
    nxt = wp + 5000.0 * np.array([math.cos(a), math.sin(a)])
    t = turn_geometry(prev, wp, nxt, False, R_CALM)
    assert t.fly_by and t.angle == pytest.approx(a, abs=1e-12) and t.radius == pytest.approx(R_CALM)
    g = WaypointGuidance(np.array([[*wp, -1000.0], [*nxt, -1000.0]]), CFG, np.array([*prev, -1000.0]), 0.0)
    g._start_arc(0, t, 0.0)
    c = np.asarray(g.arc["centre"])

    def dist_from_line(direction: np.ndarray, point: np.ndarray) -> float:
        return abs(float(direction[0] * point[1] - direction[1] * point[0]))

    d_in = dist_from_line(np.array([1.0, 0.0]), c - prev)  # distance from the incoming leg's line
    u = np.array([math.cos(a), math.sin(a)])
    d_out = dist_from_line(u, c - wp)
    assert d_in == pytest.approx(R_CALM, rel=1e-12) and d_out == pytest.approx(R_CALM, rel=1e-12)
    assert np.linalg.norm(c - wp) - R_CALM == pytest.approx(t.passing_distance, rel=1e-9)
    # entry and exit points are the tangent points: the foot of the centre on each leg
    assert math.dist(g.arc["exit"], wp + float(np.dot(c - wp, u)) * u) < 1e-6
    assert t.anticipation == pytest.approx(math.sqrt(np.linalg.norm(c - wp) ** 2 - R_CALM**2), rel=1e-9)


def test_short_legs_tighten_the_turn_and_sharp_ones_are_flown_over() -> None:
    wp, prev = np.array([0.0, 0.0]), np.array([-600.0, 0.0])
    nxt = np.array([0.0, 400.0])  # 90 deg right, outgoing leg 400 m: at most 200 m of anticipation
    t = turn_geometry(prev, wp, nxt, False, R_CALM)
    assert t.fly_by and t.anticipation == pytest.approx(200.0) and t.radius == pytest.approx(200.0)
    sharp = turn_geometry(prev, wp, np.array([-500.0, 300.0]), False, R_CALM)  # 149 deg
    assert not sharp.fly_by and sharp.anticipation == 0.0 and sharp.passing_distance == 0.0
    assert not turn_geometry(prev, wp, nxt, True, R_CALM).fly_by  # chosen per waypoint


def test_turn_radius_keeps_the_bank_at_the_fastest_ground_speed() -> None:
    for w in (0.0, 10.0, 20.0):
        R = turn_radius(75.0, w, 0.6, G0)
        # a coordinated turn at airspeed 75 m/s on a ground arc R at ground speed 75 + w
        assert math.atan(75.0 * (75.0 + w) / (G0 * R)) == pytest.approx(0.6, abs=1e-12)


def _flyby_mission() -> WaypointGuidance:
    wps = np.array([[4000.0, 0.0, -1000.0], [4000.0, 4000.0, -1200.0], [0.0, 4000.0, -1200.0]])
    return WaypointGuidance(wps, CFG, np.array([0.0, 0.0, -1000.0]), 0.0)


def test_fly_by_switches_at_the_anticipation_distance_and_leaves_the_arc_at_its_exit() -> None:
    g = _flyby_mission()
    d = R_CALM  # 90 deg: tan(45 deg) = 1
    g.update(np.array([4000.0 - d - 1.0, 0.0, -1000.0]))
    assert g.index == 0 and g.arc is None
    g.update(np.array([4000.0 - d + 1.0, 0.0, -1000.0]))
    assert g.index == 1 and g.arc is not None  # sequenced where the turn starts
    np.testing.assert_allclose(g.arc["centre"], [4000.0 - d, R_CALM], atol=1e-9)
    np.testing.assert_allclose(g.arc["exit"], [4000.0, d], atol=1e-9)
    # on the arc: course is the tangent, cross-track the distance inside the circle
    c = np.array(g.arc["centre"])
    for beta, off in ((-0.3 * math.pi, 0.0), (-0.25 * math.pi, 12.0), (-0.1 * math.pi, -7.0)):
        p = c + (R_CALM - off) * np.array([math.cos(beta), math.sin(beta)])
        g.update(np.array([*p, -1000.0]))
        assert g.arc is not None
        psi_cmd, z_t, e = g.commands(np.array([*p, -1000.0]), _velocity(beta + 0.5 * math.pi), beta + 0.5 * math.pi)
        assert e == pytest.approx(off, abs=1e-9)  # inside a right turn is right of the path
        expected = beta + 0.5 * math.pi - math.atan(off / CFG.los_distance)
        assert float(wrap_angle(psi_cmd - expected)) == pytest.approx(0.0, abs=1e-12)
        assert z_t == -1200.0  # the next waypoint's altitude from the turn on
    g.update(np.array([4000.0, d + 0.5, -1000.0]))
    assert g.arc is None and g.index == 1  # on the new leg
    psi_cmd, _, e = g.commands(np.array([4000.0, d + 0.5, -1000.0]), _velocity(0.5 * math.pi), 0.5 * math.pi)
    assert e == pytest.approx(0.0, abs=1e-9) and psi_cmd == pytest.approx(0.5 * math.pi, abs=1e-12)


def test_far_off_the_leg_at_the_turn_the_waypoint_is_not_passed() -> None:
    """0.6 R left of the leg where the turn would start: the waypoint is flown to directly, not skipped
    (see test_a_waypoint_reached_far_off_its_leg_is_flown_to_not_skipped); 0.4 R: the turn starts."""
    g = _flyby_mission()
    p = np.array([4000.0 - R_CALM + 1.0, -0.6 * R_CALM, -1000.0])
    g.update(p)
    assert g.index == 0 and g.arc is None and g.direct_to(p)
    p[1] = -0.4 * R_CALM
    g.update(p)
    assert g.index == 1 and g.arc is not None and not g.direct_to(p)


def test_path_ahead_on_a_straight_leg_towards_a_turn_in_calm_air() -> None:
    """Heading change 0 up to the arc, (s - D) / R on it, 90 deg after it; turn rate V / R on it."""
    g = _flyby_mission()
    D = 1000.0  # distance to the arc's entry
    p = np.array([4000.0 - R_CALM - D, 0.0, -1000.0])
    g.update(p)
    tau = np.linspace(0.1, 60.0, 600)
    ahead = g.path_ahead(p, _velocity(0.0), tau)
    s = V_CMD * tau
    expected = np.clip((s - D) / R_CALM, 0.0, 0.5 * math.pi)
    np.testing.assert_allclose(ahead.heading_change, expected, atol=1e-9)
    on_arc = (s > D) & (s < D + 0.5 * math.pi * R_CALM)
    np.testing.assert_allclose(ahead.turn_rate, np.where(on_arc, V_CMD / R_CALM, 0.0), atol=1e-12)
    # the references follow it: heading, and the bank of the coordinated turn on the arc
    ref = g.references(_x0(0.0), *g.commands(p, _velocity(0.0), 0.0)[:2], tau, ahead)
    np.testing.assert_allclose(ref[:, I_PSI], expected, atol=1e-9)
    bank = np.arctan(V_CMD * V_CMD / (G0 * R_CALM))
    np.testing.assert_allclose(ref[on_arc, I_PHI], bank, atol=1e-12)
    assert bank == pytest.approx(CFG.bank_turn, abs=1e-12)


def test_path_ahead_in_wind_uses_the_wind_triangle() -> None:
    """A 15 m/s tail wind on the first leg and a cross wind from the left after the right turn."""
    g = _flyby_mission()
    wind = np.array([15.0, 0.0, 0.0])
    g.update(np.array([0.0, 0.0, -1000.0]), wind)
    R = turn_radius(V_CMD, 15.0, CFG.bank_turn, G0)
    D = 500.0
    p = np.array([4000.0 - R - D, 0.0, -1000.0])
    g.update(p, wind)
    # 45 s: past the arc (about 20 s) and on the eastward leg, short of the next turn (about 52 s)
    tau = np.linspace(0.1, 45.0, 450)
    ahead = g.path_ahead(p, _velocity(0.0, V_CMD + 15.0), tau, wind)
    # on the leg: ground speed V + 15, so the arc starts at D / 90 m/s
    t_entry = D / (V_CMD + 15.0)
    assert np.all(ahead.heading_change[tau < t_entry - 0.1] == 0.0)
    assert ahead.heading_change[np.searchsorted(tau, t_entry + 0.5)] > 0.0
    # after the turn (course east) the wind blows to the left (north): the heading points into it,
    # heading = course - asin(cross / V) with ``cross`` the wind to the right of the course (south)
    cross = -15.0
    assert ahead.heading_change[-1] == pytest.approx(0.5 * math.pi - math.asin(cross / V_CMD), abs=1e-9)
    # turn rate on the arc: ground speed over R
    on = ahead.turn_rate > 0
    chi = np.clip(ahead.heading_change[on], 0, 0.5 * math.pi)
    assert np.all(ahead.turn_rate[on] <= (V_CMD + 15.0) / R + 1e-9)
    assert np.all(ahead.turn_rate[on] >= (V_CMD - 15.0) / R - 1e-9) and chi.size > 10


def test_fly_by_state_round_trip_inside_the_arc() -> None:
    g = _flyby_mission()
    p = np.array([4000.0 - 0.5 * R_CALM, 0.2 * R_CALM, -1000.0])
    g.update(np.array([4000.0 - R_CALM + 1.0, 0.0, -1000.0]))
    g.update(p)
    s = g.get_state()
    h = WaypointGuidance(g.wp.copy(), CFG, np.zeros(3), 0.0)
    h.set_state(json.loads(json.dumps(s)))
    tau = np.linspace(0.1, 30.0, 30)
    v = _velocity(0.7)
    assert h.commands(p, v, 0.7) == g.commands(p, v, 0.7)
    np.testing.assert_array_equal(h.path_ahead(p, v, tau).heading_change, g.path_ahead(p, v, tau).heading_change)


def test_path_ahead_in_a_head_wind_stronger_than_the_airspeed_stays_ordered() -> None:
    """150 m/s against 75 m/s of airspeed (the controller's wind input range): no backwards path."""
    g = _flyby_mission()
    wind = np.array([-150.0, 0.0, 0.0])
    p = np.array([4000.0 - 2.0 * R_CALM, 0.0, -1000.0])
    g.update(p, wind)
    tau = np.linspace(0.1, 30.0, 30)
    ahead = g.path_ahead(p, _velocity(0.0, 1.0), tau, wind)
    assert np.all(np.isfinite(ahead.heading_change)) and np.all(np.isfinite(ahead.turn_rate))
    # (already on the wind-sized arc) the progress is 1 m/s forward: a slow, monotone course change
    hc = ahead.heading_change
    assert np.all(np.diff(hc) * np.sign(hc[-1]) >= -1e-12)
    radius = g.arc["radius"]
    assert np.all(np.abs(ahead.turn_rate) <= 1.0 / radius + 1e-12)


def test_a_mission_with_the_wrong_number_of_fly_over_flags_is_a_config_error() -> None:
    from fmu_src.mpc.settings import ConfigError, Mission

    with pytest.raises(ConfigError, match="2 flags for 3 waypoints"):
        Mission(((1.0, 0.0, 0.0), (2.0, 0.0, 0.0), (3.0, 0.0, 0.0)), 75.0, 0, 150.0, 800.0, (True, False))
    m = Mission(((1.0, 0.0, 0.0), (2.0, 0.0, 0.0)), 75.0, 0, 150.0, 800.0)
    assert m.fly_over_flags() == (False, False)


@pytest.mark.parametrize("fly_over", [False, True], ids=["fly-by", "fly-over"])
def test_a_waypoint_reached_far_off_its_leg_is_flown_to_not_skipped(fly_over: bool) -> None:
    """An avoidance left the aircraft 1.5 km right of its leg, abeam the turn: the waypoint is not
    passed. The guidance commands the course straight to it (the bearing, independent geometry), a point
    mass flying those commands at 75 m/s and at most 3 deg/s comes back within half a turn radius of the
    leg near the waypoint, and only then is the waypoint passed."""
    wp = np.array([[6000.0, 0.0, -1000.0], [6000.0, 6000.0, -1000.0]])
    g = WaypointGuidance(wp, CFG, np.array([0.0, 0.0, -1000.0]), 0.0, [fly_over, False])
    far = 0.5 * turn_radius(CFG.speed_cmd, 0.0, CFG.bank_turn, CFG.g)
    # Left of the leg (west), 1.5 km: inside the fly-by turn's anticipation, or past the fly-over waypoint.
    p = np.array([6100.0 if fly_over else 5900.0, -1500.0, -1000.0])
    psi = 0.0
    g.update(p)
    assert g.index == 0 and g.direct_to(p)
    psi_cmd, _, xtrack = g.commands(p, np.array([75.0, 0.0, 0.0]), psi)
    assert psi_cmd == pytest.approx(math.atan2(0.0 - p[1], 6000.0 - p[0]))
    assert xtrack == pytest.approx(-1500.0)  # still the leg's cross-track
    assert np.all(g.path_ahead(p, np.array([75.0, 0.0, 0.0]), np.array([1.0, 5.0, 20.0])).heading_change == 0.0)
    passed_at = None
    for _ in range(3000):  # 300 s at 0.1 s
        g.update(p)
        if g.index > 0:
            passed_at = p.copy()
            break
        psi_cmd, _, _ = g.commands(p, 75.0 * np.array([math.cos(psi), math.sin(psi), 0.0]), psi)
        psi += float(np.clip(wrap_angle(psi_cmd - psi), -math.radians(0.3), math.radians(0.3)))
        p = p + 7.5 * np.array([math.cos(psi), math.sin(psi), 0.0])
    assert passed_at is not None
    e_leg = passed_at[1] - 0.0  # the leg runs north along east = 0
    if fly_over:
        assert math.hypot(*(passed_at[:2] - wp[0, :2])) <= CFG.acceptance_radius + 7.5 or abs(e_leg) <= far
    else:
        assert abs(e_leg) <= far
