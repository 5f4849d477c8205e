"""Recovery from glitched samples is a tested property (issue 11).

The controller flies in closed loop with the Python plant while its inputs are corrupted in
seeded random bursts of 1 to 10 samples (``tests/glitch_fuzz.py``): 2,000 bursts through the
library, 200 through the FMU. Asserted for every burst the issue names (non-finite, out of
range, or unreachable from the samples before it): status 0 ("solved") is back within 1 s of
clean input; for every plausible one (a phantom obstacle, reachable states): the aircraft is
back in its envelope within 5 s and status 0 within 1 s from then. Every output is finite and
within its declared range, nothing raises, and the aircraft itself stays in a sane flight
envelope. Then the head-on encounter of the
issue with a glitch just before the intruder is handed over, the solver's own return codes,
the dual reset, the innovation gate against a real jump, and the wings-level recovery.
NED world, FRD body, SI units.
"""

from __future__ import annotations

import dataclasses
import math

import glitch_fuzz as gf
import numpy as np
import pytest

from fmu_src.fmi.config import build_controller
from fmu_src.mpc import qp as qp_mod
from fmu_src.mpc.controller import MpcController
from plant.dynamics import rotation_nb
from plant.integrators import RigidBodyPlant
from plant.params import AirframeParams
from plant.state import EUL, N_X, POS, STATE_NAMES, VEL

P = AirframeParams()


def _assert_fuzz(rep: gf.FuzzReport, n_bursts: int) -> None:
    assert rep.bursts == n_bursts and len(rep.recovery) + len(rep.plausible) == n_bursts
    assert len(rep.recovery) > 0.4 * n_bursts and len(rep.plausible) > 0.2 * n_bursts  # both classes met
    assert set(rep.reasons) == {"non-finite or out of range", "corrupt slot", "unreachable"}, rep.reasons
    # the bursts issue 11 names (non-finite, out of range, or unreachable from the samples before them by
    # the airframe's own authority): every one back to status 0, and to a usable solve, within 1 s of clean input.
    # The clause as written; where it does not hold yet (1 of 3,531 on seeds 31-42: a stuck velocity glitch
    # within the gate's margin, 1.1 s), README, Reliability, says so.
    rec, usable = np.array(rep.recovery), np.array(rep.usable)
    assert rec.max() <= gf.RECOVERY_LIMIT, [e for e in rep.examples if "plausible" not in e]
    assert usable.max() <= gf.RECOVERY_LIMIT
    # plausible bursts (a phantom obstacle, states the airframe could reach) may make the aircraft really
    # manoeuvre: every one back in its envelope within 5 s (its last entry; gf.PLAUSIBLE_ENVELOPE_LIMIT says
    # why 5 s), and from then status 0 within 1 s
    ph = np.array(rep.plausible).reshape(-1, 4)
    assert ph[:, 2].max() <= gf.PLAUSIBLE_ENVELOPE_LIMIT, ph.max(axis=0)
    assert ph[:, 3].max() <= gf.RECOVERY_LIMIT, (ph.max(axis=0), rep.examples)
    assert rep.examples == []
    assert rep.bad_outputs == [], rep.bad_outputs[:5]
    # the aircraft never departed: near its altitude, and its speed (75 m/s commanded) never
    # below 40 m/s or above 100 m/s, although phantom obstacles and believed glitches made it
    # manoeuvre hard
    assert 40.0 <= rep.speed_range[0] and rep.speed_range[1] <= 100.0, rep.speed_range
    assert rep.max_altitude_error <= 250.0
    assert rep.min_separation >= gf.SAFETY


@pytest.mark.parametrize("seed", [11, 12, 13, 14])
def test_library_recovers_from_500_glitch_bursts(seed: int) -> None:
    """4 x 500 = 2,000 bursts through the library controller."""
    rep = gf.fly(gf.LibraryDriver, 500, seed)
    _assert_fuzz(rep, 500)
    assert rep.glitched_samples >= 500 * 2  # bursts of 1-10 samples, 40 % single


def test_fmu_recovers_from_200_glitch_bursts(fmus) -> None:
    rep = gf.fly(lambda params: gf.FmuDriver(fmus["controller"], params, "fuzz_fmu"), 200, 21)
    _assert_fuzz(rep, 200)


# --- the head-on encounter of the issue ---------------------------------------------------------

HANDOVER = 40.0  #: s, when the intruder's slot becomes active (CPA at 60 s)


def _head_on(glitch: dict[str, float] | None, t_glitch: tuple[float, float], radius_glitch: float = 0.0):
    """Head-on at 75 m/s each, 9 km apart; the inputs corrupted over ``t_glitch``; min true separation, m.

    The intruder is handed over 20 s before the closest approach, too late for well clear: the
    collision-avoidance layer alone (``daa_enabled = 0``) is what the issue's case tests.
    """
    ctrl = build_controller(
        {"wp_count": 1, "wp00_n_x": 20000.0, "wp00_n_y": 0.0, "wp00_n_z": -1000.0, "daa_enabled": 0}
    )
    x0 = np.zeros(N_X)
    x0[2], x0[3] = -1000.0, 75.0
    plant = RigidBodyPlant(P, x0)
    p_i0, v_i = np.array([9000.0, 0.0, -1000.0]), np.array([-75.0, 0.0, 0.0])
    sep, statuses = math.inf, []
    for k in range(900):
        t = 0.1 * k
        x = plant.x
        p_i = p_i0 + t * v_i
        sep = min(sep, float(np.linalg.norm(p_i - x[POS])))
        obs = np.zeros((8, 9))
        if t >= HANDOVER - 1e-9:
            obs[0] = [1, 0, *p_i, *v_i, 0.0]
        glitched = t_glitch[0] - 1e-9 <= t <= t_glitch[1] + 1e-9
        if glitched and glitch:
            x = x.copy()
            for name, value in glitch.items():
                x[STATE_NAMES.index(name)] = value
        if glitched and radius_glitch:
            obs[1] = [1, 0, *x[POS], 0, 0, 0, radius_glitch]
        res = ctrl.step(t, x, obs)
        statuses.append((t, res.status))
        plant.step(res.u, 0.1)
    after = [s for t, s in statuses if t > t_glitch[1] + 1e-9]
    return sep, after


@pytest.mark.parametrize(
    "glitch, radius",
    [
        ({"omega_b_x": 10.0}, 0.0),
        ({"phi": math.pi}, 0.0),
        ({"theta": math.pi / 2}, 0.0),
        (None, 1e7),
        ({"v_b_x": math.nan, "p_n_y": math.inf}, 0.0),
    ],
    ids=["omega_x=10", "phi=pi", "theta=pi/2", "radius=1e7", "nan"],
)
@pytest.mark.parametrize("span", [(39.9, 39.9), (39.0, 39.9)], ids=["one sample", "1 s burst"])
def test_head_on_glitch_before_handover_still_separates(glitch, radius, span) -> None:
    sep, after = _head_on(glitch, span, radius)
    assert sep >= 150.0, sep
    assert 0 in after[:10]  # back to "solved" within 1 s
    assert after[10:].count(0) >= 0.95 * len(after[10:])


def test_head_on_without_glitch_reference() -> None:
    sep, after = _head_on(None, (-1.0, -1.0))
    assert 150.0 <= sep <= 200.0  # the avoidance is real, and not a wide detour
    assert after.count(0) == len(after)


# --- the QP's own return codes and memory --------------------------------------------------------


def _fresh_qp_inputs(ctrl: MpcController):
    x = np.zeros(N_X)
    x[3] = 75.0
    A = np.tile(np.eye(N_X), (ctrl.N, 1, 1))
    B = np.zeros((ctrl.N, N_X, 6))
    return A, B, np.zeros((ctrl.N, N_X)), x, np.tile(x, (ctrl.N, 1)), np.zeros((ctrl.N, 6))


@pytest.mark.parametrize("which", ["Ad", "Bd", "e", "x0", "x_ref", "u_ref"])
@pytest.mark.parametrize("bad", [math.nan, math.inf, 1e300])
def test_qp_rejects_bad_values_before_osqp(which: str, bad: float) -> None:
    ctrl = build_controller({})
    q = ctrl.qp
    args = dict(zip(("Ad", "Bd", "e", "x0", "x_ref", "u_ref"), _fresh_qp_inputs(ctrl)))
    args[which] = args[which].copy()
    args[which].flat[3] = bad
    q.y[:] = 123.0
    res = q.solve(**args)
    assert not res.ok and res.status_val == qp_mod.STATUS_INVALID_DATA
    assert which in res.status
    assert np.all(q.y == 0.0) and q.rho == q._rho0  # the next solve starts cold


def test_qp_update_rejected_by_osqp_is_not_solved() -> None:
    """Lower bound above the upper one: OSQP's own data check refuses the update."""
    ctrl = build_controller({})
    q = ctrl.qp
    q.set_soft_bounds(np.array([100.0, 0.5, 0.5, 5.0]), np.array([50.0, -0.5, -0.5, -5.0]))
    a, _ = q.r_u
    q._l[a] = 5.0
    q._u[a] = -5.0
    res = q.solve(*_fresh_qp_inputs(ctrl))
    assert not res.ok and res.status_val == qp_mod.STATUS_INVALID_DATA
    assert "exit code" in res.status


def test_keepout_rows_with_nan_are_rejected() -> None:
    ctrl = build_controller({})
    q = ctrl.qp
    normals = np.zeros((ctrl.N, q.n_ko, 3))
    lower = np.full((ctrl.N, q.n_ko), -np.inf)
    normals[:, 0, 0], lower[:, 0] = 1.0, math.nan
    q.set_keepout(normals, lower)
    res = q.solve(*_fresh_qp_inputs(ctrl))
    assert not res.ok and "keep-out" in res.status


def test_unconverged_solve_leaves_no_duals_behind() -> None:
    """An iteration cap of 10 stops OSQP early: its duals must not seed the next solve."""
    ctrl = build_controller({"qp_max_iter": 10, "wp_count": 1, "wp00_n_x": 5000.0, "wp00_n_z": -1000.0})
    x = np.zeros(N_X)
    x[2], x[3], x[6] = -1000.0, 75.0, 0.7
    res = ctrl.step(0.0, x)
    assert res.status != 0
    assert np.all(ctrl.qp.y == 0.0) and ctrl.qp.rho == ctrl.qp._rho0


def test_solved_sample_keeps_bounded_duals() -> None:
    ctrl = build_controller({"wp_count": 1, "wp00_n_x": 5000.0, "wp00_n_z": -1000.0})
    plant = RigidBodyPlant(P, np.r_[0, 0, -1000.0, 75.0, np.zeros(8)])
    for k in range(20):
        res = ctrl.step(0.1 * k, plant.x)
        plant.step(res.u, 0.1)
        assert res.status == 0
    y_scaled = ctrl.qp.y * ctrl.qp._c / ctrl.qp._E
    assert np.any(y_scaled != 0.0) and np.max(np.abs(y_scaled)) <= qp_mod.DUAL_MAX


# --- the innovation gate and the recovery law --------------------------------------------------------


def test_gate_believes_a_real_jump_after_the_hold() -> None:
    """The aircraft really is 500 m east of where the plan said (a re-initialised plant):
    the gate holds the plan for at most 1 s, then takes the measurement and solves again."""
    ctrl = build_controller({"wp_count": 1, "wp00_n_x": 20000.0, "wp00_n_z": -1000.0})
    plant = RigidBodyPlant(P, np.r_[0, 0, -1000.0, 75.0, np.zeros(8)])
    for k in range(20):
        plant.step(ctrl.step(0.1 * k, plant.x).u, 0.1)
    x = plant.x
    x[1] += 500.0
    plant = RigidBodyPlant(P, x)
    statuses = []
    for k in range(20, 45):
        res = ctrl.step(0.1 * k, plant.x)
        statuses.append(res.status)
        plant.step(res.u, 0.1)
    held = statuses.index(0)
    assert 1 <= held <= 11 and set(statuses[:held]) == {4}
    assert statuses[held:].count(0) >= len(statuses[held:]) - 1


def test_gate_does_not_reject_normal_flight() -> None:
    """A 90 degree turn with an intruder: no measurement is ever held."""
    ctrl = build_controller(
        {
            "wp_count": 2,
            "wp00_n_x": 3000.0,
            "wp00_n_z": -1000.0,
            "wp01_n_x": 3000.0,
            "wp01_n_y": 4000.0,
            "wp01_n_z": -1000.0,
        }
    )
    plant = RigidBodyPlant(P, np.r_[0, 0, -1000.0, 75.0, np.zeros(8)])
    for k in range(900):
        t = 0.1 * k
        obs = np.zeros((8, 9))
        obs[0] = [1, 0, 3000.0, 5000.0 - 75.0 * t, -1000.0, 0.0, -75.0, 0.0, 0.0]
        res = ctrl.step(t, plant.x, obs)
        assert res.status == 0, (t, res.messages)
        plant.step(res.u, 0.1)


def test_recovery_law_levels_an_upset_aircraft(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every QP fails and there is no plan: from 115 degrees of bank and 30 degrees nose down
    the wings-level recovery brings the aircraft back to level flight near its speed."""
    ctrl = build_controller({"wp_count": 1, "wp00_n_x": 20000.0, "wp00_n_z": -1000.0})
    real = ctrl.qp.solve

    def failing(*args, **kwargs):
        return dataclasses.replace(real(*args, **kwargs), ok=False, status="forced failure", status_val=-2)

    monkeypatch.setattr(ctrl.qp, "solve", failing)
    x = np.zeros(N_X)
    x[2], x[3], x[6], x[7], x[9] = -1000.0, 75.0, 2.0, -0.5, 0.5
    plant = RigidBodyPlant(P, x)
    for k in range(300):
        res = ctrl.step(0.1 * k, plant.x)
        assert res.status == 3
        plant.step(res.u, 0.1)
    xe = plant.x
    assert abs(xe[6]) < 0.05 and abs(xe[7]) < 0.1 and np.all(np.abs(xe[9:12]) < 0.05)
    speed = float(np.linalg.norm(rotation_nb(*xe[EUL]) @ xe[VEL]))
    assert 60.0 <= speed <= 90.0


def _violent_flight(rng: np.random.Generator, phi0: float, theta0: float):
    """The plant flown with random bang-bang commands at the airframe's limits for up to 60 s,
    from level flight at 75 m/s banked ``phi0`` and pitched ``theta0`` rad; yields (k, state
    after sample k). Stops near the Euler singularity, where states leave the envelope anyway."""
    x = np.zeros(N_X)
    x[2], x[3], x[6], x[7] = -1000.0, 75.0, phi0, theta0
    plant = RigidBodyPlant(P, x)
    u = P.u_max.copy()
    for k in range(600):
        if k % int(rng.integers(1, 8)) == 0:
            u = np.where(rng.random(6) < 0.5, P.u_min, P.u_max)
        x = plant.step(u, 0.1)
        if abs(math.cos(x[7])) < 0.05:
            return
        yield k, x


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_gate_never_rejects_a_real_flight_at_full_authority(seed: int) -> None:
    """The plant flown with random bang-bang commands at the airframe's limits (the most violent
    flight it can make, far beyond what the MPC commands), from upset attitudes: every true
    measurement is reachable from the one before, so the gate accepts all of them."""
    from fmu_src.mpc.gate import MeasurementGate

    rng = np.random.default_rng(seed)
    gate = MeasurementGate(P, 10)
    for k, x in _violent_flight(rng, rng.uniform(-1.0, 1.0), rng.uniform(-0.5, 0.5)):
        verdict, why = gate.check(0.1 * (k + 1), x)
        assert verdict == "accept", (k, why)
    assert k > 50


@pytest.mark.parametrize("seed", [4, 5, 6])
def test_gate_holds_glitches_and_never_a_real_flight_at_full_authority(seed: int) -> None:
    """The same violent flight, with runs of 1-9 glitched samples (a position 1 km off) in
    between: every glitch is held and every true state accepted, also right after a hold (the
    turn bound carried over the held samples). Attitude and rate glitches are left out here:
    spinning at full authority the aircraft can really turn 1 rad, or change its rates by tens
    of rad/s, within a hold (see the next test for normal flight)."""
    from fmu_src.mpc.gate import MeasurementGate

    rng = np.random.default_rng(seed)
    gate = MeasurementGate(P, 10)
    glitch_left, held, was_glitched = 0, 0, False
    for k, x in _violent_flight(rng, 0.0, 0.0):
        if glitch_left == 0 and k > 5 and not was_glitched and rng.random() < 0.1:
            glitch_left = int(rng.integers(1, 10))
        meas = x.copy()
        was_glitched = glitch_left > 0
        if glitch_left:
            glitch_left -= 1
            meas[0] += 1000.0
            verdict, why = gate.check(0.1 * (k + 1), meas)
            assert verdict == "reject", (k, verdict)
            held += 1
        else:
            verdict, why = gate.check(0.1 * (k + 1), meas)
            assert verdict == "accept", (k, why)
    assert k > 50 and held > 10


def test_gate_holds_a_stuck_attitude_for_the_whole_second() -> None:
    """In normal flight a pitch stuck 1 rad off for 1 s (10 samples) is held throughout: the
    measured body rates bound how far the aircraft can have turned."""
    from fmu_src.mpc.gate import MeasurementGate

    ctrl = build_controller({"wp_count": 1, "wp00_n_x": 20000.0, "wp00_n_z": -1000.0})
    plant = RigidBodyPlant(P, np.r_[0, 0, -1000.0, 75.0, np.zeros(8)])
    gate = MeasurementGate(P, 10)
    for k in range(40):
        x = plant.x
        meas = x.copy()
        if 20 <= k < 30:
            meas[7] = x[7] + 1.0
        verdict, _ = gate.check(0.1 * k, meas)
        assert verdict == ("reject" if 20 <= k < 30 else "accept"), (k, verdict)
        plant.step(ctrl.step(0.1 * k, x).u, 0.1)


# --- the recovery funnel of the envelope rows, and the gate's previous reference --------------------


def test_recovery_funnel_by_hand() -> None:
    """The funnel against hand-computed bounds: 6 m/s, 6 deg, 6 deg and 2.5 m/s bands; 1 m/s^2 back."""
    from fmu_src.mpc import protection as prot

    tau = np.array([0.1, 2.0, 20.0])
    lo = np.tile([51.0, -0.7679, -0.5061, -9.5], (3, 1))
    hi = np.tile([99.0, 0.7679, 0.5061, 9.5], (3, 1))
    # 46 m/s is within 5 m/s of the 50 m/s limit (the recovery band): nothing moves
    f_lo, f_hi = prot.recovery_funnel(lo, hi, np.array([46.0, 0.0, 0.0, 0.0]), tau)
    assert np.array_equal(f_lo, lo) and np.array_equal(f_hi, hi)
    # 30 m/s and a 20 m/s descent: 30 + 6 + 1 tau, capped at 51; 20 - 2.5 - 1 tau, at least 9.5
    f_lo, f_hi = prot.recovery_funnel(lo, hi, np.array([30.0, 0.0, 0.0, 20.0]), tau)
    assert f_lo[:, 0] == pytest.approx([36.1, 38.0, 51.0])
    assert f_hi[:, 3] == pytest.approx([17.4, 15.5, 9.5])
    assert np.array_equal(f_lo[:, 1:], lo[:, 1:]) and np.array_equal(f_hi[:, :3], hi[:, :3])
    # a bank of 1.4 rad: 1.4 - (5 + 1) deg - 0.2 tau, at least 0.7679
    _, f_hi = prot.recovery_funnel(lo, hi, np.array([75.0, 1.4, 0.0, 0.0]), tau)
    assert f_hi[:, 1] == pytest.approx([1.4 - math.radians(6.0) - 0.02, 1.4 - math.radians(6.0) - 0.4, 0.7679])


@pytest.mark.parametrize(
    "name, x_set",
    [("descent 20 m/s", {"v_b_z": 20.0}), ("bank 80 deg", {"phi": 1.4})],
)
def test_solved_at_once_far_outside_the_envelope(name: str, x_set: dict, monkeypatch: pytest.MonkeyPatch) -> None:
    """From a state far outside the envelope rows (as after a believed glitch made the aircraft
    manoeuvre) the first sample is solved; without the funnel OSQP fails there (the mechanism)."""
    from fmu_src.mpc import protection as prot

    def first_statuses():
        ctrl = build_controller({"wp_count": 1, "wp00_n_x": 20000.0, "wp00_n_z": -1000.0})
        x = np.r_[0, 0, -1000.0, 75.0, np.zeros(8)]
        for k, v in x_set.items():
            x[STATE_NAMES.index(k)] = v
        plant = RigidBodyPlant(P, x)
        out = []
        for k in range(10):
            res = ctrl.step(0.1 * k, plant.x)
            out.append(res.status)
            plant.step(res.u, 0.1)
        return out

    with_funnel = first_statuses()
    assert with_funnel[0] == 0 and set(with_funnel) <= {0, 1} and with_funnel[-1] == 0, with_funnel
    monkeypatch.setattr(prot, "FUNNEL_BAND", np.full(4, 1e9))
    without = first_statuses()
    assert without[0] != 0, without


def _level(k: int) -> np.ndarray:
    """Level flight north at 75 m/s, 1000 m, at sample k (0.1 s)."""
    return np.r_[7.5 * k, 0.0, -1000.0, 75.0, np.zeros(8)]


def test_gate_takes_the_truth_back_after_a_believed_glitch() -> None:
    """A bank 1.5 rad off with a pitch rate of -4 rad/s, stuck: its own rates make it reachable
    before the hold is over (the rate bound reaches 4 rad/s after 0.6 s), so it is believed. The true
    state that follows is unreachable from it, but reachable from the reference before the hold: it is
    believed at once (a jump), not held for a second; and the gate goes on accepting the truth."""
    from fmu_src.mpc.gate import MeasurementGate

    gate = MeasurementGate(P, 10)
    for k in range(5):
        assert gate.check(0.1 * k, _level(k))[0] == "accept"
    verdicts = []
    for k in range(5, 12):
        g = _level(k)
        g[6], g[10] = 1.5, -4.0
        verdicts.append(gate.check(0.1 * k, g)[0])
    assert verdicts[0] == "reject" and "accept" in verdicts, verdicts  # held, then believed
    verdict, why = gate.check(1.2, _level(12))
    assert verdict == "jump" and "before the last hold" in why
    assert [gate.check(0.1 * k, _level(k))[0] for k in range(13, 20)] == ["accept"] * 7


def test_gate_previous_reference_expires() -> None:
    """The reference before a hold is kept for PREVIOUS_TIME only: a return after that is held."""
    from fmu_src.mpc import gate as gate_mod

    gate = gate_mod.MeasurementGate(P, 30)
    for k in range(5):
        gate.check(0.1 * k, _level(k))
    for k in range(5, 25):  # stuck, believed within the (longer) hold, then agreed with for 2 s
        g = _level(k)
        g[6], g[10] = 1.5, -4.0
        gate.check(0.1 * k, g)
    assert gate.prev_x is not None and 2.4 - gate.prev_t > gate_mod.PREVIOUS_TIME
    assert gate.check(2.5, _level(25))[0] == "reject"


def test_reachable_accepts_real_flight_and_refuses_jumps() -> None:
    """The fuzz's own reachability (1x the authority) holds for every sample of the plant flown at
    full authority, and refuses a 100 m position jump and a 10 m/s velocity jump in 0.1 s."""
    rng = np.random.default_rng(8)
    prev = None
    for k, x in _violent_flight(rng, 0.3, 0.1):
        if prev is not None:
            assert gf.reachable(prev, x, 0.1, P), k
        prev = x.copy()
    assert k > 50
    moved = prev.copy()  # on at its own velocity: reachable
    moved[POS] += 0.1 * (rotation_nb(*prev[EUL]) @ prev[VEL])
    assert gf.reachable(prev, moved, 0.1, P)
    jumped, fast = moved.copy(), moved.copy()
    jumped[0] += 100.0
    fast[3] += 10.0
    assert not gf.reachable(prev, jumped, 0.1, P) and not gf.reachable(prev, fast, 0.1, P)


def test_gate_rate_bound_by_hand() -> None:
    """The body-rate bound from level flight (no rates at the reference), by hand from Euler's equations:
    after t s the pitch rate is within 1 + 2 M_y t / J_yy + |J_zz - J_xx| / (J_yy sqrt(J_zz J_xx)) c^2 t^3 / 3
    rad/s, c = 2 |M_max| / sqrt(2 min J) (twice the authority, the rotational energy's growth): 4.19 rad/s
    after 0.6 s and 10.6 after 1 s with this airframe. Just inside it is accepted, just outside held."""
    from fmu_src.mpc.gate import MeasurementGate

    m = np.array([P.M_x_max, P.M_y_max, P.M_z_max])
    c2 = (2.0 * np.linalg.norm(m)) ** 2 / (2.0 * min(P.J_xx, P.J_yy, P.J_zz))
    gyro = abs(P.J_zz - P.J_xx) / (P.J_yy * math.sqrt(P.J_zz * P.J_xx))
    for n in (6, 10):
        t = 0.1 * n
        bound = 1.0 + 2.0 * P.M_y_max * t / P.J_yy + gyro * c2 * t**3 / 3.0
        assert bound == pytest.approx({6: 4.19, 10: 10.57}[n], abs=0.01)
        for delta, verdict in ((-0.01, "accept"), (0.01, "reject")):
            gate = MeasurementGate(P, 30)
            for k in range(3):
                gate.check(0.1 * k, _level(k))
            for k in range(3, 2 + n):  # held: position 1 km off
                g = _level(k)
                g[0] += 1000.0
                assert gate.check(0.1 * k, g)[0] == "reject"
            x = _level(2 + n)
            x[10] = bound + delta
            assert gate.check(0.1 * (2 + n), x)[0] == verdict, (n, delta)


@pytest.mark.parametrize(
    "name, value, samples",
    [("omega_b_y", -10.0, 9), ("phi", math.pi, 10), ("omega_b_z", 10.0, 9), ("v_b_x", 400.0, 10)],
)
def test_gate_holds_a_stuck_glitch_after_a_short_one(name: str, value: float, samples: int) -> None:
    """The sequences of the glitch fuzz's slowest named bursts (seeds 9 and 11 before this test): a
    one-sample glitch (a position 5.9 km off), the truth again, then a glitch stuck for up to 1 s. The
    truth after the short glitch is consistent within one sample's bounds, so the reference before the
    hold is not kept as a second hypothesis; the stuck glitch is then held for its whole length (not
    believed as a jump against that older reference), and the truth after it is accepted."""
    from fmu_src.mpc.gate import MeasurementGate

    gate = MeasurementGate(P, 10)
    for k in range(5):
        assert gate.check(0.1 * k, _level(k))[0] == "accept"
    g = _level(5)
    g[0] -= 5915.0
    assert gate.check(0.5, g)[0] == "reject"
    assert gate.check(0.6, _level(6))[0] == "accept" and gate.prev_x is None
    for k in range(7, 7 + samples):
        g = _level(k)
        g[STATE_NAMES.index(name)] = value
        assert gate.check(0.1 * k, g)[0] == "reject", k
    assert gate.check(0.1 * (7 + samples), _level(7 + samples)) == ("accept", "")
