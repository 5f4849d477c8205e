"""Keep-out geometry, the avoidance QP and closed-loop encounters (library level)."""

from __future__ import annotations

import numpy as np
import pytest

from fmu_src.fmi.config import build_controller
from fmu_src.fmi.variables import MAX_OBSTACLES
from fmu_src.mpc.avoidance import keepout_excess, keepout_rows, parse_obstacles, separation
from fmu_src.mpc.sdc import position_attitude_jacobian
from plant.dynamics import rotation_nb
from plant.integrators import RigidBodyPlant
from plant.params import AirframeParams


def _raw(*rows):
    raw = np.zeros((MAX_OBSTACLES, 9))
    for i, r in enumerate(rows):
        raw[i] = r
    return raw


def test_parse_obstacles_skips_inactive_and_bad_slots():
    raw = _raw([1, 0, 100, 200, -1000, 1, 2, 3, 50], [0, 0, 1, 1, 1, 0, 0, 0, 5], [1, 1, np.nan, 0, 0, 0, 0, 0, 10])
    obs, msgs = parse_obstacles(raw, np.array([10.0, 20.0, -990.0]))
    assert obs.count == 1 and obs.slot.tolist() == [0]
    # relative to the aircraft
    np.testing.assert_allclose(obs.p[0], [90.0, 180.0, -10.0])
    np.testing.assert_allclose(obs.v[0], [1, 2, 3])
    assert len(msgs) == 1 and "slot 2" in msgs[0]


def test_separation_sphere_and_cylinder():
    raw = _raw([1, 0, 0, 0, -1000, 0, 0, 0, 100], [1, 1, 0, 500, 0, 0, 0, 0, 50])
    obs, _ = parse_obstacles(raw, np.zeros(3))
    p = np.array([[300.0, 0.0, -1400.0], [0.0, 500.0, -3000.0]])
    sep = separation(p, obs, obs.predict(np.array([0.0, 0.0])))
    assert sep[0, 0] == pytest.approx(500.0 - 100.0)  # 3-D to the sphere surface
    assert sep[0, 1] == pytest.approx(np.hypot(300.0, 500.0) - 50.0)  # horizontal to the cylinder
    assert sep[1, 1] == pytest.approx(-50.0)  # on the cylinder axis, any altitude: inside


def test_moving_obstacle_is_predicted_at_constant_velocity():
    obs, _ = parse_obstacles(_raw([1, 0, 1000, 0, -1000, -75, 10, 0, 0]), np.zeros(3))
    o = obs.predict(np.array([0.0, 2.0, 10.0]))
    np.testing.assert_allclose(o[:, 0], [[1000, 0, -1000], [850, 20, -1000], [250, 100, -1000]])


def test_keepout_half_space_is_tangent_to_the_inflated_obstacle():
    obs, _ = parse_obstacles(_raw([1, 0, 1000, 300, -1000, 0, 0, 0, 40]), np.zeros(3))
    p_lin = np.array([[500.0, 0.0, -1000.0]])
    n, lo = keepout_rows(p_lin, np.array([[1.0, 0.0]]), obs, obs.predict(np.zeros(1)), 150.0, 150.0, 0.3)
    d = p_lin[0] - np.array([1000.0, 300.0, -1000.0])
    np.testing.assert_allclose(n[0, 0], d / np.linalg.norm(d))
    # The boundary point o + (r + clearance) n satisfies n' p = lower exactly.
    boundary = np.array([1000.0, 300.0, -1000.0]) + 190.0 * n[0, 0]
    assert n[0, 0] @ boundary == pytest.approx(lo[0, 0])


def test_exact_head_on_is_resolved_to_the_right():
    # Aircraft heading north, obstacle dead ahead: the normal must point east (right).
    obs, _ = parse_obstacles(_raw([1, 0, 2000, 0, -1000, -75, 0, 0, 0]), np.zeros(3))
    p_lin = np.array([[100.0, 0.0, -1000.0], [1000.0, 0.0, -1000.0]])
    tau = np.array([1.0, 12.0])
    n, _ = keepout_rows(p_lin, np.array([[1.0, 0.0], [1.0, 0.0]]), obs, obs.predict(tau), 165.0, 165.0, 0.3)
    assert np.all(n[:, 0, 1] > 0.0)  # biased to the right at every node
    assert n[1, 0, 1] > 0.3  # decisively so near the encounter
    # Heading east, the right-hand side is south.
    p_lin2 = np.array([[0.0, 100.0, -1000.0]])
    obs2, _ = parse_obstacles(_raw([1, 0, 0, 2000, -1000, 0, 0, 0, 0]), np.zeros(3))
    n2, _ = keepout_rows(p_lin2, np.array([[0.0, 1.0]]), obs2, obs2.predict(np.zeros(1)), 165.0, 165.0, 0.3)
    assert n2[0, 0, 0] < 0.0


def test_cylinder_normal_is_horizontal():
    obs, _ = parse_obstacles(_raw([1, 1, 1000, 300, 0, 0, 0, 0, 40]), np.zeros(3))
    n, _ = keepout_rows(
        np.array([[0.0, 0.0, -1000.0]]), np.array([[1.0, 0.0]]), obs, obs.predict(np.zeros(1)), 150, 150, 0.3
    )
    assert n[0, 0, 2] == 0.0 and np.linalg.norm(n[0, 0]) == pytest.approx(1.0)


def test_keepout_excess_is_the_cylinder_membership():
    """Inside the keep-out exactly when inside horizontally and vertically at once."""
    rng = np.random.default_rng(21)
    d = rng.uniform(-400.0, 400.0, (2000, 2, 3))
    radius, cyl = np.array([20.0, 40.0]), np.array([False, True])
    e = keepout_excess(d, radius, cyl, 150.0, 60.0)
    h = np.hypot(d[..., 0], d[..., 1])
    inside_sphere_slot = (h[:, 0] < 170.0) & (np.abs(d[:, 0, 2]) < 80.0)
    assert np.array_equal(e[:, 0] < 0.0, inside_sphere_slot)
    assert np.array_equal(e[:, 1] < 0.0, h[:, 1] < 190.0)  # no top
    # the value: the distance beyond the nearer face to leave by
    np.testing.assert_allclose(e[:, 1], h[:, 1] - 190.0)
    np.testing.assert_allclose(e[:, 0], np.maximum(h[:, 0] - 170.0, np.abs(d[:, 0, 2]) - 80.0))


def test_every_keepout_row_excludes_the_whole_cylinder():
    """The half-space of each row never holds a point of the keep-out (any linearisation point),
    and its boundary touches the cylinder: it is a supporting half-space of the convex keep-out."""
    rng = np.random.default_rng(22)
    N = 400
    raw = _raw([1, 0, 0, 0, -1000, 0, 0, 0, 25.0])
    obs, _ = parse_obstacles(raw, np.zeros(3))
    o = obs.predict(np.zeros(N))
    p_lin = np.column_stack([rng.uniform(-600, 600, N), rng.uniform(-600, 600, N), -1000 + rng.uniform(-300, 300, N)])
    track = rng.normal(size=(N, 2))
    n, lo = keepout_rows(p_lin, track, obs, o, 165.0, 45.0, 0.3)
    # points of the keep-out cylinder, on its surface and inside
    m = 3000
    ang, rad = rng.uniform(0, 2 * np.pi, m), 190.0 * np.sqrt(rng.uniform(0, 1, m))
    rad[: m // 3] = 190.0
    z = rng.uniform(-70.0, 70.0, m)
    z[m // 3 : m // 2] = np.sign(z[m // 3 : m // 2]) * 70.0
    pts = np.column_stack([rad * np.cos(ang), rad * np.sin(ang), -1000.0 + z])
    assert np.all(pts @ n[:, 0, :].T <= lo[:, 0] + 1e-9)
    assert np.all((pts @ n[:, 0, :].T - lo[:, 0]).max(axis=0) > -1.0)  # touching (up to the sampling)
    # the top or bottom exactly where the point is further out in units of the clearance
    d = p_lin - np.array([0.0, 0.0, -1000.0])
    top = np.abs(d[:, 2]) / 70.0 > np.hypot(d[:, 0], d[:, 1]) / 190.0
    assert np.array_equal(np.abs(n[:, 0, 2]) == 1.0, top)
    assert np.all(np.sign(n[top, 0, 2]) == np.sign(d[top, 2]))
    # a linearisation point outside the keep-out satisfies its own row (exact for the plan)
    outside = keepout_excess(d[:, None, :], obs.radius, obs.cylinder, 165.0, 45.0)[:, 0] >= 0.0
    assert np.all((n[:, 0, :] * p_lin).sum(axis=1)[outside] >= lo[outside, 0] - 1e-9)


def test_position_attitude_jacobian_matches_finite_differences():
    rng = np.random.default_rng(3)
    X = rng.normal(size=(20, 12))
    X[:, 3] += 75.0
    X[:, 6:9] = rng.uniform(-1.5, 1.5, size=(20, 3))
    J = position_attitude_jacobian(X)
    for k in range(len(X)):
        num = np.zeros((3, 3))
        for i in range(3):
            e = np.zeros(12)
            e[6 + i] = 1e-6
            xp, xm = X[k] + e, X[k] - e
            num[:, i] = (rotation_nb(*xp[6:9]) @ xp[3:6] - rotation_nb(*xm[6:9]) @ xm[3:6]) / 2e-6
        np.testing.assert_allclose(J[k], num, rtol=0, atol=1e-6)


def _fly_encounter(
    course_deg: float, offset: float, avoid: int = 1, t_meet: float = 60.0, v_int: float = 75.0, dz: float = 0.0
):
    """Own aircraft north at 75 m/s; a constant-velocity intruder meets its track at t_meet, ``dz`` m below.

    The collision-avoidance layer alone (``daa_enabled = 0``): the keep-out is what is tested here
    (the remain-well-clear layer above it: tests/test_daa.py).

    Returns rows ``(3-D separation, speed, east, status, avoidance_active, horizontal separation,
    vertical separation)``, m, m/s, m, -, -, m, m.
    """
    ctrl = build_controller(
        {
            "wp_count": 1,
            "wp00_n_x": 9000.0,
            "wp00_n_y": 0.0,
            "wp00_n_z": -1000.0,
            "avoidance_enabled": avoid,
            "daa_enabled": 0,
        }
    )
    x0 = np.zeros(12)
    x0[2], x0[3] = -1000.0, 75.0
    plant = RigidBodyPlant(AirframeParams(), x0)
    a = np.radians(course_deg)
    vi = v_int * np.array([np.cos(a), np.sin(a), 0.0])
    pi0 = np.array([4500.0, offset, -1000.0 + dz]) - vi * t_meet
    x, log = plant.x, []
    for k in range(int((t_meet + 25.0) / 0.1)):
        t = 0.1 * k
        res = ctrl.step(t, x, _raw([1, 0, *(pi0 + vi * t), *vi, 0.0]))
        x = plant.step(res.u, 0.1)
        rel = x[0:3] - (pi0 + vi * (t + 0.1))
        log.append(
            (
                np.linalg.norm(rel),
                np.linalg.norm(x[3:6]),
                x[1],
                res.status,
                res.avoidance_active,
                np.hypot(rel[0], rel[1]),
                abs(rel[2]),
            )
        )
    return np.array(log, float)


@pytest.mark.parametrize(
    "course, offset", [(180.0, 0.0), (270.0, 0.0), (225.0, 0.0)], ids=["head-on", "right", "oblique"]
)
def test_encounter_keeps_the_safety_distance_at_speed(course, offset):
    log = _fly_encounter(course, offset)
    sep, speed, east, status, active, _, _ = log.T
    assert sep.min() >= 150.0
    assert np.all(np.isin(status, (0, 1)))
    man = active > 0.5
    assert man.any()
    assert abs(speed[man].mean() - 75.0) <= 0.05 * 75.0
    assert np.all(np.abs(speed - 75.0) <= 0.1 * 75.0)
    if course == 180.0:
        assert east.max() > 100.0 and east.min() > -5.0  # turned right, never left
    # back on the mission leg after the conflict
    assert abs(east[-1]) < 60.0


@pytest.mark.parametrize("dz", [-90.0, 70.0, 117.0])
def test_an_intruder_at_a_vertical_offset_is_kept_out_of_the_cylinder(dz: float) -> None:
    """With 70-117 m of vertical separation a 150 m sphere let the horizontal miss fall inside the
    NMAC radius (152.4 m). The keep-out cylinder (safety distance and height 152.4 m by default)
    keeps the pair outside it on every sample: far enough horizontally or vertically."""
    log = _fly_encounter(180.0, 0.0, dz=dz)
    h, v = log[:, 5], log[:, 6]
    assert np.all((h >= 152.4) | (v >= 152.4)), (h.min(), v[np.argmin(h)])
    assert not np.any((h < 152.4) & (v < 30.48))  # never an NMAC
    assert np.all(np.isin(log[:, 3], (0, 1)))
    assert abs(log[:, 1][log[:, 4] > 0.5].mean() - 75.0) <= 0.05 * 75.0


def test_without_avoidance_the_head_on_is_a_collision():
    log = _fly_encounter(180.0, 0.0, avoid=0)
    assert log[:, 0].min() < 20.0
    assert not np.any(log[:, 4] > 0.5)


def test_late_intruder_inside_the_safety_distance_never_makes_the_qp_fail():
    # An intruder that appears 200 m ahead at a closure of 150 m/s: the keep-out cannot be met,
    # the slack absorbs it and every sample still solves.
    log = _fly_encounter(180.0, 0.0, t_meet=1.5)
    assert np.all(np.isin(log[:, 3], (0, 1)))
