"""DO-365 well-clear geometry (fmu_src/mpc/well_clear.py) against hand geometry and brute-force sampling."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fmu_src.mpc import well_clear as wc

D = 1219.2  # DMOD = HMD* = 4000 ft, m
V = 75.0


def _pair(p_own, v_own, p_intr, v_intr):
    """Relative state of the intruder: ``(p_i - p_o, v_i - v_o)``."""
    return np.subtract(p_intr, p_own, dtype=float), np.subtract(v_intr, v_own, dtype=float)


def test_the_default_volumes_are_the_standard_numbers_in_feet() -> None:
    vol = wc.WellClearVolume()
    assert (vol.dmod, vol.hmd, vol.tau_mod, vol.t_coa) == (pytest.approx(1219.2), pytest.approx(1219.2), 35.0, 0.0)
    assert vol.z_thr == pytest.approx(137.16)  # 450 ft
    assert (wc.NMAC.horizontal, wc.NMAC.vertical) == (pytest.approx(152.4), pytest.approx(30.48))
    with pytest.raises(ValueError, match="tau_mod"):
        wc.WellClearVolume(tau_mod=-1.0)
    with pytest.raises(ValueError, match="dmod"):
        wc.WellClearVolume(dmod=math.nan)


def test_head_on_at_9_km_closing_at_150_m_s() -> None:
    s, v = _pair([0, 0, -1000], [V, 0, 0], [9000, 0, -1000], [-V, 0, 0])
    assert wc.horizontal_range(s) == 9000.0
    assert wc.horizontal_range_rate(s, v) == -150.0
    assert wc.time_to_horizontal_cpa(s, v) == pytest.approx(60.0)
    assert wc.horizontal_miss_distance(s, v) == pytest.approx(0.0, abs=1e-9)
    # (D^2 - r^2) / (r r_dot) with r = 9000, r_dot = -150.
    assert wc.modified_tau(s, v) == pytest.approx((9000.0**2 - D**2) / (9000.0 * 150.0))
    assert wc.modified_tau(s, v) == pytest.approx(58.899, abs=1e-3)
    assert not wc.horizontal_violation(s, v)  # tau_mod 58.9 s > 35 s
    # 3 km apart: tau_mod = (9e6 - D^2) / 450e3 = 16.7 s <= 35 s, HMD 0: violation.
    s3 = np.array([3000.0, 0.0, 0.0])
    assert wc.modified_tau(s3, v) == pytest.approx((9e6 - D**2) / 450e3)
    assert wc.horizontal_violation(s3, v) and wc.well_clear_violation(s3, v)


def test_crossing_at_right_angles() -> None:
    # We fly north; the intruder flies west from 4500 m north, 4500 m east: both reach the origin... at 60 s.
    s, v = _pair([0, 0, 0], [V, 0, 0], [4500, 4500, 0], [0, -V, 0])
    assert wc.horizontal_range(s) == pytest.approx(4500.0 * math.sqrt(2.0))
    assert wc.horizontal_range_rate(s, v) == pytest.approx(-V * math.sqrt(2.0))  # closing along the diagonal
    assert wc.time_to_horizontal_cpa(s, v) == pytest.approx(60.0)
    assert wc.horizontal_miss_distance(s, v) == pytest.approx(0.0, abs=1e-9)
    # 600 m further east: the relative track runs at 45 deg, so it misses by 600 sin 45 deg = 424.26 m,
    # (4500 + 5100) / 150 = 64 s from now.
    s, v = _pair([0, 0, 0], [V, 0, 0], [4500, 5100, 0], [0, -V, 0])
    assert wc.time_to_horizontal_cpa(s, v) == pytest.approx(64.0)
    assert wc.horizontal_miss_distance(s, v) == pytest.approx(600.0 / math.sqrt(2.0))


def test_diverging_outside_and_inside_dmod() -> None:
    s, v = np.array([1000.0, 2000.0, 0.0]), np.array([10.0, 5.0, 0.0])
    r = math.hypot(1000.0, 2000.0)
    assert wc.horizontal_range_rate(s, v) == pytest.approx((1000.0 * 10.0 + 2000.0 * 5.0) / r)
    assert wc.time_to_horizontal_cpa(s, v) == 0.0
    assert wc.horizontal_miss_distance(s, v) == pytest.approx(r)
    assert wc.modified_tau(s, v) == math.inf and not wc.horizontal_violation(s, v)
    # Inside DMOD (1000 m < 1219.2 m), diverging: tau_mod is 0 and the range alone violates.
    s = np.array([1000.0, 0.0, 0.0])
    assert wc.modified_tau(s, v) == 0.0 and wc.horizontal_violation(s, v)
    # Constant range (parallel, same velocity): no approach, tau_mod infinite outside DMOD.
    s, v = np.array([0.0, 2000.0, 0.0]), np.zeros(3)
    assert wc.horizontal_range_rate(s, v) == 0.0 and wc.modified_tau(s, v) == math.inf
    assert wc.time_to_horizontal_cpa(s, v) == 0.0 and wc.horizontal_miss_distance(s, v) == 2000.0
    # Zero range: the rate is undefined and reported as 0.
    assert wc.horizontal_range_rate(np.zeros(3), np.array([5.0, 0.0, 0.0])) == 0.0


def test_a_close_approach_with_a_large_miss_is_no_violation() -> None:
    # Closing fast, tau_mod well below 35 s, but the projected miss (2000 m) is beyond HMD*.
    s, v = np.array([3000.0, 2000.0, 0.0]), np.array([-150.0, 0.0, 0.0])
    assert wc.modified_tau(s, v) < 35.0
    assert wc.horizontal_miss_distance(s, v) == pytest.approx(2000.0)
    assert not wc.horizontal_violation(s, v)
    assert wc.horizontal_violation(s, v, wc.WellClearVolume(hmd=2000.0))


def test_vertical_separation_and_time_to_co_altitude() -> None:
    # The intruder 200 m above (NED: z smaller) and descending towards us at 10 m/s relative: 20 s.
    s, v = np.array([0.0, 0.0, -200.0]), np.array([0.0, 0.0, 10.0])
    assert wc.vertical_separation(s) == 200.0
    assert wc.time_to_co_altitude(s, v) == pytest.approx(20.0)
    assert not wc.vertical_violation(s, v)  # 200 m > 450 ft, and TCOA = 0 for the DAA well clear
    assert wc.vertical_violation(s, v, wc.WellClearVolume(t_coa=25.0))
    assert not wc.vertical_violation(s, v, wc.WellClearVolume(t_coa=15.0))
    # Diverging and level: never co-altitude.
    assert wc.time_to_co_altitude(s, -v) == math.inf and wc.time_to_co_altitude(s, np.zeros(3)) == math.inf
    # Co-altitude now.
    assert wc.time_to_co_altitude(np.zeros(3), v) == 0.0 and wc.vertical_violation(np.zeros(3), v)
    # On the threshold: 450 ft exactly is inside (<=), 1 cm more is not.
    assert wc.vertical_violation(np.array([0.0, 0.0, 137.16]), np.zeros(3))
    assert not wc.vertical_violation(np.array([0.0, 0.0, 137.17]), np.zeros(3))
    # Horizontally inside DMOD but 200 m apart vertically: well clear.
    s_h = np.array([500.0, 0.0, -200.0])
    assert wc.horizontal_violation(s_h, v) and not wc.well_clear_violation(s_h, v)


def test_nmac_volume() -> None:
    s = np.array([[152.3, 0.0, 30.0], [152.4, 0.0, 0.0], [0.0, 0.0, 30.48], [100.0, 100.0, -10.0], [0.0, 0.0, 0.0]])
    assert wc.NMAC.violated(s).tolist() == [True, False, False, True, True]


def test_roles_can_be_swapped_and_arrays_broadcast() -> None:
    rng = np.random.default_rng(4)
    s = rng.uniform(-5000.0, 5000.0, (200, 3))
    v = rng.uniform(-150.0, 150.0, (200, 3))
    for f in (wc.horizontal_range_rate, wc.modified_tau, wc.time_to_horizontal_cpa, wc.horizontal_miss_distance):
        np.testing.assert_allclose(f(s, v), f(-s, -v), rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(wc.well_clear_violation(s, v), wc.well_clear_violation(-s, -v))
    np.testing.assert_allclose(wc.time_to_co_altitude(s, v), wc.time_to_co_altitude(-s, -v))
    one = wc.horizontal_miss_distance(s, v[0])  # one relative velocity against many positions
    assert one.shape == (200,)
    np.testing.assert_allclose(one, [wc.horizontal_miss_distance(x, v[0]) for x in s])


def test_cpa_and_miss_distance_against_brute_force_sampling() -> None:
    """The closest point of the straight-line relative track on a 1 ms grid over [0, 400 s]."""
    rng = np.random.default_rng(11)
    dt = 1e-3
    t = np.arange(0.0, 400.0 + dt / 2, dt)
    for _ in range(40):
        p_o, p_i = rng.uniform(-6000.0, 6000.0, (2, 3))
        v_o, v_i = rng.uniform(-80.0, 80.0, (2, 3))
        s, v = p_i - p_o, v_i - v_o
        d = np.hypot(s[0] + t * v[0], s[1] + t * v[1])
        k = int(np.argmin(d))
        hmd, t_cpa = wc.horizontal_miss_distance(s, v), wc.time_to_horizontal_cpa(s, v)
        speed = math.hypot(v[0], v[1])
        if t_cpa < t[-1]:
            # d^2 is a parabola about t_cpa: the grid's minimum is at the nearest grid point.
            assert hmd <= d[k] + 1e-9
            assert d[k] <= math.hypot(hmd, speed * dt / 2.0) + 1e-9
            assert abs(t[k] - t_cpa) <= dt / 2.0 + 1e-9
        # The range rate is the derivative of the sampled range.
        r_dot = (d[1] - d[0]) / dt
        assert wc.horizontal_range_rate(s, v) == pytest.approx(r_dot, abs=speed**2 * dt / max(d[0], 1.0) + 1e-6)


def test_modified_tau_from_the_sampled_range_and_its_rate() -> None:
    """tau_mod from its definition with r and r_dot measured on the sampled straight-line range."""
    rng = np.random.default_rng(5)
    h = 1e-4
    for _ in range(40):
        s = rng.uniform(-8000.0, 8000.0, 3)
        v = rng.uniform(-150.0, 150.0, 3)
        r0, r_plus, r_minus = (math.hypot(s[0] + t * v[0], s[1] + t * v[1]) for t in (0.0, h, -h))
        r_dot = (r_plus - r_minus) / (2.0 * h)
        tau = wc.modified_tau(s, v)
        if r0 <= D:
            assert tau == 0.0
        elif r_dot >= 0.0:
            assert tau == math.inf
        else:
            assert tau == pytest.approx((D**2 - r0**2) / (r0 * r_dot), rel=1e-6)


def test_head_on_violation_interval_by_hand() -> None:
    """Head-on at 150 m/s closure, co-altitude, zero miss: tau_mod <= 35 s from the range that solves
    r^2 - 35 * 150 r - D^2 = 0 (5519.3 m, 36.80 s before CPA) until the range exceeds DMOD again
    (8.13 s after CPA), sampled every 0.01 s."""
    t = np.arange(0.0, 120.0, 0.01)
    p_o = np.column_stack([V * t, 0 * t, 0 * t])
    p_i = np.column_stack([9000.0 - V * t, 0 * t, 0 * t])
    v = np.tile([-150.0, 0.0, 0.0], (len(t), 1))
    viol = wc.well_clear_violation(p_i - p_o, v)
    c = 35.0 * 150.0
    r_in = (c + math.sqrt(c * c + 4.0 * D * D)) / 2.0
    assert r_in == pytest.approx(5519.3, abs=0.1)
    t_in, t_out = 60.0 - r_in / 150.0, 60.0 + D / 150.0
    on = t[viol]
    assert on[0] == pytest.approx(t_in, abs=0.01) and on[-1] == pytest.approx(t_out, abs=0.01)
    assert np.all(viol[(t > t_in + 0.01) & (t < t_out - 0.01)])
