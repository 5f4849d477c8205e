"""Scenario files (TOML): load, validate, defaults.

A scenario names the simulation settings and one or more aircraft, each with its
initial state, mission and parameter overrides for its controller and plant FMUs.
Every field is checked; an error names the file, the field, the value and what is
allowed. Unknown keys are errors.

Example::

    name = "default"
    description = "four-waypoint mission"

    [simulation]
    stop_time = 260.0          # s
    step = 0.1                 # s, fixed communication step
    ordering = "gauss-seidel"  # or "jacobi"
    plant = "fmu"              # or "python"

    safety_distance = 152.4    # m, the keep-out cylinder's radius, for every controller and the metrics
    safety_height = 152.4      # m, its half-height around an aircraft, intruder or sphere obstacle
    well_clear = true          # false: the geometry cannot be kept well clear (the suite then does not ask it)

    [[aircraft]]
    name = "uav1"
    avoid = true                          # false: flies its mission, ignores the others
    sees = ["intruder1", "tower"]         # optional; default: every other object
    detection_range = 3000.0              # m, optional: traffic further away is not seen (default: any range)
    position_ned = [0.0, 0.0, -1000.0]    # m
    speed = 75.0                          # m/s along body x
    heading_deg = 0.0                     # or heading = <rad>
    # A waypoint is flown by (turn anticipation) unless it is a table with fly_over = true:
    waypoints_ned = [[4000.0, 0.0, -1000.0], { position_ned = [4000.0, 4000.0, -1200.0], fly_over = true }]
    [aircraft.controller]                 # controller FMU parameters by name
    speed_cmd = 75.0
    [aircraft.plant]                      # plant FMU parameters by name
    wind_n_x = 0.0                        # m/s, the wind the plant flies in (NED)
    # The controller is given the plant's wind plus this error, m/s NED (optional, default 0):
    # wind_estimate_error_ned = [2.0, -1.0, 0.0]

    [[intruder]]                          # non-cooperative, constant velocity
    name = "intruder1"
    position_ned = [6000.0, 0.0, -1000.0]
    velocity_ned = [-75.0, 0.0, 0.0]      # m/s

    [[obstacle]]
    name = "tower"
    kind = "cylinder"                     # or "sphere"
    position_ned = [3000.0, 200.0, 0.0]   # centre (sphere) / axis point (cylinder)
    radius = 50.0                         # m
    velocity_ned = [0.0, 0.0, 0.0]        # optional

An intruder that flies waypoints is an ``[[aircraft]]`` with ``avoid = false``. An
obstacle or intruder that starts inside an aircraft's keep-out cylinder (``safety_distance``
horizontally and, but for a cylinder obstacle, ``safety_height`` vertically) is an error.

Bounds (module constants, checked at load time, before any FMU is built): the file is
UTF-8 TOML of at most :data:`MAX_FILE_BYTES`, nested at most :data:`MAX_NESTING` levels;
``name`` is a plain file name (:data:`NAME_PATTERN`, at most :data:`MAX_NAME_LENGTH`
characters: it names the results folder); aircraft, intruder and obstacle names are
identifiers of at most :data:`MAX_NAME_LENGTH` characters, unique ignoring case (they
name the CSV files); ``step`` lies in [:data:`STEP_MIN`, :data:`STEP_MAX`] s and the run has
at most :data:`MAX_STEPS` communication steps; at most :data:`MAX_AIRCRAFT` aircraft and
:data:`MAX_OBJECTS` intruders and obstacles; every position and waypoint coordinate within
:data:`POSITION_LIMIT` m; an aircraft's initial speed within its controller's
``speed_min`` .. ``speed_max`` (defaults 50 .. 100 m/s) and ``speed_cmd`` strictly inside it;
intruder and obstacle speeds at most :data:`MAX_OBJECT_SPEED` m/s.
"""

from __future__ import annotations

import math
import re
import reprlib
import stat
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from fmu_src.fmi.variables import CONTROLLER_VARIABLES, MAX_WAYPOINTS, PLANT_VARIABLES, value_problem
from fmu_src.mpc.avoidance import keepout_excess
from fmu_src.mpc.settings import WIND_MAX, min_airspeed_floor

ORDERINGS = ("gauss-seidel", "jacobi")
PLANT_KINDS = ("fmu", "python")
_CTRL_PARAMS = {v.name: v for v in CONTROLLER_VARIABLES if v.causality == "parameter"}
_PLANT_PARAMS = {v.name: v for v in PLANT_VARIABLES if v.causality == "parameter"}
# Set by the scenario's own fields, not by overrides.
_CTRL_RESERVED = {"wp_count"} | {n for n in _CTRL_PARAMS if n.startswith("wp") and n[2:4].isdigit()}
_PLANT_RESERVED = {n for n in _PLANT_PARAMS if n.endswith("_0")}

#: Largest scenario file, bytes (the shipped ones are below 3 kB).
MAX_FILE_BYTES = 1 << 20
#: Deepest nesting of tables and arrays (a scenario needs 5: aircraft, table, waypoints, point).
MAX_NESTING = 8
#: Longest scenario, aircraft, intruder or obstacle name, characters.
MAX_NAME_LENGTH = 64
#: A scenario name is a plain file name: it names the results folder ``<out>/<name>``.
NAME_PATTERN = r"[A-Za-z0-9_][A-Za-z0-9_.-]*"
#: Longest description, characters.
MAX_DESCRIPTION_LENGTH = 2000
#: Communication step bounds, s (the controller samples at 0.1 s; the plant sub-steps inside).
STEP_MIN = 1e-3
STEP_MAX = 10.0
#: Most communication steps of one run: every output of every FMU is recorded at each
#: (about 90 values per aircraft, so 100,000 steps are about 72 MB per aircraft in memory).
MAX_STEPS = 100_000
#: Most aircraft (two FMU instances each) and most intruders plus obstacles in one scenario.
MAX_AIRCRAFT = 8
MAX_OBJECTS = 64
#: Largest |coordinate| of a position or waypoint, m (the FMUs accept +-1e7 m).
POSITION_LIMIT = 1e6
#: Fastest intruder or moving obstacle, m/s (about Mach 0.9; four times the UAV's cruise).
MAX_OBJECT_SPEED = 300.0

_CTRL_DEFAULT = {v.name: v.start for v in CONTROLLER_VARIABLES if v.causality == "parameter"}


class ScenarioError(ValueError):
    """A scenario file is invalid; the message names file, field, value and what is allowed."""


@dataclass
class Simulation:
    """Simulation settings: stop time and step (s), ordering, plant kind, the keep-out cylinder (m).

    ``safety_distance`` and ``safety_height`` are the horizontal radius and the vertical
    half-height of the keep-out (:mod:`fmu_src.mpc.avoidance`), beyond an object's radius: every
    controller's parameters of the same names, and the metrics' loss of separation.
    ``well_clear`` False declares a geometry that cannot be kept well clear of the DO-365 volume
    (for example traffic first seen inside it): the suite's verdict then does not ask for it, and
    the description should say why.
    """

    stop_time: float = 260.0
    step: float = 0.1
    ordering: str = "gauss-seidel"
    plant: str = "fmu"
    safety_distance: float = 152.4
    safety_height: float = 152.4
    well_clear: bool = True


@dataclass
class MovingObject:
    """A constant-velocity object: an intruder or an obstacle (SI, NED).

    Attributes
    ----------
    name : str
    kind : {"sphere", "cylinder"}
    position_ned : tuple of float
        Position at t = 0 (centre, or a point on the axis of a cylinder), m.
    velocity_ned : tuple of float
        m/s.
    radius : float
        m (0 for an intruder aircraft).
    role : {"intruder", "obstacle"}
    """

    name: str
    kind: str
    position_ned: tuple[float, float, float]
    velocity_ned: tuple[float, float, float]
    radius: float
    role: str

    def position(self, t: float) -> tuple[float, float, float]:
        """Position at time ``t`` s, NED, m."""
        return tuple(p + v * t for p, v in zip(self.position_ned, self.velocity_ned))  # type: ignore[return-value]


@dataclass
class Aircraft:
    """One aircraft: initial state, mission and parameter overrides (SI)."""

    name: str
    position_ned: tuple[float, float, float]
    speed: float
    heading: float
    waypoints_ned: list[tuple[float, float, float]]
    fly_over: list[bool] = field(default_factory=list)  # per waypoint; missing entries are flown by
    controller: dict[str, float] = field(default_factory=dict)
    plant: dict[str, float] = field(default_factory=dict)
    avoid: bool = True
    sees: list[str] | None = None
    # m: aircraft and intruders further away (3-D) are not given to its controller (a sensor's
    # range); static obstacles are known (a map) at any range
    detection_range: float = math.inf
    safety_distance: float = 152.4
    safety_height: float = 152.4
    avoidance_on: bool = True  # run-time switch (the suite's "avoidance off"); ``avoid`` is the declaration
    wind_estimate_error_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)  # m/s, added to the plant's wind

    def plant_wind_ned(self) -> tuple[float, float, float]:
        """The plant's steady wind (its ``wind_n_*`` parameters, without turbulence), NED, m/s."""
        return tuple(float(self.plant.get(f"wind_n_{a}", 0.0)) for a in "xyz")  # type: ignore[return-value]

    def wind_estimate_ned(self) -> tuple[float, float, float]:
        """The wind the controller is given: the plant's wind plus the estimate error, NED, m/s."""
        return tuple(w + e for w, e in zip(self.plant_wind_ned(), self.wind_estimate_error_ned))  # type: ignore[return-value]

    def controller_parameters(self) -> dict[str, float]:
        """Controller FMU parameter values: overrides plus the mission table and avoidance switch."""
        values: dict[str, float] = {"safety_distance": self.safety_distance, "safety_height": self.safety_height}
        values.update(self.controller)
        values["avoidance_enabled"] = int(self.avoid and self.avoidance_on)
        if not values["avoidance_enabled"]:  # no avoidance at all: neither the keep-out nor well clear
            values["daa_enabled"] = 0
        values["wp_count"] = len(self.waypoints_ned)
        for i, wp in enumerate(self.waypoints_ned):
            for axis, c in zip("xyz", wp):
                values[f"wp{i:02d}_n_{axis}"] = float(c)
            values[f"wp{i:02d}_fly_over"] = int(i < len(self.fly_over) and self.fly_over[i])
        return values

    def plant_parameters(self) -> dict[str, float]:
        """Plant FMU parameter values: overrides plus the initial state."""
        values: dict[str, float] = dict(self.plant)
        values.update(p_n_x_0=self.position_ned[0], p_n_y_0=self.position_ned[1], p_n_z_0=self.position_ned[2])
        values.update(v_b_x_0=self.speed, psi_0=self.heading)
        return values


@dataclass
class Scenario:
    """A validated scenario."""

    name: str
    description: str
    simulation: Simulation
    aircraft: list[Aircraft]
    objects: list[MovingObject] = field(default_factory=list)
    source: str = "<memory>"

    @property
    def is_encounter(self) -> bool:
        """True when there is something to avoid: an intruder, an obstacle or a second aircraft."""
        return bool(self.objects) or len(self.aircraft) > 1

    def set_avoidance(self, on: bool) -> None:
        """Switch avoidance on or off for every aircraft (those declared ``avoid = false`` never avoid)."""
        for ac in self.aircraft:
            ac.avoidance_on = on

    def set_wind(self, speed: float, from_deg: float) -> None:
        """A steady horizontal wind for every aircraft's plant (``wind_n_*``), replacing its own.

        Parameters
        ----------
        speed : float
            m/s, within the plant's wind range.
        from_deg : float
            The direction it blows from, degrees clockwise from north (the meteorological
            convention; the ``wind_n_*`` vector points the other way).

        Raises
        ------
        ScenarioError
            See :func:`wind_from`.
        """
        w = wind_from(speed, from_deg)
        for ac in self.aircraft:
            ac.plant.update(wind_n_x=w[0], wind_n_y=w[1], wind_n_z=0.0)


def wind_from(speed: float, from_deg: float, where: str = "wind") -> tuple[float, float, float]:
    """The NED wind vector (m/s) of a horizontal wind of ``speed`` m/s blowing from ``from_deg`` (from north).

    Raises
    ------
    ScenarioError
        ``speed`` is not within ``[0, WIND_MAX]`` or ``from_deg`` is not finite; the message
        starts with ``where``.
    """
    if not (math.isfinite(speed) and 0.0 <= speed <= WIND_MAX and math.isfinite(from_deg)):
        raise ScenarioError(
            f"{where}: {speed!r} m/s from {from_deg!r} deg: the speed must be within [0, {WIND_MAX:g}] m/s "
            "and the direction finite"
        )
    to = math.radians(from_deg) + math.pi  # it blows towards the opposite direction
    return (speed * math.cos(to), speed * math.sin(to), 0.0)


def show_path(path: Any, limit: int = 200) -> str:
    """A file name for an error message: as it is when printable and short, else :func:`show`."""
    text = str(path)
    return text if len(text) <= limit and text.isprintable() else show(text, limit)


def show(value: Any, limit: int = 60) -> str:
    """A value for an error message: ``repr``, bounded in length and depth, on one line."""
    r = reprlib.Repr()  # recursion-safe, unlike repr() of a deeply nested table
    r.maxstring, r.maxother, r.maxlist, r.maxdict, r.maxlevel = limit, limit, 6, 4, 2
    text = r.repr(value)
    text = "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _key(k: Any) -> str:
    """A table key as it appears in a field path (bounded, printable)."""
    text = str(k)
    if len(text) <= 40 and text.isprintable():
        return text
    return show(text, 40)


class _Checker:
    """Field-by-field validation with messages that name the file and the field."""

    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, path: str, value: Any, allowed: str) -> None:
        raise ScenarioError(f"{self.source}: field '{path}' = {show(value)}: {allowed}")

    def table(self, d: Any, path: str, allowed: set[str], required: set[str] = frozenset()) -> dict:
        if not isinstance(d, dict):
            self.fail(path, d, "must be a table")
        for k in d:
            if k not in allowed:
                self.fail(
                    f"{path}.{_key(k)}" if path else _key(k), d[k], f"unknown key; allowed keys: {sorted(allowed)}"
                )
        for k in sorted(required):
            if k not in d:
                raise ScenarioError(f"{self.source}: field '{path}.{k}' is missing (required)")
        return d

    def number(self, v: Any, path: str, lo: float | None = None, hi: float | None = None, lo_open=False) -> float:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            self.fail(path, v, "must be a finite number")
        try:
            x = float(v)  # an integer beyond 1.8e308 overflows here
        except OverflowError:
            self.fail(path, v, "must be a finite number")
        if not math.isfinite(x):
            self.fail(path, v, "must be a finite number")
        below = lo is not None and (x < lo or (lo_open and x == lo))
        if below or (hi is not None and x > hi):
            if lo is not None and hi is not None:
                allowed = f"must be within {'(' if lo_open else '['}{lo:g}, {hi:g}]"
            elif lo is not None:
                allowed = f"must be {'>' if lo_open else '>='} {lo:g}"
            else:
                allowed = f"must be <= {hi:g}"
            self.fail(path, v, allowed)
        return x

    def vector3(self, v: Any, path: str, limit: float = POSITION_LIMIT, unit: str = "m") -> tuple[float, float, float]:
        if not isinstance(v, list) or len(v) != 3:
            self.fail(path, v, f"must be a list of 3 numbers [north, east, down] in {unit}")
        return tuple(self.number(c, f"{path}[{i}]", -limit, limit) for i, c in enumerate(v))  # type: ignore[return-value]

    def boolean(self, v: Any, path: str) -> bool:
        if not isinstance(v, bool):
            self.fail(path, v, "must be true or false")
        return v

    def names(self, v: Any, path: str) -> list[str]:
        if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
            self.fail(path, v, "must be a list of names")
        if len(v) > MAX_AIRCRAFT + MAX_OBJECTS:
            self.fail(path, f"<{len(v)} names>", f"at most {MAX_AIRCRAFT + MAX_OBJECTS} names")
        return list(v)

    def identifier(self, v: Any, path: str) -> str:
        if not isinstance(v, str) or not v.isidentifier() or len(v) > MAX_NAME_LENGTH:
            self.fail(
                path, v, f"must be an identifier (letters, digits, underscore) of at most {MAX_NAME_LENGTH} characters"
            )
        return v

    def choice(self, v: Any, path: str, options: tuple[str, ...]) -> str:
        if not isinstance(v, str) or v not in options:
            self.fail(path, v, f"must be one of {list(options)}")
        return v

    def overrides(self, d: Any, path: str, table: dict, reserved: set[str]) -> dict[str, float]:
        d = self.table(d, path, set(table) - reserved)
        out = {}
        for k, v in d.items():
            problem = value_problem(table[k], v, exact_type=False)  # the FMU's own check of the value
            if problem is not None:
                self.fail(f"{path}.{k}", v, problem)
            out[k] = float(v)
        return out


def check_scenario_name(name: Any, where: str) -> str:
    """A scenario name: a plain file name, as it names the results folder.

    Parameters
    ----------
    name : Any
        The candidate name.
    where : str
        Prefix of the error message (file and field).

    Returns
    -------
    str

    Raises
    ------
    ScenarioError
        Not a string, empty, longer than :data:`MAX_NAME_LENGTH`, or not matching
        :data:`NAME_PATTERN` (no separator, no leading dot, so neither ``.`` nor ``..``,
        no null byte or other control character).
    """
    if not isinstance(name, str) or len(name) > MAX_NAME_LENGTH or not re.fullmatch(NAME_PATTERN, name):
        raise ScenarioError(
            f"{where} = {show(name)}: must be a plain file name of 1 to {MAX_NAME_LENGTH} characters "
            "(ASCII letters, digits, '_', '-', '.'; not starting with '.'; no '/' or '\\')"
        )
    return name


def check_time_grid(stop_time: float, step: float, where: str) -> None:
    """The time grid of a run: ``step <= stop_time`` and at most :data:`MAX_STEPS` steps.

    Parameters
    ----------
    stop_time, step : float
        s; both already finite and positive.
    where : str
        Prefix of the error message (file and field, or the CLI option).

    Raises
    ------
    ScenarioError
    """
    if stop_time < step:
        raise ScenarioError(f"{where} = {stop_time:g}: must be >= the step {step:g} s")
    n = stop_time / step
    if n > MAX_STEPS:
        raise ScenarioError(
            f"{where} = {stop_time:g} with step {step:g} s gives {n:.3g} steps: at most {MAX_STEPS} steps allowed "
            f"(stop_time <= {MAX_STEPS * step:g} s at this step)"
        )


def check_stop_time(value: Any, step: float, where: str = "--stop-time") -> float:
    """Validate a stop time given outside the file (the CLI's ``--stop-time``).

    Parameters
    ----------
    value : Any
        The stop time, s.
    step : float
        The scenario's communication step, s.
    where : str
        Name of the option in the message.

    Returns
    -------
    float

    Raises
    ------
    ScenarioError
        Not a finite number > 0, below the step, or more than :data:`MAX_STEPS` steps.
    """
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise ScenarioError(f"{where} = {show(value)}: must be a finite number > 0 (s)")
    check_time_grid(float(value), step, where)
    return float(value)


def speed_band(controller: dict[str, float]) -> tuple[float, float, float]:
    """``(speed_min, speed_max, speed_cmd)`` of a controller's parameter overrides, m/s (defaults filled in)."""
    return tuple(float(controller.get(k, _CTRL_DEFAULT[k])) for k in ("speed_min", "speed_max", "speed_cmd"))  # type: ignore[return-value]


def check_speed_envelope(ac: Aircraft, where: str) -> None:
    """The aircraft's initial speed within its controller's speed band, the command strictly inside,
    and the band's minimum airspeed above the stall floor (:func:`fmu_src.mpc.settings.min_airspeed_floor`).

    Parameters
    ----------
    ac : Aircraft
    where : str
        Prefix of the error message (e.g. the CLI option that changed the band).

    Raises
    ------
    ScenarioError
    """
    lo, hi, cmd = speed_band(ac.controller)
    if not lo < cmd < hi or not lo <= ac.speed <= hi:
        raise ScenarioError(
            f"{where}: aircraft '{ac.name}' would have speed_cmd = {cmd:g} and initial speed {ac.speed:g} m/s "
            f"with speed_min = {lo:g}, speed_max = {hi:g}: need speed_min < speed_cmd < speed_max and "
            "speed_min <= speed <= speed_max"
        )
    stall, margin, bank = (
        float(ac.controller.get(k, _CTRL_DEFAULT[k])) for k in ("stall_speed", "stall_margin", "bank_max")
    )
    floor = min_airspeed_floor(stall, margin, bank)
    if lo < floor:
        raise ScenarioError(
            f"{where}: aircraft '{ac.name}' would have speed_min = {lo:g} m/s, below stall_margin * stall_speed / "
            f"sqrt(cos bank_max) = {margin:g} * {stall:g} / sqrt(cos {bank:g}) = {floor:.2f} m/s (the stall margin "
            "at the bank limit)"
        )


def _nesting_depth(data: Any) -> int:
    """Deepest nesting of tables and arrays, computed without recursion."""
    deepest = 0
    stack = [(data, 0)]
    while stack:
        v, d = stack.pop()
        if isinstance(v, (dict, list)):
            deepest = max(deepest, d + 1)
            if deepest > MAX_NESTING:
                return deepest
            stack.extend((x, d + 1) for x in (v.values() if isinstance(v, dict) else v))
    return deepest


def parse_scenario(data: dict, source: str = "<memory>") -> Scenario:
    """Validate a scenario given as a dict (the parsed TOML).

    Parameters
    ----------
    data : dict
        The parsed TOML.
    source : str
        File name for the messages; its stem is the default ``name``.

    Returns
    -------
    Scenario

    Raises
    ------
    ScenarioError
        Any field outside the schema and bounds of the module docstring; the message is
        one line naming the file, the field, the value and what is allowed.
    """
    c = _Checker(source)
    if _nesting_depth(data) > MAX_NESTING:
        raise ScenarioError(f"{source}: tables and arrays nested deeper than {MAX_NESTING} levels")
    c.table(data, "", {"name", "description", "simulation", "aircraft", "intruder", "obstacle"}, {"aircraft"})
    name = check_scenario_name(data.get("name", Path(source).stem), f"{source}: field 'name'")
    description = data.get("description", "")
    if not isinstance(description, str) or len(description) > MAX_DESCRIPTION_LENGTH:
        c.fail("description", description, f"must be a string of at most {MAX_DESCRIPTION_LENGTH} characters")
    sim_keys = {"stop_time", "step", "ordering", "plant", "safety_distance", "safety_height", "well_clear"}
    s = c.table(data.get("simulation", {}), "simulation", sim_keys)
    sim = Simulation()
    if "stop_time" in s:
        sim.stop_time = c.number(s["stop_time"], "simulation.stop_time", 0.0, lo_open=True)
    if "step" in s:
        sim.step = c.number(s["step"], "simulation.step", STEP_MIN, STEP_MAX)
    if "ordering" in s:
        sim.ordering = c.choice(s["ordering"], "simulation.ordering", ORDERINGS)
    if "plant" in s:
        sim.plant = c.choice(s["plant"], "simulation.plant", PLANT_KINDS)
    if "safety_distance" in s:
        sim.safety_distance = c.number(s["safety_distance"], "simulation.safety_distance", 0.0, 1e4)
    if "safety_height" in s:
        sim.safety_height = c.number(s["safety_height"], "simulation.safety_height", 0.0, 1e4)
    if "well_clear" in s:
        sim.well_clear = c.boolean(s["well_clear"], "simulation.well_clear")
    check_time_grid(sim.stop_time, sim.step, f"{source}: field 'simulation.stop_time'")

    ac_list = data["aircraft"]
    if not isinstance(ac_list, list) or not ac_list:
        c.fail("aircraft", ac_list, "must be a non-empty array of tables ([[aircraft]])")
    if len(ac_list) > MAX_AIRCRAFT:
        c.fail("aircraft", f"<{len(ac_list)} aircraft>", f"at most {MAX_AIRCRAFT} aircraft")
    n_objects = sum(len(data.get(r, [])) for r in ("intruder", "obstacle") if isinstance(data.get(r, []), list))
    if n_objects > MAX_OBJECTS:
        c.fail("obstacle", f"<{n_objects} intruders and obstacles>", f"at most {MAX_OBJECTS} intruders and obstacles")
    aircraft = []
    names: set[str] = set()
    folded: set[str] = set()
    for i, a in enumerate(ac_list):
        p = f"aircraft[{i}]"
        keys = {
            "name",
            "position_ned",
            "speed",
            "heading",
            "heading_deg",
            "waypoints_ned",
            "controller",
            "plant",
            "avoid",
            "sees",
            "detection_range",
            "wind_estimate_error_ned",
        }
        c.table(a, p, keys, {"position_ned", "waypoints_ned"})
        nm = c.identifier(a.get("name", f"uav{i + 1}"), f"{p}.name")
        if nm.casefold() in folded:  # the names become file names: unique on case-insensitive file systems too
            c.fail(f"{p}.name", nm, "must be unique among the aircraft (ignoring case)")
        names.add(nm)
        folded.add(nm.casefold())
        if "heading" in a and "heading_deg" in a:
            c.fail(f"{p}.heading_deg", a["heading_deg"], "give either heading (rad) or heading_deg, not both")
        heading = 0.0
        if "heading" in a:
            heading = c.number(a["heading"], f"{p}.heading", -2 * math.pi, 2 * math.pi)
        elif "heading_deg" in a:
            heading = math.radians(c.number(a["heading_deg"], f"{p}.heading_deg", -360.0, 360.0))
        wps = a["waypoints_ned"]
        if not isinstance(wps, list):
            c.fail(f"{p}.waypoints_ned", wps, "must be a list of [north, east, down] points in m")
        if len(wps) > MAX_WAYPOINTS:
            c.fail(f"{p}.waypoints_ned", f"<{len(wps)} waypoints>", f"at most {MAX_WAYPOINTS} waypoints")
        wp, fly_over = [], []
        for j, w in enumerate(wps):
            # A point, or a table with the point and how the waypoint is flown.
            if isinstance(w, dict):
                c.table(w, f"{p}.waypoints_ned[{j}]", {"position_ned", "fly_over"}, {"position_ned"})
                wp.append(c.vector3(w["position_ned"], f"{p}.waypoints_ned[{j}].position_ned"))
                fly_over.append(c.boolean(w.get("fly_over", False), f"{p}.waypoints_ned[{j}].fly_over"))
            else:
                wp.append(c.vector3(w, f"{p}.waypoints_ned[{j}]"))
                fly_over.append(False)
        for j in range(1, len(wp)):
            if math.hypot(wp[j][0] - wp[j - 1][0], wp[j][1] - wp[j - 1][1]) < 1.0:
                c.fail(
                    f"{p}.waypoints_ned[{j}]",
                    list(wp[j]),
                    "must be at least 1 m horizontally from the previous waypoint",
                )
        controller = c.overrides(a.get("controller", {}), f"{p}.controller", _CTRL_PARAMS, _CTRL_RESERVED)
        # The speed envelope is the controller's own band: outside it nearly every QP fails.
        # (speed_cmd inside the band is checked by the controller FMU at initialisation, and
        # by the CLI before it builds anything: check_speed_envelope.)
        lo, hi, _ = speed_band(controller)
        speed = c.number(a.get("speed", 75.0), f"{p}.speed", lo, hi)
        aircraft.append(
            Aircraft(
                name=nm,
                position_ned=c.vector3(a["position_ned"], f"{p}.position_ned"),
                speed=speed,
                heading=heading,
                waypoints_ned=wp,
                fly_over=fly_over,
                controller=controller,
                plant=c.overrides(a.get("plant", {}), f"{p}.plant", _PLANT_PARAMS, _PLANT_RESERVED),
                avoid=c.boolean(a.get("avoid", True), f"{p}.avoid"),
                sees=c.names(a["sees"], f"{p}.sees") if "sees" in a else None,
                detection_range=(
                    c.number(a["detection_range"], f"{p}.detection_range", 0.0, 1e6, lo_open=True)
                    if "detection_range" in a
                    else math.inf
                ),
                safety_distance=sim.safety_distance,
                safety_height=sim.safety_height,
                wind_estimate_error_ned=c.vector3(
                    a.get("wind_estimate_error_ned", [0.0, 0.0, 0.0]), f"{p}.wind_estimate_error_ned", WIND_MAX, "m/s"
                ),
            )
        )
    for i, ac in enumerate(aircraft):  # the controller flies a wind beyond its input range as calm air
        if max(abs(w) for w in ac.wind_estimate_ned()) > WIND_MAX:
            c.fail(
                f"aircraft[{i}].wind_estimate_error_ned",
                list(ac.wind_estimate_error_ned),
                f"the plant's wind plus this error is {[round(w, 3) for w in ac.wind_estimate_ned()]} m/s; "
                f"each component must be within +-{WIND_MAX:g} m/s, the controller's wind input range",
            )
    objects = []
    for role in ("intruder", "obstacle"):
        items = data.get(role, [])
        if not isinstance(items, list):
            c.fail(role, items, f"must be an array of tables ([[{role}]])")
        for i, o in enumerate(items):
            p = f"{role}[{i}]"
            keys = {"name", "position_ned", "velocity_ned", "radius"} | ({"kind"} if role == "obstacle" else set())
            c.table(o, p, keys, {"position_ned"} | ({"velocity_ned"} if role == "intruder" else {"radius"}))
            nm = c.identifier(o.get("name", f"{role}{i + 1}"), f"{p}.name")
            if nm.casefold() in folded:
                c.fail(f"{p}.name", nm, "must be unique among aircraft, intruders and obstacles (ignoring case)")
            names.add(nm)
            folded.add(nm.casefold())
            kind = c.choice(o.get("kind", "sphere"), f"{p}.kind", ("sphere", "cylinder"))
            velocity = c.vector3(o.get("velocity_ned", [0.0, 0.0, 0.0]), f"{p}.velocity_ned", MAX_OBJECT_SPEED, "m/s")
            if math.hypot(*velocity) > MAX_OBJECT_SPEED:
                c.fail(
                    f"{p}.velocity_ned",
                    list(velocity),
                    f"speed {math.hypot(*velocity):.1f} m/s: at most {MAX_OBJECT_SPEED:g} m/s",
                )
            objects.append(
                MovingObject(
                    name=nm,
                    kind=kind,
                    position_ned=c.vector3(o["position_ned"], f"{p}.position_ned"),
                    velocity_ned=velocity,
                    radius=c.number(o.get("radius", 0.0), f"{p}.radius", 0.0, 1e5),
                    role=role,
                )
            )
    for i, ac in enumerate(aircraft):
        for nm in ac.sees or []:
            if nm not in names or nm == ac.name:
                c.fail(
                    f"aircraft[{i}].sees",
                    nm,
                    f"names no other aircraft, intruder or obstacle; known: {sorted(names - {ac.name})}",
                )
    _check_initial_separation(c, aircraft, objects, sim)
    return Scenario(
        name=name, description=description, simulation=sim, aircraft=aircraft, objects=objects, source=source
    )


def surface_distance(p: tuple, o: MovingObject, t: float = 0.0) -> float:
    """Distance from a point to an object's surface at time ``t`` (horizontal for a cylinder), m."""
    q = o.position(t)
    dz = 0.0 if o.kind == "cylinder" else p[2] - q[2]
    return math.sqrt((p[0] - q[0]) ** 2 + (p[1] - q[1]) ** 2 + dz * dz) - o.radius


def _check_initial_separation(
    c: _Checker, aircraft: list[Aircraft], objects: list[MovingObject], sim: Simulation
) -> None:
    """Nothing may start inside an aircraft's keep-out cylinder (the conflict would be unavoidable)."""
    keep = f"inside the safety distance (its keep-out cylinder: {sim.safety_distance} m horizontally, "

    def excess(p: tuple, q: tuple, radius: float, cylinder: bool) -> float:
        d, r, cyl = np.subtract(p, q)[None, :], np.array([radius]), np.array([cylinder])
        return float(keepout_excess(d, r, cyl, sim.safety_distance, sim.safety_height)[0])

    for i, a in enumerate(aircraft):
        for o in objects:
            if excess(a.position_ned, o.position(0.0), o.radius, o.kind == "cylinder") < 0.0:
                c.fail(
                    f"{o.role}[{[x for x in objects if x.role == o.role].index(o)}].position_ned",
                    list(o.position_ned),
                    f"starts {surface_distance(a.position_ned, o):.1f} m from aircraft '{a.name}', "
                    + keep
                    + ("no top)" if o.kind == "cylinder" else f"{sim.safety_height} m vertically)"),
                )
        for b in aircraft[i + 1 :]:
            if excess(a.position_ned, b.position_ned, 0.0, False) < 0.0:
                c.fail(
                    f"aircraft[{aircraft.index(b)}].position_ned",
                    list(b.position_ned),
                    f"starts {math.dist(a.position_ned, b.position_ned):.1f} m from aircraft '{a.name}', "
                    + keep
                    + f"{sim.safety_height} m vertically)",
                )


def shipped_scenarios() -> dict[str, Path]:
    """The scenarios shipped in ``orchestrator/scenarios``, by name."""
    folder = resources.files("orchestrator.scenarios")
    return {Path(str(p)).stem: Path(str(p)) for p in folder.iterdir() if str(p).endswith(".toml")}


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load a scenario by shipped name (e.g. ``"default"``) or by file path.

    Raises
    ------
    ScenarioError
        Missing or unreadable file, a file over :data:`MAX_FILE_BYTES`, not UTF-8, a TOML
        syntax error, nesting deeper than :data:`MAX_NESTING`, or an invalid field. The
        message is one line and names the file.
    """
    shipped = shipped_scenarios()
    text = str(name_or_path)
    shown = show_path(text)
    if "\x00" in text or len(text) > 4096:
        raise ScenarioError(f"{shown}: not a usable file name (null byte, or longer than 4096 characters)")
    path = Path(name_or_path)
    try:
        if text in shipped and not path.exists():
            path = shipped[text]
        st = path.stat()
    except FileNotFoundError:
        raise ScenarioError(
            f"{shown}: no such scenario file, and not a shipped scenario; shipped: {sorted(shipped)}"
        ) from None
    except OSError as exc:  # a component longer than NAME_MAX, a permission, a loop of links
        raise ScenarioError(f"{shown}: cannot read the scenario file: {exc.strerror or exc}") from None
    if not stat.S_ISREG(st.st_mode):
        raise ScenarioError(f"{shown}: not a regular file; a scenario is a TOML file")
    if st.st_size > MAX_FILE_BYTES:
        raise ScenarioError(f"{shown}: {st.st_size} bytes; a scenario file may have at most {MAX_FILE_BYTES} bytes")
    where = show_path(path)
    try:
        raw = path.read_bytes()[: MAX_FILE_BYTES + 1]
    except OSError as exc:
        raise ScenarioError(f"{where}: cannot read the scenario file: {exc.strerror or exc}") from None
    if raw[:3] == b"\xef\xbb\xbf":  # a UTF-8 byte-order mark, as some editors write
        raw = raw[3:]
    try:
        source = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        kind = _binary_kind(raw)
        raise ScenarioError(
            f"{where}: not UTF-8 text (byte 0x{raw[exc.start]:02x} at offset {exc.start}{kind}); "
            "a scenario is a UTF-8 TOML file"
        ) from None
    try:
        data = tomllib.loads(source)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{where}: not valid TOML: {show(str(exc), 200)}") from None
    except RecursionError:
        raise ScenarioError(f"{where}: tables and arrays nested too deeply (at most {MAX_NESTING} levels)") from None
    return parse_scenario(data, where)


def _binary_kind(raw: bytes) -> str:
    """What a file that is not UTF-8 looks like, for the message (empty when unknown)."""
    for magic, what in (
        (b"\x1f\x8b", "gzip"),
        (b"\xff\xfe", "UTF-16"),
        (b"\xfe\xff", "UTF-16"),
        (b"PK\x03\x04", "zip"),
        (b"\x7fELF", "an executable"),
    ):
        if raw.startswith(magic):
            return f"; it looks like {what}"
    return ""
