"""Tests of the 6-DoF plant against independent analytic answers.

Conventions: world NED (z down), body FRD, Z-Y-X Euler angles, SI units.
Every expected value below is computed from a closed-form solution or from
first principles, not from the plant's own helper functions.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from plant.dynamics import (
    euler_from_quat,
    f,
    f_quat,
    internal_from_state,
    quat_from_euler,
    quat_to_rotation,
    rotation_nb,
    saturate,
    state_from_internal,
    trim_input,
)
from plant.integrators import RigidBodyPlant, rk4_step
from plant.params import G0, AirframeParams
from plant.state import EUL, N_U, N_X, POS, RATE, VEL

P = AirframeParams()
ZERO_U = np.zeros(N_U)


# --- independent helpers ----------------------------------------------------------------


def rot_x(a: float) -> np.ndarray:
    """Elementary rotation about x (body-to-world for a roll by ``a``)."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    """Elementary rotation about y (body-to-world for a pitch by ``a``)."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    """Elementary rotation about z (body-to-world for a yaw by ``a``)."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def wrap(a: float) -> float:
    """Wrap an angle to (-pi, pi]."""
    w = math.remainder(a, 2.0 * math.pi)
    return math.pi if w == -math.pi else w


def state(
    p=(0.0, 0.0, 0.0), v=(0.0, 0.0, 0.0), eul=(0.0, 0.0, 0.0), w=(0.0, 0.0, 0.0)
) -> np.ndarray:
    """Build a 12-state vector from its four 3-vectors."""
    x = np.zeros(N_X)
    x[POS], x[VEL], x[EUL], x[RATE] = p, v, eul, w
    return x


def run(plant: RigidBodyPlant, u: np.ndarray, h: float, n: int) -> np.ndarray:
    """Step ``plant`` ``n`` times by ``h`` with input ``u``; return the final state."""
    for _ in range(n):
        x = plant.step(u, h)
    return x


def r_nb(plant: RigidBodyPlant) -> np.ndarray:
    """Body-to-NED rotation of the plant's current attitude (from its Euler output)."""
    return rotation_nb(*plant.x[EUL])


def hover_u(params: AirframeParams = P) -> np.ndarray:
    """Input cancelling gravity when the body is level."""
    return np.array([0.0, 0.0, -params.mass * params.g, 0.0, 0.0, 0.0])


# --- kinematics building blocks ---------------------------------------------------------


def test_rotation_matrix_is_zyx_composition():
    """``rotation_nb`` equals Rz(psi) Ry(theta) Rx(phi), and the quaternion gives the same."""
    rng = np.random.default_rng(1)
    for _ in range(20):
        phi, theta, psi = (
            rng.uniform(-3.0, 3.0),
            rng.uniform(-1.5, 1.5),
            rng.uniform(-3.0, 3.0),
        )
        expected = rot_z(psi) @ rot_y(theta) @ rot_x(phi)
        np.testing.assert_allclose(rotation_nb(phi, theta, psi), expected, atol=1e-14)
        q = quat_from_euler(phi, theta, psi)
        assert abs(np.linalg.norm(q) - 1.0) < 1e-14
        np.testing.assert_allclose(quat_to_rotation(q), expected, atol=1e-14)
        np.testing.assert_allclose(euler_from_quat(q), [phi, theta, psi], atol=1e-12)


def test_state_internal_round_trip():
    """12-state -> 13-state -> 12-state is the identity for |theta| < pi/2, psi in (-pi, pi]."""
    rng = np.random.default_rng(2)
    for _ in range(20):
        x = rng.normal(size=N_X)
        x[EUL] = rng.uniform(-3.1, 3.1), rng.uniform(-1.5, 1.5), rng.uniform(-3.1, 3.1)
        np.testing.assert_allclose(
            state_from_internal(internal_from_state(x)), x, atol=1e-12
        )


# --- 1, 2: free fall and projectile -----------------------------------------------------


@pytest.mark.parametrize("params, drag", [(P, False), (P.with_changes(rho=0.0), True)])
def test_free_fall_from_rest(params, drag):
    """Level body released at rest: z = g t^2 / 2 and v_n = (0, 0, g t)."""
    plant = RigidBodyPlant(params, state(), drag=drag)
    h, g = 0.1, params.g
    for k in range(1, 31):
        x = plant.step(ZERO_U, h)
        t = k * h
        assert x[2] == pytest.approx(0.5 * g * t * t, rel=1e-9)
        v_n = r_nb(plant) @ x[VEL]
        np.testing.assert_allclose(v_n, [0.0, 0.0, g * t], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(x[0:2], 0.0, atol=1e-12)
        np.testing.assert_allclose(x[EUL], 0.0, atol=1e-15)
        np.testing.assert_allclose(x[RATE], 0.0, atol=1e-15)
    assert x[2] == pytest.approx(0.5 * G0 * 9.0, rel=1e-9)


def test_projectile_level():
    """Level body thrown north and up: parabola x = u0 t, z = w0 t + g t^2 / 2."""
    u0, w0, g = 20.0, -15.0, P.g
    plant = RigidBodyPlant(P, state(p=(5.0, -3.0, -100.0), v=(u0, 0.0, w0)), drag=False)
    h = 0.05
    for k in range(1, 81):
        x = plant.step(ZERO_U, h)
        t = k * h
        np.testing.assert_allclose(
            x[POS],
            [5.0 + u0 * t, -3.0, -100.0 + w0 * t + 0.5 * g * t * t],
            rtol=1e-9,
            atol=1e-9,
        )
        np.testing.assert_allclose(x[VEL], [u0, 0.0, w0 + g * t], rtol=1e-9, atol=1e-9)


def test_projectile_tilted_body():
    """Free fall of a tilted, non-rotating body: the NED motion is still a parabola."""
    eul = (0.3, -0.4, 1.0)
    v_b0 = np.array([30.0, -4.0, 6.0])
    r0 = rot_z(eul[2]) @ rot_y(eul[1]) @ rot_x(eul[0])
    v_n0 = r0 @ v_b0
    plant = RigidBodyPlant(P, state(v=v_b0, eul=eul), drag=False)
    g_n = np.array([0.0, 0.0, P.g])
    t = 0.0
    for _ in range(40):
        x = plant.step(ZERO_U, 0.1)
        t += 0.1
        np.testing.assert_allclose(
            x[POS], v_n0 * t + 0.5 * g_n * t * t, rtol=1e-9, atol=1e-9
        )
        np.testing.assert_allclose(r0 @ x[VEL], v_n0 + g_n * t, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(x[EUL], eul, atol=1e-12)


# --- 3: trim -----------------------------------------------------------------------------


@pytest.mark.parametrize("psi", [0.0, 1.0, -2.5])
def test_steady_level_flight_at_trim(psi):
    """At the trim input the vehicle flies straight and level along its heading."""
    speed, t_end = 75.0, 60.0
    u = trim_input(P, speed)
    # independent: thrust balances rho/2 CdA_x V^2, lift balances the weight
    np.testing.assert_allclose(
        u,
        [0.5 * P.rho * P.CdA_x * speed**2, 0.0, -P.mass * P.g, 0.0, 0.0, 0.0],
        rtol=1e-14,
    )
    x0 = state(p=(0.0, 0.0, -500.0), v=(speed, 0.0, 0.0), eul=(0.0, 0.0, psi))
    plant = RigidBodyPlant(P, x0)
    x = run(plant, u, 0.5, int(t_end / 0.5))
    d = speed * t_end
    np.testing.assert_allclose(
        x[POS], [d * math.cos(psi), d * math.sin(psi), -500.0], atol=1e-6
    )
    np.testing.assert_allclose(x[VEL], [speed, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(x[EUL], [0.0, 0.0, psi], atol=1e-6)
    np.testing.assert_allclose(x[RATE], 0.0, atol=1e-6)


def test_trim_with_wind():
    """Trim with a constant wind balances the drag of the air-relative velocity."""
    speed, wind = 75.0, np.array([10.0, 2.0, -1.5])  # headwind, crosswind, updraft
    u = trim_input(P, speed, wind)
    v_a = np.array([speed, 0.0, 0.0]) - wind
    drag = -0.5 * P.rho * np.linalg.norm(v_a) * P.drag_area * v_a
    np.testing.assert_allclose(u[:3], -drag + [0.0, 0.0, -P.mass * P.g], rtol=1e-13)
    np.testing.assert_array_equal(saturate(u, P), u)  # not saturated
    assert u[2] > -P.mass * P.g  # the updraft drags the body up: less lift needed
    plant = RigidBodyPlant(P, state(v=(speed, 0.0, 0.0)), wind_n=wind)
    x = run(plant, u, 1.0, 30)
    np.testing.assert_allclose(x[POS], [speed * 30.0, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(x[VEL], [speed, 0.0, 0.0], atol=1e-8)
    np.testing.assert_allclose(x[EUL], 0.0, atol=1e-8)


# --- 4: torque-free rotation about principal axes ---------------------------------------


@pytest.mark.parametrize(
    "axis, rate, rot",
    [(0, 0.7, rot_x), (1, 0.2, rot_y), (2, 0.3, rot_z), (2, -1.1, rot_z)],
)
def test_principal_axis_rotation(axis, rate, rot):
    """Spin about a principal axis: constant rate and attitude R(t) = R_axis(rate t)."""
    w0 = np.zeros(3)
    w0[axis] = rate
    plant = RigidBodyPlant(P, state(w=w0), drag=False)
    h = 0.1
    for k in range(1, 101):
        x = plant.step(ZERO_U, h)
        t = k * h
        np.testing.assert_allclose(x[RATE], w0, atol=1e-15)
        np.testing.assert_allclose(r_nb(plant), rot(rate * t), atol=1e-8)
        if (
            axis != 1 or abs(rate * t) < 1.5
        ):  # past theta = pi/2 the Euler split changes
            assert x[EUL][axis] == pytest.approx(wrap(rate * t), abs=1e-8)
            np.testing.assert_allclose(np.delete(x[EUL], axis), 0.0, atol=1e-12)
    if axis != 1:
        assert -math.pi < x[EUL][axis] <= math.pi


def test_yaw_spin_hovering_keeps_position():
    """A level body spinning in yaw with the weight balanced stays where it is."""
    plant = RigidBodyPlant(P, state(w=(0.0, 0.0, 0.3)), drag=False)
    x = run(plant, hover_u(), 0.5, 60)
    np.testing.assert_allclose(x[POS], 0.0, atol=1e-9)
    np.testing.assert_allclose(x[VEL], 0.0, atol=1e-9)
    assert x[8] == pytest.approx(wrap(0.3 * 30.0), abs=1e-9)


def test_intermediate_axis_is_unstable():
    """Spin about the intermediate (y) axis: a perturbation grows like exp(lambda t).

    Linearised Euler equations about omega = (0, Q, 0):
    ``p' = -(Jz - Jy) Q r / Jx`` and ``r' = -(Jy - Jx) Q p / Jz``, whose unstable
    eigenvalue is ``lambda = Q sqrt((Jy - Jx)(Jz - Jy) / (Jx Jz))``.
    """
    jx, jy, jz = P.J_xx, P.J_yy, P.J_zz
    assert jx < jy < jz
    big_q, eps = 1.0, 1e-9
    a = (jz - jy) * big_q / jx
    lam = big_q * math.sqrt((jy - jx) * (jz - jy) / (jx * jz))
    w0 = (eps, big_q, -lam / a * eps)  # along the unstable eigenvector
    plant = RigidBodyPlant(P, state(w=w0), drag=False)
    x = run(plant, ZERO_U, 0.5, 30)
    assert x[9] / eps == pytest.approx(math.exp(lam * 15.0), rel=1e-4)
    assert x[11] / w0[2] == pytest.approx(math.exp(lam * 15.0), rel=1e-4)
    # a 1e-3 rad/s perturbation stays bounded about x and z but tumbles the body about y
    peak = []
    for axis in (0, 1, 2):
        w = np.full(3, 1e-3)
        w[axis] = 1.0
        spin = RigidBodyPlant(P, state(w=w), drag=False)
        peak.append(
            max(
                np.max(np.abs(np.delete(spin.step(ZERO_U, 0.5)[RATE], axis)))
                for _ in range(60)
            )
        )
    assert peak[0] < 1e-2 and peak[2] < 1e-2
    assert peak[1] > 0.5


# --- 5: conservation laws -----------------------------------------------------------------


def test_torque_free_conservation():
    """Rotational energy, inertial angular momentum, mechanical energy, horizontal momentum conserved."""
    w0 = np.array([0.4, -0.3, 0.5])
    x0 = state(p=(0.0, 0.0, -1000.0), v=(20.0, -5.0, -30.0), eul=(0.2, -0.1, 0.5), w=w0)
    plant = RigidBodyPlant(P, x0, drag=False, max_substep=0.0125)
    m, g, j = P.mass, P.g, P.inertia
    r0 = rot_z(0.5) @ rot_y(-0.1) @ rot_x(0.2)
    e_rot0 = 0.5 * w0 @ j @ w0
    h_n0 = r0 @ j @ w0
    e_mech0 = 0.5 * m * (x0[VEL] @ x0[VEL]) - m * g * x0[2]
    mom_xy0 = m * (r0 @ x0[VEL])[:2]
    for _ in range(40):
        x = plant.step(ZERO_U, 0.5)
        w = x[RATE]
        r = quat_to_rotation(plant.s[6:10])
        assert 0.5 * w @ j @ w == pytest.approx(e_rot0, rel=1e-8)
        np.testing.assert_allclose(
            r @ j @ w, h_n0, rtol=1e-8, atol=1e-8 * np.linalg.norm(h_n0)
        )
        e_mech = 0.5 * m * (x[VEL] @ x[VEL]) - m * g * x[2]
        assert e_mech == pytest.approx(e_mech0, rel=1e-8)
        np.testing.assert_allclose(m * (r @ x[VEL])[:2], mom_xy0, rtol=1e-8, atol=1e-8)
    # the motion is not trivial: the body rates have changed a lot
    assert np.linalg.norm(x[RATE] - w0) > 0.1


def test_rk4_rotation_invariants_with_smaller_substep():
    """Tightening the sub-step tightens the conservation of the angular momentum."""
    w0 = np.array([0.4, -0.3, 0.5])
    j = P.inertia
    errs = []
    for dt in (0.05, 0.0125):
        plant = RigidBodyPlant(P, state(w=w0), drag=False, max_substep=dt)
        run(plant, ZERO_U, 1.0, 20)
        r = quat_to_rotation(plant.s[6:10])
        errs.append(
            np.linalg.norm(r @ j @ plant.s[10:13] - j @ w0) / np.linalg.norm(j @ w0)
        )
    assert errs[1] < 1e-10
    assert errs[1] < errs[0] / 50.0


# --- 6: quaternion form vs Euler form ----------------------------------------------------


@pytest.mark.parametrize("drag", [False, True])
def test_quaternion_form_matches_euler_form(drag):
    """``f_quat`` on the quaternion state agrees with ``f`` on the Euler state."""
    rng = np.random.default_rng(6)
    for _ in range(50):
        x = np.concatenate(
            [
                rng.uniform(-100, 100, 3),
                rng.uniform(-40, 40, 3) + [60.0, 0.0, 0.0],
                [rng.uniform(-3, 3), rng.uniform(-1.4, 1.4), rng.uniform(-3, 3)],
                rng.uniform(-1, 1, 3),
            ]
        )
        u = rng.uniform(P.u_min, P.u_max)
        wind = rng.uniform(-10, 10, 3)
        xd = f(x, u, P, wind, drag)
        s = internal_from_state(x)
        sd = f_quat(s, u, P, wind, drag)
        np.testing.assert_allclose(sd[0:6], xd[0:6], rtol=1e-12, atol=1e-10)
        np.testing.assert_allclose(sd[10:13], xd[RATE], rtol=1e-12, atol=1e-12)
        # unit-norm constraint: q . q' = 0
        assert abs(s[6:10] @ sd[6:10]) < 1e-14
        # Euler rates from the quaternion derivative (central difference)
        eps = 1e-6
        e_plus = euler_from_quat(s[6:10] + eps * sd[6:10])
        e_minus = euler_from_quat(s[6:10] - eps * sd[6:10])
        eul_rate = (e_plus - e_minus) / (2 * eps)
        eul_rate[2] = wrap(e_plus[2] - e_minus[2]) / (2 * eps)
        eul_rate[0] = wrap(e_plus[0] - e_minus[0]) / (2 * eps)
        np.testing.assert_allclose(eul_rate, xd[EUL], rtol=1e-5, atol=1e-6)


def test_euler_rates_independent():
    """Euler rates of ``f`` satisfy omega_b = [phi' - sin(th) psi', ...] (inverse kinematics)."""
    rng = np.random.default_rng(7)
    for _ in range(20):
        phi, th, psi = rng.uniform(-3, 3), rng.uniform(-1.4, 1.4), rng.uniform(-3, 3)
        w = rng.uniform(-1, 1, 3)
        rates = f(state(eul=(phi, th, psi), w=w), ZERO_U, P, drag=False)[EUL]
        dphi, dth, dpsi = rates
        w_back = [
            dphi - math.sin(th) * dpsi,
            math.cos(phi) * dth + math.sin(phi) * math.cos(th) * dpsi,
            -math.sin(phi) * dth + math.cos(phi) * math.cos(th) * dpsi,
        ]
        np.testing.assert_allclose(w_back, w, atol=1e-12)


def test_euler_form_gyroscopic_and_acceleration_terms():
    """``f`` reproduces F/m + R^T g - omega x v and J^-1 (M - omega x J omega)."""
    rng = np.random.default_rng(8)
    for _ in range(20):
        eul = rng.uniform(-1.2, 1.2, 3)
        v, w = rng.uniform(-30, 30, 3), rng.uniform(-1, 1, 3)
        u = rng.uniform(-100, 100, 6)
        r = rot_z(eul[2]) @ rot_y(eul[1]) @ rot_x(eul[0])
        xd = f(state(v=v, eul=eul, w=w), u, P, drag=False)
        j = P.inertia
        np.testing.assert_allclose(xd[POS], r @ v, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(
            xd[VEL],
            u[:3] / P.mass + r.T @ [0.0, 0.0, P.g] - np.cross(w, v),
            rtol=1e-12,
            atol=1e-12,
        )
        np.testing.assert_allclose(
            xd[RATE],
            np.linalg.solve(j, u[3:] - np.cross(w, j @ w)),
            rtol=1e-12,
            atol=1e-12,
        )


# --- 7: attitude valid at any angle -------------------------------------------------------


def test_pitch_loop_through_vertical():
    """Constant pitch rate 0.5 rad/s through theta = pi/2 closes the loop after 4 pi s."""
    rate = 0.5
    t_end = 2.0 * math.pi / rate
    n = 200
    h = t_end / n
    plant = RigidBodyPlant(P, state(w=(0.0, rate, 0.0)), drag=False)
    passed_vertical = False
    for k in range(1, n + 1):
        x = plant.step(ZERO_U, h)
        assert np.all(np.isfinite(x)) and np.all(np.isfinite(plant.s))
        r = quat_to_rotation(plant.s[6:10])
        np.testing.assert_allclose(r, rot_y(rate * k * h), atol=1e-9)
        np.testing.assert_allclose(r_nb(plant), rot_y(rate * k * h), atol=1e-6)
        passed_vertical |= abs(x[7] - math.pi / 2) < 0.05
    assert passed_vertical
    np.testing.assert_allclose(quat_to_rotation(plant.s[6:10]), np.eye(3), atol=1e-9)
    np.testing.assert_allclose(x[RATE], [0.0, rate, 0.0], atol=1e-15)
    assert abs(np.linalg.norm(plant.s[6:10]) - 1.0) < 1e-14


# --- 8: saturation ----------------------------------------------------------------------


def test_saturate_clips_to_limits():
    """``saturate`` clips to the field limits and leaves in-range inputs alone."""
    lo = np.array(
        [P.F_x_min, -P.F_y_max, P.F_z_min, -P.M_x_max, -P.M_y_max, -P.M_z_max]
    )
    hi = np.array([P.F_x_max, P.F_y_max, P.F_z_max, P.M_x_max, P.M_y_max, P.M_z_max])
    np.testing.assert_array_equal(P.u_min, lo)
    np.testing.assert_array_equal(P.u_max, hi)
    np.testing.assert_array_equal(saturate(10.0 * hi, P), hi)
    np.testing.assert_array_equal(saturate(10.0 * np.abs(lo) * -1.0, P), lo)
    inside = 0.5 * (lo + hi)
    np.testing.assert_array_equal(saturate(inside, P), inside)
    mixed = np.array([1e4, -1e4, 0.0, 50.0, -1e3, 1e3])
    np.testing.assert_array_equal(
        saturate(mixed, P), [hi[0], lo[1], 0.0, 50.0, lo[4], hi[5]]
    )


def test_plant_saturates_input():
    """An out-of-range input gives exactly the trajectory of the clipped input."""
    u_big = np.array([5e3, -1e3, -2e4, 1e3, -1e3, 1e3])
    u_clip = np.array(
        [P.F_x_max, -P.F_y_max, P.F_z_min, P.M_x_max, -P.M_y_max, P.M_z_max]
    )
    x0 = state(v=(75.0, 0.0, 0.0))
    a, b = RigidBodyPlant(P, x0), RigidBodyPlant(P, x0)
    for _ in range(10):
        np.testing.assert_array_equal(a.step(u_big, 0.1), b.step(u_clip, 0.1))
    # and the first-step angular acceleration is the clipped moment over the inertia
    c = RigidBodyPlant(P, state(), drag=False)
    x = c.step(np.array([0.0, 0.0, 0.0, 1e4, 0.0, 0.0]), 0.1)
    assert x[9] == pytest.approx(P.M_x_max / P.J_xx * 0.1, rel=1e-12)


# --- 9: drag -------------------------------------------------------------------------------


def test_drag_deceleration_at_cruise():
    """Zero thrust at 75 m/s: initial deceleration rho/2 CdA_x V^2 / m."""
    speed = 75.0
    expected = -0.5 * P.rho * P.CdA_x * speed**2 / P.mass
    xd = f(state(v=(speed, 0.0, 0.0)), ZERO_U, P)
    assert xd[3] == pytest.approx(expected, rel=1e-12)
    assert xd[5] == pytest.approx(P.g, rel=1e-12)
    # the plant over a short step shows the same deceleration
    plant = RigidBodyPlant(P, state(v=(speed, 0.0, 0.0)))
    h = 1e-3
    x = plant.step(ZERO_U, h)
    assert (x[3] - speed) / h == pytest.approx(expected, rel=1e-3)
    # without drag there is no deceleration
    assert f(state(v=(speed, 0.0, 0.0)), ZERO_U, P, drag=False)[3] == 0.0


def test_drag_vanishes_with_matching_wind():
    """Wind equal to the ground velocity means zero air speed and no drag."""
    eul = (0.2, 0.3, 1.0)
    v_b = np.array([75.0, 3.0, -2.0])
    r = rot_z(eul[2]) @ rot_y(eul[1]) @ rot_x(eul[0])
    wind = r @ v_b
    x = state(v=v_b, eul=eul)
    np.testing.assert_allclose(
        f(x, ZERO_U, P, wind), f(x, ZERO_U, P, drag=False), atol=1e-12
    )
    # level flight carried by the wind: the balanced plant keeps 75 m/s for good
    plant = RigidBodyPlant(
        P, state(v=(75.0, 0.0, 0.0)), wind_n=np.array([75.0, 0.0, 0.0])
    )
    x = run(plant, hover_u(), 1.0, 20)
    np.testing.assert_allclose(x[VEL], [75.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(x[POS], [1500.0, 0.0, 0.0], atol=1e-9)


def test_drag_from_wind_on_body_at_rest():
    """Body at rest in a 10 m/s east wind, nose east: drag pushes it forward (body +x)."""
    wind = np.array([0.0, 10.0, 0.0])
    xd = f(state(eul=(0.0, 0.0, math.pi / 2)), ZERO_U, P, wind)
    assert xd[3] == pytest.approx(0.5 * P.rho * P.CdA_x * 100.0 / P.mass, rel=1e-12)
    assert xd[4] == pytest.approx(0.0, abs=1e-12)
    # nose north: the same wind pushes along body +y (right) with the side area
    xd = f(state(), ZERO_U, P, wind)
    assert xd[4] == pytest.approx(0.5 * P.rho * P.CdA_y * 100.0 / P.mass, rel=1e-12)
    assert xd[3] == pytest.approx(0.0, abs=1e-12)


def test_fall_with_drag_reaches_terminal_velocity():
    """Level fall with quadratic drag: w = v_t tanh(g t / v_t), z = v_t^2 / g ln cosh(g t / v_t)."""
    g = P.g
    v_t = math.sqrt(2.0 * P.mass * g / (P.rho * P.CdA_z))
    plant = RigidBodyPlant(P, state(), max_substep=0.01)
    for k in range(1, 41):
        x = plant.step(ZERO_U, 0.5)
        t = 0.5 * k
        assert x[5] == pytest.approx(v_t * math.tanh(g * t / v_t), rel=1e-8)
        assert x[2] == pytest.approx(
            v_t**2 / g * math.log(math.cosh(g * t / v_t)), rel=1e-8
        )
    assert x[5] == pytest.approx(v_t, rel=1e-3)  # tanh(5.1) = 0.99926


# --- 10: RK4 order --------------------------------------------------------------------------


def test_rk4_step_fourth_order_on_exponential():
    """``rk4_step`` on y' = y: one step is the 4th-order Taylor polynomial; global error ~ h^4."""
    y1 = rk4_step(lambda y: y, np.array([1.0]), 0.1)[0]
    assert y1 == pytest.approx(1 + 0.1 + 0.01 / 2 + 0.001 / 6 + 0.0001 / 24, rel=1e-15)
    errs = []
    for n in (10, 20, 40):
        y = np.array([1.0])
        for _ in range(n):
            y = rk4_step(lambda s: s, y, 1.0 / n)
        errs.append(abs(y[0] - math.e))
    for coarse, fine in itertools.pairwise(errs):
        assert 14.0 < coarse / fine < 17.0


def test_rk4_step_on_oscillator():
    """``rk4_step`` on the harmonic oscillator converges at 4th order."""

    def osc(s: np.ndarray) -> np.ndarray:
        return np.array([s[1], -4.0 * s[0]])

    errs = []
    for n in (20, 40):
        s = np.array([1.0, 0.0])
        for _ in range(n):
            s = rk4_step(osc, s, 2.0 / n)
        errs.append(np.linalg.norm(s - [math.cos(4.0), -2.0 * math.sin(4.0)]))
    assert 14.0 < errs[0] / errs[1] < 17.5


def test_plant_substeps_fourth_order():
    """Halving the plant sub-step cuts the error of the drag fall by about 16."""
    g = P.g
    v_t = math.sqrt(2.0 * P.mass * g / (P.rho * P.CdA_z))
    t_end = 4.0
    exact = v_t * math.tanh(g * t_end / v_t)
    errs = []
    for dt in (0.4, 0.2, 0.1):
        plant = RigidBodyPlant(P, state(), max_substep=dt)
        x = plant.step(ZERO_U, t_end)
        errs.append(abs(x[5] - exact))
    for coarse, fine in itertools.pairwise(errs):
        assert 12.0 < coarse / fine < 20.0


def test_substeps_equal_short_steps():
    """One 1 s step with 0.025 s sub-steps equals forty 0.025 s steps."""
    x0 = state(v=(60.0, 2.0, -3.0), eul=(0.1, 0.2, 0.3), w=(0.4, -0.3, 0.5))
    u = np.array([300.0, 10.0, -1800.0, 20.0, -10.0, 5.0])
    a, b = RigidBodyPlant(P, x0), RigidBodyPlant(P, x0)
    xa = a.step(u, 1.0)
    xb = run(b, u, 0.025, 40)
    np.testing.assert_allclose(xa, xb, rtol=1e-12, atol=1e-12)
    # a single coarse RK4 step is measurably different, so the sub-steps are really taken
    c = RigidBodyPlant(P, x0, max_substep=1.0)
    assert np.max(np.abs(c.step(u, 1.0) - xa)) > 1e-6


def test_plant_rejects_bad_substep():
    """``max_substep`` must be positive."""
    for bad in (0.0, -0.1, float("nan")):
        with pytest.raises(ValueError, match="max_substep"):
            RigidBodyPlant(P, state(), max_substep=bad)


# --- 11: parameter validation ------------------------------------------------------------


@pytest.mark.parametrize(
    "name, value",
    [
        ("mass", float("nan")),
        ("mass", float("inf")),
        ("mass", -1.0),
        ("mass", 0.0),
        ("J_yy", -5.0),
        ("J_zz", float("nan")),
        ("g", 0.0),
        ("rho", -0.1),
        ("CdA_z", -1.0),
        ("M_x_max", 0.0),
    ],
)
def test_params_reject_bad_values(name, value):
    """Non-finite or out-of-range values raise ValueError naming the field."""
    with pytest.raises(ValueError, match=name):
        P.with_changes(**{name: value})
    with pytest.raises(ValueError, match=name):
        AirframeParams(**{name: value})


def test_params_cross_checks():
    """Inconsistent limits raise ValueError."""
    with pytest.raises(ValueError, match="F_x_min"):
        P.with_changes(F_x_min=800.0)
    with pytest.raises(ValueError, match="F_z"):
        P.with_changes(mass=1000.0)  # weight 9807 N beyond the 4 g lift limit


def test_with_changes():
    """``with_changes`` copies, validates, and rejects unknown fields."""
    with pytest.raises(ValueError, match="bogus"):
        P.with_changes(bogus=1.0)
    q = P.with_changes(rho=0.0, mass=150.0)
    assert (q.rho, q.mass) == (0.0, 150.0)
    assert (P.rho, P.mass) == (1.225, 200.0)
    assert q.J_xx == P.J_xx
    np.testing.assert_array_equal(q.inertia, np.diag([74.0, 102.0, 158.0]))
    np.testing.assert_array_equal(q.drag_area, [0.0475, 0.6, 2.2])
