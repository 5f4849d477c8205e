"""Flight-path quality of one aircraft: turns, cross-track error per leg, speed band, limit exceedances.

Pure functions on recorded arrays, one row per communication point (SI units, NED world
frame, angles in rad). Row 0 is the output before the first controller sample (the
guidance outputs are start values there), so everything read from the controller starts
at row 1. (In Gauss-Seidel order the controller outputs of row ``k`` were computed from the
state of row ``k - 1``: the leg switch and the cross-track error lag the track by one step.)

Definitions
-----------
Leg ``i``
    From waypoint ``i - 1`` (leg 0: the aircraft's initial position, where the guidance
    starts its first leg) to waypoint ``i``. Its *course* is the horizontal direction of
    that segment, ``atan2(east, north)``. Leg ``i`` is active on the rows where the
    controller's ``wp_index`` is ``i``; ``wp_index = M`` (all ``M`` waypoints done) is no leg.
Track
    Course over ground from the ground velocity, ``chi = atan2(v_n_y, v_n_x)``: in wind the
    heading differs from it by the crab angle, which is no overshoot. Undefined (NaN) below
    :data:`MIN_GROUND_SPEED` horizontally.
Settling
    On a stretch of rows (a leg), |cross-track error| has settled at the first row from which
    it stays within :data:`SETTLE_DISTANCE` for :data:`SETTLE_HOLD`, on rows of the same leg (so
    crossing the leg is not settling, and neither is entering the band shortly before the next
    switch or the end of the run). A leg on which this never happens has not settled.
Turn
    A change of the active leg between two sampled rows: ``wp_index`` increments at row
    ``k_s`` (the switch) to a new leg ``j`` (the increment to ``M`` completes the mission and
    is no turn). Its *angle* is the new leg's course minus the course of the leg active before
    the switch, wrapped to (-pi, pi]; positive is a right turn (clockwise seen from above), and
    its *direction* ``s`` is the sign of the angle. The turn's *window* runs from ``k_s`` to the
    row where the distance from the new leg's line (from the positions, :func:`leg_line_error`)
    settles (inclusive), or to the end of the leg if it never does. (A fly-by turn switches
    where its arc starts, so the window covers the arc and the roll-out onto the leg.)
Overshoot (per turn)
    The largest excursion of the track past the new leg's course in the turn direction over
    the window: ``max(0, max s * d)``, with ``d`` the track minus the new course, continuous
    over the window and starting from ``-angle + wrap_angle(chi(k_s) - previous course)`` (so a turn
    near 180 deg is not taken the wrong way round), rad. A turn of angle exactly 0 has no
    direction: its overshoot is ``max |d|``.
Counter-bank (per turn)
    The largest bank angle opposite to the turn direction over the window, ``max(0, max -s *
    phi)``, rad (``max |phi|`` for a turn of angle 0).
Settling time (per turn)
    From the switch to the settling row of the new leg, s (None if it never settles).
Cross-track error (per leg)
    The controller's ``cross_track_error``: from the active path, the leg or, in a fly-by
    turn, the arc. ``max``: the largest |cross-track error| on the leg's rows, turn included, m. ``steady``:
    the median |cross-track error| over the second half of the leg's rows from its settling
    row on, m (None if the leg never settles).
Speed band
    From :data:`SPEED_SKIP` on: the smallest and largest airspeed and horizontal ground speed,
    and their largest deviation from the speed command, in percent of the command. (The
    controller's ``speed_cmd`` is an airspeed by default, ``speed_mode`` 0, and a speed over
    ground with ``speed_mode`` 1: in wind the other speed departs from it by about the wind
    along the track.)
Limit exceedances
    For each :class:`Limit` of :data:`LIMITS` whose parameter is known: the number of rows
    on which the signal is beyond the limit, and the worst value of the signal on that side
    (also when within the limit). Every row counts, row 0 included.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from fmu_src.mpc.guidance import wrap_angle

#: |cross-track error| within this counts as on the leg, m.
SETTLE_DISTANCE = 10.0
#: ... when it stays there this long, on rows of the same leg, s.
SETTLE_HOLD = 5.0
#: The speed band starts here, s (the initial trim transient is not part of it).
SPEED_SKIP = 5.0
#: Below this horizontal ground speed the track is undefined, m/s.
MIN_GROUND_SPEED = 1.0
#: Rounding allowed when the hold time is compared with the times of the rows, s.
HOLD_ROUNDING = 1e-9
#: First row with controller outputs from a sample (row 0 holds the start values).
FIRST_SAMPLE_ROW = 1


def track_angle(v_n: np.ndarray, min_speed: float = MIN_GROUND_SPEED) -> np.ndarray:
    """Course over ground.

    Parameters
    ----------
    v_n : numpy.ndarray, shape (n, 3) or (n, 2)
        Ground velocity, NED, m/s.
    min_speed : float
        Below this horizontal speed (m/s) the track is NaN.

    Returns
    -------
    numpy.ndarray, shape (n,)
        ``atan2(v_east, v_north)``, rad in (-pi, pi].
    """
    v = np.asarray(v_n, float)
    chi = np.arctan2(v[:, 1], v[:, 0])
    return np.where(np.hypot(v[:, 0], v[:, 1]) >= min_speed, chi, np.nan)


def ground_speed(v_n: np.ndarray) -> np.ndarray:
    """Horizontal speed over ground, m/s, shape (n,), from the NED ground velocity ``v_n`` (n, 3)."""
    v = np.asarray(v_n, float)
    return np.hypot(v[:, 0], v[:, 1])


def leg_courses(start_ned: np.ndarray, waypoints_ned: np.ndarray) -> np.ndarray:
    """Course of every leg.

    Parameters
    ----------
    start_ned : numpy.ndarray, shape (3,)
        Where the first leg starts (the initial position), NED, m.
    waypoints_ned : numpy.ndarray, shape (M, 3)
        NED, m.

    Returns
    -------
    numpy.ndarray, shape (M,)
        Course of leg ``i`` (waypoint ``i - 1`` to ``i``), rad in (-pi, pi] (0 for a leg of zero length).
    """
    pts = np.vstack([np.asarray(start_ned, float).reshape(1, 3), np.asarray(waypoints_ned, float).reshape(-1, 3)])
    d = np.diff(pts[:, :2], axis=0)
    return np.arctan2(d[:, 1], d[:, 0])


def leg_line_error(
    p_n: np.ndarray, wp_index: np.ndarray, start_ned: np.ndarray, waypoints_ned: np.ndarray
) -> np.ndarray:
    """Signed horizontal distance of every row from the line of its active leg, right positive.

    Independent of the guidance: straight from the positions and the mission. On a fly-by arc
    it is the distance from the new leg's line, not from the arc.

    Parameters
    ----------
    p_n : numpy.ndarray, shape (n, >= 2)
        Positions, NED, m.
    wp_index : numpy.ndarray, shape (n,)
        Active waypoint index (leg) per row.
    start_ned, waypoints_ned : numpy.ndarray, shapes (3,) and (M, 3)
        The first leg's start and the waypoints, NED, m.

    Returns
    -------
    numpy.ndarray, shape (n,)
        m; 0 on rows with no leg (``wp_index`` outside ``0 .. M - 1``).
    """
    pts = np.vstack([np.asarray(start_ned, float).reshape(1, 3), np.asarray(waypoints_ned, float).reshape(-1, 3)])
    w = np.rint(np.asarray(wp_index, float)).astype(int)
    ok = (w >= 0) & (w < len(pts) - 1)
    out = np.zeros(len(w))
    if not ok.any():
        return out
    a, b = pts[w[ok], :2], pts[w[ok] + 1, :2]
    d = b - a
    n = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)
    r = np.asarray(p_n, float)[ok, :2] - a
    out[ok] = (r[:, 1] * d[:, 0] - r[:, 0] * d[:, 1]) / n
    return out


@dataclass(frozen=True)
class LegSpan:
    """Rows ``start`` .. ``stop - 1`` on which leg ``leg`` is active."""

    leg: int
    start: int
    stop: int


def leg_spans(wp_index: np.ndarray, n_legs: int, first_row: int = FIRST_SAMPLE_ROW) -> list[LegSpan]:
    """The runs of constant active leg from ``first_row`` on.

    Parameters
    ----------
    wp_index : numpy.ndarray, shape (n,)
        Active waypoint index per row.
    n_legs : int
        Number of waypoints ``M``; rows with ``wp_index >= M`` (mission complete) are no leg.
    first_row : int

    Returns
    -------
    list of LegSpan
        In time order.
    """
    w = np.rint(np.asarray(wp_index, float)[first_row:]).astype(int)
    if w.size == 0:
        return []
    cuts = np.nonzero(np.diff(w))[0] + 1
    starts = np.concatenate([[0], cuts])
    stops = np.concatenate([cuts, [w.size]])
    return [
        LegSpan(int(w[a]), int(a) + first_row, int(b) + first_row) for a, b in zip(starts, stops) if 0 <= w[a] < n_legs
    ]


def settle_row(
    t: np.ndarray,
    e: np.ndarray,
    start: int,
    stop: int,
    band: float = SETTLE_DISTANCE,
    hold: float = SETTLE_HOLD,
) -> int | None:
    """First row in ``start .. stop - 1`` from which |e| stays within ``band`` for ``hold``, before ``stop``.

    Parameters
    ----------
    t : numpy.ndarray, shape (n,)
        Time, s.
    e : numpy.ndarray, shape (n,)
        Cross-track error, m (NaN counts as outside the band).
    start, stop : int
        The rows of one leg.
    band : float
        m.
    hold : float
        s.

    Returns
    -------
    int or None
        The row ``k`` (``|e| <= band`` on every row from ``k`` to the last row with ``t <= t[k] + hold``,
        and that time is within the stretch), or None if |e| never settles there.
    """
    inside = np.abs(np.asarray(e[start:stop], float)) <= band
    if not inside.any():
        return None
    tt = np.asarray(t[start:stop], float)
    outside = np.nonzero(~inside)[0]
    cand = np.nonzero(inside)[0]
    # Time of the first row outside the band after each candidate (infinity: none before the end).
    j = np.searchsorted(outside, cand)
    t_out = np.append(tt[outside], np.inf)[j]
    # The hold must end within the stretch (with a margin for the rounding of k h).
    ok = np.nonzero((t_out > tt[cand] + hold) & (tt[-1] >= tt[cand] + hold - HOLD_ROUNDING))[0]
    return int(cand[ok[0]]) + start if ok.size else None


@dataclass(frozen=True)
class Turn:
    """One turn (see the module's definitions).

    Attributes
    ----------
    leg : int
        The new leg.
    time : float
        Time of the switch, s.
    course : float
        The new leg's course, rad.
    angle : float
        New course minus the previous leg's course, wrapped, rad (positive: right turn).
    overshoot : float
        Track past the new course in the turn direction, rad, >= 0.
    overshoot_time : float or None
        When the overshoot peaked, s (None without overshoot).
    counter_bank : float
        Bank opposite to the turn direction, rad, >= 0.
    settling_time : float or None
        Switch to settling within :data:`SETTLE_DISTANCE` of the new leg, s.
    avoiding : bool
        The controller's avoidance was active in the window: the track is then that of an
        avoidance manoeuvre, not of the turn alone.
    """

    leg: int
    time: float
    course: float
    angle: float
    overshoot: float
    overshoot_time: float | None
    counter_bank: float
    settling_time: float | None
    avoiding: bool = False


def turns(
    t: np.ndarray,
    wp_index: np.ndarray,
    track: np.ndarray,
    phi: np.ndarray,
    e: np.ndarray,
    courses: np.ndarray,
    band: float = SETTLE_DISTANCE,
    hold: float = SETTLE_HOLD,
    avoiding: np.ndarray | None = None,
) -> list[Turn]:
    """Every turn of a run with its overshoot, counter-bank and settling time.

    Parameters
    ----------
    t : numpy.ndarray, shape (n,)
        Time, s.
    wp_index : numpy.ndarray, shape (n,)
        Active waypoint index.
    track : numpy.ndarray, shape (n,)
        Course over ground (:func:`track_angle`), rad.
    phi : numpy.ndarray, shape (n,)
        Bank angle, rad.
    e : numpy.ndarray, shape (n,)
        Distance from the active leg's line (:func:`leg_line_error`), m: the window of a fly-by
        turn ends after the roll-out onto the new leg, not on the arc.
    courses : numpy.ndarray, shape (M,)
        Leg courses (:func:`leg_courses`), rad.
    band, hold : float
        Settling band (m) and hold time (s).
    avoiding : numpy.ndarray, shape (n,), optional
        Rows on which the controller avoids (keep-out binding or a resolution flown; :attr:`Turn.avoiding`).

    Returns
    -------
    list of Turn
    """
    w = np.rint(np.asarray(wp_index, float)).astype(int)
    out = []
    for span in leg_spans(w, len(courses)):
        k = span.start
        prev = w[k - 1]
        if k - 1 < FIRST_SAMPLE_ROW or not 0 <= prev < span.leg:
            continue  # the first leg, or no increment between two samples
        course = float(courses[span.leg])
        angle = float(wrap_angle(course - courses[prev]))
        ks = settle_row(t, e, span.start, span.stop, band, hold)
        rows = slice(k, span.stop if ks is None else ks + 1)
        chi = np.asarray(track[rows], float)
        valid = ~np.isnan(chi)
        d = np.zeros(0)
        t_valid = np.asarray(t[rows], float)[valid]
        if valid.any():
            # Continuous over the window, on the branch where the turn starts at -angle (plus how far
            # the track was off the previous leg), whatever the wrapping of the new course.
            d = np.unwrap(wrap_angle(chi[valid] - course))
            d0 = -angle + float(wrap_angle(chi[valid][0] - courses[prev]))
            d += 2.0 * np.pi * np.round((d0 - d[0]) / (2.0 * np.pi))
        bank = np.asarray(phi[rows], float)
        s = np.sign(angle)
        past = np.abs(d) if s == 0.0 else s * d  # track past the new course, rad
        over = max(0.0, float(np.max(past, initial=0.0)))
        t_over = float(t_valid[np.argmax(past)]) if over > 0.0 else None
        counter = max(0.0, float(np.nanmax(np.abs(bank) if s == 0.0 else -s * bank, initial=0.0)))
        out.append(
            Turn(
                leg=span.leg,
                time=float(t[k]),
                course=course,
                angle=angle,
                overshoot=over,
                overshoot_time=t_over,
                counter_bank=counter,
                settling_time=None if ks is None else float(t[ks] - t[k]),
                avoiding=bool(avoiding is not None and np.any(np.asarray(avoiding[rows], float) > 0.5)),
            )
        )
    return out


@dataclass(frozen=True)
class LegCrossTrack:
    """Cross-track error of one leg (see the module's definitions).

    Attributes
    ----------
    leg : int
    start_time, end_time : float
        First and last row of the leg, s.
    max : float
        Largest |cross-track error|, m.
    settled_time : float or None
        When |cross-track error| settled, s.
    steady : float or None
        Median |cross-track error| over the second half of the settled rows, m.
    """

    leg: int
    start_time: float
    end_time: float
    max: float
    settled_time: float | None
    steady: float | None


def leg_cross_track(
    t: np.ndarray,
    wp_index: np.ndarray,
    e: np.ndarray,
    n_legs: int,
    band: float = SETTLE_DISTANCE,
    hold: float = SETTLE_HOLD,
) -> list[LegCrossTrack]:
    """Largest and steady |cross-track error| of every leg flown.

    Parameters
    ----------
    t : numpy.ndarray, shape (n,)
        Time, s.
    wp_index : numpy.ndarray, shape (n,)
        Active waypoint index.
    e : numpy.ndarray, shape (n,)
        Cross-track error of the active leg, m.
    n_legs : int
        Number of waypoints ``M``.
    band, hold : float
        Settling band (m) and hold time (s).
    avoiding : numpy.ndarray, shape (n,), optional
        Rows on which the controller avoids (keep-out binding or a resolution flown; :attr:`Turn.avoiding`).

    Returns
    -------
    list of LegCrossTrack
        One per run of constant active leg, in time order.
    """
    out = []
    for span in leg_spans(wp_index, n_legs):
        a = np.abs(np.asarray(e[span.start : span.stop], float))
        ks = settle_row(t, e, span.start, span.stop, band, hold)
        steady = None
        if ks is not None:
            n = span.stop - ks
            steady = float(np.median(np.abs(np.asarray(e[ks + n // 2 : span.stop], float))))
        out.append(
            LegCrossTrack(
                leg=span.leg,
                start_time=float(t[span.start]),
                end_time=float(t[span.stop - 1]),
                max=float(np.nanmax(a)) if np.any(~np.isnan(a)) else float("nan"),
                settled_time=None if ks is None else float(t[ks]),
                steady=steady,
            )
        )
    return out


@dataclass(frozen=True)
class SpeedBand:
    """Airspeed and horizontal ground speed from ``from_time`` on (None without such rows).

    Attributes
    ----------
    from_time : float
        s.
    airspeed_min, airspeed_max : float or None
        m/s.
    airspeed_max_dev_percent : float or None
        Largest |airspeed - command| in percent of the command.
    ground_speed_min, ground_speed_max : float or None
        m/s.
    ground_speed_max_dev_percent : float or None
        Largest |ground speed - command| in percent of the command.
    """

    from_time: float
    airspeed_min: float | None
    airspeed_max: float | None
    airspeed_max_dev_percent: float | None
    ground_speed_min: float | None
    ground_speed_max: float | None
    ground_speed_max_dev_percent: float | None


def speed_band(
    t: np.ndarray, airspeed: np.ndarray, ground: np.ndarray, speed_cmd: float, skip: float = SPEED_SKIP
) -> SpeedBand:
    """The airspeed and ground-speed band from ``skip`` on.

    Parameters
    ----------
    t : numpy.ndarray, shape (n,)
        Time, s.
    airspeed, ground : numpy.ndarray, shape (n,)
        Airspeed and horizontal ground speed, m/s.
    speed_cmd : float
        Speed command, m/s (> 0).
    skip : float
        s.

    Returns
    -------
    SpeedBand
    """
    keep = np.asarray(t, float) >= skip
    va, vg = np.asarray(airspeed, float)[keep], np.asarray(ground, float)[keep]
    if va.size == 0:
        return SpeedBand(float(skip), None, None, None, None, None, None)

    def dev(v: np.ndarray) -> float:
        return float(100.0 * np.max(np.abs(v - speed_cmd)) / speed_cmd)

    return SpeedBand(
        float(skip),
        float(va.min()),
        float(va.max()),
        dev(va),
        float(vg.min()),
        float(vg.max()),
        dev(vg),
    )


#: Sides of a limit: beyond it when ``|x| > limit``, ``x > limit`` or ``x < limit``.
SIDES = ("abs", "above", "below")


@dataclass(frozen=True)
class Limit:
    """One flight limit: ``signal`` must not be beyond the controller parameter ``parameter`` on ``side``.

    Attributes
    ----------
    name : str
        Key of the result.
    signal : str
        Key of the signal in the mapping given to :func:`limit_exceedances`.
    parameter : str
        Controller parameter that holds the limit.
    side : {"abs", "above", "below"}
    """

    name: str
    signal: str
    parameter: str
    side: str


#: The limits checked, one line each: every protection of the controller
#: (:class:`fmu_src.mpc.settings.Limits`). Signals: ``phi``, ``theta`` (rad), ``airspeed`` (the
#: plant's true airspeed, gusts included, m/s), ``climb_rate = -v_n_z`` and ``descent_rate = v_n_z``
#: (the recorded vertical speed over ground, m/s, both positive in their own sense). The minimum
#: airspeed is ``speed_min`` (the controller refuses one below the stall margin at the bank limit);
#: ``stall`` is the airspeed below the declared 1-g stall speed. A limit whose parameter the
#: controller does not have is not checked.
LIMITS: tuple[Limit, ...] = (
    Limit("bank", "phi", "bank_max", "abs"),
    Limit("pitch", "theta", "pitch_max", "abs"),
    Limit("speed_low", "airspeed", "speed_min", "below"),
    Limit("speed_high", "airspeed", "speed_max", "above"),
    Limit("stall", "airspeed", "stall_speed", "below"),
    Limit("climb_rate", "climb_rate", "vs_climb_max", "above"),
    Limit("descent_rate", "descent_rate", "vs_descent_max", "above"),
)


@dataclass(frozen=True)
class Exceedance:
    """How often and how far one signal went beyond its limit.

    Attributes
    ----------
    name, signal, parameter, side : str
        As in the :class:`Limit`.
    limit : float
        The parameter's value.
    samples : int
        Rows beyond the limit.
    worst : float or None
        Largest ``|x|`` (``abs``), largest ``x`` (``above``) or smallest ``x`` (``below``); None without rows.
    """

    name: str
    signal: str
    parameter: str
    side: str
    limit: float
    samples: int
    worst: float | None


def limit_exceedances(
    signals: Mapping[str, np.ndarray], parameters: Mapping[str, float], table: Sequence[Limit] = LIMITS
) -> tuple[list[Exceedance], list[str]]:
    """Rows beyond every limit whose parameter and signal are known.

    Parameters
    ----------
    signals : mapping of str to numpy.ndarray, shape (n,)
        The signals the table names (NaN rows are never beyond a limit).
    parameters : mapping of str to float
        Controller parameter values (with the defaults filled in).
    table : sequence of Limit

    Returns
    -------
    (checked, unchecked) : tuple of (list of Exceedance, list of str)
        One :class:`Exceedance` per limit checked; the names of the limits not checked
        because their parameter or signal is missing.
    """
    checked, unchecked = [], []
    for lim in table:
        if lim.side not in SIDES:
            raise ValueError(f"limit {lim.name!r}: side {lim.side!r} is not one of {SIDES}")
        if lim.parameter not in parameters or lim.signal not in signals:
            unchecked.append(lim.name)
            continue
        value = float(parameters[lim.parameter])
        x = np.asarray(signals[lim.signal], float)
        x = x[~np.isnan(x)]
        if lim.side == "abs":
            x = np.abs(x)
        beyond = x < value if lim.side == "below" else x > value
        worst = None
        if x.size:
            worst = float(x.min() if lim.side == "below" else x.max())
        checked.append(Exceedance(lim.name, lim.signal, lim.parameter, lim.side, value, int(beyond.sum()), worst))
    return checked, unchecked
