"""From a sampled encounter to a scenario: the participants placed at their unequipped CPA.

The ownship starts at the origin at :data:`~.model.OWNSHIP_ALTITUDE`, heading north, on a
northbound leg it cannot finish before the stop time, at :data:`~.model.OWNSHIP_SPEED`
airspeed. Every aircraft holds its leg over the ground, so in the wind ``w`` (NED, the
direction the air moves to) it flies its track ``chi`` at the ground speed of the wind
triangle, ``V_g = w . t + sqrt(V^2 - (w . n)^2)`` (``t``, ``n`` the unit vectors along and to
the right of the track). Constant-velocity intruders fly their track at the same ground speed.

A participant with track ``chi`` (the sampled bearing, the ownship's track being 0), ground
velocity ``v`` and climb rate ``h'`` is placed so that, with both flying straight, the
horizontal CPA comes at ``t_c``:
``p(t_c) = p_own(t_c) + m n_u + (0, 0, -vmd)``, with ``n_u`` the horizontal unit vector to the
right of the relative velocity ``u = v - v_own`` and ``m`` the signed horizontal miss, then
``p(0) = p(t_c) - v t_c``. A tower (vertical cylinder of radius ``r``) stands beside the
ownship's path where the ownship is at ``t_c``, its surface ``|m|`` m to the right (``m >= 0``)
or left of the path. A manoeuvring intruder is an aircraft that does not avoid, on a fly-over
waypoint at its position at the manoeuvre time and a second one along the turned track.

:func:`scenario_data` gives the scenario as the table a scenario file holds, so that
:func:`encounter_scenario` (in memory) and :func:`scenario_toml` (a file for ``uavmpc run``)
are the same scenario; :func:`orchestrator.scenario.parse_scenario` validates both.
"""

from __future__ import annotations

import json
import math

import numpy as np

from orchestrator.montecarlo.model import OWNSHIP_ALTITUDE, OWNSHIP_SPEED
from orchestrator.montecarlo.sampler import Encounter, Participant
from orchestrator.scenario import Scenario, parse_scenario

#: Communication step of every Monte Carlo run, s (the controller's sample period).
STEP = 0.1
#: Legs end this far beyond where an aircraft could be at the stop time, m.
LEG_MARGIN = 2000.0
#: Below this horizontal relative speed (m/s) the CPA is undefined and the encounter is refused.
MIN_RELATIVE_SPEED = 1.0


class GeometryError(ValueError):
    """A sampled encounter has no well-defined CPA (or a wind at least as fast as an aircraft)."""


def wind_ned(enc: Encounter) -> np.ndarray:
    """The steady wind, NED, m/s (the direction the air moves to), shape (3,)."""
    return -enc.wind_speed * np.array([math.cos(enc.wind_from), math.sin(enc.wind_from), 0.0])


def ground_speed(airspeed: float, track: float, wind_n: np.ndarray) -> float:
    """Ground speed on the track ``track`` (rad) at ``airspeed`` (m/s) in the wind ``wind_n`` (NED, m/s).

    Raises
    ------
    GeometryError
        The crosswind is at least the airspeed, or the aircraft would not move forward.
    """
    t = np.array([math.cos(track), math.sin(track)])
    n = np.array([-math.sin(track), math.cos(track)])
    along, cross = float(wind_n[:2] @ t), float(wind_n[:2] @ n)
    if abs(cross) >= airspeed or along + math.sqrt(airspeed**2 - cross**2) <= 0.0:
        raise GeometryError(f"airspeed {airspeed:.1f} m/s cannot hold track {math.degrees(track):.1f} deg in the wind")
    return along + math.sqrt(airspeed**2 - cross**2)


def ownship_velocity(enc: Encounter) -> np.ndarray:
    """The ownship's ground velocity on its northbound leg, NED, m/s, shape (3,)."""
    return np.array([ground_speed(OWNSHIP_SPEED, 0.0, wind_ned(enc)), 0.0, 0.0])


def ownship_start() -> np.ndarray:
    """The ownship's initial position, NED, m, shape (3,)."""
    return np.array([0.0, 0.0, -OWNSHIP_ALTITUDE])


def participant_velocity(enc: Encounter, p: Participant) -> np.ndarray:
    """A participant's ground velocity before any manoeuvre, NED, m/s, shape (3,) (0 for a tower)."""
    if p.kind == "obstacle":
        return np.zeros(3)
    vg = ground_speed(p.speed, p.bearing, wind_ned(enc))
    return np.array([vg * math.cos(p.bearing), vg * math.sin(p.bearing), -p.vertical_rate])


def participant_start(enc: Encounter, p: Participant) -> np.ndarray:
    """A participant's initial position (a tower's axis point at the ground), NED, m, shape (3,).

    Raises
    ------
    GeometryError
        The horizontal relative velocity is below :data:`MIN_RELATIVE_SPEED`.
    """
    v_own = ownship_velocity(enc)
    at_cpa = ownship_start() + v_own * p.time_to_cpa
    if p.kind == "obstacle":
        side = 1.0 if p.horizontal_miss >= 0.0 else -1.0
        return np.array([at_cpa[0], side * (abs(p.horizontal_miss) + p.radius), 0.0])
    v = participant_velocity(enc, p)
    u = (v - v_own)[:2]
    speed = float(np.hypot(*u))
    if speed < MIN_RELATIVE_SPEED:
        raise GeometryError(
            f"encounter {enc.seed}/{enc.index}: horizontal relative speed {speed:.2f} m/s is below "
            f"{MIN_RELATIVE_SPEED} m/s; the CPA is undefined"
        )
    right = np.array([-u[1], u[0]]) / speed
    p_cpa = at_cpa + np.array([p.horizontal_miss * right[0], p.horizontal_miss * right[1], -p.vertical_miss])
    return p_cpa - v * p.time_to_cpa


def _point(x: np.ndarray) -> list[float]:
    return [float(c) for c in x]


def scenario_data(enc: Encounter) -> dict:
    """The encounter as a scenario file's table (see the module docstring for the placement).

    Raises
    ------
    GeometryError
    """
    wind = wind_ned(enc)
    stop = enc.stop_time
    plant = {"wind_n_x": float(wind[0]), "wind_n_y": float(wind[1])} if enc.wind_speed > 0.0 else {}
    v_own = ownship_velocity(enc)
    own_leg = float(v_own[0] * stop + LEG_MARGIN)
    aircraft = [
        {
            "name": "own",
            "position_ned": _point(ownship_start()),
            "speed": OWNSHIP_SPEED,
            "heading": 0.0,
            "waypoints_ned": [[own_leg, 0.0, -OWNSHIP_ALTITUDE]],
            **({"plant": dict(plant)} if plant else {}),
        }
    ]
    intruders, obstacles = [], []
    for j, p in enumerate(enc.participants, start=1):
        p0 = participant_start(enc, p)
        if p.kind == "obstacle":
            obstacles.append({"name": f"tower{j}", "kind": "cylinder", "position_ned": _point(p0), "radius": p.radius})
        elif p.kind == "intruder" and not p.manoeuvre:
            intruders.append(
                {
                    "name": f"intruder{j}",
                    "position_ned": _point(p0),
                    "velocity_ned": _point(participant_velocity(enc, p)),
                }
            )
        else:
            v = participant_velocity(enc, p)
            leg = float(np.hypot(*v[:2]) * stop + LEG_MARGIN)
            if p.manoeuvre:
                turn_at = p0 + v * p.manoeuvre_time
                chi = p.bearing + p.manoeuvre_turn
                after = turn_at + leg * np.array([math.cos(chi), math.sin(chi), 0.0])
                wps: list = [{"position_ned": _point(turn_at), "fly_over": True}, _point(after)]
            else:
                wps = [_point(p0 + leg * np.array([math.cos(p.bearing), math.sin(p.bearing), 0.0]))]
            aircraft.append(
                {
                    "name": f"{'intruder' if p.kind == 'intruder' else 'uav'}{j}",
                    "position_ned": _point(p0),
                    "speed": p.speed,
                    "heading": math.remainder(p.bearing, 2 * math.pi),
                    "waypoints_ned": wps,
                    "avoid": p.kind == "uav",
                    "controller": {"speed_cmd": p.speed},
                    **({"plant": dict(plant)} if plant else {}),
                }
            )
    first = enc.participants[0]
    description = (
        f"Monte Carlo encounter {enc.index} of seed {enc.seed}: {enc.geometry_class}, "
        f"{len(enc.participants)} participant(s); first: {first.subclass}, "
        f"bearing {math.degrees(first.bearing):.1f} deg, "
        f"miss {first.horizontal_miss:.1f} m / {first.vertical_miss:.1f} m at t = {first.time_to_cpa:.1f} s; "
        f"wind {enc.wind_speed:.1f} m/s from {math.degrees(enc.wind_from) % 360:.0f} deg"
    )
    data: dict = {
        "name": scenario_name(enc.seed, enc.index),
        "description": description,
        "simulation": {"stop_time": stop, "step": STEP, "plant": "fmu"},
        "aircraft": aircraft,
    }
    if intruders:
        data["intruder"] = intruders
    if obstacles:
        data["obstacle"] = obstacles
    return data


def scenario_name(seed: int, index: int) -> str:
    """The scenario (and results folder) name of encounter ``index`` of ``seed``."""
    return f"mc_s{seed}_i{index}"


def encounter_scenario(enc: Encounter) -> Scenario:
    """The encounter as a validated :class:`~orchestrator.scenario.Scenario` (the same as its file)."""
    return parse_scenario(scenario_data(enc), f"<encounter {enc.seed}/{enc.index}>")


def _toml_value(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError(f"{v!r} cannot be written: a scenario holds finite numbers only")
        return repr(v)  # the shortest text that reads back to the same double
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a TOML basic string
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def toml_text(data: dict) -> str:
    """A scenario table (as :func:`scenario_data` gives) as TOML text that ``tomllib`` reads back equal.

    Top-level scalars first, then tables (``[name]``, with sub-tables ``[name.sub]``) and arrays of
    tables (``[[name]]``, with sub-tables ``[name.sub]`` after each element); other values inline.
    """
    lines = [f"{k} = {_toml_value(v)}" for k, v in data.items() if not _is_table(v) and not _is_table_array(v)]
    for k, v in data.items():
        if _is_table(v):
            lines += ["", f"[{k}]", *_table_body(k, v)]
        elif _is_table_array(v):
            for item in v:
                lines += ["", f"[[{k}]]", *_table_body(k, item)]
    return "\n".join(lines) + "\n"


def _is_table(v: object) -> bool:
    return isinstance(v, dict)


def _is_table_array(v: object) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)


def _table_body(prefix: str, table: dict) -> list[str]:
    lines = [f"{k} = {_toml_value(v)}" for k, v in table.items() if not _is_table(v)]
    for k, v in table.items():
        if _is_table(v):
            lines += [f"[{prefix}.{k}]", *_table_body(f"{prefix}.{k}", v)]
    return lines


def scenario_toml(enc: Encounter) -> str:
    """The encounter as the text of a scenario file that ``uavmpc run`` flies as :func:`encounter_scenario`."""
    return f"# {scenario_name(enc.seed, enc.index)}: written by uavmpc montecarlo export\n" + toml_text(
        scenario_data(enc)
    )


def initial_geometry(enc: Encounter, p: Participant) -> tuple[float, float]:
    """A participant's initial horizontal range (m) and bearing from the ownship (rad, from its heading, north)."""
    d = participant_start(enc, p) - ownship_start()
    return float(np.hypot(d[0], d[1])), float(math.atan2(d[1], d[0]))
