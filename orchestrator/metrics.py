"""Metrics of a co-simulation run: speed band, waypoints, solver, real time, flight-path quality.

The flight-path quality (turns, cross-track error per leg, airspeed band, limit
exceedances) is defined and computed in :mod:`orchestrator.flight_path`.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from fmu_src.fmi.variables import CONTROLLER_VARIABLES
from fmu_src.mpc import encounter as enc
from fmu_src.mpc import well_clear as wc
from fmu_src.mpc.avoidance import keepout_excess
from fmu_src.mpc.guidance import TURN_BANK_FRACTION, mission_turns, turn_radius
from fmu_src.mpc.status import NO_PLAN_STATUSES, SOLVED_STATUSES, Status, status_label
from fmu_src.mpc.wind import SPEED_AIR, body_wind
from orchestrator import flight_path as fp
from orchestrator.master import AircraftRecord, RunResult

#: A sample is "in a turn" above this |bank| (rad) or |yaw rate| (rad/s).
TURN_BANK = np.radians(5.0)
TURN_RATE = np.radians(1.0)
#: A waypoint counts as reached when the trajectory passes within this 3-D distance of it, m,
#: plus its allowance (:func:`waypoint_allowances`: the fly-by turn's passing distance, or how
#: far inside a static obstacle's keep-out it lies).
WAYPOINT_TOLERANCE = 100.0
#: Statuses that are no solver failure: the QP produced the applied command, or "no sample
#: yet" (the status start value: not a solver outcome, so not a failure either). Sorted
#: lists, since ``np.isin`` does not look inside a set.
NOT_FAILURES = sorted({*SOLVED_STATUSES, Status.NO_SAMPLE})
#: Statuses that mean a fixed law (recovery or trim) was applied: the failure was not recovered by a plan.
NO_PLAN = sorted(NO_PLAN_STATUSES)
#: Below this mission length (m) the extra path is not given as a percentage.
MIN_MISSION_LENGTH = 1.0
#: Near-mid-air-collision volume: closer than this horizontally and vertically, m: the standard
#: 500 ft (152.4 m) and 100 ft (30.48 m) of :data:`fmu_src.mpc.well_clear.NMAC` (before: 152 m, 30 m).
NMAC_HORIZONTAL = wc.NMAC.horizontal
NMAC_VERTICAL = wc.NMAC.vertical
#: An aircraft whose track left its mission course by at least this much gave way, m ...
GIVE_WAY_DEVIATION = 50.0
#: ... when its deviation is also at least this share of the larger one of the pair (so both
#: aircraft of a head-on that turn alike gave way, and an aircraft that was only pushed aside
#: by the other's manoeuvre did not).
GIVE_WAY_SHARE = 0.5
#: Controller parameter start values: what a parameter is when the scenario does not set it.
CONTROLLER_DEFAULTS = {v.name: float(v.start) for v in CONTROLLER_VARIABLES if v.causality == "parameter"}


def controller_parameter_values(ac: AircraftRecord) -> dict[str, float]:
    """Every controller parameter of the aircraft: its recorded values over the start values of the table."""
    return {**CONTROLLER_DEFAULTS, **{k: float(v) for k, v in ac.controller_parameters.items()}}


def waypoint_allowances(
    ac: AircraftRecord, wind_n: np.ndarray | None = None, keepouts: Sequence[tuple[str, np.ndarray, float]] = ()
) -> list[float]:
    """How far from each waypoint the flown path is meant to pass, m (before the tolerance).

    * A fly-by waypoint: the passing distance of its turn (:func:`fmu_src.mpc.guidance.turn_geometry`),
      sized as the guidance sizes it, for the aircraft's ``speed_cmd``, bank limit and gravity and
      the horizontal steady wind ``wind_n``; a fly-over waypoint and the last one: 0.
    * A waypoint inside a static obstacle's keep-out (its radius plus the aircraft's
      ``safety_distance``, ``safety_height`` and ``safety_margin``: a finite cylinder for a sphere,
      an infinite one for a cylinder; :func:`fmu_src.mpc.avoidance.keepout_excess`) is reached at the
      keep-out boundary: at least the depth of the waypoint inside it (towards its nearest face).

    Parameters
    ----------
    ac : AircraftRecord
    wind_n : numpy.ndarray, shape (3,), optional
        NED, m/s.
    keepouts : sequence of (kind, position_ned (3,), radius)
        The static obstacles: ``"cylinder"`` or ``"sphere"``, NED m, m.
    """
    wps = np.asarray(ac.waypoints_ned, float).reshape(-1, 3)
    if not len(wps):
        return []
    v = controller_parameter_values(ac)
    start = np.array([ac.signal(n)[0] for n in ("p_n_x", "p_n_y", "p_n_z")])
    wind = 0.0 if wind_n is None else float(np.hypot(wind_n[0], wind_n[1]))
    radius = turn_radius(v["speed_cmd"], wind, TURN_BANK_FRACTION * v["bank_max"], v["g"])
    fly_over = [bool(int(v[f"wp{i:02d}_fly_over"])) for i in range(len(wps))]
    allow = [t.passing_distance for t in mission_turns(start, wps, fly_over, radius)] + [0.0]
    if ac.avoid and int(v["avoidance_enabled"]):
        clear_h = v["safety_distance"] + v["safety_margin"]
        clear_v = v["safety_height"] + v["safety_margin"]
        for kind, pos, r in keepouts:
            d = wps - np.asarray(pos, float)
            cyl = np.array([kind == "cylinder"])
            depth = -keepout_excess(d[:, None, :], np.array([r]), cyl, clear_h, clear_v)[:, 0]
            allow = [max(a, float(x)) for a, x in zip(allow, depth)]
    return allow


def _max(values: list) -> float | None:
    """Largest of the values that are not None; None if there is none."""
    vals = [v for v in values if v is not None]
    return max(vals) if vals else None


def manoeuvring(ac: AircraftRecord) -> np.ndarray:
    """Rows on which the controller avoids: its keep-out binds (``avoidance_active``) or it flies a
    well-clear resolution (``daa_kind`` > 0; absent from records of controllers without the layer)."""
    active = ac.signal("avoidance_active") > 0.5
    if "daa_kind" in ac.controller_names:
        active |= ac.signal("daa_kind") > 0.5
    return active


def flight_path_metrics(ac: AircraftRecord, t: np.ndarray) -> dict:
    """Turns, cross-track error per leg, airspeed band and limit exceedances of one aircraft.

    Definitions in :mod:`orchestrator.flight_path`. The limits are the aircraft's controller
    parameters (:func:`controller_parameter_values`).

    Parameters
    ----------
    ac : AircraftRecord
    t : numpy.ndarray, shape (n,)
        Communication points, s.

    Returns
    -------
    dict
        JSON-ready; angles in rad, distances in m, speeds in m/s, times in s:

        * ``turns``: one dict per turn (:class:`~orchestrator.flight_path.Turn`);
          ``turn_overshoot_max``, ``turn_counter_bank_max`` (None without turns),
          ``turn_settling_time_max`` (over the turns that settled), ``turns_unsettled``;
        * ``legs``: one dict per leg flown (:class:`~orchestrator.flight_path.LegCrossTrack`);
          ``cross_track_max``, ``cross_track_steady_max`` (over the legs that settled);
        * ``speed_band_from``, ``airspeed_min``, ``airspeed_max``, ``airspeed_max_dev_percent``,
          ``ground_speed_min``, ``ground_speed_max``, ``ground_speed_max_dev_percent``
          (:class:`~orchestrator.flight_path.SpeedBand`);
        * ``limit_exceedances``: per limit checked, ``samples``, ``worst``, ``limit``,
          ``parameter``, ``signal``, ``side``; ``limit_exceedances_total`` (samples, summed);
          ``limits_unchecked``: the limits whose parameter the controller does not have.
    """
    v_n = np.column_stack([ac.signal(n) for n in ("v_n_x", "v_n_y", "v_n_z")])
    phi, wp, e = ac.signal("phi"), ac.signal("wp_index"), ac.signal("cross_track_error")
    start = np.array([ac.signal(n)[0] for n in ("p_n_x", "p_n_y", "p_n_z")])
    courses = fp.leg_courses(start, ac.waypoints_ned)
    p_n = np.column_stack([ac.signal(n) for n in ("p_n_x", "p_n_y")])
    e_line = fp.leg_line_error(p_n, wp, start, ac.waypoints_ned)
    turns = fp.turns(t, wp, fp.track_angle(v_n), phi, e_line, courses, avoiding=manoeuvring(ac))
    legs = fp.leg_cross_track(t, wp, e, len(courses))
    params = controller_parameter_values(ac)
    band = asdict(fp.speed_band(t, ac.signal("airspeed"), fp.ground_speed(v_n), params["speed_cmd"]))
    band["speed_band_from"] = band.pop("from_time")
    signals = {
        "phi": phi,
        "theta": ac.signal("theta"),
        "airspeed": ac.signal("airspeed"),
        "climb_rate": -v_n[:, 2],
        "descent_rate": v_n[:, 2],
    }
    checked, unchecked = fp.limit_exceedances(signals, params)
    return {
        "turns": [asdict(x) for x in turns],
        "turn_overshoot_max": _max([x.overshoot for x in turns]),
        "turn_counter_bank_max": _max([x.counter_bank for x in turns]),
        "turn_settling_time_max": _max([x.settling_time for x in turns]),
        "turns_unsettled": sum(x.settling_time is None for x in turns),
        "legs": [asdict(x) for x in legs],
        "cross_track_max": _max([x.max for x in legs]),
        "cross_track_steady_max": _max([x.steady for x in legs]),
        **band,
        "limit_exceedances": {x.name: {k: v for k, v in asdict(x).items() if k != "name"} for x in checked},
        "limit_exceedances_total": sum(x.samples for x in checked),
        "limits_unchecked": unchecked,
    }


def aircraft_metrics(
    ac: AircraftRecord,
    t: np.ndarray,
    wind_n: np.ndarray | None = None,
    keepouts: Sequence[tuple[str, np.ndarray, float]] = (),
) -> dict:
    """Speed, waypoint, solver and timing statistics of one aircraft.

    The speed is the one the controller holds: with ``speed_mode`` 0 (the default) the
    airspeed against the steady wind ``wind_n`` (NED, m/s; the plant's constant wind, without
    the turbulence), with 1 the speed over ground.

    The extra path is the path flown up to the closest approach to the last waypoint,
    once the mission is complete, minus the mission polyline (start, then the waypoints).
    It is None without waypoints (no mission: the aircraft holds its initial course and
    altitude) and while the mission is incomplete; its percentage is None as well when
    the mission is shorter than :data:`MIN_MISSION_LENGTH` (a single waypoint at the start).
    The flight-path quality is that of :func:`flight_path_metrics`. A waypoint is reached when
    the path passes within its allowance (:func:`waypoint_allowances`, for the static obstacles
    ``keepouts``) plus :data:`WAYPOINT_TOLERANCE`.

    Parameters
    ----------
    ac : AircraftRecord
    t : numpy.ndarray
        Communication points, s.
    wind_n : numpy.ndarray, shape (3,), optional
    keepouts : sequence of (kind, position_ned (3,), radius)

    Returns
    -------
    dict
        JSON-ready; speeds in m/s, distances in m, times in s.
    """
    # The speed the controller holds: airspeed (speed_mode 0, the default) or speed over ground (1).
    # The airspeed is taken against the steady wind, not the gusts: a gust moves the airspeed
    # faster than any controller that is not told of it could follow, and it is not a speed error.
    v_b = np.column_stack([ac.signal(n) for n in ("v_b_x", "v_b_y", "v_b_z")])
    if int(controller_parameter_values(ac)["speed_mode"]) == SPEED_AIR and wind_n is not None and np.any(wind_n):
        euler = np.column_stack([ac.signal(n) for n in ("phi", "theta", "psi")])
        v_b = v_b - body_wind(euler, np.asarray(wind_n, float))
    speed = np.linalg.norm(v_b, axis=1)
    turning = (np.abs(ac.signal("phi")) > TURN_BANK) | (np.abs(ac.signal("omega_b_z")) > TURN_RATE)
    p = np.column_stack([ac.signal(n) for n in ("p_n_x", "p_n_y", "p_n_z")])
    status = ac.signal("status")[1:].astype(int)  # row 0 is the initial (trim) output
    st = ac.signal("step_time")[1:]
    qt = ac.signal("qp_solve_time")[1:]
    sampled = st > 0
    miss = [float(np.min(np.linalg.norm(p - w, axis=1))) for w in ac.waypoints_ned]
    allow = waypoint_allowances(ac, wind_n, keepouts)
    cmd = float(ac.controller_parameters.get("speed_cmd", 75.0))

    def stats(x: np.ndarray) -> dict:
        if x.size == 0:
            return {"n": 0}
        return {"n": int(x.size), "mean": float(x.mean()), "min": float(x.min()), "max": float(x.max())}

    steps = np.linalg.norm(np.diff(p, axis=0), axis=1)
    path_len = float(np.sum(steps))
    # Extra path against the mission polyline (start -> waypoints): the path flown up to the
    # closest approach to the last waypoint, once the mission is complete.
    done = np.nonzero(ac.signal("mission_complete") > 0.5)[0] if len(ac.waypoints_ned) else np.zeros(0, int)
    flown = path_len
    if done.size:
        k_last = int(np.argmin(np.linalg.norm(p - ac.waypoints_ned[-1], axis=1)))
        flown = float(np.sum(steps[:k_last]))
    legs = np.vstack([p[:1], ac.waypoints_ned]) if len(ac.waypoints_ned) else p[:1]
    planned = float(np.sum(np.linalg.norm(np.diff(legs, axis=0), axis=1)))
    avoiding = manoeuvring(ac)[1:]
    # The manoeuvre: from the first to the last sample with avoidance active or a resolution flown.
    if np.any(avoiding):
        a0, a1 = np.nonzero(avoiding)[0][[0, -1]]
        manoeuvre = speed[1:][a0 : a1 + 1]
    else:
        manoeuvre = np.zeros(0)
    return {
        "speed_cmd": cmd,
        "speed_cruise": stats(speed[~turning]),
        "speed_turn": stats(speed[turning]),
        "speed_all": stats(speed),
        "max_dev_cruise": float(np.max(np.abs(speed[~turning] - cmd))) if np.any(~turning) else 0.0,
        "max_dev_turn": float(np.max(np.abs(speed[turning] - cmd))) if np.any(turning) else 0.0,
        "waypoint_miss": miss,
        "waypoint_allowance": allow,
        "waypoints_reached": int(sum(m <= a + WAYPOINT_TOLERANCE for m, a in zip(miss, allow))),
        "waypoints_total": len(miss),
        "mission_complete": bool(ac.signal("mission_complete")[-1] > 0.5),
        "status_counts": {status_label(k): int(n) for k, n in zip(*np.unique(status, return_counts=True))},
        "solver_failures": int(np.sum(~np.isin(status, NOT_FAILURES))),
        "trim_fallbacks": int(np.sum(np.isin(status, NO_PLAN))),
        "samples_without_status": int(np.sum(status == Status.NO_SAMPLE)),
        "step_time_median": float(np.median(st[sampled])) if np.any(sampled) else 0.0,
        "step_time_p99": float(np.percentile(st[sampled], 99)) if np.any(sampled) else 0.0,
        "qp_solve_time_median": float(np.median(qt[sampled])) if np.any(sampled) else 0.0,
        "qp_solve_time_p99": float(np.percentile(qt[sampled], 99)) if np.any(sampled) else 0.0,
        "path_length": path_len,
        "mission_length": planned,
        "extra_path": flown - planned if done.size else None,
        "extra_path_percent": (
            100.0 * (flown - planned) / planned if done.size and planned >= MIN_MISSION_LENGTH else None
        ),
        "speed_manoeuvre": stats(manoeuvre),
        "avoidance_active_fraction": float(np.mean(avoiding)) if avoiding.size else 0.0,
        "altitude_min": float(-p[:, 2].max()),
        "altitude_max": float(-p[:, 2].min()),
        "max_bank": float(np.max(np.abs(ac.signal("phi")))),
        **flight_path_metrics(ac, t),
    }


def _pair(t: np.ndarray, h: np.ndarray, v: np.ndarray, d3: np.ndarray, safety: tuple[float, float]) -> dict:
    """Separation statistics of one pair from horizontal, vertical and 3-D distance series (m).

    The closest approach is the row of the smallest 3-D distance; the horizontal and vertical
    distances are given there too. ``safety`` is the keep-out cylinder ``(safety_distance,
    safety_height)``, m: separation is lost on a row inside both at once.
    """
    k = int(np.argmin(d3))
    excess = np.maximum(h - safety[0], v - safety[1])
    return {
        "min_separation": float(d3[k]),
        "time_of_closest_approach": float(t[k]),
        "horizontal_separation_at_cpa": float(h[k]),
        "vertical_separation_at_cpa": float(v[k]),
        "min_keepout_excess": float(excess.min()),
        "loss_of_separation": bool(excess.min() < 0.0),
        "nmac": bool(np.any((h < NMAC_HORIZONTAL) & (v < NMAC_VERTICAL))),
    }


@dataclass(frozen=True)
class _Track:
    """What the pair metrics need of a moving participant, one row per communication point.

    Attributes
    ----------
    name : str
    p_n, v_n : numpy.ndarray, shape (n, 3)
        Position (m) and ground velocity (m/s), NED.
    deviation : numpy.ndarray, shape (n,)
        Horizontal distance from its mission course, m.
    mission_v_n : numpy.ndarray, shape (n, 3)
        Its velocity had it flown its mission course (the active leg's course at its horizontal
        ground speed, and its vertical speed), NED, m/s: what the encounter is classified with, so
        that a turn in progress (the fly-by turn onto a new leg, or an avoidance) does not decide the
        class.
    """

    name: str
    p_n: np.ndarray
    v_n: np.ndarray
    deviation: np.ndarray
    mission_v_n: np.ndarray


def _aircraft_track(ac: AircraftRecord) -> _Track:
    """An aircraft: its mission course is the guidance's active leg or fly-by arc (``cross_track_error``)."""
    p = np.column_stack([ac.signal(n) for n in ("p_n_x", "p_n_y", "p_n_z")])
    v = np.column_stack([ac.signal(n) for n in ("v_n_x", "v_n_y", "v_n_z")])
    mission_v = v
    if len(ac.waypoints_ned):
        courses = fp.leg_courses(p[0], ac.waypoints_ned)
        c = courses[np.clip(ac.signal("wp_index").astype(int), 0, len(courses) - 1)]
        gs = np.hypot(v[:, 0], v[:, 1])
        mission_v = np.column_stack([gs * np.cos(c), gs * np.sin(c), v[:, 2]])
    return _Track(ac.name, p, v, np.abs(ac.signal("cross_track_error")), mission_v)


def _object_track(name: str, p: np.ndarray, t: np.ndarray) -> _Track:
    """An intruder: its velocity from the recorded positions, its course the line of its initial velocity."""
    v = np.gradient(p, t, axis=0) if len(t) > 1 else np.zeros_like(p)
    d = p[:, :2] - p[0, :2]
    u = v[0, :2] / max(float(np.hypot(*v[0, :2])), 1e-9)
    return _Track(name, p, v, np.abs(d[:, 0] * u[1] - d[:, 1] * u[0]), v)


#: Where the aircraft that gave way passed the other, by the class it saw: crossing classes say
#: behind or ahead of the other, the others on which side of it.
_CROSSING = (enc.EncounterClass.CONVERGING_RIGHT, enc.EncounterClass.CONVERGING_LEFT)


def _passed(seen: enc.EncounterClass, x: _Track, y: _Track, k: int) -> str:
    """Where ``x`` passed ``y`` at row ``k``, in ``y``'s track frame.

    Converging (``seen`` by ``x``): ``"behind"`` or ``"ahead"`` of ``y`` (the sign of the
    along-track component of ``x - y``); otherwise ``"right"`` or ``"left"`` of ``y`` (its
    cross-track component).
    """
    rel = x.p_n[k, :2] - y.p_n[k, :2]
    chi = float(enc.track(y.v_n[k]))
    along = rel[0] * np.cos(chi) + rel[1] * np.sin(chi)
    right = -rel[0] * np.sin(chi) + rel[1] * np.cos(chi)
    if seen in _CROSSING:
        return "ahead" if along > 0.0 else "behind"
    return "right" if right > 0.0 else "left"


#: The classes in which the ownship (``a``) gives way; in the others but head-on, ``b`` does.
_A_GIVES_WAY = (enc.EncounterClass.CONVERGING_RIGHT, enc.EncounterClass.OVERTAKING)


def _rule(
    seen_a: enc.EncounterClass,
    a: _Track,
    b: _Track,
    k: int,
    gave_way: list[str],
    avoids: tuple[bool, bool],
    dev: dict[str, float],
) -> dict:
    """The rules of the air (14 CFR 91.113, SERA.3210) for one pair in conflict, judged at row ``k``.

    ``seen_a`` is the class ``a`` saw at detection; ``gave_way`` the names that deviated (see
    :func:`encounter_metrics`), ``dev`` their deviations from their mission courses (m); ``avoids``:
    whether ``a`` and ``b`` avoid (an intruder never gives way, nor an aircraft declared
    ``avoid = false``). Head-on: the two pass left of each other
    (both turned right). Converging: the aircraft that has the other on its right passes behind
    it; overtaking: the overtaker passes right of the other. The give-way aircraft is judged where
    it passed only when it avoids (an intruder that holds its course gives the stand-on aircraft
    the right to act, any side).

    Returns
    -------
    dict
        ``give_way`` (names that the rule asks to give way), ``stand_on`` (name or None),
        ``rule_followed`` (bool; None without a conflict), ``stand_on_moved`` (the stand-on
        aircraft deviated although the other gave way: judged over the whole scenario by
        :func:`suite_row`, as a third aircraft may have made it move) and ``rule`` (in words).
    """
    none = {"give_way": [], "stand_on": None, "rule_followed": None, "stand_on_moved": False}
    if seen_a == enc.EncounterClass.NO_CONFLICT:
        return {**none, "rule": "no conflict"}
    avoids = {a.name: avoids[0], b.name: avoids[1]}
    if seen_a == enc.EncounterClass.HEAD_ON:
        side = _passed(seen_a, a, b, k)
        duty = [n for n, on in avoids.items() if on]
        turned = [n for n in duty if n in gave_way]
        ok = side == "left" or not turned  # a vertical resolution, or no manoeuvre, turns neither way
        if not turned:
            why = f"nobody turned, passed {side} of each other"
        elif ok:
            why = f"{' and '.join(turned)} turned right, passed left of each other"
        else:
            why = f"{' and '.join(turned)} turned, passed right of each other: a left turn"
        return {**none, "give_way": duty, "rule_followed": ok, "rule": f"head-on: {why}"}
    g, s_ = (a, b) if seen_a in _A_GIVES_WAY else (b, a)
    seen_g = seen_a if g is a else seen_a.mirrored
    converging = seen_a in _CROSSING
    wanted = "behind" if converging else "right"
    what = "converging" if converging else "overtaking"
    out = {**none, "give_way": [g.name], "stand_on": s_.name}
    if not avoids[g.name]:
        return {**out, "rule_followed": True, "rule": f"{what}: {g.name} (no avoidance) did not give way"}
    where = _passed(seen_g, g, s_, k)
    ok = where == wanted
    # The stand-on aircraft left its course by GIVE_WAY_DEVIATION or more while the other gave way (the
    # share test of ``gave_way`` would excuse a smaller manoeuvre of its own beside a large give-way).
    moved = g.name in gave_way and dev[s_.name] >= GIVE_WAY_DEVIATION
    return {
        **out,
        "rule_followed": ok,
        "stand_on_moved": moved,
        "rule": f"{what}: {g.name} gave way and passed {where} {s_.name}"
        + ("" if ok else f" (must pass {wanted})")
        + (f"; {s_.name} (stand-on) left its course by {dev[s_.name]:.0f} m too" if moved else ""),
    }


def _moving_pair(
    t: np.ndarray, a: _Track, b: _Track, safety: tuple[float, float], avoids: tuple[bool, bool] = (True, False)
) -> dict:
    """Separation, DO-365 well clear, encounter class and who gave way, for two moving participants.

    ``a`` is the ownship (an aircraft), ``b`` an aircraft or an intruder. See
    :func:`encounter_metrics` for the definitions.
    """
    s, v = b.p_n - a.p_n, b.v_n - a.v_n
    h, dz = wc.horizontal_range(s), wc.vertical_separation(s)
    out = _pair(t, h, dz, np.linalg.norm(s, axis=1), safety)
    step = float(t[1] - t[0]) if len(t) > 1 else 0.0
    tau = wc.modified_tau(s, v)
    k_h = int(np.argmin(h))
    conflict = np.nonzero(enc.in_conflict(s, v))[0]
    k_det = int(conflict[0]) if conflict.size else None
    seen_a = seen_b = enc.EncounterClass.NO_CONFLICT
    if k_det is not None:
        k = k_det
        # In conflict there (the recorded motion): the class of the mission courses' geometry.
        va, vb = a.mission_v_n[k], b.mission_v_n[k]
        seen_a = enc.EncounterClass(int(enc.geometry_class(va, vb)))
        seen_b = enc.EncounterClass(int(enc.geometry_class(vb, va)))
    first = k_det if k_det is not None and k_det <= k_h else 0
    dev = {x.name: float(np.max(x.deviation[first : k_h + 1])) for x in (a, b)}
    largest = max(dev.values())
    gave_way = sorted(
        (n for n, d in dev.items() if d >= GIVE_WAY_DEVIATION and d >= GIVE_WAY_SHARE * largest),
        key=lambda n: -dev[n],
    )
    x, y, seen_x = (b, a, seen_b) if gave_way and gave_way[0] == b.name else (a, b, seen_a)
    out.update(
        {
            "time_well_clear_violated": step * int(np.count_nonzero(wc.well_clear_violation(s, v))),
            "min_tau_mod": float(tau.min()) if np.isfinite(tau.min()) else None,
            "horizontal_miss_distance": float(h[k_h]),
            "time_of_horizontal_cpa": float(t[k_h]),
            "vertical_separation_at_horizontal_cpa": float(dz[k_h]),
            "detection_time": None if k_det is None else float(t[k_det]),
            "class_a": seen_a.name,
            "class_b": seen_b.name,
            "role_a": seen_a.role.name,
            "role_b": seen_b.role.name,
            "deviation_a": dev[a.name],
            "deviation_b": dev[b.name],
            "gave_way": gave_way,
            "passer": x.name,
            "passed": _passed(seen_x, x, y, k_h),
            **_rule(seen_a, a, b, k_h, gave_way, avoids, dev),
        }
    )
    return out


def encounter_metrics(result: RunResult) -> list[dict]:
    """Separation, well clear and the rules of the air for every aircraft pair and aircraft-object pair.

    Every pair has ``a`` (an aircraft), ``b``, ``kind`` (``"aircraft"``, or the object's role
    ``"intruder"`` / ``"obstacle"``), ``avoiding`` (false when no aircraft of it avoids), and
    the separation at the rows of the record (every ``h`` s; at 150 m/s of closure and
    ``h = 0.1 s`` a sampled minimum is at most 7.5 m above the true one):

    * ``min_separation`` (3-D), ``time_of_closest_approach`` (the CPA: its row),
      ``horizontal_separation_at_cpa``, ``vertical_separation_at_cpa``, m and s;
      ``min_keepout_excess``: the least distance outside the keep-out cylinder
      (``max(h - safety_distance, v - safety_height)``, m, negative inside) and
      ``loss_of_separation``: inside it on some row; ``nmac``: closer than 500 ft
      (152.4 m) horizontally and 100 ft (30.48 m) vertically at once (:data:`NMAC_HORIZONTAL`,
      :data:`NMAC_VERTICAL`; the standard numbers, before 152 m and 30 m). For an object the
      distances are to its surface (horizontal for a cylinder, whose vertical clearance is 0).

    Pairs of two moving participants (aircraft, intruders; intruders as points at their
    centres) add, from the positions and ground velocities (an intruder's from its recorded
    positions), with the definitions of :mod:`fmu_src.mpc.well_clear` (DO-365 DAA well clear)
    and :mod:`fmu_src.mpc.encounter`:

    * ``time_well_clear_violated``: rows in violation of the DAA well-clear volume times the
      step, s; ``min_tau_mod``: the smallest modified tau, s (0 once inside DMOD; None if the
      pair never closes outside it);
    * ``horizontal_miss_distance``: the smallest horizontal distance over the run (the actual
      closest horizontal approach), ``time_of_horizontal_cpa``,
      ``vertical_separation_at_horizontal_cpa``, m and s;
    * ``detection_time``: the first row on which the pair is in conflict
      (:func:`fmu_src.mpc.encounter.in_conflict`: closing, CPA within 180 s and DO-365's miss
      thresholds), s (None: never); ``class_a``, ``class_b``: the encounter class there as
      ``a`` and as ``b`` see it, an aircraft with the velocity along its active leg's course (a
      turn in progress does not decide the class), and ``role_a``, ``role_b`` (names of
      :class:`~fmu_src.mpc.encounter.EncounterClass`, :class:`~fmu_src.mpc.encounter.OwnshipRole`);
    * ``deviation_a``, ``deviation_b``: the largest horizontal distance of each from its
      mission course from the detection (or the start) to the horizontal CPA, m: an
      aircraft's ``|cross_track_error|`` (from its active leg or fly-by arc), an intruder's
      distance from the line of its initial velocity;
    * ``gave_way``: the names of those that deviated by at least :data:`GIVE_WAY_DEVIATION`
      and :data:`GIVE_WAY_SHARE` of the larger deviation, the largest first; ``passer``: the
      first of them (``a`` if none), and ``passed``: where it passed the other at the
      horizontal CPA, in the other's track frame: ``"behind"``/``"ahead"`` for the converging
      class it saw, ``"right"``/``"left"`` (of the other) otherwise.
    """
    sim = result.scenario.simulation
    safety = (sim.safety_distance, sim.safety_height)
    t = result.time
    tracks = {ac.name: _aircraft_track(ac) for ac in result.aircraft}
    out = []
    acs = result.aircraft
    for i, a in enumerate(acs):
        for b in acs[i + 1 :]:
            pair = _moving_pair(t, tracks[a.name], tracks[b.name], safety, (a.avoid, b.avoid))
            out.append({"a": a.name, "b": b.name, "kind": "aircraft", "avoiding": a.avoid or b.avoid, **pair})
        p_a = tracks[a.name].p_n
        for o in result.objects:
            head = {"a": a.name, "b": o.name, "kind": o.role, "avoiding": a.avoid}
            if o.role == "intruder":
                pair = _moving_pair(t, tracks[a.name], _object_track(o.name, o.position, t), safety, (a.avoid, False))
                # The separations of an intruder are to its surface, like those of an obstacle.
                d = o.position - p_a
                h = np.maximum(np.linalg.norm(d[:, :2], axis=1) - o.radius, 0.0)
                v = np.maximum(np.abs(d[:, 2]) - o.radius, 0.0)
                pair.update(_pair(t, h, v, np.linalg.norm(d, axis=1) - o.radius, safety))
                out.append({**head, **pair})
                continue
            d = p_a - o.position
            h = np.maximum(np.linalg.norm(d[:, :2], axis=1) - o.radius, 0.0)
            if o.kind == "cylinder":
                v = np.zeros(len(t))  # no top: inside the safety distance at any altitude
                d3 = np.linalg.norm(d[:, :2], axis=1) - o.radius
            else:
                v = np.maximum(np.abs(d[:, 2]) - o.radius, 0.0)
                d3 = np.linalg.norm(d, axis=1) - o.radius
            out.append({**head, **_pair(t, h, v, d3, safety)})
    return out


def rules_before_well_clear(result: RunResult) -> dict[str, float | None]:
    """Per aircraft that avoids: the time of its first sample of a conflict (its output ``daa_conflict``) if two or
    more intruders were in conflict there and no manoeuvre kept well clear of all of them under all their rules of
    the air at once (:func:`fmu_src.mpc.resolution.rules_allow_well_clear`, on the recorded states: the other
    moving participants within its detection range, straight at their recorded velocities; its mission the active
    leg's course at its ground speed), else None.

    In that geometry the resolution keeps the rules before well clear (collision avoidance first, then the rules,
    then well clear: README, Avoidance), so a loss of well clear of that aircraft is the documented precedence and
    :func:`suite_row` does not require well clear of its pairs.
    """
    from fmu_src.fmi.config import controller_config
    from fmu_src.mpc.daa import DaaStage
    from fmu_src.mpc.resolution import rules_allow_well_clear

    t = result.time
    tracks = {ac.name: _aircraft_track(ac) for ac in result.aircraft}
    intruders = [_object_track(o.name, o.position, t) for o in result.objects if o.role == "intruder"]
    others = list(tracks.values()) + intruders
    scenario = {a.name: a for a in result.scenario.aircraft}
    out: dict[str, float | None] = {}
    for ac in result.aircraft:
        conflict = np.flatnonzero(ac.signal("daa_conflict") > 0.5) if ac.avoid else np.zeros(0, int)
        if not conflict.size:
            out[ac.name] = None
            continue
        k = int(conflict[0])
        own = tracks[ac.name]
        cfg = controller_config(controller_parameter_values(ac))
        air = cfg.mission.speed_mode == SPEED_AIR
        stage = DaaStage(cfg.daa, cfg.limits, cfg.mission.speed_cmd, air, cfg.airframe.g)
        scn = scenario[ac.name]
        p_i = np.array([x.p_n[k] for x in others if x.name != ac.name]).reshape(-1, 3)
        v_i = np.array([x.v_n[k] for x in others if x.name != ac.name]).reshape(-1, 3)
        seen = np.hypot(*(p_i - own.p_n[k])[:, :2].T) <= scn.detection_range
        mission = own.mission_v_n[k]
        allowed = rules_allow_well_clear(
            own.p_n[k],
            own.v_n[k],
            p_i[seen],
            v_i[seen],
            stage.layer.perf,
            stage.layer.settings,
            np.array(scn.plant_wind_ned(), float),
            track_ref=float(np.arctan2(mission[1], mission[0])),
        )
        out[ac.name] = None if allowed else float(t[k])
    return out


def run_metrics(result: RunResult) -> dict:
    """Metrics of every aircraft and every pair, plus the run's real-time factor."""
    winds = {a.name: a.plant_wind_ned() for a in result.scenario.aircraft}
    # The static obstacles: a waypoint inside one's keep-out is reached at its boundary.
    keepouts = [
        (o.kind, o.position[0], o.radius)
        for o in result.objects
        if o.role == "obstacle" and not np.any(o.position != o.position[0])
    ]
    return {
        "safety_distance": result.scenario.simulation.safety_distance,
        "safety_height": result.scenario.simulation.safety_height,
        "well_clear_expected": result.scenario.simulation.well_clear,
        "pairs": encounter_metrics(result),
        "rules_before_well_clear": rules_before_well_clear(result),
        "scenario": result.scenario.name,
        "stop_time": float(result.time[-1]),
        "wall_time": result.wall_time,
        "real_time_factor": result.real_time_factor,
        "waypoint_tolerance": WAYPOINT_TOLERANCE,
        "aircraft": {
            ac.name: aircraft_metrics(ac, result.time, np.array(winds.get(ac.name, (0.0, 0.0, 0.0))), keepouts)
            for ac in result.aircraft
        },
    }


def _dash(x: float | None, fmt: str = ".1f") -> str:
    return "-" if x is None else format(x, fmt)


def _flight_path_lines(a: dict) -> list[str]:
    """Summary lines of :func:`flight_path_metrics` (angles in degrees)."""
    lines = []
    if a.get("turns"):
        per = ", ".join(
            f"WP{x['leg'] - 1} {np.degrees(x['overshoot']):.1f}/{np.degrees(x['counter_bank']):.1f}/"
            f"{_dash(x['settling_time'])}" + (" (avoiding)" if x["avoiding"] else "")
            for x in a["turns"]
        )
        lines.append(f"    turns (track overshoot / counter-bank deg, settling s): {per}")
    if a.get("legs"):
        per = ", ".join(f"{_dash(x['steady'])}/{x['max']:.1f}" for x in a["legs"])
        lines.append(f"    cross-track per leg (steady/max m): {per}")
    if a.get("airspeed_min") is not None:
        lines.append(
            f"    airspeed {a['airspeed_min']:.2f} .. {a['airspeed_max']:.2f} m/s (max "
            f"{a['airspeed_max_dev_percent']:.2f} % off the command {a['speed_cmd']:.1f}); ground speed "
            f"{a['ground_speed_min']:.2f} .. {a['ground_speed_max']:.2f} m/s (max "
            f"{a['ground_speed_max_dev_percent']:.2f} %), from t = {a['speed_band_from']:.0f} s"
        )
    if "limit_exceedances" in a:
        over = [
            f"{name} {x['samples']} samples (worst {_limit_value(x, x['worst'])} vs {_limit_value(x, x['limit'])})"
            for name, x in a["limit_exceedances"].items()
            if x["samples"]
        ]
        checked = ", ".join(a["limit_exceedances"]) or "none"
        lines.append(
            f"    limit exceedances {a['limit_exceedances_total']}"
            + (f": {'; '.join(over)}" if over else f" ({checked} checked)")
        )
    return lines


def _limit_value(x: dict, v: float | None) -> str:
    """A limit or worst value in the summary's units (degrees for angles)."""
    if v is None:
        return "-"
    return f"{np.degrees(v):.1f} deg" if x["signal"] in ("phi", "theta") else f"{v:.2f}"


def format_summary(m: dict) -> str:
    """Human-readable summary of :func:`run_metrics`."""
    lines = [
        f"scenario {m['scenario']}: {m['stop_time']:.1f} s simulated in {m['wall_time']:.1f} s "
        f"(real-time factor {m['real_time_factor']:.1f})"
    ]
    for name, a in m["aircraft"].items():
        c, tr = a["speed_cruise"], a["speed_turn"]
        lines.append(f"  {name}:")
        if c.get("n"):
            lines.append(
                f"    speed in cruise  mean {c['mean']:.2f}  min {c['min']:.2f}  max {c['max']:.2f} m/s "
                f"(command {a['speed_cmd']:.1f})"
            )
        if tr.get("n"):
            lines.append(f"    speed in turns   mean {tr['mean']:.2f}  min {tr['min']:.2f}  max {tr['max']:.2f} m/s")
        if a["waypoints_total"]:
            miss = ", ".join(f"{d:.1f}/{x:.1f}" for d, x in zip(a["waypoint_miss"], a["waypoint_allowance"]))
            lines.append(
                f"    waypoints reached {a['waypoints_reached']}/{a['waypoints_total']} "
                f"(within {m['waypoint_tolerance']:.0f} m of the allowance); miss / allowance [m]: {miss}"
            )
        else:
            lines.append("    no waypoints: held the initial course and altitude")
        lines.append(
            f"    controller step  median {a['step_time_median'] * 1e3:.2f} ms  p99 {a['step_time_p99'] * 1e3:.2f} ms;"
            f" OSQP solve median {a['qp_solve_time_median'] * 1e3:.2f} ms  p99 {a['qp_solve_time_p99'] * 1e3:.2f} ms"
        )
        lines.append(f"    solver statuses  {a['status_counts']}  (failures: {a['solver_failures']})")
        if a.get("extra_path") is not None:
            pct = a.get("extra_path_percent")
            lines.append(
                f"    path {a['path_length']:.0f} m; extra against the mission {a['extra_path']:.0f} m "
                + (
                    f"({pct:.1f} %)"
                    if pct is not None
                    else f"(mission {a['mission_length']:.0f} m long: no percentage)"
                )
            )
        lines += _flight_path_lines(a)
        sm = a.get("speed_manoeuvre", {})
        if sm.get("n"):
            lines.append(
                f"    speed during avoidance  mean {sm['mean']:.2f}  min {sm['min']:.2f}  max {sm['max']:.2f} m/s"
            )
    if m.get("pairs"):
        lines.append(
            f"  separation (keep-out: safety distance {m['safety_distance']:.1f} m, "
            f"safety height {m.get('safety_height', m['safety_distance']):.1f} m):"
        )
        for pr in m["pairs"]:
            flags = ("LOSS OF SEPARATION " if pr["loss_of_separation"] else "") + ("NMAC" if pr["nmac"] else "")
            lines.append(
                f"    {pr['a']:>10s} - {pr['b']:<12s} ({pr['kind']}) min {pr['min_separation']:8.1f} m "
                f"at t = {pr['time_of_closest_approach']:6.1f} s  {flags or 'ok'}"
            )
            lines += _pair_lines(pr)
    return "\n".join(lines)


#: Short names of the encounter classes, for the summary and the suite table.
CLASS_LABELS = {
    "NO_CONFLICT": "no conflict",
    "HEAD_ON": "head-on",
    "CONVERGING_RIGHT": "from the right",
    "CONVERGING_LEFT": "from the left",
    "OVERTAKING": "overtaking",
    "OVERTAKEN": "overtaken",
}


def _gave_way(pr: dict) -> str:
    """Who gave way and where the first of them passed the other, in words."""
    if not pr["gave_way"]:
        return "nobody gave way"
    other = pr["b"] if pr["passer"] == pr["a"] else pr["a"]
    where = {"behind": "behind", "ahead": "ahead of", "left": "left of", "right": "right of"}[pr["passed"]]
    return f"{' and '.join(pr['gave_way'])} gave way, {pr['passer']} passed {where} {other}"


def _pair_lines(pr: dict) -> list[str]:
    """The summary lines of one pair below its separation line (see :func:`encounter_metrics`)."""
    at_cpa = (
        f"at the CPA horizontal {pr['horizontal_separation_at_cpa']:.1f} m, "
        f"vertical {pr['vertical_separation_at_cpa']:.1f} m"
    )
    if "class_a" not in pr:  # an obstacle
        return [f"      {at_cpa}"]
    tau = _dash(pr["min_tau_mod"])
    detected = "never in conflict" if pr["detection_time"] is None else f"at t = {pr['detection_time']:.1f} s"
    return [
        f"      well clear (DO-365) violated {pr['time_well_clear_violated']:.1f} s, min tau_mod {tau} s; "
        f"horizontal miss {pr['horizontal_miss_distance']:.1f} m at t = {pr['time_of_horizontal_cpa']:.1f} s "
        f"(vertical {pr['vertical_separation_at_horizontal_cpa']:.1f} m); {at_cpa}",
        f"      {CLASS_LABELS[pr['class_a']]} for {pr['a']} ({pr['role_a'].lower().replace('_', ' ')}), "
        f"{CLASS_LABELS[pr['class_b']]} for {pr['b']} ({pr['role_b'].lower().replace('_', ' ')}), detected {detected}; "
        f"deviation from the mission {pr['deviation_a']:.0f} m / {pr['deviation_b']:.0f} m: {_gave_way(pr)}",
        f"      rules of the air: {pr['rule']}"
        + ({True: " (kept)", False: " (BROKEN)", None: ""}[pr["rule_followed"]]),
    ]


def write_metrics(m: dict, path: Path) -> Path:
    """Write the metrics as JSON."""
    path.write_text(json.dumps(m, indent=2))
    return path


#: Mean speed over the avoidance manoeuvre must stay within this fraction of the command.
SPEED_BAND = 0.05


def suite_row(m: dict, avoid: bool) -> dict:
    """One row of the suite table from :func:`run_metrics`, with its pass/fail verdict.

    With avoidance on, a scenario passes when no pair with an avoiding aircraft loses
    separation (enters the keep-out cylinder: inside the safety distance horizontally and the
    safety height vertically at once) or has an NMAC, no pair of moving participants enters the
    DO-365 well-clear volume (unless the scenario declares ``simulation.well_clear = false``),
    every pair in conflict kept the rules of the air (:func:`_rule`, :func:`_rule_held`; the
    count is ``rules``, the broken ones ``rules_broken``), every aircraft reaches all its
    waypoints, its mean speed over the manoeuvre is within 5 % of the command and no solver
    failure went unrecovered (the trim fallback was never needed). With avoidance off it passes when at least
    one such pair loses separation: the scenario is a real conflict.

    Over the pairs with an avoiding aircraft, the row also gives the separations at the CPA
    of the pair with the smallest separation (``cpa_horizontal``, ``cpa_vertical``) and, over
    those of two moving participants (:func:`encounter_metrics`), the longest time in
    violation of the DO-365 well-clear volume, the smallest modified tau, the smallest
    horizontal miss distance, and per pair its class as ``a`` saw it at detection, who gave
    way and where (``encounters``). None where there is no such pair.
    """
    pairs = [p for p in m["pairs"] if p["avoiding"]]
    moving = [p for p in pairs if "class_a" in p]
    worst = min(pairs, key=lambda p: p["min_separation"], default=None)
    taus = [p["min_tau_mod"] for p in moving if p["min_tau_mod"] is not None]
    min_sep = min((p["min_separation"] for p in pairs), default=float("inf"))
    los = sum(p["loss_of_separation"] for p in pairs)
    nmac = sum(p["nmac"] for p in pairs)
    reached = sum(a["waypoints_reached"] for a in m["aircraft"].values())
    total = sum(a["waypoints_total"] for a in m["aircraft"].values())
    speed_dev = 0.0
    for a in m["aircraft"].values():
        sm = a["speed_manoeuvre"] if a["speed_manoeuvre"].get("n") else a["speed_all"]
        speed_dev = max(speed_dev, abs(sm["mean"] - a["speed_cmd"]) / a["speed_cmd"])
    unrecovered = sum(a["trim_fallbacks"] for a in m["aircraft"].values())
    failures = sum(a["solver_failures"] for a in m["aircraft"].values())
    extra = [a["extra_path_percent"] for a in m["aircraft"].values() if a.get("extra_path_percent") is not None]
    judged = [p for p in moving if p["rule_followed"] is not None]
    broken = [p for p in judged if not _rule_held(p, judged)]
    wc_max = max((p["time_well_clear_violated"] for p in moving), default=None)
    # Well clear is not required of an aircraft whose first conflict put the rules before it (rules_before_well_clear).
    excused = {n for n, t in m.get("rules_before_well_clear", {}).items() if t is not None}
    required = [p for p in moving if not excused & {p["a"], p["b"]}]
    wc_req = max((p["time_well_clear_violated"] for p in required), default=None)
    wc_ok = not m.get("well_clear_expected", True) or not wc_req
    if avoid:
        ok = los == 0 and nmac == 0 and reached == total and speed_dev <= SPEED_BAND and unrecovered == 0
        ok = ok and wc_ok and not broken
    else:
        ok = los > 0
    return {
        "scenario": m["scenario"],
        "aircraft": len(m["aircraft"]),
        "min_separation": min_sep,
        "loss_of_separation": los,
        "nmac": nmac,
        "well_clear_violated_max": wc_max,
        "well_clear_expected": m.get("well_clear_expected", True),
        "well_clear_required_max": wc_req,
        "rules_before_well_clear": sorted(excused),
        "rules": f"{len(judged) - len(broken)}/{len(judged)}",
        "rules_broken": [f"{p['a']}-{p['b']}: {p['rule']}" for p in broken],
        "min_tau_mod": min(taus, default=None),
        "min_horizontal_miss": min((p["horizontal_miss_distance"] for p in moving), default=None),
        "cpa_horizontal": None if worst is None else worst["horizontal_separation_at_cpa"],
        "cpa_vertical": None if worst is None else worst["vertical_separation_at_cpa"],
        "encounters": [_encounter_cell(p) for p in moving],
        "waypoints": f"{reached}/{total}",
        "max_speed_deviation_percent": 100.0 * speed_dev,
        "max_extra_path_percent": max(extra) if extra else None,
        "solver_failures": failures,
        "unrecovered_failures": unrecovered,
        "step_p99_ms": 1e3 * max(a["step_time_p99"] for a in m["aircraft"].values()),
        "real_time_factor": m["real_time_factor"],
        "pass": bool(ok),
    }


def _rule_held(p: dict, pairs: list[dict]) -> bool:
    """Pair ``p`` kept the rules of the air (:func:`_rule`): its give-way aircraft passed where the rule
    says, and its stand-on aircraft did not manoeuvre as well, unless another pair of ``pairs`` asked
    it to give way (three aircraft converging from three sides each give way to one of the others)."""
    if not p["rule_followed"]:
        return False
    if not p["stand_on_moved"]:
        return True
    return any(p["stand_on"] in q["give_way"] for q in pairs if q is not p)


def _encounter_cell(p: dict) -> str:
    """One pair in the suite table: ``a-b class: who gave way, where`` (class as ``a`` saw it)."""
    who = "+".join(p["gave_way"]) or "nobody"
    where = f" {p['passed']}" if p["gave_way"] else ""
    return f"{p['a']}-{p['b']} {CLASS_LABELS[p['class_a']]}: {who}{where}"


def format_suite(rows: list[dict], avoid: bool) -> str:
    """The suite table (markdown), with a legend of the well-clear and encounter columns."""
    head = (
        "| scenario | UAVs | min sep [m] | LoS | NMAC | WC viol [s] | min tau_mod [s] | HMD [m] | CPA h/v [m] "
        "| waypoints | max speed dev [%] | max extra path [%] "
        "| solver fail (unrecovered) | step p99 [ms] | RTF | encounters | rules kept | "
        + ("pass" if avoid else "conflict shown")
        + " |"
    )
    lines = [head, "|" + "---|" * 18]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['scenario']} | error: {r['error']} |")
            continue
        extra = "-" if r["max_extra_path_percent"] is None else f"{r['max_extra_path_percent']:.1f}"
        cpa = "-" if r["cpa_horizontal"] is None else f"{r['cpa_horizontal']:.0f}/{r['cpa_vertical']:.0f}"
        excused = r.get("well_clear_violated_max") and not r.get("well_clear_required_max")
        wcv = _dash(r["well_clear_violated_max"]) + (
            " (n/r)" if not r.get("well_clear_expected", True) else (" (rules first)" if excused else "")
        )
        lines.append(
            f"| {r['scenario']} | {r['aircraft']} | {r['min_separation']:.1f} | {r['loss_of_separation']} "
            f"| {r['nmac']} | {wcv} | {_dash(r['min_tau_mod'])} "
            f"| {_dash(r['min_horizontal_miss'])} | {cpa} "
            f"| {r['waypoints']} | {r['max_speed_deviation_percent']:.2f} | {extra} "
            f"| {r['solver_failures']} ({r['unrecovered_failures']}) | {r['step_p99_ms']:.1f} "
            f"| {r['real_time_factor']:.1f} | {'; '.join(r['encounters']) or '-'} | {r['rules'] if avoid else '-'} "
            f"| {'yes' if r['pass'] else 'NO'} |"
        )
    lines.append(
        "\nWC viol: the longest time a pair spent inside the DO-365 well-clear volume ((n/r): not required, the "
        "scenario declares a geometry that cannot be kept well clear; (rules first): not required, at the first sample "
        "of its conflict two or more intruders were in conflict and no manoeuvre kept well clear under all their "
        "rules at once, and the rules go first); min tau_mod: the smallest "
        "modified tau (0 inside DMOD); HMD: the smallest horizontal miss distance of a pair of aircraft or an "
        "aircraft and an intruder; CPA h/v: horizontal and vertical separation at the closest approach of the "
        "pair with the smallest separation; encounters: per pair, the class the first aircraft saw at detection, "
        "who gave way (deviated most from the mission course) and where the first of them passed the other; "
        "rules kept: the pairs in conflict that kept the rules of the air (head-on: both right; converging: the "
        "give-way aircraft behind; overtaking: on the right; the stand-on aircraft held on when the other gave way). "
        "Pass: no loss of separation, no NMAC, well clear where required, the rules kept, every waypoint reached, "
        "the mean speed over the manoeuvre within 5 % and no unrecovered solver failure."
    )
    n_ok = sum(r["pass"] for r in rows)
    lines.append(f"\n{n_ok}/{len(rows)} scenarios " + ("pass" if avoid else "show a conflict with avoidance off"))
    return "\n".join(lines)
