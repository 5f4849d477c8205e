"""Several intruders at once: how the rules of the air of every intruder in conflict are combined, and the
precedence when they cannot all be kept with well clear (fmu_src/mpc/resolution.py, ``_rule_keeping_recovery``
and ``rules_allow_well_clear``).

Against answers computed here: hand-built bands whose choice is known, the crossing of a give-way intruder's
track judged by a small-step kinematic flight of the chosen manoeuvre (not by ``bands.crosses_ahead``), and the
library controller and plant flown in closed loop through the shipped ``three_intruders`` geometry, judged on the
flown tracks with :mod:`fmu_src.mpc.well_clear`. The C stage's agreement on these geometries is in
``tests/test_native_stages.py``. NED world, SI units, rad.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from fmu_src.fmi.config import build_controller, controller_config
from fmu_src.mpc import well_clear as wc
from fmu_src.mpc.bands import Band, Bands
from fmu_src.mpc.resolution import (
    ResolutionKind,
    ResolutionSettings,
    ResolutionState,
    _rule_keeping_recovery,
    performance_from_limits,
    resolve,
    rules_allow_well_clear,
)
from fmu_src.mpc.settings import Limits
from orchestrator.scenario import load_scenario
from plant.dynamics import rotation_nb
from plant.integrators import RigidBodyPlant
from plant.params import AirframeParams

V = 75.0  # m/s
G = 9.80665
LIMITS: Limits = controller_config({}).limits
PERF = performance_from_limits(LIMITS, V, G)
SETTINGS = ResolutionSettings()
P_OWN = np.array([0.0, 0.0, -1000.0])
V_OWN = np.array([V, 0.0, 0.0])  # north


def _band(values, t_regain, nmac) -> Band:
    n = len(values)
    return Band(
        values=np.asarray(values, float),
        feasible=np.ones(n, bool),
        t_lowc=np.full(n, 5.0),
        t_regain=np.asarray(t_regain, float),
        nmac=np.asarray(nmac, bool),
        t_leave=np.zeros(n),
        t_lowc_each=np.full((n, 1), 5.0),
        p_leave=np.zeros((n, 3)),
        v_after=np.zeros((n, 3)),
    )


def _hand_bands(nmac_kept: bool = False) -> tuple[Bands, tuple, np.ndarray]:
    """Mission track 0; candidates -4, -2, +2, +4, +6 deg. A head-on intruder forbids the left ones (which regain
    well clear soonest, 1 s); on the right +4 deg regains soonest (8 s), +6 deg at 9 s, +2 deg at 20 s."""
    deg = np.radians([0.0, -4.0, -2.0, 2.0, 4.0, 6.0])
    trk = _band(deg, [30.0, 1.0, 1.0, 20.0, 8.0, 9.0], [nmac_kept, False, False, nmac_kept, nmac_kept, nmac_kept])
    vsb = _band([0.0], [30.0], [nmac_kept])
    gsb = _band([V], [30.0], [nmac_kept])
    broken = (deg < 0.0, np.zeros(1, bool), np.zeros(1, bool))
    return Bands(trk, vsb, gsb, look_ahead=90.0, airspeed=V), broken, deg


def test_the_rule_keeping_recovery_never_takes_a_broken_rule_while_a_kept_one_avoids_the_nmac() -> None:
    bands, broken, d = _hand_bands()
    zero = np.zeros(1)
    # The left turns regain well clear 7 s sooner, but break the head-on rule: +4 deg, the soonest kept one.
    assert _rule_keeping_recovery(bands, d, zero, zero, SETTINGS, ResolutionState(), broken) == (1, 4)
    # The reference being flown is kept within the recovery hysteresis (5 s) of the soonest ...
    held = ResolutionState(active=True, kind=1, sense=1, value=float(np.radians(6.0)))
    assert _rule_keeping_recovery(bands, d, zero, zero, SETTINGS, held, broken) == (1, 5)
    # ... and left beyond it (+2 deg regains 12 s later).
    held = dataclasses.replace(held, value=float(np.radians(2.0)))
    assert _rule_keeping_recovery(bands, d, zero, zero, SETTINGS, held, broken) == (1, 4)
    # Every kept candidate enters the NMAC volume: none (then the rules yield, in resolve).
    bands, broken, d = _hand_bands(nmac_kept=True)
    assert _rule_keeping_recovery(bands, d, zero, zero, SETTINGS, ResolutionState(), broken) is None


def _three() -> tuple[np.ndarray, np.ndarray]:
    """The shipped three_intruders geometry at t = 0: head-on, one from the left, one from the right."""
    scn = load_scenario("three_intruders")
    p = np.array([o.position_ned for o in scn.objects if o.role == "intruder"], float)
    v = np.array([o.velocity_ned for o in scn.objects if o.role == "intruder"], float)
    return p, v


def _crosses_behind(track: float, p_i: np.ndarray, v_i: np.ndarray, t_end: float = 90.0, dt: float = 0.01) -> bool:
    """Fly the bands' manoeuvre to ``track`` (1 s latency, then a coordinated turn at the resolution bank, then
    straight) in small steps, and judge where the ownship crosses the intruder's track line: behind it (the
    intruder already past that point) or ahead; True also when it does not cross within ``t_end``."""
    rate = PERF.turn_rate(V)
    p, psi = P_OWN[:2].copy(), 0.0
    u = v_i[:2] / np.linalg.norm(v_i[:2])
    n = np.array([-u[1], u[0]])
    side0 = float((p - p_i[:2]) @ n)
    for k in range(int(t_end / dt)):
        t = k * dt
        if t >= PERF.latency:
            psi += float(np.clip((track - psi + math.pi) % (2 * math.pi) - math.pi, -rate * dt, rate * dt))
        p = p + V * np.array([math.cos(psi), math.sin(psi)]) * dt
        q = p_i[:2] + v_i[:2] * (t + dt)
        if float((p - p_i[:2]) @ n) * side0 <= 0.0:  # on its track line now: is the intruder past this point?
            return float((p - q) @ u) < 0.0
    return True


def test_three_intruders_at_first_sight_turn_right_and_pass_behind_the_one_from_the_right() -> None:
    p_i, v_i = _three()
    res, state = resolve(0.0, P_OWN, V_OWN, p_i, v_i, PERF, SETTINGS, ResolutionState())
    assert res.conflict and res.kind == ResolutionKind.HEADING
    assert res.side == 1 and 0.0 < res.track_ref < math.radians(120.0)  # right, for the head-on
    assert _crosses_behind(res.track_ref, p_i[2], v_i[2])  # behind the one from the right
    # Some left turn kept well clear of all three: the rules were put before well clear, and said so.
    trk = res.bands.track
    left = ((trk.values + math.pi) % (2 * math.pi) - math.pi) < 0.0
    assert (trk.free & left).any() and not (trk.free & ~left).any()
    assert res.recovery and state.active
    assert not rules_allow_well_clear(P_OWN, V_OWN, p_i, v_i, PERF, SETTINGS)
    # The left turn that keeps well clear crosses ahead of the intruder from the right (what is excluded).
    first_free_left = float(trk.values[np.flatnonzero(trk.free & left)][np.argmax(trk.values[trk.free & left])])
    assert not _crosses_behind(first_free_left, p_i[2], v_i[2])


def test_with_a_free_rule_keeping_manoeuvre_it_is_taken_and_well_clear_is_required() -> None:
    # Head-on and one from the right 90 s out: a right turn passing behind it keeps well clear of both.
    p_i, v_i = _three()
    p_i, v_i = p_i[[0, 2]], v_i[[0, 2]]
    p_i[1] = p_i[1] + np.array([2500.0, 0.0, 0.0])
    res, _ = resolve(0.0, P_OWN, V_OWN, p_i, v_i, PERF, SETTINGS, ResolutionState())
    assert res.conflict and res.kind == ResolutionKind.HEADING and not res.recovery
    assert res.side == 1 and _crosses_behind(res.track_ref, p_i[1], v_i[1])
    assert rules_allow_well_clear(P_OWN, V_OWN, p_i, v_i, PERF, SETTINGS)
    # One intruder alone never puts the rules before well clear.
    p3, v3 = _three()
    assert rules_allow_well_clear(P_OWN, V_OWN, p3[2:], v3[2:], PERF, SETTINGS)


def test_three_intruders_closed_loop_no_nmac_keepout_held_behind_the_give_way_traffic() -> None:
    """The library controller and plant through the shipped three_intruders geometry (65 s, past the pass of
    the one from the right and of the head-on): no NMAC, outside the keep-out cylinder (152.4 m both ways) at
    every sample, the one from the right passed behind, the head-on passed left of each other."""
    scn = load_scenario("three_intruders")
    ac = scn.aircraft[0]
    wp = ac.waypoints_ned[0]
    ctrl = build_controller({"wp_count": 1, "wp00_n_x": wp[0], "wp00_n_y": wp[1], "wp00_n_z": wp[2]})
    x0 = np.zeros(12)
    x0[0:3], x0[3] = ac.position_ned, ac.speed
    plant = RigidBodyPlant(AirframeParams(), x0)
    p_i0, v_i = _three()
    x, ts = plant.x, 0.1
    rel, rel_v = [], []
    for k in range(650):
        t = ts * k
        raw = np.zeros((8, 9))
        p_i = p_i0 + v_i * t
        order = np.argsort(np.linalg.norm(p_i - x[0:3], axis=1))  # the master's order: nearest first
        for slot, i in enumerate(order):
            raw[slot] = [1, 0, *p_i[i], *v_i[i], 0.0]
        x = plant.step(ctrl.step(t, x, raw).u, ts)
        rel.append(p_i0 + v_i * (t + ts) - x[0:3])
        rel_v.append(v_i - rotation_nb(*x[6:9]) @ x[3:6])
    s = np.array(rel)  # (K, 3 intruders, 3)
    h, dz = np.hypot(s[..., 0], s[..., 1]), np.abs(s[..., 2])
    assert not wc.NMAC.violated(s).any()
    assert np.all((h >= 152.4) | (dz >= 152.4))
    # At each horizontal closest approach: behind the one from the right (index 2), in its track frame; left of
    # the head-on (index 0) as it sees it (east of it: it flies south).
    for i, want in ((2, "behind"), (0, "left")):
        k = int(np.argmin(h[:, i]))
        own_minus_i = -s[k, i, :2]
        u = v_i[i, :2] / np.linalg.norm(v_i[i, :2])
        along, right = float(own_minus_i @ u), float(-own_minus_i[0] * u[1] + own_minus_i[1] * u[0])
        got = ("ahead" if along > 0.0 else "behind") if want == "behind" else ("right" if right > 0.0 else "left")
        assert got == want, (i, k, along, right)
        assert k < 640, "the closest approach must be flown, not at the end of the run"
