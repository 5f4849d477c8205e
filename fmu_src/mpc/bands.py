"""Manoeuvre bands in the manner of NASA's DAIDALUS: which ground tracks, vertical speeds and ground
speeds keep the ownship well clear of every intruder over the look-ahead.

Trajectories
------------
The intruders fly straight at their present ground velocities. The ownship flies a kinematic
manoeuvre to each candidate value, then straight on (DAIDALUS's kinematic bands); one dimension
varies at a time, the other two keep their present values:

* **track**: straight for :attr:`OwnshipPerformance.latency` (the controller's sample and the
  roll-in), then a coordinated turn at the constant rate ``omega = g tan(bank) / V_a``. The air
  velocity rotates and the wind adds its drift, so the ground path is a trochoid. The turn ends at
  the heading that the wind triangle gives for the candidate ground track; it turns the short way;
* **vertical speed**: after the latency, a constant vertical acceleration to the candidate;
* **ground speed**: after the latency, a constant acceleration along the present track.

Every manoeuvre in one direction (right turns, say) is a prefix of the manoeuvre to its limit
(the half turn, the largest climb rate, the fastest speed). So each of the six common paths is
evaluated once, in chords of :attr:`BandSettings.piece_dt`, and each candidate adds only the
straight line flown after it leaves its path at ``t_leave``: a band costs one vectorised evaluation
of all the chords and all the candidates' lines at once.

Loss of well clear on a straight relative line
----------------------------------------------
With the relative position ``s(t) = s + v t`` (intruder minus ownship), the DO-365 horizontal
violation of :mod:`fmu_src.mpc.well_clear` is the union of two intervals of ``t``, each where a
quadratic is not positive:

* inside DMOD: ``|s_h(t)|^2 - DMOD^2 <= 0``;
* the modified-tau test: closing with ``tau_mod <= TTHR``, i.e. ``(DMOD^2 - r^2) >= TTHR (s_h . v_h)``,
  i.e. ``|s_h(t)|^2 + TTHR s_h(t) . v_h - DMOD^2 <= 0``, while the line's miss distance is within
  HMD* (the miss distance is constant along a line until its closest point; where the range
  diverges, this quadratic is non-positive only inside DMOD).

Both contain the closest point whenever the first is not empty, so their union is one interval. The
vertical violation ``|s_z(t)| <= ZTHR`` (with DAIDALUS's time to co-altitude within TCOA) is one
interval too. Well clear is lost over their intersection. The NMAC volume is a cylinder and gives
an interval the same way.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from fmu_src.mpc.well_clear import DO365_WELL_CLEAR, NMAC, NmacVolume, WellClearVolume

#: Standard gravity, m/s^2.
G0 = 9.80665
#: Relative horizontal speeds below this are taken as zero, (m/s)^2.
_A_MIN = 1e-12
#: Vertical speeds below this are taken as zero, m/s.
_VZ_MIN = 1e-9


@dataclass(frozen=True)
class OwnshipPerformance:
    """What the ownship's kinematic manoeuvres may use (SI units, rad).

    Attributes
    ----------
    bank : float
        Bank angle of the resolution turns, rad; the turn rate is ``g tan(bank) / V_a``.
    climb_rate_max, descent_rate_max : float
        Largest rate of climb and of descent, both positive, m/s.
    vertical_accel : float
        Vertical acceleration to a new vertical speed, m/s^2.
    speed_min, speed_max : float
        Airspeed band, m/s.
    accel : float
        Acceleration along the track to a new ground speed, m/s^2.
    latency : float
        Straight flight before any manoeuvre starts, s (> 0): the controller's sample and the time
        to establish the bank or the pitch.
    altitude_min, altitude_max : float
        Altitude limits (altitude = -z), m: a vertical speed that ends the look-ahead beyond one of
        them while moving away from the allowed band is not a candidate.
    g : float
        Gravity, m/s^2.
    """

    bank: float
    climb_rate_max: float
    descent_rate_max: float
    vertical_accel: float
    speed_min: float
    speed_max: float
    accel: float
    latency: float = 1.0
    altitude_min: float = -math.inf
    altitude_max: float = math.inf
    g: float = G0

    def __post_init__(self) -> None:
        if not (np.isfinite(self.bank) and 0.0 < self.bank < 0.5 * math.pi):
            raise ValueError(f"OwnshipPerformance.bank = {self.bank!r} rad: must be in (0, pi/2)")
        for name in ("climb_rate_max", "descent_rate_max", "speed_min", "speed_max"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0.0):
                raise ValueError(f"OwnshipPerformance.{name} = {value!r}: must be finite and >= 0")
        for name in ("vertical_accel", "accel", "latency", "g"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0.0):
                raise ValueError(f"OwnshipPerformance.{name} = {value!r}: must be finite and > 0")
        if not self.speed_min <= self.speed_max:
            raise ValueError(
                f"OwnshipPerformance.speed_min = {self.speed_min!r} m/s > speed_max = {self.speed_max!r} m/s"
            )
        if not self.altitude_min <= self.altitude_max:  # NaN fails too
            raise ValueError(
                f"OwnshipPerformance.altitude_min = {self.altitude_min!r} m must be <= "
                f"altitude_max = {self.altitude_max!r} m"
            )

    def turn_rate(self, airspeed: float) -> float:
        """Rate of the coordinated turn at :attr:`bank` and ``airspeed`` (m/s, at least 1), rad/s."""
        return self.g * math.tan(self.bank) / max(float(airspeed), 1.0)


@dataclass(frozen=True)
class BandSettings:
    """Grids and horizon of the bands (SI units).

    Attributes
    ----------
    look_ahead : float
        Horizon of the conflict test, s (see ``docs/daa.md`` for the choice).
    n_tracks : int
        Track candidates, evenly spaced over the full circle around the reference track.
    vs_step : float
        Spacing of the vertical-speed candidates, m/s.
    gs_step : float
        Spacing of the ground-speed candidates, m/s.
    piece_dt : float
        Chord length of the manoeuvre paths, s.
    volume : WellClearVolume
    nmac : NmacVolume
    """

    look_ahead: float = 90.0
    n_tracks: int = 180
    vs_step: float = 0.5
    gs_step: float = 1.0
    piece_dt: float = 1.0
    volume: WellClearVolume = DO365_WELL_CLEAR
    nmac: NmacVolume = NMAC

    def __post_init__(self) -> None:
        for name in ("look_ahead", "vs_step", "gs_step", "piece_dt"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0.0):
                raise ValueError(f"BandSettings.{name} = {value!r}: must be finite and > 0")
        if not (isinstance(self.n_tracks, int) and 4 <= self.n_tracks <= 3600):
            raise ValueError(f"BandSettings.n_tracks = {self.n_tracks!r}: must be an integer in [4, 3600]")


@dataclass(frozen=True)
class Band:
    """One dimension's candidates and what flying each one gives over the look-ahead.

    ``C`` candidates, ``I`` intruders. Times are from now, s.

    Attributes
    ----------
    values : numpy.ndarray, shape (C,)
        Ground track (rad), NED vertical speed (m/s, positive down) or ground speed (m/s).
    feasible : numpy.ndarray of bool, shape (C,)
        Within the performance (airspeed band, altitude limits, a wind the airspeed can fly against).
    t_lowc : numpy.ndarray, shape (C,)
        First loss of well clear with any intruder within the look-ahead; ``inf`` if none.
    t_regain : numpy.ndarray, shape (C,), or None
        Well clear with every intruder from this time on (the end of the last violation within
        the look-ahead); 0 if well clear is never lost. None unless asked for.
    nmac : numpy.ndarray of bool, shape (C,), or None
        The NMAC volume is entered within the look-ahead. None unless asked for.
    t_leave : numpy.ndarray, shape (C,)
        When the manoeuvre to the candidate ends (0 for no manoeuvre).
    t_lowc_each : numpy.ndarray, shape (C, I)
        :attr:`t_lowc` per intruder.
    p_leave : numpy.ndarray, shape (C, 3)
        Where the manoeuvre ends, relative to the ownship's present position, NED, m.
    v_after : numpy.ndarray, shape (C, 3)
        The ground velocity flown after it, NED, m/s.
    """

    values: np.ndarray
    feasible: np.ndarray
    t_lowc: np.ndarray
    t_regain: np.ndarray | None
    nmac: np.ndarray | None
    t_leave: np.ndarray
    t_lowc_each: np.ndarray
    p_leave: np.ndarray
    v_after: np.ndarray

    @functools.cached_property
    def free(self) -> np.ndarray:
        """Feasible and well clear of every intruder over the look-ahead, shape (C,)."""
        return self.feasible & (self.t_lowc == np.inf)


@dataclass(frozen=True)
class Bands:
    """The three bands of one sample.

    Attributes
    ----------
    track, vertical_speed, ground_speed : Band
        Candidate ground tracks (rad, absolute), NED vertical speeds (m/s) and ground speeds along
        the present track (m/s). Index 0 of each is the reference value (the mission's), the
        others the grid.
    look_ahead : float
        s.
    airspeed : float
        The ownship's present airspeed, m/s.
    """

    track: Band
    vertical_speed: Band
    ground_speed: Band
    look_ahead: float
    airspeed: float
    _recovery: Callable[[], tuple[np.ndarray, np.ndarray]] | None = field(default=None, repr=False, compare=False)

    def with_recovery(self) -> Bands:
        """These bands with :attr:`Band.t_regain` and :attr:`Band.nmac` (computed now if they were not)."""
        if self.track.t_regain is not None or self._recovery is None:
            return self
        t_regain, nmac = self._recovery()
        out, start = [], 0
        for b in (self.track, self.vertical_speed, self.ground_speed):
            sl = slice(start, start + len(b.values))
            start = sl.stop
            out.append(dataclasses.replace(b, t_regain=t_regain[sl], nmac=nmac[sl]))
        return Bands(*out, look_ahead=self.look_ahead, airspeed=self.airspeed)


# --- straight lines -------------------------------------------------------------------------------
# (Few numpy calls: at these sizes each costs microseconds and the arithmetic almost nothing, and
# the divisions are guarded with np.where rather than np.errstate, which costs as much as a call.)
def _quadratic_interval(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where ``a t^2 + b t + c <= 0`` for ``a >= 0``: ``(lo, hi)``; empty as ``hi = -inf``.

    ``a`` below :data:`_A_MIN` (no relative horizontal motion, so ``b`` vanishes with it) is a
    constant: everywhere when ``c <= 0``. An empty interval's ``lo`` is the vertex ``-b / 2a``: every
    use tests ``lo <= hi`` first, and the union of :func:`_windows` takes the minimum of the two
    ``lo`` only where the tau interval, whose vertex comes ``TTHR / 2`` earlier, is not empty.
    """
    disc = b * b - 4.0 * a * c
    moving = a > _A_MIN
    sq = np.sqrt(np.maximum(disc, 0.0))
    inv = 0.5 / np.where(moving, a, 1.0)
    lo = (-b - sq) * inv
    hi = np.where(disc >= 0.0, (sq - b) * inv, -np.inf)
    if not moving.all():
        always = ~moving & (c <= 0.0)
        lo, hi = np.where(always, -np.inf, lo), np.where(always, np.inf, np.where(moving, hi, -np.inf))
    return lo, hi


def _vertical_interval(sz: np.ndarray, vz: np.ndarray, z_thr: float, t_coa: float) -> tuple[np.ndarray, np.ndarray]:
    """Where ``|sz + vz t| <= z_thr``, or the altitudes converge with ``t_coa`` or less to co-altitude."""
    moving = np.abs(vz) > _VZ_MIN
    inv = 1.0 / np.where(moving, vz, 1.0)
    t1, t2 = (-z_thr - sz) * inv, (z_thr - sz) * inv
    lo, hi = np.minimum(t1, t2), np.maximum(t1, t2)
    if t_coa > 0.0:  # (DO-365 sets TCOA = 0) co-altitude at -sz / vz lies inside the band
        lo = np.minimum(lo, -sz * inv - t_coa)
    if not moving.all():
        level_in = ~moving & (np.abs(sz) <= z_thr)
        lo = np.where(moving, lo, np.where(level_in, -np.inf, np.inf))
        hi = np.where(moving, hi, np.where(level_in, np.inf, -np.inf))
    return lo, hi


def _windows(s_n: np.ndarray, v_n: np.ndarray, duration, volume: WellClearVolume) -> tuple[np.ndarray, np.ndarray]:
    """:func:`lowc_window` without its argument checks."""
    sx, sy, sz = s_n[..., 0], s_n[..., 1], s_n[..., 2]
    vx, vy, vz = v_n[..., 0], v_n[..., 1], v_n[..., 2]
    a = vx * vx + vy * vy
    sv = sx * vx + sy * vy
    r2 = sx * sx + sy * sy
    d2 = volume.dmod * volume.dmod
    T = volume.tau_mod
    # The two quadratics stacked: inside DMOD, and the modified-tau test.
    lo, hi = _quadratic_interval(a, np.stack([2.0 * sv, 2.0 * sv + T * a]), np.stack([r2 - d2, r2 + T * sv - d2]))
    # The line's miss distance within HMD*: (r^2 - sv^2 / a) <= HMD^2, times a (without a relative
    # motion both intervals are the constant inside-DMOD test, and this flag does not matter).
    tau_ok = r2 * a - sv * sv <= (volume.hmd * volume.hmd) * a
    lo_h = np.where(tau_ok, np.minimum(lo[0], lo[1]), lo[0])
    hi_h = np.where(tau_ok, np.maximum(hi[0], hi[1]), hi[0])
    lo_z, hi_z = _vertical_interval(sz, vz, volume.z_thr, volume.t_coa)
    return np.maximum(np.maximum(lo_h, lo_z), 0.0), np.minimum(np.minimum(hi_h, hi_z), duration)


def _nmac_windows(s_n: np.ndarray, v_n: np.ndarray, duration, nmac: NmacVolume) -> tuple[np.ndarray, np.ndarray]:
    """:func:`nmac_window` without its argument checks."""
    sx, sy = s_n[..., 0], s_n[..., 1]
    vx, vy = v_n[..., 0], v_n[..., 1]
    a = vx * vx + vy * vy
    lo_h, hi_h = _quadratic_interval(a, 2.0 * (sx * vx + sy * vy), sx * sx + sy * sy - nmac.horizontal**2)
    lo_z, hi_z = _vertical_interval(s_n[..., 2], v_n[..., 2], nmac.vertical, 0.0)
    return np.maximum(np.maximum(lo_h, lo_z), 0.0), np.minimum(np.minimum(hi_h, hi_z), duration)


def lowc_window(
    s_n: np.ndarray, v_n: np.ndarray, duration: np.ndarray | float, volume: WellClearVolume = DO365_WELL_CLEAR
) -> tuple[np.ndarray, np.ndarray]:
    """When well clear is lost on a straight relative line within ``[0, duration]``, shape ``(...)``.

    Parameters
    ----------
    s_n : numpy.ndarray, shape (..., 3)
        Relative position ``p_intruder - p_own`` at ``t = 0``, NED, m.
    v_n : numpy.ndarray, shape (..., 3)
        Relative velocity, NED, m/s (constant).
    duration : float or numpy.ndarray, shape (...)
        Length of the line, s.
    volume : WellClearVolume

    Returns
    -------
    (t_in, t_out) : tuple of numpy.ndarray, shape (...)
        First and last time of the violation (:func:`fmu_src.mpc.well_clear.well_clear_violation`
        at ``s_n + t v_n``), s; ``t_in > t_out`` when well clear holds throughout.
    """
    return _windows(np.asarray(s_n, float), np.asarray(v_n, float), duration, volume)


def nmac_window(
    s_n: np.ndarray, v_n: np.ndarray, duration: np.ndarray | float, nmac: NmacVolume = NMAC
) -> tuple[np.ndarray, np.ndarray]:
    """When the NMAC cylinder is entered on a straight relative line within ``[0, duration]``.

    Same arguments and conventions as :func:`lowc_window` (the boundary counts as inside).
    """
    return _nmac_windows(np.asarray(s_n, float), np.asarray(v_n, float), duration, nmac)


def horizontal_cpa(s_n: np.ndarray, v_n: np.ndarray, duration: np.ndarray | float = np.inf):
    """The horizontal closest point of approach of a straight relative line within ``[0, duration]``.

    Parameters
    ----------
    s_n : numpy.ndarray, shape (..., 3)
        Relative position ``p_intruder - p_own`` at ``t = 0``, NED, m.
    v_n : numpy.ndarray, shape (..., 3)
        Relative velocity, NED, m/s.
    duration : float or numpy.ndarray, shape (...)
        Length of the line, s.

    Returns
    -------
    (t_cpa, q_h) : numpy.ndarray, shapes (...) and (..., 2)
        ``clip(-s_h . v_h / |v_h|^2, 0, duration)`` (0 without relative horizontal motion), s, and the
        horizontal relative position then (north, east), m.
    """
    s_n, v_n = np.asarray(s_n, float), np.asarray(v_n, float)
    a = v_n[..., 0] ** 2 + v_n[..., 1] ** 2
    sv = s_n[..., 0] * v_n[..., 0] + s_n[..., 1] * v_n[..., 1]
    t = np.clip(-sv / np.where(a > _A_MIN, a, 1.0) * (a > _A_MIN), 0.0, duration)
    return t, s_n[..., :2] + v_n[..., :2] * t[..., None]


# --- the ownship's manoeuvres ---------------------------------------------------------------------
@dataclass(frozen=True)
class OwnshipNow:
    """The ownship's present motion, as the manoeuvres start from it (plain floats).

    Attributes
    ----------
    v_n : tuple of float
        Ground velocity, NED, m/s.
    wind_ne : tuple of float
        Horizontal wind, north and east, m/s.
    airspeed : float
        Horizontal airspeed ``|v_h - w_h|``, m/s.
    heading : float
        Direction of the horizontal air velocity, rad.
    track : float
        Direction of the horizontal ground velocity, rad.
    ground_speed : float
        Horizontal ground speed, m/s.
    """

    v_n: tuple[float, float, float]
    wind_ne: tuple[float, float]
    airspeed: float
    heading: float
    track: float
    ground_speed: float

    @classmethod
    def from_velocity(cls, v_n: np.ndarray, wind_n: np.ndarray | None = None) -> OwnshipNow:
        """From the ground velocity (NED, m/s) and the wind (NED, m/s; None is calm air)."""
        vn, ve, vd = (float(x) for x in np.asarray(v_n, float).reshape(3))
        wn, we = (0.0, 0.0) if wind_n is None else (float(wind_n[0]), float(wind_n[1]))
        return cls(
            (vn, ve, vd),
            (wn, we),
            math.hypot(vn - wn, ve - we),
            math.atan2(ve - we, vn - wn),
            math.atan2(ve, vn),
            math.hypot(vn, ve),
        )

    def wind_triangle(self, track: np.ndarray, airspeed: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Heading (rad), ground speed (m/s) and whether the ``track`` (rad) can be flown at ``airspeed``."""
        wn, we = self.wind_ne
        if wn == 0.0 and we == 0.0:  # calm air: the heading is the track
            return track, np.full(np.shape(track), float(airspeed)), np.full(np.shape(track), airspeed > 0.0)
        c, s = np.cos(track), np.sin(track)
        ratio = (we * c - wn * s) * (1.0 / airspeed)  # the cross wind, right of the track positive
        ok = np.abs(ratio) < 1.0
        crab = -np.arcsin(np.clip(ratio, -1.0, 1.0))  # heading minus track: into the cross wind
        gs = wn * c + we * s + airspeed * np.cos(crab)
        return track + crab, gs, ok & (gs > 0.0)

    def speed_limits(self, perf: OwnshipPerformance) -> tuple[float, float]:
        """Ground speeds along the present track at the airspeed band's ends, m/s."""
        c, s = math.cos(self.track), math.sin(self.track)
        wn, we = self.wind_ne
        along, cross = wn * c + we * s, we * c - wn * s

        def ground(va: float) -> float:
            return max(along + math.sqrt(max(va * va - cross * cross, 0.0)), 0.0)

        return ground(perf.speed_min), ground(perf.speed_max)


def _wrap(a: np.ndarray) -> np.ndarray:
    """Wrap to (-pi, pi], rad."""
    w = np.pi - np.mod(np.pi - a, 2.0 * np.pi)
    return np.where(w <= -np.pi, w + 2.0 * np.pi, w)


#: The kinds of manoeuvre, and the directions of their two paths; the six paths are numbered
#: ``2 kind + which``: right and left turns, climbs and descents, faster and slower.
_TURN, _VERTICAL, _SPEED = 0, 1, 2
_DIRECTIONS = ((1.0, -1.0), (-1.0, 1.0), (1.0, -1.0))


def _ramp(t: np.ndarray, latency: float, x0: float, x_lim: np.ndarray, rate: float) -> np.ndarray:
    """Integral over ``[0, t]`` of a speed that starts changing at ``latency`` from ``x0`` toward
    ``x_lim`` at ``rate`` and then holds it."""
    tau = np.maximum(t - latency, 0.0)
    dx = x_lim - x0
    tm = np.minimum(tau, np.abs(dx) * (1.0 / rate))  # time on the ramp
    acc = np.copysign(rate, dx)
    return x0 * t + tm * (0.5 * acc * tm + acc * (tau - tm))


def _positions(own: OwnshipNow, perf: OwnshipPerformance, kind: int, t: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Displacement from now after ``t`` s on the path of ``kind`` in direction ``d``, shape (n, 3), m.

    ``d``: for a turn +1 right, -1 left; for the vertical +1 down, -1 up; for the speed +1 faster,
    -1 slower; 0 is no manoeuvre (with ``t = 0``).
    """
    vn, ve, vd = own.v_n
    out = np.empty((len(t), 3))
    lat = perf.latency
    if kind == _TURN:
        tau = np.maximum(t - lat, 0.0)
        rate = np.where(d == 0, 1.0, d) * perf.turn_rate(own.airspeed)
        psi0 = own.heading
        psi = psi0 + rate * tau
        k = own.airspeed / rate
        straight = t - tau
        out[:, 0] = vn * straight + own.wind_ne[0] * tau + k * (np.sin(psi) - math.sin(psi0))
        out[:, 1] = ve * straight + own.wind_ne[1] * tau + k * (math.cos(psi0) - np.cos(psi))
        out[:, 2] = vd * t
    elif kind == _VERTICAL:
        lim = np.where(d > 0, perf.descent_rate_max, -perf.climb_rate_max)  # (d = 0 comes with t = 0)
        out[:, 0], out[:, 1] = vn * t, ve * t
        out[:, 2] = _ramp(t, lat, vd, lim, perf.vertical_accel)
    else:
        gs0 = own.ground_speed
        gs_lo, gs_hi = own.speed_limits(perf)
        lim = np.where(d > 0, max(gs_hi, gs0), min(gs_lo, gs0))  # (d = 0 comes with t = 0)
        dist = _ramp(t, lat, gs0, lim, perf.accel)
        out[:, 0], out[:, 1], out[:, 2] = math.cos(own.track) * dist, math.sin(own.track) * dist, vd * t
    return out


@dataclass
class _Candidates:
    """One kind's candidates as the evaluation takes them."""

    values: np.ndarray  # (C,)
    d: np.ndarray  # (C,) direction of the manoeuvre, 0 for none
    t_leave: np.ndarray  # (C,) s
    v_after: np.ndarray  # (C, 3) ground velocity after the manoeuvre, m/s
    feasible: np.ndarray  # (C,) bool


def _direction(delta: np.ndarray) -> np.ndarray:
    return np.where(np.abs(delta) < 1e-9, 0.0, np.sign(delta))


def _track_candidates(own: OwnshipNow, perf: OwnshipPerformance, tracks: np.ndarray) -> _Candidates:
    psi, gs, ok = own.wind_triangle(tracks, max(own.airspeed, 1.0))  # (at least 1 m/s, as the turn rate)
    dpsi = _wrap(psi - own.heading)
    d = _direction(dpsi)
    t_leave = np.where(d == 0, 0.0, perf.latency + np.abs(dpsi) * (1.0 / perf.turn_rate(own.airspeed)))
    v_after = np.empty((len(tracks), 3))
    v_after[:, 0], v_after[:, 1], v_after[:, 2] = gs * np.cos(tracks), gs * np.sin(tracks), own.v_n[2]
    return _Candidates(tracks, d, t_leave, v_after, ok)


def _vertical_candidates(own: OwnshipNow, perf: OwnshipPerformance, vz: np.ndarray) -> _Candidates:
    vn, ve, vd = own.v_n
    d = _direction(vz - vd)
    t_leave = np.where(d == 0, 0.0, perf.latency + np.abs(vz - vd) * (1.0 / perf.vertical_accel))
    ok = (vz >= -perf.climb_rate_max - 1e-9) & (vz <= perf.descent_rate_max + 1e-9)
    v_after = np.empty((len(vz), 3))
    v_after[:, 0], v_after[:, 1], v_after[:, 2] = vn, ve, vz
    return _Candidates(vz, d, t_leave, v_after, ok)


def _speed_candidates(own: OwnshipNow, perf: OwnshipPerformance, gs: np.ndarray) -> _Candidates:
    gs_lo, gs_hi = own.speed_limits(perf)
    d = _direction(gs - own.ground_speed)
    t_leave = np.where(d == 0, 0.0, perf.latency + np.abs(gs - own.ground_speed) * (1.0 / perf.accel))
    v_after = np.empty((len(gs), 3))
    c, s = math.cos(own.track), math.sin(own.track)
    v_after[:, 0], v_after[:, 1], v_after[:, 2] = gs * c, gs * s, own.v_n[2]
    ok = (gs >= gs_lo - 1e-9) & (gs <= gs_hi + 1e-9)
    return _Candidates(gs, d, t_leave, v_after, ok)


def candidate_grids(
    own: OwnshipNow,
    perf: OwnshipPerformance,
    cfg: BandSettings,
    track_ref: float,
    vz_ref: float,
    gs_ref: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The candidate values of the three bands, each with its reference value first.

    Tracks: ``track_ref + k 2 pi / n_tracks`` for ``k = -n/2 + 1 .. n/2`` (rad, the reference itself
    once more at ``k = 0``); NED vertical speeds from ``-climb_rate_max`` to ``descent_rate_max``
    through 0 at ``vs_step``; ground speeds along the present track between those of the airspeed
    band, at ``gs_step`` and both ends.

    Returns
    -------
    tracks (1 + n_tracks,), vertical speeds, ground speeds : numpy.ndarray
    """
    n = cfg.n_tracks
    tracks = track_ref + (2.0 * np.pi / n) * np.arange(-(n // 2), n - n // 2 + 1)
    tracks[0] = track_ref
    n_up = int(math.floor(perf.climb_rate_max / cfg.vs_step + 1e-9))
    n_down = int(math.floor(perf.descent_rate_max / cfg.vs_step + 1e-9))
    vz = cfg.vs_step * np.arange(-n_up - 1, n_down + 1, dtype=float)
    vz[0] = vz_ref
    gs_lo, gs_hi = own.speed_limits(perf)
    n_gs = max(int(math.floor((gs_hi - gs_lo) / cfg.gs_step + 1e-9)), 0)
    gs = np.empty(n_gs + 3)
    gs[0], gs[-1] = gs_ref, gs_hi
    gs[1:-1] = gs_lo + cfg.gs_step * np.arange(n_gs + 1)
    return tracks, vz, gs


def compute_bands(
    p_own_n: np.ndarray,
    v_own_n: np.ndarray,
    p_intr_n: np.ndarray,
    v_intr_n: np.ndarray,
    perf: OwnshipPerformance,
    cfg: BandSettings = BandSettings(),
    wind_n: np.ndarray | None = None,
    track_ref: float | None = None,
    vz_ref: float | None = None,
    gs_ref: float | None = None,
    recovery: bool = True,
) -> Bands:
    """The track, vertical-speed and ground-speed bands against straight-flying intruders.

    Parameters
    ----------
    p_own_n, v_own_n : numpy.ndarray, shape (3,)
        The ownship's position (m) and ground velocity (m/s), NED.
    p_intr_n, v_intr_n : numpy.ndarray, shape (I, 3)
        The intruders' positions (m) and ground velocities (m/s), NED; ``I`` may be 0.
    perf : OwnshipPerformance
    cfg : BandSettings
    wind_n : numpy.ndarray, shape (3,), optional
        The wind, NED, m/s (None: calm air); the turns are flown through the air and drift with it.
    track_ref, vz_ref, gs_ref : float, optional
        The reference values (the mission's ground track, rad; NED vertical speed, m/s; ground
        speed, m/s), index 0 of each band; by default the present ones.
    recovery : bool
        Also compute :attr:`Band.t_regain` and :attr:`Band.nmac` (else None; the resolution
        needs them only when no candidate is free).

    Returns
    -------
    Bands
    """
    own = OwnshipNow.from_velocity(v_own_n, wind_n)
    track_ref = own.track if track_ref is None else float(track_ref)
    vz_ref = own.v_n[2] if vz_ref is None else float(vz_ref)
    gs_ref = own.ground_speed if gs_ref is None else float(gs_ref)
    tracks, vz, gs = candidate_grids(own, perf, cfg, track_ref, vz_ref, gs_ref)
    dims = (
        _track_candidates(own, perf, tracks),
        _vertical_candidates(own, perf, vz),
        _speed_candidates(own, perf, gs),
    )
    p_own_n = np.asarray(p_own_n, float).reshape(3)
    rel_p = np.asarray(p_intr_n, float).reshape(-1, 3) - p_own_n
    v_i = np.asarray(v_intr_n, float).reshape(-1, 3)
    near = _within_reach(own, perf, cfg, rel_p, v_i)
    bands, finish = _evaluate(own, perf, cfg, float(p_own_n[2]), rel_p[near], v_i[near], dims)
    if not near.all():  # the intruders out of reach lose well clear with no candidate
        bands = [_widen(b, near) for b in bands]
    out = Bands(*bands, look_ahead=cfg.look_ahead, airspeed=own.airspeed, _recovery=finish)
    return out.with_recovery() if recovery else out


def _within_reach(own: OwnshipNow, perf: OwnshipPerformance, cfg: BandSettings, rel_p, v_i) -> np.ndarray:
    """The intruders that some candidate could bring into the well-clear volume within the look-ahead.

    The separation closes at most at the sum of the speeds: horizontally the intruder's plus the
    fastest ground speed the ownship can fly, vertically the intruder's plus the faster vertical limit.
    """
    T = cfg.look_ahead
    wind = math.hypot(*own.wind_ne)
    own_h = max(perf.speed_max, own.airspeed) + wind
    own_v = max(perf.climb_rate_max, perf.descent_rate_max, abs(own.v_n[2]))
    reach_h = (np.hypot(v_i[:, 0], v_i[:, 1]) + own_h) * T + max(cfg.volume.dmod, cfg.volume.hmd)
    reach_v = (np.abs(v_i[:, 2]) + own_v) * T + cfg.volume.z_thr
    return (np.hypot(rel_p[:, 0], rel_p[:, 1]) <= reach_h) & (np.abs(rel_p[:, 2]) <= reach_v)


def _widen(band: Band, near: np.ndarray) -> Band:
    """The band with the columns of the intruders out of reach put back (never a loss of well clear)."""
    n_c = len(band.values)
    t_each = np.full((n_c, len(near)), np.inf)
    t_each[:, near] = band.t_lowc_each
    return dataclasses.replace(band, t_lowc_each=t_each)


def _chord_counts(own: OwnshipNow, perf: OwnshipPerformance, cfg: BandSettings) -> tuple[int, int, int]:
    """Chords per path of each kind: the latency, then ``piece_dt`` each to the end of the longer
    manoeuvre of the two directions (the half turn, the vertical or the speed ramp to its limit)."""
    vd = own.v_n[2]
    gs_lo, gs_hi = own.speed_limits(perf)
    gs0 = own.ground_speed
    spans = (
        math.pi / perf.turn_rate(own.airspeed),
        max(vd + perf.climb_rate_max, perf.descent_rate_max - vd, 0.0) / perf.vertical_accel,
        max(gs_hi - gs0, gs0 - gs_lo, 0.0) / perf.accel,
    )
    span_max = max(cfg.look_ahead - perf.latency, 0.0)
    return tuple(1 + max(math.ceil(min(x, span_max) / cfg.piece_dt - 1e-9), 0) for x in spans)


@dataclass(frozen=True)
class _Layout:
    """The chords of the six paths, one path after the other (ragged), for given chord counts."""

    times: tuple[np.ndarray, ...]  # per kind: the chords' start and end times of both paths, (4 n,)
    d: tuple[np.ndarray, ...]  # per kind: their directions, (4 n,)
    inv_dt: tuple[np.ndarray, ...]  # per kind: 1 / the chords' durations, (2 n, 1)
    t0: np.ndarray  # (M,) start times of all chords
    offsets: np.ndarray  # (6,) first chord of each path
    durations: np.ndarray  # (M,) the chords' durations


@functools.lru_cache(maxsize=64)
def _layout(n_k: tuple[int, int, int], lat: float, dt: float) -> _Layout:
    """The chord layout (a cache: it changes only with the chord counts)."""
    times, d, inv_dt, t0s, durations = [], [], [], [], []
    for kind, n in enumerate(n_k):
        t1 = lat + dt * np.arange(n, dtype=float)
        t0 = np.concatenate([[0.0], t1[:-1]])
        da, db = _DIRECTIONS[kind]
        times.append(np.concatenate([t0, t0, t1, t1]))
        d.append(np.repeat([da, db, da, db], n))
        inv_dt.append(np.tile(1.0 / (t1 - t0), 2)[:, None])
        t0s += [t0, t0]
        durations += [t1 - t0, t1 - t0]
    counts = np.repeat(n_k, 2)
    offsets = np.concatenate([[0], np.cumsum(counts)[:-1]])
    return _Layout(tuple(times), tuple(d), tuple(inv_dt), np.concatenate(t0s), offsets, np.concatenate(durations))


def _evaluate(own, perf, cfg, z_n: float, rel_p, v_i, dims) -> tuple[list[Band], Callable]:
    """Evaluate the candidates of every kind against every intruder, in one vectorised pass; and a
    function that computes the recovery terms (the regain times and the NMACs) from the same lines."""
    T, lat, dt = cfg.look_ahead, perf.latency, cfg.piece_dt
    n_i = len(rel_p)
    n_k = _chord_counts(own, perf, cfg)
    lay = _layout(n_k, lat, dt)
    # Per kind, one call for the chords' ends of both paths and the candidates' leaving points.
    p0s, v0s, p_leave, path = [], [], [], []
    for kind, c in enumerate(dims):
        m = 2 * n_k[kind]
        t = np.concatenate([lay.times[kind], c.t_leave])
        P = _positions(own, perf, kind, t, np.concatenate([lay.d[kind], c.d]))
        p0s.append(P[:m])
        v0s.append((P[m : 2 * m] - P[:m]) * lay.inv_dt[kind])
        p_leave.append(P[2 * m :])
        path.append(2 * kind + (c.d == _DIRECTIONS[kind][1]))
    t0, P0, V0, offsets = lay.t0, np.concatenate(p0s), np.concatenate(v0s), lay.offsets
    n_m = len(t0)
    # The vertical candidates that end the look-ahead beyond an altitude limit, moving away from it.
    vz, t_v = dims[1].values, dims[1].t_leave
    alt_end = -(z_n + p_leave[1][:, 2] + vz * np.maximum(T - t_v, 0.0))
    dims[1].feasible = dims[1].feasible & ((alt_end >= perf.altitude_min) | (vz <= 0.0))
    dims[1].feasible &= (alt_end <= perf.altitude_max) | (vz >= 0.0)

    # The chords of the six paths (M) and every candidate's straight line after its manoeuvre (C), as
    # one set of straight relative lines: start time, ownship displacement and velocity, duration.
    path = np.concatenate(path)
    t_c = np.concatenate([c.t_leave for c in dims])
    p_c = np.concatenate(p_leave)
    v_c = np.concatenate([c.v_after for c in dims])
    n_c = len(t_c)
    tc = t_c[:, None]
    t_all = np.concatenate([t0, t_c])
    s_all = rel_p[None, :, :] + v_i[None, :, :] * t_all[:, None, None] - np.concatenate([P0, p_c])[:, None, :]
    v_all = v_i[None, :, :] - np.concatenate([V0, v_c])[:, None, :]
    rest = np.maximum(T - t_c, 0.0)
    durations = np.concatenate([lay.durations, rest])[:, None]
    lo, hi = _windows(s_all, v_all, durations, cfg.volume)
    lo1, hi1, lo2, hi2 = lo[:n_m], hi[:n_m], lo[n_m:], hi[n_m:]
    viol = lo1 <= hi1
    a_k = np.where(viol, t0[:, None] + lo1, np.inf)  # (M, I)
    viol2 = lo2 <= hi2
    # On the common path up to t_leave: the first violation (before t_leave if at all).
    f = np.minimum.reduceat(a_k, offsets, axis=0)[path] if n_i else np.zeros((n_c, 0))  # (C, I)
    first = np.where(f <= tc, f, np.where(viol2, tc + lo2, np.inf))

    def finish() -> tuple[np.ndarray, np.ndarray]:
        n_lo, n_hi = _nmac_windows(s_all, v_all, durations, cfg.nmac)
        nmac_win = (n_lo[:n_m], n_hi[:n_m], n_lo[n_m:], n_hi[n_m:])
        return _recovery_terms(viol, t0, hi1, a_k, viol2, tc, hi2, nmac_win, offsets, path, t_c, n_k, dims, lat, dt)

    out = []
    start = 0
    t_lowc = first.min(axis=1, initial=np.inf)
    for c in dims:
        sl = slice(start, start + len(c.values))
        start = sl.stop
        first_c = first[sl]
        out.append(
            Band(
                values=c.values,
                feasible=c.feasible,
                t_lowc=t_lowc[sl],
                t_regain=None,
                nmac=None,
                t_leave=c.t_leave,
                t_lowc_each=first_c,
                p_leave=p_c[sl],
                v_after=c.v_after,
            )
        )
    return out, finish


def crosses_ahead(band: Band, rel_p: np.ndarray, v_intr_n: np.ndarray, look_ahead: float) -> np.ndarray:
    """Whether each candidate's straight line, after its manoeuvre, crosses an intruder's track ahead of
    it within the look-ahead (what the give-way aircraft of a converging pair must not do), shape (C, I).

    The ownship's lateral offset from the intruder's track line ``l(tau) = -s . n + (v_c . n) tau``
    (``s`` the relative position when the manoeuvre ends, ``n`` the track's left normal) is zero at
    ``tau_x = (s . n) / (v_c . n)``; the crossing is ahead when the intruder has not reached that point
    yet: ``(s + v tau_x) . u < 0`` with ``v`` the relative velocity and ``u`` the intruder's track.

    Parameters
    ----------
    band : Band
    rel_p : numpy.ndarray, shape (I, 3)
        The intruders' positions relative to the ownship now, NED, m.
    v_intr_n : numpy.ndarray, shape (I, 3)
        Their ground velocities, NED, m/s.
    look_ahead : float
        s.
    """
    v_i = np.asarray(v_intr_n, float).reshape(-1, 3)
    tc = band.t_leave[:, None]
    s2 = np.asarray(rel_p, float).reshape(-1, 3)[None] + v_i[None] * tc[:, :, None] - band.p_leave[:, None, :]
    v_c = band.v_after
    v2 = v_i[None] - v_c[:, None, :]
    rest = np.maximum(look_ahead - tc, 0.0)
    vi_h = np.hypot(v_i[:, 0], v_i[:, 1])
    inv = 1.0 / np.where(vi_h > 0.0, vi_h, 1.0)
    ux, uy = v_i[:, 0] * inv, v_i[:, 1] * inv  # (I,)
    sn = -s2[..., 0] * uy + s2[..., 1] * ux  # (C, I): s . n with n = (-uy, ux)
    vn = -v_c[:, None, 0] * uy + v_c[:, None, 1] * ux
    moving = np.abs(vn) > 1e-9
    tau_x = sn / np.where(moving, vn, 1.0)
    along = (s2[..., 0] + v2[..., 0] * tau_x) * ux + (s2[..., 1] + v2[..., 1] * tau_x) * uy
    return moving & (vi_h > 0.0) & (tau_x >= 0.0) & (tau_x <= rest) & (along < 0.0)


def _recovery_terms(viol, t0, hi1, a_k, viol2, tc, hi2, nmac_win, offsets, path, t_c, n_k, dims, lat, dt):
    """The end of the last violation and any NMAC, per candidate, shapes (C,).

    A chord's violation ends before the next chord starts, so the end of the last one before
    ``t_leave`` is in the chord holding ``t_leave`` or else in the last violated chord before it.
    """
    n_m, n_i = viol.shape
    n_c = len(t_c)
    b_k = np.where(viol, t0[:, None] + hi1, -np.inf)
    off = offsets[path]
    n_path = np.concatenate([np.full(len(c.values), n) for c, n in zip(dims, n_k)])
    j_local = np.where(t_c < lat, 0, 1 + np.floor((t_c - lat) / dt)).astype(int)
    j = off + np.minimum(j_local, n_path - 1)  # the chord holding t_leave
    last_viol = np.maximum.accumulate(np.where(viol, np.arange(n_m)[:, None], -1), axis=0)  # (M, I)
    before = last_viol[np.maximum(j - 1, 0)]
    ok_before = (j > off)[:, None] & (before >= off[:, None])
    cum_before = np.where(ok_before, b_k[np.maximum(before, 0), np.arange(n_i)[None, :]], -np.inf)
    in_j = np.where(a_k[j] <= tc, np.minimum(b_k[j], tc), -np.inf)
    last = np.maximum(np.maximum(cum_before, in_j), np.where(viol2, tc + hi2, -np.inf))
    n_lo1, n_hi1, n_lo2, n_hi2 = nmac_win
    n1 = np.where(n_lo1 <= n_hi1, t0[:, None] + n_lo1, np.inf)
    nmac_path = np.minimum.reduceat(n1, offsets, axis=0)[path] if n_i else np.zeros((n_c, 0))
    nmac = (nmac_path <= tc) | (n_lo2 <= n_hi2)
    return np.maximum(last.max(axis=1, initial=0.0), 0.0), nmac.any(axis=1)


def lowc_turning(
    rel_p: np.ndarray,
    v_intr_n: np.ndarray,
    turn_rate: np.ndarray,
    v_own_n: np.ndarray,
    cfg: BandSettings = BandSettings(),
) -> np.ndarray:
    """First loss of well clear within the look-ahead of a straight-flying ownship against intruders that
    keep turning at constant rates (their track rates), shape (I,), s; ``inf`` if none.

    Each intruder flies a circle over the ground at its present horizontal speed ``V`` and rate
    ``omega``: ``p(t) = p + (V / omega) [sin(chi + omega t) - sin chi, cos chi - cos(chi + omega t)]``,
    its vertical speed held. The relative path is cut into chords of :attr:`BandSettings.piece_dt`, each a
    straight relative line (:func:`lowc_window`), as the ownship's turns of the bands are.

    Parameters
    ----------
    rel_p : numpy.ndarray, shape (I, 3)
        The intruders' positions relative to the ownship, NED, m.
    v_intr_n : numpy.ndarray, shape (I, 3)
        Their ground velocities, NED, m/s.
    turn_rate : numpy.ndarray, shape (I,)
        Their track rates, rad/s, each non-zero (positive: turning right, clockwise seen from above).
    v_own_n : numpy.ndarray, shape (3,)
        The ownship's ground velocity, held, NED, m/s.
    cfg : BandSettings
    """
    rel_p = np.asarray(rel_p, float).reshape(-1, 3)
    v_i = np.asarray(v_intr_n, float).reshape(-1, 3)
    w = np.asarray(turn_rate, float).reshape(-1)
    vo = np.asarray(v_own_n, float).reshape(3)
    T, dt = cfg.look_ahead, cfg.piece_dt
    n = max(math.ceil(T / dt - 1e-9), 1)
    t = np.minimum(dt * np.arange(n + 1, dtype=float), T)[:, None]  # (K + 1, 1) the chords' ends
    chi = np.arctan2(v_i[:, 1], v_i[:, 0])
    k = np.hypot(v_i[:, 0], v_i[:, 1]) / w  # the signed turn radius, m
    psi = chi + w * t
    s = np.empty((n + 1, len(w), 3))
    s[..., 0] = rel_p[:, 0] + k * (np.sin(psi) - np.sin(chi)) - vo[0] * t
    s[..., 1] = rel_p[:, 1] + k * (np.cos(chi) - np.cos(psi)) - vo[1] * t
    s[..., 2] = rel_p[:, 2] + (v_i[:, 2] - vo[2]) * t
    dur = t[1:] - t[:-1]  # (K, 1)
    v = (s[1:] - s[:-1]) * (1.0 / dur)[..., None]
    lo, hi = _windows(s[:-1], v, dur, cfg.volume)
    first = np.where(lo <= hi, t[:-1] + lo, np.inf)
    return first.min(axis=0, initial=np.inf)
