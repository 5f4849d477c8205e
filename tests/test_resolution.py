"""The resolution layer (fmu_src/mpc/bands.py, fmu_src/mpc/resolution.py) against independent answers:
the straight-line windows against the sampled definitions of well_clear.py, a band edge against a
small-step simulation of the same manoeuvre, mirror and air-mass symmetry, the rules of the air, and
the resolutions flown by a kinematic point-mass model written here (bank-limited, with roll-in)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np
import pytest

from fmu_src.fmi.config import controller_config
from fmu_src.mpc import well_clear as wc
from fmu_src.mpc.bands import Band, BandSettings, compute_bands, horizontal_cpa, lowc_window, nmac_window
from fmu_src.mpc.encounter import EncounterClass as C
from fmu_src.mpc.encounter import OwnshipRole as R
from fmu_src.mpc.resolution import (
    ResolutionKind,
    ResolutionLayer,
    ResolutionSettings,
    ResolutionState,
    performance_from_limits,
    resolve,
)

V = 75.0  # m/s
G = 9.80665
BANK_MAX = math.radians(45.0)  # the controller's default bank limit
ALT = 1000.0  # m
VS_MAX = V * math.sin(0.0873)  # the controller's default climb angle, m/s
# The controller's default limits (whatever else they hold), with a 5 % speed band around V.
LIMITS = dataclasses.replace(
    controller_config({}).limits, speed_min=0.95 * V, speed_max=1.05 * V, bank_max=BANK_MAX, climb_angle_max=0.0873
)
PERF = performance_from_limits(LIMITS, V, G)
D = wc.DO365_WELL_CLEAR.dmod


def _e(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([math.cos(a), math.sin(a), 0.0])


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def _encounter(chi_i: float, v_i: float, t_cpa: float = 60.0, miss=(0.0, 0.0, 0.0), vz_i: float = 0.0):
    """Ownship at (0, 0, -ALT) flying north at V; the intruder on track ``chi_i`` (deg) at ``v_i`` placed
    so that the straight lines meet at ``t_cpa`` s, offset there by ``miss`` (north, east, down) m."""
    p_o, v_o = np.array([0.0, 0.0, -ALT]), V * _e(0.0)
    vi = v_i * _e(chi_i) + np.array([0.0, 0.0, vz_i])
    p_i = p_o + (v_o - vi) * t_cpa + np.asarray(miss, float)
    return p_o, v_o, p_i, vi


# --- an independent kinematic point-mass model ---------------------------------------------------------
@dataclass
class Fleet:
    """Aircraft of S scenarios with A aircraft each, flown together (arrays (S, A, ...))."""

    p: np.ndarray  # (S, A, 3) NED, m
    psi: np.ndarray  # (S, A) heading, rad
    va: np.ndarray  # (S, A) airspeed, m/s
    vz: np.ndarray  # (S, A) NED vertical speed, m/s
    track_m: np.ndarray  # (S, A) mission ground track, rad
    z_m: np.ndarray  # (S, A) mission NED z, m
    avoids: np.ndarray  # (S, A) runs the resolution layer
    wind: np.ndarray = field(default_factory=lambda: np.zeros(3))  # NED, m/s
    phi: np.ndarray | None = None  # (S, A) bank, rad

    def velocity(self) -> np.ndarray:
        v = np.empty(self.p.shape)
        v[..., 0] = self.va * np.cos(self.psi) + self.wind[0]
        v[..., 1] = self.va * np.sin(self.psi) + self.wind[1]
        v[..., 2] = self.vz
        return v


def heading_for_track(chi: np.ndarray, va: np.ndarray, wind: np.ndarray) -> np.ndarray:
    """The heading whose air velocity plus the wind points along ``chi`` (the wind triangle)."""
    cross = -wind[0] * np.sin(chi) + wind[1] * np.cos(chi)
    return chi - np.arcsin(np.clip(cross / va, -1.0, 1.0))


def fly(
    fleet: Fleet,
    t_end: float,
    settings: ResolutionSettings | None = None,
    dt: float = 0.1,
    period: float = 2.0,
    bank_max: float = BANK_MAX,
    ref_bank: float = 0.75 * BANK_MAX,
    roll_rate: float = math.radians(30.0),
    record: bool = False,
    noise: tuple[float, float, int] | None = None,
):
    """Fly the fleet for ``t_end`` s; every ``period`` s each avoiding aircraft asks its layer for a
    reference (the others of its scenario are its intruders) and then tracks it as the controller
    does: a heading reference that turns at the rate of the guidance's reference turns (``ref_bank``),
    tracked by a heading loop that banks at most ``bank_max`` with the roll rate limited; first-order
    vertical and speed loops with limited accelerations.

    Returns per pair (S, A, A): well clear lost, NMAC, seconds inside the well-clear volume; per aircraft
    the largest track and altitude deviation from the mission and the airspeed range; and, if asked,
    the trajectories (K, S, A, 3), the resolutions (per step, a dict (s, a) -> Resolution) and the
    inputs of every layer call (``((s, a), args of ResolutionLayer.step)``).
    ``noise = (sigma_p, sigma_v, seed)`` adds Gaussian errors (m, m/s, horizontal) to the intruders'
    states the layers are told.
    """
    rng = None if noise is None else np.random.default_rng(noise[2])
    S, A = fleet.psi.shape
    fleet.phi = np.zeros((S, A)) if fleet.phi is None else fleet.phi
    layers = {(s, a): ResolutionLayer(PERF, settings) for s in range(S) for a in range(A) if fleet.avoids[s, a]}
    chi_ref = fleet.track_m.copy()
    psi_ref = fleet.psi.copy()
    psi_ref_prev = psi_ref.copy()
    vz_ref = fleet.vz.copy()  # the intruders hold their vertical speeds
    va_ref = fleet.va.copy()
    va_cmd = fleet.va.copy()
    lost = np.zeros((S, A, A), bool)
    nmac = np.zeros((S, A, A), bool)
    inside = np.zeros((S, A, A))
    dev_track = np.zeros((S, A))
    dev_alt = np.zeros((S, A))
    va_lo, va_hi = fleet.va.copy(), fleet.va.copy()
    done = np.zeros(S, bool)
    clear = ~fleet.avoids.copy()  # the last answer of each layer was clear of conflict
    traj, resolutions, inputs = [], [], []
    n_steps = int(round(t_end / dt))
    every = int(round(period / dt))
    eye = np.eye(A, dtype=bool)[None]
    for k in range(n_steps):
        t = k * dt
        v = fleet.velocity()
        if k % every == 0:
            step_res = {}
            for (s, a), layer in layers.items():
                # The mission: its track, back to its altitude at most at the climb rate, its airspeed.
                vz_m = float(np.clip(0.1 * (fleet.z_m[s, a] - fleet.p[s, a, 2]), -VS_MAX, VS_MAX))
                if done[s]:
                    chi_ref[s, a], vz_ref[s, a], va_ref[s, a] = fleet.track_m[s, a], vz_m, va_cmd[s, a]
                    continue
                others = [b for b in range(A) if b != a]
                chi, w = fleet.track_m[s, a], fleet.wind
                cross, along = -w[0] * math.sin(chi) + w[1] * math.cos(chi), w[0] * math.cos(chi) + w[1] * math.sin(chi)
                gs_m = along + math.sqrt(va_cmd[s, a] ** 2 - cross**2)
                intr_p, intr_v = fleet.p[s, others], v[s, others]
                if rng is not None:
                    horizontal = np.array([1.0, 1.0, 0.0])
                    intr_p = intr_p + rng.normal(0.0, noise[0], intr_p.shape) * horizontal
                    intr_v = intr_v + rng.normal(0.0, noise[1], intr_v.shape) * horizontal
                args = (
                    t,
                    fleet.p[s, a].copy(),
                    v[s, a].copy(),
                    intr_p,
                    intr_v,
                    fleet.wind,
                    fleet.track_m[s, a],
                    vz_m,
                    gs_m,
                )
                res = layer.step(*args)
                if record:
                    inputs.append(((s, a), args))
                chi_ref[s, a], vz_ref[s, a], va_ref[s, a] = res.track_ref, res.vz_ref, res.airspeed_ref
                clear[s, a] = res.clear_of_conflict
                step_res[(s, a)] = res
            resolutions.append(step_res)
        # The heading reference moves to the heading that flies the reference track at the rate of the
        # guidance's reference turns; the heading loop tracks it, bank-limited and roll-rate limited.
        psi_goal = heading_for_track(chi_ref, fleet.va, fleet.wind)
        r_ref = G * math.tan(ref_bank) / fleet.va * dt
        psi_ref = psi_ref + np.clip(_wrap(psi_goal - psi_ref), -r_ref, r_ref)
        r_max = G * math.tan(bank_max) / fleet.va
        r_cmd = np.clip(0.5 * _wrap(psi_ref - fleet.psi) + (psi_ref - psi_ref_prev) / dt, -r_max, r_max)
        psi_ref_prev = psi_ref.copy()
        phi_cmd = np.arctan(r_cmd * fleet.va / G)
        fleet.phi = fleet.phi + np.clip(phi_cmd - fleet.phi, -roll_rate * dt, roll_rate * dt)
        fleet.psi = fleet.psi + G * np.tan(fleet.phi) / fleet.va * dt
        fleet.vz = fleet.vz + np.clip(0.5 * (vz_ref - fleet.vz), -1.0, 1.0) * dt
        fleet.va = fleet.va + np.clip(0.5 * (va_ref - fleet.va), -1.0, 1.0) * dt
        fleet.p = fleet.p + fleet.velocity() * dt
        v = fleet.velocity()
        s_rel = fleet.p[:, None, :, :] - fleet.p[:, :, None, :]  # (S, A, A, 3): b relative to a
        v_rel = v[:, None, :, :] - v[:, :, None, :]
        viol = wc.well_clear_violation(s_rel, v_rel) & ~eye
        lost |= viol
        inside += viol * dt
        nmac |= wc.NMAC.violated(s_rel) & ~eye
        track = np.arctan2(v[..., 1], v[..., 0])
        dev_track = np.maximum(dev_track, np.abs(_wrap(track - fleet.track_m)))
        dev_alt = np.maximum(dev_alt, np.abs(fleet.p[..., 2] - fleet.z_m))
        va_lo, va_hi = np.minimum(va_lo, fleet.va), np.maximum(va_hi, fleet.va)
        if record:
            traj.append(fleet.p.copy())
        # A scenario is over when every pair diverges beyond DMOD and every layer is clear of conflict
        # (the mission then holds well clear over the layer's look-ahead, longer than what is left).
        r = np.hypot(s_rel[..., 0], s_rel[..., 1])
        diverging = (s_rel[..., 0] * v_rel[..., 0] + s_rel[..., 1] * v_rel[..., 1]) > 0.0
        done |= ((diverging & (r > 1.2 * D)) | eye).all(axis=(1, 2)) & clear.all(axis=1)
    out = {
        "lost": lost,
        "nmac": nmac,
        "inside": inside,
        "dev_track": dev_track,
        "dev_alt": dev_alt,
        "va_range": (va_lo, va_hi),
    }
    if record:
        out["traj"] = np.array(traj)
        out["resolutions"] = resolutions
        out["inputs"] = inputs
    return out


def _pair_fleet(p_o, v_o, p_i, v_i, wind=None, intruder_avoids=False) -> Fleet:
    """One scenario: the ownship (index 0, avoiding) and the intruder (index 1), each on its own mission."""
    wind = np.zeros(3) if wind is None else np.asarray(wind, float)
    p = np.array([[p_o, p_i]], float)
    v = np.array([[v_o, v_i]], float)
    air = v - wind
    return Fleet(
        p=p,
        psi=np.arctan2(air[..., 1], air[..., 0]),
        va=np.hypot(air[..., 0], air[..., 1]),
        vz=v[..., 2].copy(),
        track_m=np.arctan2(v[..., 1], v[..., 0]),
        z_m=p[..., 2].copy(),
        avoids=np.array([[True, intruder_avoids]]),
        wind=np.asarray(wind, float),
    )


# --- straight lines ----------------------------------------------------------------------------------
def _random_lines(rng, n):
    s = np.column_stack([rng.uniform(-6000, 6000, (n, 2)), rng.uniform(-250, 250, n)])
    v = np.column_stack([rng.uniform(-150, 150, (n, 2)), rng.uniform(-10, 10, n)])
    v[::5, 2] = 0.0  # level pairs
    s[::7, 2] = rng.uniform(-100, 100, len(s[::7]))  # inside the altitude band
    v[3::11, :2] = 0.0  # no relative horizontal motion
    k = np.arange(2, n, 4)  # near collision courses: through the NMAC cylinder or close by
    miss = np.column_stack([rng.uniform(-250, 250, (len(k), 2)), rng.uniform(-50, 50, len(k))])
    s[k] = -v[k] * rng.uniform(5, 80, len(k))[:, None] + miss
    return s, v


def test_the_windows_are_the_sampled_definitions_of_well_clear_and_nmac() -> None:
    """First and last time of loss of well clear and of NMAC on straight lines against well_clear.py
    sampled every 5 ms (the windows are single intervals: the sampled set is checked to be one)."""
    rng = np.random.default_rng(365)
    s, v = _random_lines(rng, 300)
    T, dt = 90.0, 0.005
    t = np.arange(0.0, T + dt / 2, dt)
    lo, hi = lowc_window(s, v, T)
    n_lo, n_hi = nmac_window(s, v, T)
    n_lost = n_nmac = 0
    nm = wc.NMAC
    for k in range(len(s)):
        pts = s[k] + t[:, None] * v[k]
        for (a, b), inside in (
            ((lo[k], hi[k]), wc.well_clear_violation(pts, np.broadcast_to(v[k], pts.shape))),
            ((n_lo[k], n_hi[k]), (wc.horizontal_range(pts) <= nm.horizontal) & (np.abs(pts[:, 2]) <= nm.vertical)),
        ):
            idx = np.flatnonzero(inside)
            if idx.size:
                assert np.all(np.diff(idx) == 1), "the violation is one interval"
                assert a == pytest.approx(t[idx[0]], abs=dt) and b == pytest.approx(t[idx[-1]], abs=dt)
            else:
                assert not b - a > dt
        n_lost += bool(lo[k] <= hi[k])
        n_nmac += bool(n_lo[k] <= n_hi[k])
    assert n_lost > 25 and n_nmac > 3 and n_lost < len(s) - 25  # both outcomes occur in the set


def test_the_cpa_is_the_analytic_straight_line_solution() -> None:
    # Head-on, 9 km apart, 300 m lateral offset: CPA after 9000 / 150 = 60 s, at 300 m.
    t, q = horizontal_cpa(np.array([9000.0, 300.0, 0.0]), np.array([-150.0, 0.0, 0.0]))
    assert t == pytest.approx(60.0) and np.hypot(*q) == pytest.approx(300.0)
    # A 90 degree crossing: relative velocity (-75, -75); the closest point by hand.
    s0, v0 = np.array([4000.0, 5000.0, 0.0]), np.array([-75.0, -75.0, 0.0])
    t, q = horizontal_cpa(s0, v0)
    assert t == pytest.approx((4000.0 * 75 + 5000.0 * 75) / (2 * 75.0**2))
    assert np.hypot(*q) == pytest.approx(1000.0 / math.sqrt(2.0))
    # Random lines against a brute-force minimum over 1 ms samples, within the duration.
    rng = np.random.default_rng(7)
    s, v = _random_lines(rng, 60)
    tt = np.arange(0.0, 120.0, 0.001)
    t_cpa, q = horizontal_cpa(s, v, 120.0)
    for k in range(len(s)):
        r = np.hypot(s[k, 0] + tt * v[k, 0], s[k, 1] + tt * v[k, 1])
        assert np.hypot(*q[k]) == pytest.approx(r.min(), abs=1e-3)
        if np.hypot(*v[k, :2]) > 0:
            assert t_cpa[k] == pytest.approx(tt[np.argmin(r)], abs=2e-3)
    # The well-clear module's own CPA agrees where it looks ahead (t >= 0).
    assert np.allclose(horizontal_cpa(s, v)[0], wc.time_to_horizontal_cpa(s, v))


# --- band edges against a small-step simulation of the same manoeuvre ------------------------------------
def _brute_turn_loses_well_clear(p_o, v_o, p_i, v_i, wind, chi_target, perf, T=90.0, dt=0.01) -> np.ndarray:
    """Whether turning to the ground tracks ``chi_target`` (array) loses well clear within ``T``: the
    heading integrated in ``dt`` steps at the turn rate after the latency, the wind added; vectorised
    over the targets, sampled at every step."""
    chi_target = np.atleast_1d(chi_target)
    air = v_o[:2] - wind[:2]
    va, psi0 = math.hypot(*air), math.atan2(air[1], air[0])
    omega = perf.g * math.tan(perf.bank) / va
    psi_t = heading_for_track(chi_target, np.full(chi_target.shape, va), wind)
    dpsi = _wrap(psi_t - psi0)
    t = np.arange(1, int(round(T / dt)) + 1) * dt
    turned = np.clip((t[None, :] - perf.latency) * omega, 0.0, np.abs(dpsi)[:, None])  # (n, K)
    psi = psi0 + np.sign(dpsi)[:, None] * turned
    vel = np.stack([va * np.cos(psi) + wind[0], va * np.sin(psi) + wind[1], np.full(psi.shape, v_o[2])], axis=-1)
    pos = p_o + np.cumsum(vel * dt, axis=1)
    rel = p_i + t[None, :, None] * v_i - pos
    return wc.well_clear_violation(rel, v_i - vel).any(axis=1)


@pytest.mark.parametrize("wind", [(0.0, 0.0), (0.0, 20.0), (15.0, -10.0)], ids=["calm", "cross_20", "quartering"])
def test_a_track_band_edge_matches_a_small_step_simulation(wind) -> None:
    w = np.array([*wind, 0.0])
    crab = -math.asin(w[1] / V)
    p_o, v_o = np.array([0.0, 0.0, -ALT]), np.array([w[0] + V * math.cos(crab), 0.0, 0.0])  # on track 0 at airspeed V
    p_i, v_i = np.array([9000.0, 300.0, -ALT]), np.array([-V, 0.0, 0.0])
    b = compute_bands(p_o, v_o, p_i[None], v_i[None], PERF, BandSettings(n_tracks=3600), wind_n=w)
    d = _wrap(b.track.values)
    right = np.flatnonzero(b.track.free & (d > 0) & (d < 1.5))
    edge = d[right].min()  # the smallest free right turn, on a 0.1 deg grid
    # Bisect the brute-force edge to 0.01 deg.
    lo, hi = edge - math.radians(2.0), edge + math.radians(2.0)
    assert _brute_turn_loses_well_clear(p_o, v_o, p_i, v_i, w, lo, PERF)[0]
    assert not _brute_turn_loses_well_clear(p_o, v_o, p_i, v_i, w, hi, PERF)[0]
    for _ in range(8):
        grid = np.linspace(lo, hi, 5)
        lost = _brute_turn_loses_well_clear(p_o, v_o, p_i, v_i, w, grid, PERF)
        k = int(np.argmin(lost))  # the first free one
        lo, hi = grid[k - 1], grid[k]
    # The bands' chords of 1 s lie within 0.2 deg of the exact turn (and the grid within 0.1 deg).
    assert math.degrees(edge - hi) == pytest.approx(0.0, abs=0.25)


def test_a_vertical_speed_band_edge_matches_a_small_step_simulation() -> None:
    """Head-on, the intruder 150 m below: the smallest climb rate that stays well clear."""
    p_o, v_o, p_i, v_i = _encounter(180.0, V, 60.0, (0.0, 0.0, 100.0))
    b = compute_bands(p_o, v_o, p_i[None], v_i[None], PERF, BandSettings(vs_step=0.05))
    vz = b.vertical_speed.values
    climbs = np.flatnonzero(b.vertical_speed.free & (vz < 0))
    edge = vz[climbs].max()  # the gentlest free climb (NED: the largest negative vertical speed)
    dt = 0.01
    t = np.arange(1, int(90.0 / dt) + 1) * dt

    def lost(vz_target: float) -> bool:
        ramp = np.clip((t - PERF.latency) * PERF.vertical_accel, 0.0, abs(vz_target))
        vzt = -ramp  # climbing
        pos = p_o + np.cumsum(np.stack([np.full(t.shape, V), np.zeros(t.shape), vzt], axis=-1) * dt, axis=0)
        vel = np.stack([np.full(t.shape, V), np.zeros(t.shape), vzt], axis=-1)
        return bool(wc.well_clear_violation(p_i + t[:, None] * v_i - pos, v_i - vel).any())

    lo, hi = edge + 0.3, edge - 0.3
    assert lost(lo) and not lost(hi)
    for _ in range(12):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if lost(mid) else (lo, mid)
    assert edge == pytest.approx(hi, abs=0.06)


# --- symmetry ---------------------------------------------------------------------------------------
def test_a_mirrored_geometry_gives_mirrored_bands() -> None:
    """East and west exchanged: the track band at +d from the reference is the band at -d, the vertical
    and speed bands are unchanged (a wind mirrors with the rest)."""
    rng = np.random.default_rng(11)
    m = np.diag([1.0, -1.0, 1.0])
    for _ in range(12):
        p_o, v_o, p_i, v_i = _encounter(
            rng.uniform(-180, 180),
            rng.uniform(40, 110),
            rng.uniform(40, 80),
            (*rng.uniform(-900, 900, 2), rng.uniform(-100, 100)),
            rng.uniform(-3, 3),
        )
        wind = np.array([*rng.uniform(-15, 15, 2), 0.0])
        chi = rng.uniform(-0.5, 0.5)
        a = compute_bands(p_o, v_o, p_i[None], v_i[None], PERF, wind_n=wind, track_ref=chi)
        b = compute_bands(m @ p_o, m @ v_o, (m @ p_i)[None], (m @ v_i)[None], PERF, wind_n=m @ wind, track_ref=-chi)
        da, db = _wrap(a.track.values - chi), _wrap(b.track.values + chi)
        n = len(da)
        for i in range(1, n):
            j = int(np.argmin(np.abs(_wrap(db + da[i]))))
            if abs(abs(da[i]) - math.pi) < 1e-6:
                continue  # the half turn has no mirror on the grid
            assert np.isclose(db[j], -da[i])
            assert a.track.free[i] == b.track.free[j]
            assert a.track.t_lowc[i] == pytest.approx(b.track.t_lowc[j], rel=1e-9, abs=1e-9)
        for x, y in ((a.vertical_speed, b.vertical_speed), (a.ground_speed, b.ground_speed)):
            np.testing.assert_array_equal(x.free, y.free)
            np.testing.assert_allclose(x.t_lowc, y.t_lowc, rtol=1e-9)


def test_the_bands_in_a_wind_are_those_of_the_air_mass() -> None:
    """In a uniform wind the relative motion is that of the air mass: the ground-track band edge maps, by
    the wind triangle, to the heading band edge of the same encounter computed in calm air with the
    air-relative velocities (0.1 deg grids)."""
    w = np.array([0.0, 20.0, 0.0])
    p_o, v_o, p_i, v_i = _encounter(180.0, V, 60.0, (0.0, 300.0, 0.0))
    v_o = v_o + w  # both aircraft drift with the air
    v_i = v_i + w
    cfg = BandSettings(n_tracks=3600)
    g = compute_bands(p_o, v_o, p_i[None], v_i[None], PERF, cfg, wind_n=w)
    c = compute_bands(p_o, v_o - w, p_i[None], (v_i - w)[None], PERF, cfg)
    chi0 = math.atan2(v_o[1], v_o[0])
    dg = _wrap(g.track.values - chi0)
    right = g.track.free & (dg > 0) & (dg < 1.5)
    edge_track = g.track.values[right][np.argmin(dg[right])]
    edge_heading = heading_for_track(np.array([edge_track]), np.array([V]), w)[0]
    dc = _wrap(c.track.values)
    sel = c.track.free & (dc > 0) & (dc < 1.5)
    assert math.degrees(_wrap(edge_heading - dc[sel].min())) == pytest.approx(0.0, abs=0.25)
    # The two headings the bands start from are the same air heading.
    assert heading_for_track(np.array([chi0]), np.array([V]), w)[0] == pytest.approx(0.0, abs=1e-12)


# --- the rules of the air, one geometry each --------------------------------------------------------------
def _first(p_o, v_o, p_i, v_i, **kw):
    res, _ = resolve(0.0, p_o, v_o, p_i[None], v_i[None], PERF, ResolutionSettings(), ResolutionState(), **kw)
    return res


def _side(traj_own: np.ndarray, traj_intr: np.ndarray) -> float:
    """Where the intruder passes, seen from the ownship at the closest approach: > 0 on the right."""
    rel = traj_intr - traj_own
    k = int(np.argmin(np.hypot(rel[:, 0], rel[:, 1])))
    v = traj_own[k + 1] - traj_own[k - 1]
    return float(v[0] * rel[k, 1] - v[1] * rel[k, 0])


def test_head_on_turns_right_and_keeps_well_clear() -> None:
    g = _encounter(180.0, V)
    res = _first(*g)
    assert (res.kind, res.side) == (ResolutionKind.HEADING, 1)
    assert (res.encounter_class, res.ownship_role) == (C.HEAD_ON, R.TURN_RIGHT)
    assert 0.0 < _wrap(res.track_ref) < math.radians(45.0)
    assert res.conflict and not res.clear_of_conflict and res.time_to_lowc == pytest.approx(23.2, abs=0.5)
    out = fly(_pair_fleet(*g), 100.0, record=True)
    assert not out["lost"][0, 0, 1]
    assert _side(out["traj"][:, 0, 0], out["traj"][:, 0, 1]) < 0.0  # the intruder passes on our left


def test_two_cooperating_aircraft_head_on_both_turn_right() -> None:
    out = fly(_pair_fleet(*_encounter(180.0, V), intruder_avoids=True), 100.0, record=True)
    assert not out["lost"].any()
    for a in (0, 1):
        sides = {r[(0, a)].side for r in out["resolutions"] if (0, a) in r and r[(0, a)].kind == ResolutionKind.HEADING}
        assert sides == {1}
    assert _side(out["traj"][:, 0, 0], out["traj"][:, 0, 1]) < 0.0  # each passes the other on its left


def test_head_on_with_a_lateral_offset_to_the_left_still_turns_right() -> None:
    """The intruder 300 m to our left: turning left would be shorter; the rule says right."""
    res = _first(*_encounter(180.0, V, miss=(0.0, -300.0, 0.0)))
    assert (res.kind, res.side, res.encounter_class) == (ResolutionKind.HEADING, 1, C.HEAD_ON)


@pytest.mark.parametrize("chi_i, side", [(270.0, 1), (225.0, 1), (300.0, -1)])
def test_crossing_from_the_right_gives_way_and_passes_behind(chi_i: float, side: int) -> None:
    """On track 300 the intruder comes from 60 deg right of our nose: every right turn meets it, and
    the way behind it is to the left."""
    g = _encounter(chi_i, V)
    res = _first(*g)
    assert (res.encounter_class, res.ownship_role) == (C.CONVERGING_RIGHT, R.GIVE_WAY)
    assert (res.kind, res.side) == (ResolutionKind.HEADING, side)
    out = fly(_pair_fleet(*g), 100.0, record=True)
    assert not out["lost"][0, 0, 1]
    own, intr = out["traj"][:, 0, 0], out["traj"][:, 0, 1]
    # Where we cross the intruder's track line, it has passed already: we cross behind it.
    u = g[3][:2] / np.hypot(*g[3][:2])
    lateral = (own[:, 0] - intr[0, 0]) * -u[1] + (own[:, 1] - intr[0, 1]) * u[0]
    crossings = np.flatnonzero(np.sign(lateral[1:]) != np.sign(lateral[:-1]))
    for k in crossings:
        assert (own[k, :2] - intr[k, :2]) @ u < 0.0, "crossed its track ahead of it"


def test_crossing_from_the_left_stands_on_and_acts_only_when_the_other_does_not_give_way() -> None:
    g = _encounter(90.0, V)
    res = _first(*g)
    assert (res.encounter_class, res.ownship_role) == (C.CONVERGING_LEFT, R.STAND_ON)
    assert res.conflict and res.standing_on and res.kind == ResolutionKind.NONE and res.track_ref == 0.0
    # A non-manoeuvring intruder: we hold until the time to loss of well clear is the stand-on time.
    out = fly(_pair_fleet(*g), 100.0, record=True)
    answers = [r[(0, 0)] for r in out["resolutions"] if (0, 0) in r]
    acted = [(k, r) for k, r in enumerate(answers) if r.kind != ResolutionKind.NONE]
    k0, first = acted[0]
    before = answers[k0 - 1]
    assert before.standing_on and before.time_to_lowc > ResolutionSettings().stand_on_time
    assert first.time_to_lowc <= ResolutionSettings().stand_on_time
    assert not out["lost"][0, 0, 1]


def test_two_cooperating_aircraft_crossing_at_90_degrees_exactly_one_gives_way() -> None:
    """Both run the layer: the one with the other on its right turns right and passes behind; the other
    never leaves its track."""
    g = _encounter(90.0, V)  # the intruder comes from our left: it gives way
    out = fly(_pair_fleet(*g, intruder_avoids=True), 110.0, record=True)
    assert not out["lost"].any() and not out["nmac"].any()
    assert math.degrees(out["dev_track"][0, 0]) < 0.5  # we stand on
    assert math.degrees(out["dev_track"][0, 1]) > 10.0  # it gives way
    kinds = [r[(0, 1)].kind for r in out["resolutions"] if (0, 1) in r]
    assert ResolutionKind.HEADING in kinds
    assert all(r[(0, 0)].kind == ResolutionKind.NONE for r in out["resolutions"] if (0, 0) in r)


def test_overtaking_passes_on_the_right() -> None:
    g = _encounter(0.0, 40.0)  # a 40 m/s aircraft ahead on our track
    res = _first(*g)
    assert (res.encounter_class, res.ownship_role) == (C.OVERTAKING, R.GIVE_WAY)
    assert (res.kind, res.side) == (ResolutionKind.HEADING, 1)
    out = fly(_pair_fleet(*g), 100.0, record=True)
    assert not out["lost"][0, 0, 1]
    assert _side(out["traj"][:, 0, 0], out["traj"][:, 0, 1]) < 0.0  # it stays on our left


@pytest.mark.parametrize("cooperative", [True, False], ids=["overtaker_gives_way", "overtaker_does_not"])
def test_being_overtaken_stands_on_within_its_speed_band_and_never_dives(cooperative: bool) -> None:
    """A 115 m/s aircraft 4 km behind on our track. If it gives way (it runs the layer too) it passes on
    our right and we hold course, speed and altitude; if it does not, we act at the stand-on time, by
    the heading, still within the speed band and without descending."""
    g = _encounter(0.0, 115.0, t_cpa=100.0)
    res = _first(*g)
    assert (res.encounter_class, res.ownship_role) == (C.OVERTAKEN, R.STAND_ON)
    assert res.conflict and res.standing_on and res.kind == ResolutionKind.NONE
    out = fly(_pair_fleet(*g, intruder_avoids=cooperative), 160.0, record=True)
    lo, hi = out["va_range"]
    assert 0.95 * V - 1e-6 <= lo[0, 0] and hi[0, 0] <= 1.05 * V + 1e-6
    z = out["traj"][:, 0, 0, 2]
    assert z.max() - z[0] < 1.0  # never below its altitude
    assert not out["lost"][0].any()
    if cooperative:
        assert math.degrees(out["dev_track"][0, 0]) < 0.5 and out["dev_alt"][0, 0] < 1.0
        assert _side(out["traj"][:, 0, 0], out["traj"][:, 0, 1]) > 0.0  # it passes on our right
    else:
        kinds = {r[(0, 0)].kind for r in out["resolutions"] if (0, 0) in r}
        assert ResolutionKind.HEADING in kinds and ResolutionKind.SPEED not in kinds


@pytest.mark.parametrize("vz_i", [-5.0, 5.0], ids=["climbing", "descending"])
def test_an_intruder_climbing_or_descending_through_our_level(vz_i: float) -> None:
    """Head-on, 300 m below (above) and climbing (descending) through our altitude at the CPA: a vertical
    resolution that stays on our side of its path (climb above a climbing one), and well clear."""
    g = _encounter(180.0, V, 60.0, (0.0, 0.0, 0.0), vz_i)  # co-altitude at the CPA
    res = _first(*g)
    assert res.kind == ResolutionKind.VERTICAL
    assert np.sign(res.vz_ref) == np.sign(vz_i)  # NED: a climbing intruder (vz < 0) makes us climb
    out = fly(_pair_fleet(*g), 100.0, record=True)
    assert not out["lost"][0, 0, 1]


def test_when_the_rules_leave_no_free_track_the_resolution_is_vertical() -> None:
    """Head-on with an intruder 100 m above (we must turn right), and an aircraft flying our track 1.4 km
    to our right (every right turn meets it): a descent, away from the one above; flown, well clear of
    both and on our track."""
    p_o, v_o, p_i, v_i = _encounter(180.0, V, 60.0, (0.0, 0.0, -100.0))
    p_2, v_2 = np.array([0.0, 1400.0, -ALT]), V * _e(0.0)
    res, _ = resolve(
        0.0, p_o, v_o, np.array([p_i, p_2]), np.array([v_i, v_2]), PERF, ResolutionSettings(), ResolutionState()
    )
    d = _wrap(res.bands.track.values)
    assert not (res.bands.track.free & (d > 0)).any()  # no right turn is free
    assert res.kind == ResolutionKind.VERTICAL and res.vz_ref > 0.0  # NED: descending
    p = np.array([[p_o, p_i, p_2]])
    fleet = Fleet(
        p=p,
        psi=np.array([[0.0, math.pi, 0.0]]),
        va=np.full((1, 3), V),
        vz=np.zeros((1, 3)),
        track_m=np.array([[0.0, math.pi, 0.0]]),
        z_m=p[..., 2].copy(),
        avoids=np.array([[True, False, False]]),
    )
    out = fly(fleet, 100.0)
    assert not out["lost"][0, 0].any() and math.degrees(out["dev_track"][0, 0]) < 0.5


def test_an_intruder_100_m_above_on_our_track_head_on() -> None:
    """Within ZTHR vertically: a conflict; resolved (by the heading, right) and well clear."""
    g = _encounter(180.0, V, 60.0, (0.0, 0.0, -100.0))
    res = _first(*g)
    assert res.conflict and (res.kind, res.side) == (ResolutionKind.HEADING, 1)
    assert not fly(_pair_fleet(*g), 100.0)["lost"][0, 0, 1]


# --- the random geometries ---------------------------------------------------------------------------
def random_encounters(n: int, seed: int = 14) -> list[tuple[np.ndarray, ...]]:
    """``n`` non-manoeuvring intruders first seen 60 s before the CPA of the straight lines: tracks all
    round, 40 to 110 m/s, a miss of up to 700 m north and east and 100 m vertically at the CPA, and
    three in ten climbing or descending at up to 5 m/s."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        chi, v_i = rng.uniform(-180.0, 180.0), rng.uniform(40.0, 110.0)
        miss = np.array([*rng.uniform(-700.0, 700.0, 2), rng.uniform(-100.0, 100.0)])
        vz = rng.uniform(-5.0, 5.0) if rng.random() < 0.3 else 0.0
        out.append(_encounter(chi, v_i, 60.0, miss, vz))
    return out


def fly_encounters(geoms, settings: ResolutionSettings | None = None, period: float = 3.0, t_end: float = 100.0):
    """Fly every encounter at once (the ownship avoiding, the intruder straight); the outputs of :func:`fly`."""
    p = np.array([[g[0], g[2]] for g in geoms])
    v = np.array([[g[1], g[3]] for g in geoms])
    fleet = Fleet(
        p=p,
        psi=np.arctan2(v[..., 1], v[..., 0]),
        va=np.hypot(v[..., 0], v[..., 1]),
        vz=v[..., 2].copy(),
        track_m=np.arctan2(v[..., 1], v[..., 0]),
        z_m=p[..., 2].copy(),
        avoids=np.tile([True, False], (len(geoms), 1)),
    )
    return fly(fleet, t_end, settings, period=period)


def test_200_random_intruders_seen_60_s_before_cpa_are_resolved_without_entering_the_volume() -> None:
    """Every encounter whose intruder is not already inside the well-clear volume when first seen (a
    closure too slow for 60 s: the range is within DMOD or tau_mod within 35 s at first sight) is
    resolved without ever entering it, flown by the point-mass model with the layer called every 3 s
    (``benchmarks/resolution.py --sweep`` flies the same set at 2 s); none has an NMAC."""
    geoms = random_encounters(200)
    lost_at_sight = np.array([bool(wc.well_clear_violation(g[2] - g[0], g[3] - g[1])) for g in geoms])
    out = fly_encounters(geoms)
    lost = out["lost"][:, 0, 1]
    assert lost_at_sight.sum() <= 25  # the rest, at least 175, can be resolved
    assert not (lost & ~lost_at_sight).any(), f"well clear lost in {np.flatnonzero(lost & ~lost_at_sight)}"
    assert not out["nmac"].any()
    # The impossible ones are the slow closures: relative speeds too low to be 60 s out beyond the volume.
    closure = np.array([np.hypot(*(g[3] - g[1])[:2]) for g in geoms])
    assert closure[lost_at_sight].max() < closure[~lost_at_sight].mean()


# --- hysteresis, wind, state, inputs -----------------------------------------------------------------
def test_hysteresis_holds_the_side_over_a_noisy_sequence() -> None:
    """Overtaken from dead astern (no side preferred by the rules), the intruder's reported position and
    velocity noisy (30 m, 1 m/s), the resolution flown: once the layer acts the side never flips, and
    well clear holds."""
    g = _encounter(0.0, 115.0, t_cpa=100.0)
    out = fly(_pair_fleet(*g), 120.0, period=0.5, record=True, noise=(30.0, 1.0, 5))
    assert not out["lost"][0, 0, 1]
    answers = [r[(0, 0)] for r in out["resolutions"] if (0, 0) in r]
    held = [r.side for r in answers if r.kind == ResolutionKind.HEADING]
    assert len(held) > 10 and len(set(held)) == 1
    # Without memory, the noise alone picks the side in this geometry (at the stand-on time, 38 s in).
    rng = np.random.default_rng(8)
    t = 38.0
    fresh = set()
    for _ in range(30):
        p_i = g[2] + g[3] * t + rng.normal(0.0, 30.0, 3) * [1.0, 1.0, 0.0]
        v_i = g[3] + rng.normal(0.0, 1.0, 3) * [1.0, 1.0, 0.0]
        r, _ = resolve(t, g[0] + g[1] * t, g[1], p_i[None], v_i[None], PERF, ResolutionSettings(), ResolutionState())
        fresh.add(r.side)
    assert {1, -1} <= fresh


def test_the_state_round_trips_through_an_array_and_json() -> None:
    import json

    g = _encounter(180.0, V)
    a, b = ResolutionLayer(PERF), ResolutionLayer(PERF)
    for t in (0.0, 1.0):
        a.step(t, g[0] + g[1] * t, g[1], (g[2] + g[3] * t)[None], g[3][None], track_ref=0.0)
    b.set_state(json.loads(json.dumps(a.get_state())))
    assert b.state == a.state and a.state.active and a.state.kind == ResolutionKind.HEADING
    for t in (2.0, 3.0):
        ra = a.step(t, g[0] + g[1] * t, g[1], (g[2] + g[3] * t)[None], g[3][None], track_ref=0.0)
        rb = b.step(t, g[0] + g[1] * t, g[1], (g[2] + g[3] * t)[None], g[3][None], track_ref=0.0)
        assert (ra.kind, ra.track_ref, ra.side) == (rb.kind, rb.track_ref, rb.side)
    with pytest.raises(ValueError, match="needs 6"):
        ResolutionState.from_array([0.0] * 5)
    with pytest.raises(ValueError, match="kind = 7.0"):
        ResolutionState.from_array([1.0, 7.0, 1.0, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="value = nan"):
        ResolutionState.from_array([1.0, 1.0, 1.0, math.nan, 0.0, 0.0])


def test_bad_inputs_and_settings_are_named() -> None:
    g = _encounter(180.0, V)
    st = ResolutionState()
    with pytest.raises(ValueError, match="p_intr_n has shape"):
        resolve(0.0, g[0], g[1], np.zeros((2, 2)), np.zeros((2, 2)), PERF, ResolutionSettings(), st)
    with pytest.raises(ValueError, match="v_own_n .* must be finite"):
        resolve(0.0, g[0], np.array([math.nan, 0, 0]), g[2][None], g[3][None], PERF, ResolutionSettings(), st)
    with pytest.raises(ValueError, match="1 intruders and v_intr_n 2"):
        resolve(0.0, g[0], g[1], g[2][None], np.zeros((2, 3)), PERF, ResolutionSettings(), st)
    with pytest.raises(ValueError, match="wind_n"):
        resolve(0.0, g[0], g[1], g[2][None], g[3][None], PERF, ResolutionSettings(), st, wind_n=[1.0, 2.0])
    with pytest.raises(ValueError, match="priority"):
        ResolutionSettings(priority=(ResolutionKind.NONE,))
    with pytest.raises(ValueError, match="look_ahead = -1"):
        BandSettings(look_ahead=-1.0)
    with pytest.raises(ValueError, match=r"OwnshipPerformance.bank = 1.59.* must be in \(0, pi/2\)"):
        performance_from_limits(LIMITS, V, G, bank_fraction=1.6 / BANK_MAX)


def test_head_on_in_a_20_m_s_crosswind_is_classified_by_the_tracks_and_turns_right() -> None:
    """Reciprocal ground tracks, both crabbing 15.5 deg into a 20 m/s crosswind (headings 31 deg off
    reciprocal): head-on, a right turn; the heading reference flies the track reference in the wind;
    flown in the wind it keeps well clear and the intruder passes on our left."""
    w = np.array([0.0, 20.0, 0.0])
    crab = math.asin(20.0 / V)
    gs = V * math.cos(crab)
    p_o, v_o = np.array([0.0, 0.0, -ALT]), np.array([gs, 0.0, 0.0])
    v_i = np.array([-gs, 0.0, 0.0])
    p_i = p_o + (v_o - v_i) * 60.0
    res = _first(p_o, v_o, p_i, v_i, wind_n=w)
    assert (res.encounter_class, res.kind, res.side) == (C.HEAD_ON, ResolutionKind.HEADING, 1)
    air = V * np.array([math.cos(res.heading_ref), math.sin(res.heading_ref)]) + w[:2]
    assert math.atan2(air[1], air[0]) == pytest.approx(res.track_ref, abs=1e-9)
    assert res.heading_ref == pytest.approx(float(heading_for_track(np.array([res.track_ref]), np.array([V]), w)[0]))
    out = fly(_pair_fleet(p_o, v_o, p_i, v_i, wind=w), 100.0, record=True)
    assert not out["lost"][0, 0, 1]
    assert _side(out["traj"][:, 0, 0], out["traj"][:, 0, 1]) < 0.0


def test_recovery_when_well_clear_is_already_lost() -> None:
    """An intruder 1 km ahead, head-on and co-altitude, 400 m to the right: every candidate loses well clear
    now. The one chosen has no NMAC and regains well clear soonest once a left turn (against the head-on
    rule) is charged the recovery hysteresis, over all three bands (a brute-force choice); the soonest turn's
    regain time agrees with a small-step simulation of that turn."""
    p_o, v_o, p_i, v_i = _encounter(180.0, V, t_cpa=8.0, miss=(0.0, 400.0, 0.0))
    res = _first(p_o, v_o, p_i, v_i)
    assert res.recovery and res.conflict and res.time_to_lowc == 0.0
    assert res.encounter_class == C.HEAD_ON
    b = compute_bands(p_o, v_o, p_i[None], v_i[None], PERF).with_recovery()
    hyst = ResolutionSettings().recovery_hysteresis
    costs = []  # (cost, kind, value) of every feasible candidate without an NMAC
    for kind, band in (
        (ResolutionKind.HEADING, b.track),
        (ResolutionKind.VERTICAL, b.vertical_speed),
        (ResolutionKind.SPEED, b.ground_speed),
    ):
        ok = band.feasible & ~band.nmac
        if kind == ResolutionKind.HEADING:
            ok &= np.abs(_wrap(band.values)) <= ResolutionSettings().max_track_change + 1e-9
            left = _wrap(band.values) < 0.0
        else:
            left = np.zeros(band.values.shape, bool)
        costs += [(band.t_regain[j] + hyst * left[j], kind, band.values[j]) for j in np.flatnonzero(ok)]
    cost, kind, value = min(costs, key=lambda c: c[0])
    chosen = {
        ResolutionKind.HEADING: res.track_ref,
        ResolutionKind.VERTICAL: res.vz_ref,
        ResolutionKind.SPEED: res.gs_ref,
    }[res.kind]
    assert res.kind == kind and chosen == pytest.approx(value)
    # The soonest turn (here a left one) against a small-step simulation: the last sampled violation.
    trk = b.track
    ok = trk.feasible & ~trk.nmac & (np.abs(_wrap(trk.values)) <= ResolutionSettings().max_track_change + 1e-9)
    i = int(np.flatnonzero(ok)[np.argmin(trk.t_regain[ok])])
    dt = 0.01
    t = np.arange(1, 9001) * dt
    psi_t = float(trk.values[i])
    omega = PERF.turn_rate(V)
    psi = np.sign(psi_t) * np.clip((t - PERF.latency) * omega, 0.0, abs(psi_t))
    vel = np.stack([V * np.cos(psi), V * np.sin(psi), np.zeros(t.shape)], axis=-1)
    pos = p_o + np.cumsum(vel * dt, axis=0)
    viol = wc.well_clear_violation(p_i + t[:, None] * v_i - pos, v_i - vel)
    assert trk.t_regain[i] == pytest.approx(t[np.flatnonzero(viol)[-1]], abs=0.3)


def test_altitude_limits_remove_the_vertical_speeds_that_cross_them() -> None:
    g = _encounter(180.0, V, miss=(0.0, 0.0, 0.0))
    low = performance_from_limits(LIMITS, V, G, altitude_min=ALT - 50.0)
    b = compute_bands(g[0], g[1], g[2][None], g[3][None], low)
    vz = b.vertical_speed.values
    # Descending (NED positive) for the 90 s look-ahead ends below the floor unless slower than ~0.55 m/s.
    assert not b.vertical_speed.feasible[(vz > 1.0)].any()
    assert b.vertical_speed.feasible[(vz <= 0.0)].all()


def test_a_stopped_ownship_in_a_wind_gets_finite_answers() -> None:
    """No airspeed, no ground speed, a 10 m/s wind: no division by zero; every output finite."""
    g = _encounter(180.0, V)
    res, _ = resolve(
        0.0, g[0], np.zeros(3), g[2][None], g[3][None], PERF, ResolutionSettings(), ResolutionState(), [10.0, 0, 0]
    )
    assert all(np.isfinite(x) for x in res.outputs().values())


def test_no_intruders_no_conflict() -> None:
    g = _encounter(180.0, V)
    none = np.zeros((0, 3))
    res, state = resolve(0.0, g[0], g[1], none, none, PERF, ResolutionSettings(), ResolutionState())
    assert not res.conflict and res.clear_of_conflict and res.kind == ResolutionKind.NONE
    assert res.encounter_class == C.NO_CONFLICT and res.ownship_role == R.NONE and res.critical_intruder == -1
    assert res.bands.track.free[res.bands.track.feasible].all() and not state.active
    assert all(np.isfinite(x) for x in res.outputs().values())


def _band(values, t_regain, feasible=None) -> Band:
    """A band of candidate ``values`` with the regain times ``t_regain`` (s), every one feasible, none an NMAC."""
    v = np.asarray(values, float)
    n = len(v)
    ok = np.ones(n, bool) if feasible is None else np.asarray(feasible, bool)
    z = np.zeros((n, 3))
    return Band(v, ok, np.zeros(n), np.asarray(t_regain, float), np.zeros(n, bool), np.zeros(n), np.zeros((n, 1)), z, z)


def test_recovery_ties_within_the_tolerance_go_to_the_smallest_change_then_the_priority() -> None:
    """The recovery's choice among regain times a few ulps apart is not decided by those bits: times within
    RECOVERY_TIE (1e-6 s) of the soonest tie, and the smallest change among them wins, then the first kind in the
    priority; a regain 2e-6 s sooner is sooner. Checked against the rule written out on each case (the
    candidates' indices in the band: 0 the mission's value, then the grid)."""
    from fmu_src.mpc.resolution import RECOVERY_TIE, _recovery_choice

    st = ResolutionSettings()
    step = 2.0 * math.pi / st.bands.n_tracks
    trk_values = np.array([0.0, -2 * step, -step, 0.0, step, 2 * step])  # d_trk = the values (reference 0)
    ulp = np.spacing(10.0)
    vs_none = _band([0.0, 1.0], [0.0, 0.0], feasible=[False, False])
    broken = (np.zeros(6, bool), np.zeros(2, bool), np.zeros(3, bool))

    def choose(t_trk, t_gs, gs_values=(0.0, -1.0, 1.0)):
        trk, gsb = _band(trk_values, t_trk), _band(gs_values, t_gs)
        return _recovery_choice(trk, vs_none, gsb, trk.values, vs_none.values, gsb.values, st, (0, 0), broken)

    H, S = int(ResolutionKind.HEADING), int(ResolutionKind.SPEED)
    rng = np.random.default_rng(7)
    for _ in range(50):  # the same moment, last bits at random: the mission's track (zero change, heading first)
        t = 10.0 + ulp * rng.integers(-8, 9, 6)
        assert choose(t, 10.0 + ulp * rng.integers(-8, 9, 3)) == (H, 0)
    # a right turn of one step that is really sooner (beyond the tolerance), against ulps elsewhere
    t = np.full(6, 10.0) + ulp
    t[4] = 10.0 - 2.0 * RECOVERY_TIE
    assert choose(t, np.full(3, 10.0)) == (H, 4)
    # within the tolerance the smaller change wins over the sooner regain: one step left before two right
    t = np.array([20.0, 20.0, 10.0 + 0.5 * RECOVERY_TIE, 20.0, 20.0, 10.0])
    assert choose(t, np.full(3, 20.0)) == (H, 2)
    # one step each side at the same moment (ulps apart): the first in the band, whichever bit is sooner
    for sign in (1, -1):
        t = np.array([20.0, 20.0, 10.0 + sign * ulp, 20.0, 10.0 - sign * ulp, 20.0])
        assert choose(t, np.full(3, 20.0)) == (H, 2)
    # a speed change of the same size (one grid step) ties with a one-step turn: the heading, first in priority
    t = np.array([20.0, 20.0, 20.0, 20.0, 10.0 + ulp, 20.0])
    assert choose(t, np.array([20.0, 10.0, 20.0])) == (H, 4)
    # without an NMAC first: the heading candidates all enter the NMAC volume, so the slower speed is taken
    trk = dataclasses.replace(_band(trk_values, np.full(6, 5.0)), nmac=np.ones(6, bool))
    gsb = _band([0.0, -1.0, 1.0], [30.0, 9.0, 9.0 + ulp])
    got = _recovery_choice(trk, vs_none, gsb, trk.values, vs_none.values, gsb.values, st, (0, 0), broken)
    assert got == (S, 1)
