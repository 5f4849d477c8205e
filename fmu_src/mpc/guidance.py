"""Waypoint guidance: fly-by and fly-over turns, line-of-sight tracking, and the MPC references.

The mission path
----------------
The guidance follows the legs of a mission; the first leg starts where the aircraft was at
initialisation. Every waypoint but the last is a turn from its incoming to its outgoing leg:

* **fly-by** (the default, as in DO-236): the path leaves the incoming leg at the
  *anticipation distance* ``d = R tan(|dchi| / 2)`` before the waypoint and follows a circular
  arc of ground radius ``R`` tangent to both legs, so that it passes the waypoint at the
  *passing distance* ``R (1 / cos(dchi / 2) - 1)`` on the inside of the turn (:func:`turn_geometry`).
  ``R = V_a (V_a + |w|) / (g tan(phi_turn))`` is the radius that the airspeed ``V_a`` flies at
  a bank of at most ``phi_turn`` also at the ground speed ``V_a + |w|`` of a tail wind ``w``.
  Where the legs are shorter than twice ``d``, ``d`` is cut to half the shorter leg and the radius
  with it (the bank reference then saturates at its limit). Turns through more than
  :data:`FLYBY_MAX_TURN` are flown over, as the standard's fly-by turns stop there too.
* **fly-over** (chosen per waypoint): the path runs to the waypoint; the waypoint is
  sequenced within the acceptance radius or on passing the plane through it normal to the
  leg, and the aircraft then turns onto the next leg and intercepts it.

The last waypoint is flown over; after it the aircraft holds the last leg's course and the
last waypoint's altitude. A waypoint is sequenced (``index`` moves on, and with it the altitude
target) where its turn starts. An aircraft more than half a turn radius off its leg when a
fly-by turn starts (after an avoidance manoeuvre, say) intercepts the next leg directly.

Tracking and references
-----------------------
The lateral law is a line-of-sight law ``chi_cmd = chi_path - atan(e / L)`` on the cross-track
error ``e`` (right of the path positive) from the active leg or arc, corrected for the crab
angle so that the course, not the heading, follows the path. Over the prediction grid the
heading references follow the path ahead (:meth:`WaypointGuidance.path_ahead`): its course at the
distance the aircraft covers by each node, at the ground speed of the wind triangle, so that the
plan rolls into a turn before it starts instead of reacting to it; the bank references are those of
the coordinated turn at the reference turn rate. An error from the path is taken out by a
closed-form, rate-limited first-order response on top. Altitude targets the active waypoint's
altitude, rate-limited to the climb angle.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from plant.state import I_PHI, I_PSI, I_THETA, I_U, I_ZD, N_X, RATE

#: Reference turns bank at this fraction of the bank limit (the rest is the margin of the tracking).
TURN_BANK_FRACTION = 0.75
#: Largest turn flown by; larger ones are flown over, rad.
FLYBY_MAX_TURN = math.radians(120.0)
#: Largest crab angle the heading references take, rad.
CRAB_MAX = 0.5


def wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    """Wrap an angle to (-pi, pi], rad (a float for a scalar, else an array)."""
    if np.ndim(a) == 0:  # the controller's scalars: Python's float modulo, as np.mod, without array calls
        w = math.pi - (math.pi - float(a)) % (2.0 * math.pi)
        return w + 2.0 * math.pi if w <= -math.pi else w  # the modulo can round up to exactly 2 pi
    w = np.pi - np.mod(np.pi - np.asarray(a, float), 2.0 * np.pi)
    return np.where(w <= -np.pi, w + 2.0 * np.pi, w)


@dataclass(frozen=True)
class GuidanceConfig:
    """Guidance settings (SI units).

    Attributes
    ----------
    speed_cmd : float
        Commanded speed, m/s (the airspeed of the turn radius).
    acceptance_radius : float
        Horizontal arrival radius of fly-over waypoints and of the last one, m.
    los_distance : float
        Line-of-sight look-ahead distance ``L``, m.
    bank_turn : float
        Bank angle of the reference turns, rad.
    climb_angle_max : float
        Largest flight-path angle of the altitude reference, rad.
    g : float
        Gravity, m/s^2.
    heading_gain, altitude_gain : float
        Bandwidth of the first-order reference responses, 1/s.
    bank_ref_max : float
        Largest bank angle of the references, rad (where a short leg's turn or an error to take
        out asks for more).
    """

    speed_cmd: float
    acceptance_radius: float
    los_distance: float
    bank_turn: float
    climb_angle_max: float
    g: float
    heading_gain: float = 0.4
    altitude_gain: float = 0.08
    bank_ref_max: float = 1.4


@dataclass(frozen=True)
class Turn:
    """The turn at one waypoint, horizontal geometry.

    Attributes
    ----------
    angle : float
        Outgoing minus incoming leg course, wrapped to (-pi, pi]; positive is a right turn, rad.
    radius : float
        Ground radius of the arc, m.
    anticipation : float
        Distance before the waypoint where the turn starts, m (0 for a fly-over).
    fly_by : bool
        Flown by (an arc tangent to both legs) rather than over.
    passing_distance : float
        Closest horizontal distance of the fly-by arc to the waypoint, m (0 for a fly-over).
    """

    angle: float
    radius: float
    anticipation: float
    fly_by: bool
    passing_distance: float


def turn_radius(airspeed: float, wind_speed: float, bank: float, g: float) -> float:
    """Ground radius ``V_a (V_a + |w|) / (g tan(bank))`` that needs at most ``bank`` in the wind, m.

    At ground speed ``V_g`` on an arc of radius ``R`` the heading turns at about ``V_g / R``,
    which a coordinated turn at airspeed ``V_a`` flies at ``tan(phi) = V_a V_g / (g R)``; the
    largest ground speed is ``V_a + |w|``.
    """
    return airspeed * (airspeed + abs(wind_speed)) / (g * math.tan(bank))


def turn_geometry(
    p_prev: np.ndarray,
    p_wp: np.ndarray,
    p_next: np.ndarray,
    fly_over: bool,
    radius: float,
) -> Turn:
    """The turn at waypoint ``p_wp`` between the legs from ``p_prev`` and to ``p_next``.

    Parameters
    ----------
    p_prev, p_wp, p_next : numpy.ndarray, shape (>= 2,)
        Start of the incoming leg, the waypoint, end of the outgoing leg; north and east, m.
    fly_over : bool
        The waypoint is to be flown over.
    radius : float
        Turn radius at the reference bank (:func:`turn_radius`), m.

    Returns
    -------
    Turn
        A fly-over for ``fly_over`` or a turn through more than :data:`FLYBY_MAX_TURN`.
    """
    ax, ay = float(p_wp[0] - p_prev[0]), float(p_wp[1] - p_prev[1])
    bx, by = float(p_next[0] - p_wp[0]), float(p_next[1] - p_wp[1])
    angle = float(wrap_angle(math.atan2(by, bx) - math.atan2(ay, ax)))
    if fly_over or abs(angle) > FLYBY_MAX_TURN:
        return Turn(angle, radius, 0.0, False, 0.0)
    half = 0.5 * abs(angle)
    d = radius * math.tan(half)
    d_max = 0.5 * min(math.hypot(ax, ay), math.hypot(bx, by))
    if d > d_max:  # legs too short for the turn at the reference bank: a tighter one
        d = d_max
        radius = d / math.tan(half)
    return Turn(angle, radius, d, True, radius * (1.0 / math.cos(half) - 1.0))


def mission_turns(
    start_n: np.ndarray,
    waypoints_n: np.ndarray,
    fly_over: Sequence[bool],
    radius: float,
) -> list[Turn]:
    """The turn at every waypoint that has a next one (all but the last), as the guidance flies it.

    Parameters
    ----------
    start_n : numpy.ndarray, shape (>= 2,)
        Start of the first leg, NED, m.
    waypoints_n : numpy.ndarray, shape (M, >= 2)
        NED, m.
    fly_over : sequence of bool, length M
    radius : float
        Turn radius at the reference bank (:func:`turn_radius`), m.

    Returns
    -------
    list of Turn, length ``max(M - 1, 0)``
    """
    pts = np.vstack([np.asarray(start_n, float)[:2], np.asarray(waypoints_n, float).reshape(-1, 3)[:, :2]])
    return [turn_geometry(pts[i], pts[i + 1], pts[i + 2], bool(fly_over[i]), radius) for i in range(len(pts) - 2)]


def rate_limited_response(delta, tau: np.ndarray, gain, rate_max) -> tuple:
    """Closed-form response of ``y' = clip(gain (delta - y), -rate_max, rate_max)``, ``y(0) = 0``.

    Parameters
    ----------
    delta, gain, rate_max : float or numpy.ndarray, shape (M,)
        Step to follow, bandwidth (1/s) and rate limit; arrays give ``M`` responses at once.
    tau : numpy.ndarray, shape (K,)
        Times after now, s.

    Returns
    -------
    (y, y_dot) : tuple of numpy.ndarray, shape (K,) or (M, K)
    """
    delta = np.asarray(delta, float)[..., None]
    gain = np.asarray(gain, float)[..., None]
    rate_max = np.asarray(rate_max, float)[..., None]
    # (Few numpy calls: at the controller's sizes each costs microseconds, the arithmetic nothing.)
    mag = np.abs(delta)
    sign = np.copysign(1.0, delta)
    knee = rate_max / gain  # error below which the response is linear
    t_sw = np.maximum(0.0, (mag - knee) / rate_max)
    err = np.where(tau < t_sw, mag - rate_max * tau, np.minimum(mag, knee) * np.exp(gain * (t_sw - tau)))
    # At the rate limit while the error exceeds the knee, exponential below it.
    rate = np.minimum(gain * err, rate_max)
    return sign * (mag - err), sign * rate


@dataclass(frozen=True)
class PathAhead:
    """The path's heading over the prediction nodes, relative to now.

    Attributes
    ----------
    heading_change : numpy.ndarray, shape (K,)
        Heading that follows the path at each node minus the one that follows it now, rad
        (unwrapped): the course change minus the change of the crab angle.
    turn_rate : numpy.ndarray, shape (K,)
        Course rate of the path at each node, rad/s (positive to the right).
    """

    heading_change: np.ndarray
    turn_rate: np.ndarray


_SIN_CRAB_MAX = math.sin(CRAB_MAX)


def _wind_triangle(chi: np.ndarray | float, airspeed: float, wind_ne: tuple[float, float]):
    """Ground speed (m/s) and crab angle (rad, heading minus course) on course ``chi`` in a wind."""
    wn, we = wind_ne
    c, s = np.cos(chi), np.sin(chi)
    along, cross = wn * c + we * s, -wn * s + we * c
    ratio = np.minimum(np.maximum(cross * (1.0 / airspeed), -_SIN_CRAB_MAX), _SIN_CRAB_MAX)
    # The heading points into the cross wind: heading = course - asin(cross / V_a). A head wind
    # stronger than the airspeed would move the aircraft backwards along its path: the progress
    # along it is taken as at least 1 m/s, so the distances ahead stay increasing.
    return np.maximum(along + airspeed * np.sqrt(1.0 - ratio * ratio), 1.0), -np.arcsin(ratio)


class WaypointGuidance:
    """Mission state machine and reference generator.

    Parameters
    ----------
    waypoints_n : numpy.ndarray, shape (M, 3)
        Waypoints, NED, m. ``M = 0`` holds the initial heading and altitude.
    cfg : GuidanceConfig
    start_n : numpy.ndarray, shape (3,)
        Where the first leg starts (the initial position), NED, m.
    heading0 : float
        Initial heading, used as the course when there is no mission, rad.
    fly_over : sequence of bool, length M, optional
        The waypoints to fly over; all are flown by if omitted.
    """

    def __init__(
        self,
        waypoints_n: np.ndarray,
        cfg: GuidanceConfig,
        start_n: np.ndarray,
        heading0: float,
        fly_over: Sequence[bool] | None = None,
    ) -> None:
        self.wp = np.asarray(waypoints_n, float).reshape(-1, 3)
        self.fly_over = tuple(bool(f) for f in (fly_over if fly_over is not None else [False] * len(self.wp)))
        if len(self.fly_over) != len(self.wp):
            raise ValueError(f"fly_over has {len(self.fly_over)} entries for {len(self.wp)} waypoints")
        self.cfg = cfg
        self.index = 0
        self.start = np.asarray(start_n, float).copy()
        self.leg_start = self.start.copy()
        self.complete = len(self.wp) == 0
        self.final_course = float(heading0)
        self.final_z = float(start_n[2])
        #: The fly-by arc being flown, or None: centre (north, east, m), radius (m), direction
        #: (+1 right), exit point (north, east, m) and outgoing course (rad).
        self.arc: dict | None = None
        self.wind_speed = 0.0  # horizontal wind the next turns are sized for, m/s
        self._turns: dict[tuple[int, float], Turn] = {}  # turn geometry by waypoint and wind speed
        # Bandwidths and rate limits of the heading and altitude reference responses.
        turn_rate = cfg.g * math.tan(cfg.bank_turn) / cfg.speed_cmd
        climb_rate = cfg.speed_cmd * math.sin(cfg.climb_angle_max)
        self._resp = (np.array([cfg.heading_gain, cfg.altitude_gain]), np.array([turn_rate, climb_rate]))
        self._rate_max = cfg.g * math.tan(cfg.bank_ref_max) / cfg.speed_cmd
        if len(self.wp):
            self._set_final_from_last_leg()

    def _set_final_from_last_leg(self) -> None:
        a = self.wp[-2] if len(self.wp) > 1 else self.leg_start
        d = self.wp[-1] - a
        self.final_course = float(np.arctan2(d[1], d[0]))
        self.final_z = float(self.wp[-1, 2])

    # --- state for FMU save/restore ---------------------------------------------------------
    def get_state(self) -> dict:
        """Hidden state, JSON-serialisable."""
        return {
            "index": self.index,
            "start": self.start.tolist(),
            "leg_start": self.leg_start.tolist(),
            "complete": self.complete,
            "final_course": self.final_course,
            "final_z": self.final_z,
            "arc": self.arc,
            "wind_speed": self.wind_speed,
        }

    def set_state(self, s: dict) -> None:
        """Restore :meth:`get_state`."""
        self.index = int(s["index"])
        self.start = np.asarray(s["start"], float)
        self._turns.clear()  # sized from the start
        self.leg_start = np.asarray(s["leg_start"], float)
        self.complete = bool(s["complete"])
        self.final_course = float(s["final_course"])
        self.final_z = float(s["final_z"])
        self.arc = None if s["arc"] is None else dict(s["arc"])
        self.wind_speed = float(s["wind_speed"])

    # --- geometry -----------------------------------------------------------------------------
    def turn(self, i: int) -> Turn | None:
        """The turn at waypoint ``i`` for the current wind, or None for the last waypoint."""
        if i + 1 >= len(self.wp):
            return None
        key = (i, self.wind_speed)
        t = self._turns.get(key)
        if t is None:
            if len(self._turns) > 4 * len(self.wp):  # a wind that keeps changing: keep the cache small
                self._turns.clear()
            prev = self.start if i == 0 else self.wp[i - 1]
            c = self.cfg
            radius = turn_radius(c.speed_cmd, self.wind_speed, c.bank_turn, c.g)
            t = self._turns[key] = turn_geometry(prev, self.wp[i], self.wp[i + 1], self.fly_over[i], radius)
        return t

    def _leg(self, i: int) -> tuple[float, float, float]:
        """Unit direction (north, east) and length (m) of leg ``i`` (ending at waypoint ``i``)."""
        a = self.start if i == 0 else self.wp[i - 1]
        lx, ly = float(self.wp[i, 0] - a[0]), float(self.wp[i, 1] - a[1])
        ln = max(math.hypot(lx, ly), 1e-9)
        return lx / ln, ly / ln, ln

    def _start_arc(self, i: int, t: Turn, e_line: float) -> None:
        """Enter the fly-by arc of waypoint ``i`` (unless the aircraft is far off its leg)."""
        if t.angle == 0.0 or abs(e_line) > 0.5 * t.radius:
            self.arc = None
            return
        tx, ty, _ = self._leg(i)
        ux, uy, _ = self._leg(i + 1)
        sgn = 1.0 if t.angle > 0 else -1.0
        wx, wy = float(self.wp[i, 0]), float(self.wp[i, 1])
        ex, ey = wx - t.anticipation * tx, wy - t.anticipation * ty  # the arc's entry point
        self.arc = {
            "centre": [ex - sgn * t.radius * ty, ey + sgn * t.radius * tx],  # right normal is (-ty, tx)
            "radius": t.radius,
            "direction": sgn,
            "exit": [wx + t.anticipation * ux, wy + t.anticipation * uy],
            "course_out": math.atan2(uy, ux),
        }

    # --- guidance ---------------------------------------------------------------------------
    def update(self, p_n: np.ndarray, wind_n: np.ndarray | None = None) -> None:
        """Advance the mission for the position ``p_n`` (NED, m) in the wind ``wind_n`` (NED, m/s)."""
        self.wind_speed = 0.0 if wind_n is None else math.hypot(float(wind_n[0]), float(wind_n[1]))
        px, py = float(p_n[0]), float(p_n[1])
        while not self.complete:
            arc = self.arc
            if arc is not None:
                cx, cy = arc["centre"]
                ux, uy = math.cos(arc["course_out"]), math.sin(arc["course_out"])
                past_exit = (px - arc["exit"][0]) * ux + (py - arc["exit"][1]) * uy >= 0.0
                lost = abs(math.hypot(px - cx, py - cy) - arc["radius"]) > arc["radius"]
                if not (past_exit or lost):
                    break
                self.arc = None
                continue
            i = self.index
            wx, wy = float(self.wp[i, 0]), float(self.wp[i, 1])
            tx, ty, _ = self._leg(i)
            to_go = (wx - px) * tx + (wy - py) * ty
            t = self.turn(i)
            e_line = self._path_here(p_n)[1]  # no arc yet: the leg's cross-track
            if t is not None and t.fly_by:
                if to_go > t.anticipation or abs(e_line) > self._far_off():
                    break
                self._start_arc(i, t, e_line)
            else:
                arrived = math.hypot(px - wx, py - wy) <= self.cfg.acceptance_radius
                if not (arrived or (to_go <= 0.0 and abs(e_line) <= self._far_off())):
                    break
            self.leg_start = self.wp[i].copy()
            self.index += 1
            if self.index >= len(self.wp):
                self.complete = True

    def _far_off(self) -> float:
        """Farther than this from its leg (m), the aircraft does not pass the active waypoint: half the
        radius of the reference turn in the present wind (a fly-by turn starts only within it)."""
        c = self.cfg
        return 0.5 * turn_radius(c.speed_cmd, self.wind_speed, c.bank_turn, c.g)

    def direct_to(self, p_n: np.ndarray) -> bool:
        """The aircraft is where the active waypoint would be passed (the start of its fly-by turn, or
        abeam a fly-over or the last waypoint) but farther than :meth:`_far_off` from the leg (an
        avoidance carried it there): the waypoint is not skipped, the guidance flies straight to it.

        :meth:`update` passes it once the aircraft is back within that distance of the leg (or within
        the acceptance radius of a fly-over or last waypoint). This is the same test as there, for the
        position ``p_n`` (NED, m) of the last :meth:`update`.
        """
        if self.complete or self.arc is not None:
            return False
        i = self.index
        tx, ty, _ = self._leg(i)
        px, py = float(p_n[0]), float(p_n[1])
        wx, wy = float(self.wp[i, 0]), float(self.wp[i, 1])
        to_go = (wx - px) * tx + (wy - py) * ty
        t = self.turn(i)
        at = to_go <= (t.anticipation if t is not None and t.fly_by else 0.0)
        return at and abs(self._path_here(p_n)[1]) > self._far_off()

    def _path_here(self, p_n: np.ndarray) -> tuple[float, float]:
        """Course of the active path (leg or arc) at the position (rad) and the cross-track error (m)."""
        px, py = float(p_n[0]), float(p_n[1])
        if self.complete:
            return self.final_course, 0.0
        arc = self.arc
        if arc is not None:
            rx, ry = px - arc["centre"][0], py - arc["centre"][1]
            sgn = arc["direction"]
            # Tangent of the arc through the position's radial; inside the arc is right of a right turn.
            return math.atan2(ry, rx) + sgn * 0.5 * math.pi, sgn * (arc["radius"] - math.hypot(rx, ry))
        tx, ty, _ = self._leg(self.index)
        return math.atan2(ty, tx), (px - float(self.leg_start[0])) * -ty + (py - float(self.leg_start[1])) * tx

    def commands(self, p_n: np.ndarray, v_n: np.ndarray, psi: float) -> tuple[float, float, float]:
        """Heading command, target down-position and cross-track error.

        Returns
        -------
        psi_cmd : float
            Heading command, rad (wrapped): the line-of-sight course (the course straight to the
            waypoint while :meth:`direct_to`) minus the measured crab.
        z_target : float
            Target NED down position, m.
        cross_track : float
            Signed distance right of the active leg or fly-by arc, m (0 when the mission is complete).
        """
        chi_path, e = self._path_here(p_n)
        if self.direct_to(p_n):  # straight to the waypoint; the cross-track is still the leg's
            i = self.index
            chi_cmd = math.atan2(float(self.wp[i, 1]) - float(p_n[1]), float(self.wp[i, 0]) - float(p_n[0]))
        elif not self.complete:
            chi_cmd = chi_path - math.atan(e / self.cfg.los_distance)
        else:
            chi_cmd = chi_path
        z_t = self.final_z if self.complete else float(self.wp[self.index][2])
        ground = math.hypot(float(v_n[0]), float(v_n[1]))
        crab = float(wrap_angle(math.atan2(v_n[1], v_n[0]) - psi)) if ground > 1.0 else 0.0
        crab = min(max(crab, -CRAB_MAX), CRAB_MAX)
        return float(wrap_angle(chi_cmd - crab)), z_t, e

    def _segments(self, p_n: np.ndarray, length: float) -> tuple[list[float], list[float]]:
        """The path ahead of the position as segments: lengths (m) and curvatures (1/m, + right)."""
        lengths: list[float] = []
        curv: list[float] = []
        if self.complete:
            return [math.inf], [0.0]
        px, py = float(p_n[0]), float(p_n[1])
        k = self.index
        arc = self.arc
        if arc is not None:
            chi, _ = self._path_here(p_n)
            rest = max(0.0, arc["direction"] * float(wrap_angle(arc["course_out"] - chi)))
            lengths.append(arc["radius"] * rest)
            curv.append(arc["direction"] / arc["radius"])
            to_wp = math.hypot(float(self.wp[k, 0]) - arc["exit"][0], float(self.wp[k, 1]) - arc["exit"][1])
        else:
            tx, ty, _ = self._leg(k)
            to_wp = (float(self.wp[k, 0]) - px) * tx + (float(self.wp[k, 1]) - py) * ty
        while sum(lengths) < length:
            t = self.turn(k)
            if t is None:  # the last waypoint: its leg's course is held beyond it
                break
            lengths.append(max(to_wp - t.anticipation, 0.0))
            curv.append(0.0)
            if t.angle != 0.0:
                lengths.append(t.radius * abs(t.angle))
                curv.append(math.copysign(1.0 / t.radius, t.angle))
            k += 1
            to_wp = self._leg(k)[2] - t.anticipation
        lengths.append(math.inf)
        curv.append(0.0)
        return lengths, curv

    def path_ahead(
        self, p_n: np.ndarray, v_n: np.ndarray, tau: np.ndarray, wind_n: np.ndarray | None = None
    ) -> PathAhead:
        """The path's heading change and turn rate at the prediction nodes.

        The distance covered by each node is integrated at the ground speed of the wind triangle
        on the path's course at the start of each step; without a wind it is the measured
        horizontal ground speed.

        Parameters
        ----------
        p_n, v_n : numpy.ndarray, shape (3,)
            Position (NED, m) and velocity over ground (NED, m/s).
        tau : numpy.ndarray, shape (K,)
            Node times after now, increasing, s.
        wind_n : numpy.ndarray, shape (3,), optional
            Wind, NED, m/s (None: the ground speed is the measured one, the crab constant).
        """
        V = self.cfg.speed_cmd
        wind = None if wind_n is None else (float(wind_n[0]), float(wind_n[1]))
        chi0, _ = self._path_here(p_n)
        if wind is None:
            v_g0, crab0 = max(math.hypot(float(v_n[0]), float(v_n[1])), 1.0), 0.0
        else:
            v_g0, crab0 = (float(x) for x in _wind_triangle(chi0, V, wind))
        tau = np.asarray(tau, float)
        if self.direct_to(p_n):  # straight to the waypoint
            zero = np.zeros(len(tau))
            return PathAhead(zero, zero)
        # Far enough for the fastest ground speed of the horizon (a tail wind after a turn).
        reach = (v_g0 + (0.0 if wind is None else 2.0 * math.hypot(*wind))) * float(tau[-1]) + 1.0
        lengths, curv = self._segments(p_n, reach)
        if lengths[0] >= reach:  # straight beyond the horizon (most samples): nothing changes
            zero = np.zeros(len(tau))
            return PathAhead(zero, zero)
        dt = np.diff(tau, prepend=0.0)
        lens = np.asarray(lengths)
        kap = np.asarray(curv)
        s_start = np.concatenate([[0.0], np.cumsum(lens[:-1])])
        chi_start = chi0 + np.concatenate([[0.0], np.cumsum(kap[:-1] * lens[:-1])])

        def course(s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            j = np.searchsorted(s_start, s, side="right") - 1
            return chi_start[j] + kap[j] * (s - s_start[j]), kap[j]

        if wind is None:
            s = v_g0 * tau
            chi, k = course(s)
            return PathAhead(chi - chi0, k * v_g0)
        # Distance at the ground speed of the course at the start of each step, from a first
        # guess at the present ground speed (one refinement: the course is piecewise smooth).
        chi, _ = course(v_g0 * tau)
        chi[1:] = chi[:-1]
        chi[0] = chi0
        v_g, _ = _wind_triangle(chi, V, wind)
        chi, k = course(np.cumsum(v_g * dt))
        v_g, crab = _wind_triangle(chi, V, wind)
        return PathAhead((chi - chi0) + (crab - crab0), k * v_g)

    def references(
        self,
        x0: np.ndarray,
        psi_cmd: float,
        z_target: float,
        tau: np.ndarray,
        ahead: PathAhead | None = None,
        speed: float | None = None,
    ) -> np.ndarray:
        """State references at the prediction nodes.

        Parameters
        ----------
        x0 : numpy.ndarray, shape (12,)
            Current state; ``x0[psi]`` is the heading the references start from.
        psi_cmd : float
            From :meth:`commands`, rad.
        z_target : float
            Target down position in the frame of ``x0`` (relative when ``x0`` is), m.
        tau : numpy.ndarray, shape (K,)
            Node times after now, s.
        ahead : PathAhead, optional
            The path ahead (:meth:`path_ahead`); None holds the command's heading (a straight path).
        speed : float, optional
            Body-x speed reference, m/s; default the command ``cfg.speed_cmd``.

        Returns
        -------
        numpy.ndarray, shape (K, 12)
            References; heading unwrapped around ``x0[psi]``, ``p_n_z`` in the frame of
            ``x0``; the horizontal position entries are zero (not tracked).
        """
        c = self.cfg
        V = c.speed_cmd if speed is None else float(speed)
        delta = np.array([float(wrap_angle(psi_cmd - float(x0[I_PSI]))), z_target - float(x0[I_ZD])])
        (dpsi, dz), (psi_dot, z_dot) = rate_limited_response(delta, tau, *self._resp)
        if ahead is not None:
            dpsi = dpsi + ahead.heading_change
            psi_dot = np.clip(psi_dot + ahead.turn_rate, -self._rate_max, self._rate_max)
        ref = np.zeros((len(tau), N_X))
        ref[:, I_ZD] = x0[I_ZD] + dz
        ref[:, I_U] = V
        phi = np.arctan(psi_dot * (V / c.g))
        theta = np.arcsin(np.minimum(np.maximum(z_dot * (-1.0 / V), -1.0), 1.0))
        ref[:, I_PHI] = phi
        ref[:, I_THETA] = theta
        ref[:, I_PSI] = x0[I_PSI] + dpsi
        # Body rates of a coordinated turn at the reference turn rate.
        r_turn = psi_dot * np.cos(theta)
        ref[:, RATE.start + 1] = r_turn * np.sin(phi)
        ref[:, RATE.start + 2] = r_turn * np.cos(phi)
        return ref
