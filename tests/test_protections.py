"""Flight-envelope protections: the parameters, the stall margin, the command layer and the recorded states.

Independent answers: the stall floor from its formula, the protected quantities recomputed
from the plant's recorded states (bank, pitch, airspeed, vertical speed over ground) against the
limits, and the plant's own equations of motion for the command layer's forecast.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from fmu_src.fmi.config import build_controller, controller_config
from fmu_src.fmi.variables import CONTROLLER_VARIABLES
from fmu_src.mpc.fallback import RECOVERY_SPEED_GAIN
from fmu_src.mpc.protection import PLAN_MARGIN, EnvelopeProtection, _second_order_bound
from fmu_src.mpc.settings import ConfigError
from orchestrator.scenario import ScenarioError, check_speed_envelope, load_scenario, shipped_scenarios
from plant.dynamics import euler_rate_matrix, f, rotation_nb, trim_input
from plant.integrators import RigidBodyPlant
from plant.integrators import airspeed as plant_airspeed
from plant.params import AirframeParams
from plant.state import EUL, RATE, STATE_NAMES, VEL

PARAMS = {v.name: v for v in CONTROLLER_VARIABLES if v.causality == "parameter"}

# --- the parameters --------------------------------------------------------------------------


@pytest.mark.parametrize(
    "name, start, unit",
    [
        ("speed_min", 50.0, "m/s"),
        ("speed_max", 100.0, "m/s"),
        ("stall_speed", 30.0, "m/s"),
        ("stall_margin", 1.3, "1"),
        ("bank_max", 0.7854, "rad"),
        ("pitch_max", 0.5236, "rad"),
        ("vs_climb_max", 10.0, "m/s"),
        ("vs_descent_max", 10.0, "m/s"),
    ],
)
def test_every_protection_is_a_parameter_with_a_documented_default(name: str, start: float, unit: str) -> None:
    var = PARAMS[name]
    assert var.start == start and (var.unit or "1") == unit and len(var.description) > 20
    assert var.min is not None and var.max is not None and var.min <= start <= var.max


def test_the_default_stall_speed_is_that_of_the_default_airframe() -> None:
    """200 kg on a 2.5 m^2 wing (the normal drag area's wing, plant/params.py) with CL_max 1.4 at sea level."""
    from plant.params import AirframeParams

    p = AirframeParams()
    v_s = math.sqrt(2.0 * p.mass * p.g / (p.rho * 2.5 * 1.4))
    assert v_s == pytest.approx(30.2, abs=0.05)
    assert PARAMS["stall_speed"].start == pytest.approx(v_s, abs=0.5)


def test_a_minimum_airspeed_below_the_stall_margin_at_the_bank_limit_is_refused() -> None:
    floor = 1.3 * 30.0 / math.sqrt(math.cos(0.7854))  # 46.38 m/s: a level turn at 45 deg stalls at 35.7 m/s
    assert controller_config({"speed_min": 46.4}).limits.speed_min == 46.4
    with pytest.raises(ConfigError, match=r"speed_min = 46\.3 .*stall_margin.*stall_speed.*bank_max.* 46\.38 m/s"):
        controller_config({"speed_min": 46.3})
    assert controller_config({}).limits.speed_floor == pytest.approx(floor, rel=1e-12)
    # each of the three moves the floor
    with pytest.raises(ConfigError, match="stall_speed"):
        controller_config({"stall_speed": 34.0})
    with pytest.raises(ConfigError, match="stall_margin"):
        controller_config({"stall_margin": 1.5})
    with pytest.raises(ConfigError, match="bank_max"):
        controller_config({"bank_max": 1.2})
    controller_config({"bank_max": 1.2, "speed_min": 65.0})  # 1.3 * 30 / sqrt(cos 1.2) = 64.7 m/s


def test_the_scenario_and_command_line_refuse_it_before_anything_is_built() -> None:
    scn = load_scenario("default")
    ac = scn.aircraft[0]
    ac.controller["speed_min"] = 40.0
    with pytest.raises(ScenarioError, match=r"speed_min = 40 m/s, below .* = 46\.38 m/s"):
        check_speed_envelope(ac, "--set speed_min=40")


@pytest.mark.parametrize("name", sorted(shipped_scenarios()))
def test_every_shipped_scenario_keeps_the_stall_margin(name: str) -> None:
    scn = load_scenario(name)
    for ac in scn.aircraft:
        check_speed_envelope(ac, name)
        cfg = controller_config(ac.controller)
        assert cfg.limits.speed_min >= cfg.limits.speed_floor


# --- the command layer, against the plant's own equations ------------------------------------

P = AirframeParams()
LIMITS = controller_config({}).limits


def _cruise(**over: float) -> np.ndarray:
    x = np.zeros(12)
    x[2], x[3] = -1000.0, 75.0
    for name, value in over.items():
        x[STATE_NAMES.index(name)] = value
    return x


def test_the_stopping_bound_stops_exactly_at_the_limit() -> None:
    """The largest acceleration after which y can still stop at the limit, against bisection."""
    rng = np.random.default_rng(5)
    Ts = 0.1
    for _ in range(200):
        y, y_dot, limit, brake = rng.uniform(-1, 0.7), rng.uniform(-2, 2), 0.8, rng.uniform(0.2, 3.0)

        def stop(acc: float, y=y, y_dot=y_dot, brake=brake) -> float:  # where y stops: acc over Ts, then braking
            w = y_dot + acc * Ts
            return y + Ts * (y_dot + w) / 2 + max(w, 0.0) ** 2 / (2 * brake)

        lo, hi = -1e4, 1e4
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if stop(mid) <= limit else (lo, mid)
        assert _second_order_bound(y, y_dot, limit, brake, Ts) == pytest.approx(lo, rel=1e-9, abs=1e-9)


def test_the_euler_accelerations_are_those_of_the_plant() -> None:
    """phi'' and theta'' of the command layer against central differences of W(Theta) omega along f."""
    wide = EnvelopeProtection(P, dataclasses.replace(LIMITS, bank_max=1.4, pitch_max=1.4), 0.1)
    rng = np.random.default_rng(9)
    for _ in range(20):
        x = _cruise()
        x[EUL] = rng.uniform([-0.5, -0.3, -3.0], [0.5, 0.3, 3.0])
        x[RATE] = rng.uniform(-0.3, 0.3, 3)
        x[VEL] = [75.0, *rng.uniform(-3.0, 3.0, 2)]
        u = np.clip(trim_input(P, 75.0) + rng.normal(0.0, 0.1, 6) * (P.u_max - P.u_min), P.u_min, P.u_max)
        out = u.copy()
        phi_dot, theta_dot, phi_ddot, theta_ddot = wide._attitude(x, out, np.zeros(6), [])
        np.testing.assert_array_equal(out, u)  # far from these limits: nothing changed

        def euler_rates(s: np.ndarray) -> np.ndarray:
            return euler_rate_matrix(s[6], s[7]) @ s[RATE]

        h = 1e-5
        xd = f(x, u, P)
        d2 = (euler_rates(x + h * xd) - euler_rates(x - h * xd)) / (2 * h)
        np.testing.assert_allclose([phi_dot, theta_dot], euler_rates(x)[:2], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose([phi_ddot, theta_ddot], d2[:2], rtol=1e-6, atol=1e-7)


def test_away_from_the_limits_the_command_is_not_changed() -> None:
    prot = EnvelopeProtection(P, LIMITS, 0.1)
    rng = np.random.default_rng(2)
    u_trim = trim_input(P, 75.0)
    for _ in range(200):
        x = _cruise(phi=rng.uniform(-0.5, 0.5), theta=rng.uniform(-0.1, 0.1), psi=rng.uniform(-3, 3))
        x[RATE] = rng.uniform(-0.05, 0.05, 3)
        u = u_trim + rng.normal(0.0, 0.02, 6) * (P.u_max - P.u_min)
        res = prot.command(x, u, np.array([5.0, -10.0, 0.0]), np.zeros(6))
        assert res.active == ()
        np.testing.assert_array_equal(res.u, np.clip(u, P.u_min, P.u_max))


@pytest.mark.parametrize("glitch", [{"phi": math.pi}, {"omega_b_x": 10.0}, {"v_b_z": -200.0}])
def test_a_believed_glitch_far_beyond_a_limit_is_left_to_the_plan(glitch: dict) -> None:
    """Full authority from one glitched sample would make a real upset (see the module's description)."""
    prot = EnvelopeProtection(P, LIMITS, 0.1)
    u = trim_input(P, 75.0)
    res = prot.command(_cruise(**glitch), u, None, np.zeros(6))
    assert res.active == () and np.array_equal(res.u, u)


def _fly_one_channel_at_its_limits(channel: int, seed: int, wind_n: np.ndarray | None) -> dict[str, float]:
    """The plant under the recovery law with one input driven bang-bang between its airframe limits (held
    for 0.1 to 4 s), every command through the command layer; the extremes of the plant's states."""
    ctrl = build_controller({})
    rng = np.random.default_rng(seed)
    worst = {"bank": 0.0, "pitch": 0.0, "climb": -np.inf, "descent": -np.inf, "air_min": np.inf, "air_max": 0.0}
    w = np.zeros(3) if wind_n is None else wind_n
    for _ in range(3):
        x0 = _cruise()
        x0[VEL] += w  # heading north: the body axes are the NED axes
        plant = RigidBodyPlant(P, x0, wind_n=wind_n)
        x, hold, level = plant.x, 0, 0.0
        for _ in range(400):
            if hold <= 0:
                level, hold = (P.u_min if rng.random() < 0.5 else P.u_max)[channel], int(rng.integers(1, 40))
            hold -= 1
            u = ctrl.fallback.recovery_command(x, wind_n)
            u[channel] = level
            x = plant.step(ctrl.protection.command(x, u, wind_n, np.zeros(6)).u, 0.1)
            v_n = rotation_nb(*x[EUL]) @ x[VEL]
            air = plant_airspeed(plant)
            worst["bank"] = max(worst["bank"], abs(x[6]))
            worst["pitch"] = max(worst["pitch"], abs(x[7]))
            worst["climb"], worst["descent"] = max(worst["climb"], -v_n[2]), max(worst["descent"], v_n[2])
            worst["air_min"], worst["air_max"] = min(worst["air_min"], air), max(worst["air_max"], air)
    return worst


@pytest.mark.parametrize("wind", [None, (0.0, -20.0, 0.0)], ids=["calm", "20 m/s crosswind"])
@pytest.mark.parametrize("channel", [0, 2, 3, 4], ids=["thrust", "normal force", "roll moment", "pitching moment"])
def test_an_input_at_its_limits_never_takes_its_quantity_beyond_the_limit(channel: int, wind) -> None:
    """Each protection holds through its own input against commands at the airframe's limits: the thrust
    cannot leave the airspeed band, the normal force the vertical-speed band, the roll moment the bank
    limit, the pitching moment the pitch limit; the recorded states are the plant's own."""
    wind_n = None if wind is None else np.array(wind)
    worst = _fly_one_channel_at_its_limits(channel, 3, wind_n)
    lim = LIMITS
    assert worst["bank"] <= lim.bank_max and worst["pitch"] <= lim.pitch_max
    if channel in (0, 2, 3):  # a pitch held at 30 deg by the pitching moment leaves no authority for the
        # vertical speed in this plant (the normal force against the drag of a 25 deg angle of attack)
        assert worst["climb"] <= lim.vs_climb_max and worst["descent"] <= lim.vs_descent_max
        assert lim.speed_min <= worst["air_min"] and worst["air_max"] <= lim.speed_max
    # and each was driven to its limit, or the test would hold without the layer
    reached = {
        0: worst["air_max"] - lim.speed_max,
        2: worst["climb"] - lim.vs_climb_max,
        3: worst["bank"] - lim.bank_max,
        4: worst["pitch"] - lim.pitch_max,
    }[channel]
    assert reached > -0.2


def test_the_recovery_law_holds_the_airspeed_in_wind() -> None:
    """Recovery law alone in a 20 m/s headwind: 75 m/s through the air in airspeed mode (55 over ground).

    In ground-speed mode it holds the ground speed as before, with its proportional law's offset
    against the trim thrust of calm air: ``m k (75 - u_g) = rho/2 CdA_x ((u_g + 20)^2 - 75^2)``.
    """
    from scipy.optimize import brentq

    wind_n = np.array([-20.0, 0.0, 0.0])
    k = RECOVERY_SPEED_GAIN
    u_g = brentq(lambda v: P.mass * k * (75.0 - v) - 0.5 * P.rho * P.CdA_x * ((v + 20.0) ** 2 - 75.0**2), 40, 80)
    for mode, ground, air in ((0, 55.0, 75.0), (1, u_g, u_g + 20.0)):
        ctrl = build_controller({"speed_mode": mode})
        plant = RigidBodyPlant(P, _cruise(v_b_x=60.0), wind_n=wind_n)  # 80 m/s airspeed, 60 over ground
        x = plant.x
        for _ in range(500):
            x = plant.step(ctrl.fallback.recovery_command(x, wind_n), 0.1)
        assert x[3] == pytest.approx(ground, abs=0.05) and plant_airspeed(plant) == pytest.approx(air, abs=0.05)


# --- the QP's envelope rows --------------------------------------------------------------------


def test_the_plan_bounds_hold_the_airspeed_at_the_plans_attitude_in_both_speed_modes() -> None:
    """The speed rows bound v_b_x - (R_nb^T wind)_x at the linearisation plan's attitudes, inside the limits."""
    wind_n = np.array([12.0, -16.0, 0.0])
    for mode in (0, 1):
        ctrl = build_controller({"speed_mode": mode})
        N = ctrl.N
        plan = np.zeros((N + 1, 12))
        plan[:, 8] = np.linspace(0.0, 1.5, N + 1)  # a turning plan
        plan[:, 6] = 0.4
        ctrl._set_envelope(plan, wind_n)
        lo, hi = ctrl.qp._soft_lo, ctrl.qp._soft_hi
        w_x = np.array([(rotation_nb(*e).T @ wind_n)[0] for e in plan[1:, EUL]])
        np.testing.assert_allclose(lo[:, 0], LIMITS.speed_min + PLAN_MARGIN[0] + w_x, rtol=0, atol=1e-12)
        np.testing.assert_allclose(hi[:, 0], LIMITS.speed_max - PLAN_MARGIN[0] + w_x, rtol=0, atol=1e-12)
        np.testing.assert_allclose(
            hi[:, 1:], np.tile([LIMITS.bank_max, LIMITS.pitch_max, LIMITS.vs_descent_max] - PLAN_MARGIN[1:], (N, 1))
        )
        np.testing.assert_allclose(lo[:, 3], -LIMITS.vs_climb_max + PLAN_MARGIN[3])


# --- closed loop: the recorded states against every limit ---------------------------------------


def _recorded_beyond_limits(ac, params: dict) -> dict[str, float]:
    """How far the recorded plant states went beyond each protection (<= 0: within), from the raw signals."""
    lim = controller_config(params).limits
    air = ac.signal("airspeed")  # the plant's true airspeed
    v_z = ac.signal("v_n_z")
    return {
        "bank": float(np.max(np.abs(ac.signal("phi")))) - lim.bank_max,
        "pitch": float(np.max(np.abs(ac.signal("theta")))) - lim.pitch_max,
        "airspeed_min": lim.speed_min - float(np.min(air)),
        "airspeed_max": float(np.max(air)) - lim.speed_max,
        "climb": float(np.max(-v_z)) - lim.vs_climb_max,
        "descent": float(np.max(v_z)) - lim.vs_descent_max,
    }


def _run(name: str, fmus: dict, controller: dict, wind_from_deg: float | None, stop_time: float, speed: float = 20.0):
    from orchestrator.master import run
    from orchestrator.metrics import run_metrics

    scn = load_scenario(name)
    scn.simulation.plant = "python"
    scn.simulation.stop_time = stop_time  # the encounter, without the flight on to the waypoint
    for ac in scn.aircraft:
        ac.controller.update(controller)
        if wind_from_deg is not None:
            to = math.radians(wind_from_deg) + math.pi
            ac.plant.update(wind_n_x=speed * math.cos(to), wind_n_y=speed * math.sin(to), wind_n_z=0.0)
    if "safety_distance" in controller:
        scn.simulation.safety_distance = controller["safety_distance"]
    res = run(scn, fmus["controller"], None, progress=False)
    return scn, res, run_metrics(res)


@pytest.mark.parametrize(
    "name, controller, wind_from_deg, stop_time, binding",
    [
        # The measured failure before the protections: 46.8 deg of bank (limit 45) at 79.7 s, 10.7 m/s of climb.
        # Collision avoidance alone (the well-clear layer off): the keep-out of 1219.2 m forces the hard
        # manoeuvres the protections are for; with the layer on, the resolution starts at first sight and
        # the keep-out never binds.
        (
            "crossing_right",
            {"safety_distance": 1219.2, "daa_enabled": 0},
            None,
            100.0,
            {"bank": math.radians(0.5), "climb": 1.0},
        ),
        # The same with the airspeed and climb limits where this avoidance meets them (80.6 m/s and 9.7 m/s
        # without them): they bind, and hold.
        (
            "crossing_right",
            {"safety_distance": 1219.2, "speed_max": 78.0, "vs_climb_max": 5.0, "daa_enabled": 0},
            None,
            100.0,
            {"airspeed_max": 1.5, "climb": 1.0},
        ),
        # Head-on in a 20 m/s crosswind from the east (the largest airspeed deviation of the wind encounters:
        # 5.3 % with the references' wind at their own attitudes; controller._air_references).
        ("head_on", {}, 90.0, 85.0, {}),
    ],
    ids=["crossing, 1219.2 m", "crossing, 1219.2 m, tight limits", "head-on, 20 m/s easterly"],
)
def test_recorded_states_stay_within_every_protection(
    fmus: dict, name: str, controller: dict, wind_from_deg, stop_time: float, binding: dict
) -> None:
    """Through the controller FMU and the master: 0 exceedances in metrics.json, and the same from the raw
    recorded states; the separation is kept; the limits in ``binding`` were met within the given distance
    (so the test would fail without the protections). (The default mission: tests/test_flight_path.py.)"""
    scn, res, m = _run(name, fmus, controller, wind_from_deg, stop_time)
    ac = res.aircraft[0]
    a = m["aircraft"][ac.name]
    assert a["limits_unchecked"] == [] and a["limit_exceedances_total"] == 0, a["limit_exceedances"]
    beyond = _recorded_beyond_limits(ac, {**ac.controller_parameters})
    assert max(beyond.values()) <= 0.0, beyond
    assert all(p["min_separation"] >= scn.simulation.safety_distance for p in m["pairs"]), m["pairs"]
    assert a["solver_failures"] <= 2, a["status_counts"]  # a plan the command layer cut back may fail a check
    for limit, within in binding.items():
        assert beyond[limit] > -within, (limit, beyond)
    if wind_from_deg is not None:  # the airspeed band of encounters in wind: within 5 % of the command
        air = ac.signal("airspeed")[res.time >= 5.0]
        assert np.max(np.abs(air / 75.0 - 1.0)) <= 0.05, (air.min(), air.max())


def test_the_vertical_speed_limits_bind_in_the_default_missions_climb() -> None:
    """The default mission's climb and descent (6.6 m/s by its 5 deg guidance) with 3 m/s limits, library loop
    over its first 130 s (the climbing leg): the recorded vertical speed over ground stays within 3 m/s."""
    wps = [[4000.0, 0.0, -1000.0], [4000.0, 4000.0, -1200.0], [0.0, 6000.0, -1200.0]]
    values = {"wp_count": 3, "vs_climb_max": 3.0, "vs_descent_max": 3.0}
    for i, w in enumerate(wps):
        values.update({f"wp{i:02d}_n_x": w[0], f"wp{i:02d}_n_y": w[1], f"wp{i:02d}_n_z": w[2]})
    ctrl = build_controller(values)
    plant = RigidBodyPlant(P, _cruise())
    x, climb = plant.x, []
    for k in range(1300):
        x = plant.step(ctrl.step(0.1 * k, x).u, 0.1)
        climb.append(-(rotation_nb(*x[EUL]) @ x[VEL])[2])
    assert 2.0 < max(climb) <= 3.0
    assert -x[2] == pytest.approx(1200.0, abs=20.0)  # and the climb was flown, slower
