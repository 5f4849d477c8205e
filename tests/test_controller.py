"""Tests of the SDC-MPC waypoint controller (``fmu_src.mpc.controller``).

Configuration errors, safe fallbacks, state save/restore and a short closed loop with
the RK4 plant (``plant.integrators.RigidBodyPlant``). NED world, FRD body, SI units.
The closed-loop checks are physical outcomes (speed, bank, altitude, progress), not
values produced by the controller itself.
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from fmu_src.fmi.config import build_controller
from fmu_src.fmi.variables import MAX_WAYPOINTS
from fmu_src.mpc.controller import MpcController
from fmu_src.mpc.grid import time_grid
from fmu_src.mpc.guidance import turn_geometry, turn_radius
from fmu_src.mpc.qp import QpResult
from fmu_src.mpc.settings import ConfigError
from plant.dynamics import trim_input
from plant.integrators import RigidBodyPlant
from plant.params import AirframeParams
from plant.state import N_U, N_X, STATE_NAMES

P = AirframeParams()
TURN_MISSION = {
    "wp_count": 2,
    "wp00_n_x": 2000.0, "wp00_n_y": 0.0, "wp00_n_z": -1000.0,
    "wp01_n_x": 2000.0, "wp01_n_y": 2500.0, "wp01_n_z": -1000.0,
}


def _make(**over) -> MpcController:
    return build_controller({**TURN_MISSION, **over})


def _cruise(speed: float = 75.0, **set_) -> np.ndarray:
    x = np.zeros(N_X)
    x[2] = -1000.0
    x[3] = speed
    for name, value in set_.items():
        x[STATE_NAMES.index(name)] = value
    return x


def _assert_safe(u: np.ndarray) -> None:
    assert u.shape == (N_U,)
    assert np.all(np.isfinite(u))
    assert np.all(u >= P.u_min) and np.all(u <= P.u_max), u


def _trim_command(speed: float = 75.0) -> np.ndarray:
    """Level flight at ``speed`` from the plant's own trim (independent of the controller)."""
    return trim_input(P, speed)


# --- configuration errors ------------------------------------------------------------------


def test_defaults_build() -> None:
    ctrl = build_controller({})
    assert ctrl.N == 30 and ctrl.Ts == 0.1
    np.testing.assert_allclose(ctrl.dt, time_grid(0.1, 30, 24.0))
    assert issubclass(ConfigError, ValueError)


@pytest.mark.parametrize(
    "name, value",
    [
        ("horizon_steps", 1),
        ("horizon_steps", 201),
        ("sample_period", 0.0),
        ("sample_period", 2.0),
        ("lookahead", 0.0),
        ("bank_max", 1.5),
        ("pitch_max", 0.01),
        ("qp_max_iter", 5),
        ("prediction_mode", 2),
        ("disturbance_gain", -0.1),
        ("w_speed", -1.0),
        ("mass", -5.0),
        ("CdA_x", -0.01),
        ("acceptance_radius", 0.5),
        ("speed_cmd", 0.5),
    ],
)
def test_out_of_range_value_names_the_variable(name: str, value: float) -> None:
    with pytest.raises(ConfigError, match=rf"\b{name}\b"):
        _make(**{name: value})


@pytest.mark.parametrize("name", ["horizon", "wp16_n_x", "Mass", "p_n_x", "F_b_x", "status"])
def test_unknown_name_is_rejected(name: str) -> None:
    with pytest.raises(ConfigError, match=name):
        _make(**{name: 1.0})


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("name", ["w_speed", "speed_cmd", "wp01_n_y", "mass", "lookahead"])
def test_non_finite_value_is_rejected(name: str, value: float) -> None:
    with pytest.raises(ConfigError, match=rf"\b{name}\b"):
        _make(**{name: value})


@pytest.mark.parametrize("name, value", [("horizon_steps", 30.5), ("w_speed", "fast"), ("wp_count", None)])
def test_non_numbers_and_non_integers_are_rejected(name: str, value) -> None:
    with pytest.raises(ConfigError, match=rf"\b{name}\b"):
        _make(**{name: value})


def test_too_many_waypoints() -> None:
    with pytest.raises(ConfigError, match="wp_count"):
        _make(wp_count=MAX_WAYPOINTS + 1)
    # exactly the capacity is fine
    values = {"wp_count": MAX_WAYPOINTS}
    for i in range(MAX_WAYPOINTS):
        values.update({f"wp{i:02d}_n_x": 1000.0 * (i + 1), f"wp{i:02d}_n_y": 0.0, f"wp{i:02d}_n_z": -1000.0})
    assert build_controller(values).waypoints.shape == (MAX_WAYPOINTS, 3)


def test_consecutive_identical_waypoints() -> None:
    values = {**TURN_MISSION, "wp_count": 3, "wp02_n_x": 2000.0, "wp02_n_y": 2500.0, "wp02_n_z": -1200.0}
    with pytest.raises(ConfigError, match="wp02_n_x"):
        build_controller(values)
    # identical but not consecutive is a legitimate loop
    values.update({"wp02_n_x": 2000.0, "wp02_n_y": 0.0})
    build_controller(values)


@pytest.mark.parametrize(
    "over",
    [
        {"speed_cmd": 45.0},
        {"speed_cmd": 50.0},
        {"speed_cmd": 100.0},
        {"speed_cmd": 130.0},
        {"speed_min": 80.0},
        {"speed_max": 70.0},
    ],
)
def test_speed_cmd_outside_speed_bounds(over: dict) -> None:
    with pytest.raises(ConfigError, match="speed_cmd"):
        _make(**over)


@pytest.mark.parametrize(
    "over, name",
    [({"F_x_min": 900.0}, "F_x_min"), ({"F_z_min": -1000.0}, "F_z"), ({"F_z_max": -2500.0}, "F_z")],
)
def test_inconsistent_airframe_is_a_config_error(over: dict, name: str) -> None:
    with pytest.raises(ConfigError, match=name):
        _make(**over)


# --- bad measurements ------------------------------------------------------------------------


@pytest.mark.parametrize("bad", [math.nan, math.inf])
@pytest.mark.parametrize("index", range(N_X))
def test_non_finite_measurement_before_any_plan(index: int, bad: float) -> None:
    ctrl = _make()
    x = _cruise()
    x[index] = bad
    res = ctrl.step(0.0, x)
    assert res.status == 5
    _assert_safe(res.u)
    np.testing.assert_allclose(res.u, _trim_command(75.0), rtol=1e-12)  # trim level flight
    assert any(STATE_NAMES[index] in m for m in res.messages), res.messages


def test_wrong_shape_measurement_does_not_raise() -> None:
    ctrl = _make()
    res = ctrl.step(0.0, np.full(11, 1.0))
    assert res.status == 5
    _assert_safe(res.u)
    assert res.messages


@pytest.mark.parametrize("index", [3, 0, 6, 8, 11])
def test_non_finite_measurement_after_a_good_step_uses_the_plan(index: int) -> None:
    ctrl = _make()
    good = ctrl.step(0.0, _cruise())
    assert good.status in (0, 1)
    plan_U = ctrl.plan_U.copy()
    x = _cruise()
    x[index] = math.nan
    res = ctrl.step(0.1, x)
    assert res.status == 4
    _assert_safe(res.u)
    assert any(STATE_NAMES[index] in m for m in res.messages), res.messages
    # the move the plan foresaw for t = Ts (node 1 of the grid starts at Ts)
    u_plan = np.clip(ctrl.u0 + plan_U[1] * ctrl.u_scale, P.u_min, P.u_max)
    np.testing.assert_allclose(res.u, u_plan, rtol=1e-12, atol=1e-9)
    # physically a level-flight command: lift close to the weight
    assert abs(res.u[2] + P.mass * P.g) < 0.2 * P.mass * P.g


def test_long_outage_falls_back_to_trim_then_recovers() -> None:
    ctrl = _make()
    plant = RigidBodyPlant(P, _cruise())
    x = plant.x
    for k in range(5):
        res = ctrl.step(0.1 * k, x)
        x = plant.step(res.u, 0.1)
    statuses = []
    bad = x.copy()
    bad[4] = math.nan
    for k in range(5, 45):
        res = ctrl.step(0.1 * k, bad)
        _assert_safe(res.u)
        assert "v_b_y" in " ".join(res.messages)
        statuses.append(res.status)
    assert set(statuses) == {4, 5}
    first5 = statuses.index(5)
    assert all(s == 4 for s in statuses[:first5]) and all(s == 5 for s in statuses[first5:])
    np.testing.assert_allclose(res.u, _trim_command(75.0), rtol=1e-12)
    # a good measurement again: the MPC is back
    res = ctrl.step(4.5, plant.x)
    assert res.status in (0, 1)


# --- solver failures -------------------------------------------------------------------------


def _failing_solve(qp):
    """A replacement for ``qp.solve`` that runs the real solver, then reports a failure."""
    real = qp.solve

    def solve(*args, **kwargs) -> QpResult:
        res = real(*args, **kwargs)
        return dataclasses.replace(res, status="forced failure", status_val=-2, ok=False,
                                   X=np.full_like(res.X, np.nan), U=np.full_like(res.U, np.nan))
    return solve


def test_forced_qp_failure_plan_then_trim(monkeypatch: pytest.MonkeyPatch) -> None:
    ctrl = _make()
    plant = RigidBodyPlant(P, _cruise())
    x = plant.x
    res = ctrl.step(0.0, x)
    assert res.status in (0, 1)
    x = plant.step(res.u, 0.1)
    plan_U = ctrl.plan_U.copy()
    tau_all = np.concatenate([[0.0], np.cumsum(ctrl.dt)])
    monkeypatch.setattr(ctrl.qp, "solve", _failing_solve(ctrl.qp))
    statuses = []
    for k in range(1, 40):
        res = ctrl.step(0.1 * k, x)
        _assert_safe(res.u)
        statuses.append(res.status)
        if res.status == 2:
            # the stored plan's move for the time elapsed since it was computed
            node = int(np.searchsorted(tau_all, 0.1 * k + 1e-9, side="right") - 1)
            expected = np.clip(ctrl.u0 + plan_U[node] * ctrl.u_scale, P.u_min, P.u_max)
            np.testing.assert_allclose(res.u, expected, rtol=1e-12, atol=1e-9)
            assert any("forced failure" in m for m in res.messages)
        x = plant.step(res.u, 0.1)
        # the aircraft stays in controlled level flight on the fallbacks
        assert abs(x[2] + 1000.0) < 20.0 and abs(x[6]) < 0.3
    assert statuses[0] == 2
    assert 3 in statuses
    first3 = statuses.index(3)
    assert all(s == 2 for s in statuses[:first3]) and all(s == 3 for s in statuses[first3:])
    # the wings-level recovery near level flight: close to the trim forces, small moments
    trim = _trim_command(75.0)
    np.testing.assert_allclose(res.u[:3], trim[:3], rtol=0.05, atol=0.02 * P.mass * P.g)
    assert np.all(np.abs(res.u[3:]) <= 0.2 * np.array([P.M_x_max, P.M_y_max, P.M_z_max]))
    monkeypatch.undo()
    assert ctrl.step(4.0, x).status in (0, 1)


def test_forced_qp_failure_without_plan_gives_trim(monkeypatch: pytest.MonkeyPatch) -> None:
    ctrl = _make()
    monkeypatch.setattr(ctrl.qp, "solve", _failing_solve(ctrl.qp))
    res = ctrl.step(0.0, _cruise())
    assert res.status == 3
    np.testing.assert_allclose(res.u, _trim_command(75.0), rtol=1e-12)
    assert res.messages


def test_tiny_iteration_limit_never_raises() -> None:
    ctrl = _make(qp_max_iter=10)
    plant = RigidBodyPlant(P, _cruise(phi=0.3))
    x = plant.x
    statuses = []
    for k in range(30):
        res = ctrl.step(0.1 * k, x)
        _assert_safe(res.u)
        assert res.iterations <= 10
        statuses.append(res.status)
        x = plant.step(res.u, 0.1)
    assert set(statuses) <= {1, 2, 3}  # never "solved" at 10 iterations
    assert {2, 3} & set(statuses)


# --- soft bounds in the controller -------------------------------------------------------------


@pytest.mark.parametrize(
    "speed, phi",
    [(103.0, 0.0), (47.0, 0.0), (75.0, 0.9), (75.0, -0.9), (103.0, 0.9), (47.0, -0.9), (47.0, 0.9)],
)
def test_starting_outside_soft_bounds_is_still_solved(speed: float, phi: float) -> None:
    """Speed and bank bounds are soft: outside them the QP must stay feasible and recover."""
    ctrl = _make()
    plant = RigidBodyPlant(P, _cruise(speed, phi=phi))
    x = plant.x
    statuses = []
    for k in range(60):
        res = ctrl.step(0.1 * k, x)
        _assert_safe(res.u)
        statuses.append(res.status)
        x = plant.step(res.u, 0.1)
    assert set(statuses) <= {0, 1}, statuses
    assert 50.0 < np.linalg.norm(x[3:6]) < 100.0
    assert abs(x[6]) < 0.7854


# --- state save / restore ----------------------------------------------------------------------


def _run(ctrl: MpcController, plant: RigidBodyPlant, k0: int, n: int) -> np.ndarray:
    x = plant.x
    for k in range(k0, k0 + n):
        res = ctrl.step(0.1 * k, x)
        x = plant.step(res.u, 0.1)
    return x


@pytest.mark.parametrize(
    "mission, x0_over, n_before",
    [
        (TURN_MISSION, {}, 15),
        ({"wp_count": 0}, {"psi": 1.0}, 15),
        ({"wp_count": 1, "wp00_n_x": 700.0, "wp00_n_y": 250.0, "wp00_n_z": -1000.0}, {"psi": 0.4}, 100),
    ],
    ids=["two-waypoints", "no-mission", "one-waypoint-completed"],
)
def test_state_round_trip_reproduces_commands(mission: dict, x0_over: dict, n_before: int) -> None:
    x0 = _cruise(**x0_over)
    x0[0:2] = [100.0, -50.0]
    a = build_controller(mission)
    plant = RigidBodyPlant(P, x0)
    x = _run(a, plant, 0, n_before)
    saved = json.loads(json.dumps(a.get_state()))
    b = build_controller(mission)
    b.set_state(saved)
    for k in range(n_before, n_before + 20):
        ra, rb = a.step(0.1 * k, x), b.step(0.1 * k, x)
        assert (ra.status, ra.wp_index, ra.mission_complete) == (rb.status, rb.wp_index, rb.mission_complete)
        assert rb.heading_ref == ra.heading_ref, f"k={k}: heading_ref {rb.heading_ref} != {ra.heading_ref}"
        assert rb.altitude_ref == ra.altitude_ref, f"k={k}: altitude_ref {rb.altitude_ref} != {ra.altitude_ref}"
        # identical up to 1e-6 of each input's range (JSON keeps floats exactly)
        diff = np.abs(rb.u - ra.u)
        assert np.all(diff <= 1e-6 * (P.u_max - P.u_min)), f"k={k}: |u_restored - u_original| = {diff} N, N m"
        x = plant.step(ra.u, 0.1)


def test_state_restored_twice_gives_identical_commands() -> None:
    a = _make()
    plant = RigidBodyPlant(P, _cruise(psi=0.3))
    x = _run(a, plant, 0, 10)
    saved = json.loads(json.dumps(a.get_state()))
    b, c = _make(), _make()
    b.set_state(saved)
    c.set_state(json.loads(json.dumps(saved)))
    for k in range(10, 25):
        rb, rc = b.step(0.1 * k, x), c.step(0.1 * k, x)
        np.testing.assert_array_equal(rb.u, rc.u)
        assert rb.status == rc.status
        x = plant.step(rb.u, 0.1)


# --- closed loop -------------------------------------------------------------------------------


def test_closed_loop_ninety_degree_turn() -> None:
    ctrl = _make()
    bank_max = ctrl.config.limits.bank_max
    plant = RigidBodyPlant(P, _cruise())  # at [0, 0, -1000] m, 75 m/s, heading north
    x = plant.x
    xs, statuses, wp_idx = [x], [], []
    for k in range(400):  # 40 s
        res = ctrl.step(0.1 * k, x)
        _assert_safe(res.u)
        statuses.append(res.status)
        wp_idx.append(res.wp_index)
        x = plant.step(res.u, 0.1)
        xs.append(x)
    X = np.array(xs)
    speed = np.linalg.norm(X[:, 3:6], axis=1)
    assert set(statuses) <= {0, 1}
    assert np.all(np.abs(speed - 75.0) <= 3.75), (speed.min(), speed.max())
    assert np.all(np.abs(-X[:, 2] - 1000.0) <= 20.0), (-X[:, 2]).min()
    assert np.max(np.abs(X[:, 6])) <= bank_max + 0.02
    assert wp_idx[0] == 0 and wp_idx[-1] == 1
    assert np.all(np.diff(wp_idx) >= 0)
    # the fly-by turn at wp0 (2000 m north) starts its anticipation distance before it
    k_sw = wp_idx.index(1)
    g = ctrl.guid_cfg
    turn = turn_geometry(np.zeros(2), np.array([2000.0, 0.0]), np.array([2000.0, 2500.0]), False,
                         turn_radius(g.speed_cmd, 0.0, g.bank_turn, g.g))
    assert turn.fly_by and turn.anticipation > 500.0
    assert abs(X[k_sw, 0] - (2000.0 - turn.anticipation)) <= 75.0 * 0.1 + 5.0
    # until then the aircraft flies the first leg straight and level
    assert np.max(np.abs(X[: k_sw - 20, 1])) < 5.0
    assert np.max(np.abs(X[: k_sw - 20, 6])) < 0.02
    # then a right turn (towards east): positive bank and growing heading
    assert np.max(X[k_sw:, 6]) > 0.3
    assert X[-1, 8] > 0.7
    # the turn is coordinated: little sideslip, bank ~ atan(V psi' / g)
    assert np.max(np.abs(X[:, 4])) < 1.0
    psi_dot = np.gradient(np.unwrap(X[:, 8]), 0.1)
    turning = slice(k_sw + 40, len(X) - 2)
    np.testing.assert_allclose(np.tan(X[turning, 6]), speed[turning] * psi_dot[turning] / P.g, atol=0.05)
