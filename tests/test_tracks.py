"""Traffic tracks (``fmu_src/mpc/tracks.py``) and the stand-on judgement of a manoeuvring intruder.

Held against independent answers: the track rate against the analytic rate of a constant-rate turn
(``omega = g tan(bank) / V``) and the exact decay of the first-order filter after the turn ends; the
association against the same traffic with its slots shuffled at every sample; the constant-turn
projection (:func:`fmu_src.mpc.bands.lowc_turning`) against :func:`fmu_src.mpc.well_clear.well_clear_violation`
sampled every 10 ms on the analytic circle; and the stand-on rule of :func:`fmu_src.mpc.resolution.resolve`
against geometries whose answer follows from the rules of the air. NED, SI units, rad.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from fmu_src.fmi.config import controller_config
from fmu_src.mpc import tracks as tr
from fmu_src.mpc import well_clear as wc
from fmu_src.mpc.bands import BandSettings, lowc_turning
from fmu_src.mpc.resolution import (
    GAVE_WAY_COURSE_CHANGE,
    ResolutionKind,
    ResolutionSettings,
    ResolutionState,
    performance_from_limits,
    resolve,
)

G = 9.80665


def circle(t: np.ndarray, p0, chi0: float, speed: float, omega: float, vz: float = 0.0):
    """Positions and velocities (NED) of a constant-rate turn (``omega`` rad/s, right positive) from ``p0``."""
    t = np.asarray(t, float)
    chi = chi0 + omega * t
    if omega == 0.0:
        d = np.stack([speed * t * math.cos(chi0), speed * t * math.sin(chi0), vz * t], axis=-1)
    else:
        r = speed / omega
        d = np.stack([r * (np.sin(chi) - math.sin(chi0)), r * (math.cos(chi0) - np.cos(chi)), vz * t], axis=-1)
    v = np.stack([speed * np.cos(chi), speed * np.sin(chi), np.full_like(t, vz)], axis=-1)
    return np.asarray(p0, float) + d, v


@pytest.mark.parametrize("bank_deg, chi0_deg", [(30.0, 170.0), (-20.0, -175.0), (45.0, 0.0)])
def test_the_track_rate_is_the_analytic_rate_of_a_constant_turn(bank_deg: float, chi0_deg: float) -> None:
    """An aircraft in a coordinated turn at 75 m/s (its rate g tan(bank) / V, through the +-pi wrap): the
    estimate equals the analytic rate from the second sample on, at 0.1 s and at uneven steps; after the turn
    the estimate decays exactly as (tau / (tau + dt))^k; the course change is the angle turned."""
    omega = G * math.tan(math.radians(bank_deg)) / 75.0
    own_v = np.array([75.0, 0.0, 0.0])
    times = np.concatenate([np.arange(0.0, 6.0, 0.1), 6.0 + np.cumsum([0.05, 0.3, 0.2, 0.7, 0.1])])
    p, v = circle(times, [3000.0, 2000.0, 100.0], math.radians(chi0_deg), 75.0, omega)
    tracks = tr.TrafficTracks()
    for k, t in enumerate(times):
        rel = p[k] - own_v * t  # relative to an ownship flying north from the origin
        tracks = tracks.update(float(t), rel[None], v[k][None], own_v)
        if k == 0:
            assert not tracks.has_rate[0] and tracks.turn_rates()[0] == 0.0
        else:
            assert tracks.rate[0] == pytest.approx(omega, abs=1e-9), (k, t)
            assert tracks.turn_rates()[0] == tracks.rate[0]
    turned = math.remainder(omega * times[-1], 2.0 * math.pi)
    assert tracks.course_changes()[0] == pytest.approx(turned, abs=1e-9)
    # the turn ends: straight flight at the last velocity, every 0.1 s
    t_end, p_end, v_end = float(times[-1]), p[-1], v[-1]
    a = 1.0 / (tr.RATE_TAU + 0.1)
    for k in range(1, 31):
        t = t_end + 0.1 * k
        rel = p_end + v_end * (t - t_end) - own_v * t
        tracks = tracks.update(t, rel[None], v_end[None], own_v)
        assert tracks.rate[0] == pytest.approx(omega * (tr.RATE_TAU * a) ** k, abs=1e-12), k
    # below TURN_RATE_MIN the reported rate is straight flight
    assert abs(tracks.rate[0]) < tr.TURN_RATE_MIN and tracks.turn_rates()[0] == 0.0


def test_the_association_does_not_depend_on_the_slot_order() -> None:
    """Five aircraft (three turning, two of them 150 m apart in formation) over 80 samples, their slots shuffled
    at every sample: each keeps its own track, its rate equal bit for bit to that of the unshuffled run and to
    its analytic rate; a host that sorts by distance (the fmpy master) is one such order."""
    rng = np.random.default_rng(7)
    own_v = np.array([0.0, 75.0, 0.0])
    specs = [  # p0, chi0, speed, omega
        ([5000.0, 0.0, 0.0], math.pi, 75.0, math.radians(5.0)),
        ([5000.0, 150.0, 0.0], math.pi, 75.0, math.radians(5.0)),  # in formation with the first
        ([-3000.0, 4000.0, 50.0], 0.3, 90.0, -math.radians(3.0)),
        ([2000.0, -6000.0, -30.0], 1.2, 60.0, 0.0),
        ([-500.0, 9000.0, 0.0], -2.0, 100.0, math.radians(1.5)),
    ]
    times = 0.1 * np.arange(80)
    paths = [circle(times, *s) for s in specs]
    plain, shuffled = tr.TrafficTracks(), tr.TrafficTracks()
    for k, t in enumerate(times):
        rel = np.array([p[k] - own_v * t for p, _ in paths])
        vel = np.array([v[k] for _, v in paths])
        plain = plain.update(float(t), rel, vel, own_v)
        order = rng.permutation(len(specs))
        shuffled = shuffled.update(float(t), rel[order], vel[order], own_v)
        back = np.empty_like(order)
        back[order] = np.arange(len(order))
        assert np.array_equal(shuffled.rate[back], plain.rate), k
        assert np.array_equal(shuffled.has_rate[back], plain.has_rate), k
        assert np.array_equal(shuffled.course_changes()[back], plain.course_changes()), k
    assert plain.rate == pytest.approx([s[3] for s in specs], abs=1e-9)


def test_a_track_restarts_outside_the_gate_after_a_gap_or_when_time_goes_back() -> None:
    """A position jump beyond the gate, a gap longer than MAX_GAP, or an earlier time: a new track (no rate)."""
    own_v = np.zeros(3)
    p, v = circle(np.array([0.0, 0.1, 0.2]), [1000.0, 0.0, 0.0], 0.0, 75.0, math.radians(4.0))
    base = tr.TrafficTracks().update(0.0, p[0][None], v[0][None], own_v).update(0.1, p[1][None], v[1][None], own_v)
    assert base.has_rate[0]
    gate = tr.GATE_MIN + 0.5 * tr.GATE_ACCEL * 0.1**2
    inside = p[2] + np.array([0.0, 0.95 * gate, 0.0])
    outside = p[2] + np.array([0.0, 1.05 * gate, 0.0])
    assert base.update(0.2, inside[None], v[2][None], own_v).has_rate[0]
    assert not base.update(0.2, outside[None], v[2][None], own_v).has_rate[0]
    assert not base.update(0.1 + tr.MAX_GAP + 0.1, p[2][None], v[2][None], own_v).has_rate[0]
    assert not base.update(0.05, p[2][None], v[2][None], own_v).has_rate[0]


def test_the_tracks_state_round_trips_and_a_bad_one_is_named() -> None:
    own_v = np.array([75.0, 0.0, 0.0])
    times = 0.1 * np.arange(12)
    p, v = circle(times, [4000.0, -3000.0, 0.0], 1.0, 75.0, math.radians(5.0))
    a = tr.TrafficTracks()
    for k in range(6):
        a = a.update(float(times[k]), (p[k] - own_v * times[k])[None], v[k][None], own_v)
    b = tr.TrafficTracks()
    b.set_state(a.get_state())
    for k in range(6, 12):
        args = (float(times[k]), (p[k] - own_v * times[k])[None], v[k][None], own_v)
        a, b = a.update(*args), b.update(*args)
        assert a.get_state() == b.get_state()
    good = a.get_state()
    for i, value, text in [
        (0, 9.0, "traffic tracks count = 9.0: allowed the integers 0 .. 8"),
        (2 + 7, 0.5, "traffic track 0 has-rate flag = 0.5: must be 0 or 1"),
        (5, math.inf, "traffic tracks state entry 5 = inf: must be finite"),
    ]:
        bad = list(good)
        bad[i] = value
        with pytest.raises(ValueError, match=text.replace(".", r"\.")):
            tr.TrafficTracks().set_state(bad)
    with pytest.raises(ValueError, match=f"needs {tr.STATE_LEN}"):
        tr.TrafficTracks().set_state(good[:-1])


def _first_violation_sampled(rel_p, v_i, omega, v_own, T=90.0, dt=0.01) -> float:
    """The first time the analytic circle (position and tangent velocity) violates well clear, sampled."""
    t = np.arange(0.0, T + dt / 2, dt)
    chi0 = math.atan2(v_i[1], v_i[0])
    p, v = circle(t, rel_p, chi0, math.hypot(v_i[0], v_i[1]), omega, v_i[2])
    s = p - np.asarray(v_own) * t[:, None]
    viol = wc.well_clear_violation(s, v - np.asarray(v_own))
    return float(t[np.argmax(viol)]) if viol.any() else math.inf


def test_the_turn_projection_is_the_sampled_definition_on_the_circle() -> None:
    """lowc_turning against well_clear_violation sampled every 10 ms on the exact circle (position and tangent
    velocity), the ownship north at 75 m/s, over 60 seeded intruders (within 8 km, 40 to 110 m/s, turning at 1
    to 8 deg/s either way): the same verdict, and the same first time within 0.6 s (measured: 0.35 s at worst;
    over 1 s chords the chord's velocity is the tangent's turned by half a chord of turn, and its path lies
    inside the arc by under 1 m)."""
    v_own = np.array([75.0, 0.0, 0.0])
    rng = np.random.default_rng(3)
    finite = 0
    for k in range(60):
        rel = np.array([rng.uniform(-8000.0, 8000.0), rng.uniform(-8000.0, 8000.0), rng.uniform(-100.0, 100.0)])
        chi, speed = rng.uniform(-math.pi, math.pi), rng.uniform(40.0, 110.0)
        v_i = np.array([speed * math.cos(chi), speed * math.sin(chi), rng.uniform(-3.0, 3.0)])
        omega = math.radians(rng.choice([-1.0, 1.0]) * rng.uniform(1.0, 8.0))
        got = float(lowc_turning(rel[None], v_i[None], np.array([omega]), v_own, BandSettings())[0])
        want = _first_violation_sampled(rel, v_i, omega, v_own)
        assert math.isinf(got) == math.isinf(want), (k, got, want)
        if math.isfinite(want):
            assert abs(got - want) <= 0.6, (k, got, want)
            finite += want > 5.0  # lost during the turn, not at the start
    assert finite >= 5, finite


def test_a_tiny_turn_rate_projects_the_straight_line() -> None:
    """1e-7 rad/s over 90 s bends the path by millimetres: the straight line's time (lowc_window)."""
    from fmu_src.mpc.bands import lowc_window

    rel, vi, vo = np.array([4500.0, -4500.0, 0.0]), np.array([0.0, 75.0, 0.0]), np.array([75.0, 0.0, 0.0])
    lo, hi = lowc_window(rel, vi - vo, 90.0)
    got = float(lowc_turning(rel[None], vi[None], np.array([1e-7]), vo)[0])
    assert float(lo) <= float(hi) and got == pytest.approx(float(lo), abs=1e-3)


# --- the stand-on rule (resolve, step 3) ------------------------------------------------------------------

PERF = performance_from_limits(controller_config({}).limits, 75.0, G)
SETTINGS = ResolutionSettings()


def _stand_on(p_i, v_i, rate: float = 0.0, change: float = 0.0):
    """Ownship north at 75 m/s from the origin; one intruder; the resolution of a fresh state."""
    res, _ = resolve(
        0.0,
        np.array([0.0, 0.0, -1000.0]),
        np.array([75.0, 0.0, 0.0]),
        np.array([p_i]) + [0.0, 0.0, -1000.0],
        np.array([v_i]),
        PERF,
        SETTINGS,
        ResolutionState(),
        turn_rate_intr=np.array([rate]),
        course_change_intr=np.array([change]),
    )
    return res


def test_the_stand_on_aircraft_judges_the_others_manoeuvre() -> None:
    """A 90 deg crossing from our left (we stand on), the intruder's straight line losing well clear in 2 to 10 s:

    * flying straight and never turned: it has not given way, we act (the non-cooperative case);
    * its line passing 900 m behind us and turning right at 5 deg/s, toward our tail: its turn keeps well
      clear, we hold;
    * its line passing 900 m ahead of us, turning right at 5 deg/s: its turn still crosses our nose within
      10 s, we act;
    * turned by 20 deg and now straight, its line passing 900 m behind us: it gives way, we hold;
    * the same course change with its line passing ahead of us, or 100 m behind (a miss of 71 m, inside the
      NMAC radius): we act.
    """
    v_i = np.array([0.0, 75.0, 0.0])  # flying east, from our left (west)

    def placed(t_cross: float, miss_along: float) -> list[float]:
        """Where the intruder is so that it crosses our track ``t_cross`` s from now, ``miss_along`` m from us
        then (negative: behind us)."""
        return [75.0 * t_cross + miss_along, -75.0 * t_cross, 0.0]

    behind, ahead, close = placed(50.0, -900.0), placed(40.0, 900.0), placed(46.0, -100.0)
    for p in (behind, ahead, close):
        straight = _stand_on(p, v_i)
        assert straight.conflict and straight.encounter_class == 3 and straight.ownship_role == 1
        assert 2.0 < straight.time_to_lowc <= SETTINGS.stand_on_time
        assert straight.kind != ResolutionKind.NONE and not straight.standing_on  # not given way: act
    right = math.radians(5.0)
    assert _stand_on(behind, v_i, rate=right).standing_on
    assert not _stand_on(ahead, v_i, rate=right).standing_on
    turned = math.radians(20.0)
    assert turned >= GAVE_WAY_COURSE_CHANGE
    assert _stand_on(behind, v_i, change=turned).standing_on
    assert _stand_on(behind, v_i, change=-turned).standing_on  # the direction it came from does not matter
    assert not _stand_on(ahead, v_i, change=turned).standing_on
    assert not _stand_on(close, v_i, change=turned).standing_on
    assert not _stand_on(behind, v_i, change=0.9 * GAVE_WAY_COURSE_CHANGE).standing_on  # too little to count
