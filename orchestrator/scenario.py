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

    safety_distance = 150.0    # m, for every controller and for the metrics

    [[aircraft]]
    name = "uav1"
    avoid = true                          # false: flies its mission, ignores the others
    sees = ["intruder1", "tower"]         # optional; default: every other object
    position_ned = [0.0, 0.0, -1000.0]    # m
    speed = 75.0                          # m/s along body x
    heading_deg = 0.0                     # or heading = <rad>
    waypoints_ned = [[4000.0, 0.0, -1000.0], [4000.0, 4000.0, -1200.0]]
    [aircraft.controller]                 # controller FMU parameters by name
    speed_cmd = 75.0
    [aircraft.plant]                      # plant FMU parameters by name
    wind_n_x = 0.0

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
obstacle or intruder that starts inside an aircraft's safety distance is an error.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from fmu_src.variables import CONTROLLER_VARIABLES, MAX_WAYPOINTS, PLANT_VARIABLES

ORDERINGS = ("gauss-seidel", "jacobi")
PLANT_KINDS = ("fmu", "python")
_CTRL_PARAMS = {v.name: v for v in CONTROLLER_VARIABLES if v.causality == "parameter"}
_PLANT_PARAMS = {v.name: v for v in PLANT_VARIABLES if v.causality == "parameter"}
# Set by the scenario's own fields, not by overrides.
_CTRL_RESERVED = {"wp_count"} | {n for n in _CTRL_PARAMS if n.startswith("wp") and n[2:4].isdigit()}
_PLANT_RESERVED = {n for n in _PLANT_PARAMS if n.endswith("_0")}


class ScenarioError(ValueError):
    """A scenario file is invalid; the message names file, field, value and what is allowed."""


@dataclass
class Simulation:
    """Simulation settings: stop time and step (s), ordering, plant kind, safety distance (m)."""

    stop_time: float = 260.0
    step: float = 0.1
    ordering: str = "gauss-seidel"
    plant: str = "fmu"
    safety_distance: float = 150.0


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
    controller: dict[str, float] = field(default_factory=dict)
    plant: dict[str, float] = field(default_factory=dict)
    avoid: bool = True
    sees: list[str] | None = None
    safety_distance: float = 150.0
    avoidance_on: bool = True  # run-time switch (the suite's "avoidance off"); ``avoid`` is the declaration

    def controller_parameters(self) -> dict[str, float]:
        """Controller FMU parameter values: overrides plus the mission table and avoidance switch."""
        values: dict[str, float] = {"safety_distance": self.safety_distance}
        values.update(self.controller)
        values["avoidance_enabled"] = int(self.avoid and self.avoidance_on)
        values["wp_count"] = len(self.waypoints_ned)
        for i, wp in enumerate(self.waypoints_ned):
            for axis, c in zip("xyz", wp):
                values[f"wp{i:02d}_n_{axis}"] = float(c)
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


class _Checker:
    """Field-by-field validation with messages that name the file and the field."""

    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, path: str, value: Any, allowed: str) -> None:
        raise ScenarioError(f"{self.source}: field '{path}' = {value!r}: {allowed}")

    def table(self, d: Any, path: str, allowed: set[str], required: set[str] = frozenset()) -> dict:
        if not isinstance(d, dict):
            self.fail(path, d, "must be a table")
        for k in d:
            if k not in allowed:
                self.fail(f"{path}.{k}" if path else k, d[k], f"unknown key; allowed keys: {sorted(allowed)}")
        for k in required:
            if k not in d:
                raise ScenarioError(f"{self.source}: field '{path}.{k}' is missing (required)")
        return d

    def number(self, v: Any, path: str, lo: float | None = None, hi: float | None = None, lo_open=False) -> float:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            self.fail(path, v, "must be a finite number")
        if lo is not None and (v < lo or (lo_open and v == lo)):
            self.fail(path, v, f"must be {'>' if lo_open else '>='} {lo}")
        if hi is not None and v > hi:
            self.fail(path, v, f"must be <= {hi}")
        return float(v)

    def vector3(self, v: Any, path: str) -> tuple[float, float, float]:
        if not isinstance(v, list) or len(v) != 3:
            self.fail(path, v, "must be a list of 3 numbers [north, east, down] in m")
        return tuple(self.number(c, f"{path}[{i}]") for i, c in enumerate(v))  # type: ignore[return-value]

    def boolean(self, v: Any, path: str) -> bool:
        if not isinstance(v, bool):
            self.fail(path, v, "must be true or false")
        return v

    def names(self, v: Any, path: str) -> list[str]:
        if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
            self.fail(path, v, "must be a list of names")
        return list(v)

    def choice(self, v: Any, path: str, options: tuple[str, ...]) -> str:
        if v not in options:
            self.fail(path, v, f"must be one of {list(options)}")
        return v

    def overrides(self, d: Any, path: str, table: dict, reserved: set[str]) -> dict[str, float]:
        d = self.table(d, path, set(table) - reserved)
        out = {}
        for k, v in d.items():
            var = table[k]
            out[k] = self.number(v, f"{path}.{k}", var.min, var.max)
            if var.type == "Integer" and out[k] != int(out[k]):
                self.fail(f"{path}.{k}", v, "must be an integer")
        return out


def parse_scenario(data: dict, source: str = "<memory>") -> Scenario:
    """Validate a scenario given as a dict (the parsed TOML)."""
    c = _Checker(source)
    c.table(data, "", {"name", "description", "simulation", "aircraft", "intruder", "obstacle"}, {"aircraft"})
    name = data.get("name", Path(source).stem)
    if not isinstance(name, str) or not name:
        c.fail("name", name, "must be a non-empty string")
    description = data.get("description", "")
    if not isinstance(description, str):
        c.fail("description", description, "must be a string")
    s = c.table(data.get("simulation", {}), "simulation", {"stop_time", "step", "ordering", "plant", "safety_distance"})
    sim = Simulation()
    if "stop_time" in s:
        sim.stop_time = c.number(s["stop_time"], "simulation.stop_time", 0.0, lo_open=True)
    if "step" in s:
        sim.step = c.number(s["step"], "simulation.step", 0.0, 10.0, lo_open=True)
    if "ordering" in s:
        sim.ordering = c.choice(s["ordering"], "simulation.ordering", ORDERINGS)
    if "plant" in s:
        sim.plant = c.choice(s["plant"], "simulation.plant", PLANT_KINDS)
    if "safety_distance" in s:
        sim.safety_distance = c.number(s["safety_distance"], "simulation.safety_distance", 0.0, 1e4)
    if sim.stop_time < sim.step:
        c.fail("simulation.stop_time", sim.stop_time, f"must be >= simulation.step = {sim.step}")

    ac_list = data["aircraft"]
    if not isinstance(ac_list, list) or not ac_list:
        c.fail("aircraft", ac_list, "must be a non-empty array of tables ([[aircraft]])")
    aircraft = []
    names = set()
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
        }
        c.table(a, p, keys, {"position_ned", "waypoints_ned"})
        nm = a.get("name", f"uav{i + 1}")
        if not isinstance(nm, str) or not nm.isidentifier():
            c.fail(f"{p}.name", nm, "must be an identifier (letters, digits, underscore)")
        if nm in names:
            c.fail(f"{p}.name", nm, "must be unique among the aircraft")
        names.add(nm)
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
        wp = [c.vector3(w, f"{p}.waypoints_ned[{j}]") for j, w in enumerate(wps)]
        for j in range(1, len(wp)):
            if math.hypot(wp[j][0] - wp[j - 1][0], wp[j][1] - wp[j - 1][1]) < 1.0:
                c.fail(
                    f"{p}.waypoints_ned[{j}]",
                    list(wp[j]),
                    "must be at least 1 m horizontally from the previous waypoint",
                )
        aircraft.append(
            Aircraft(
                name=nm,
                position_ned=c.vector3(a["position_ned"], f"{p}.position_ned"),
                speed=c.number(a.get("speed", 75.0), f"{p}.speed", 0.0, 400.0),
                heading=heading,
                waypoints_ned=wp,
                controller=c.overrides(a.get("controller", {}), f"{p}.controller", _CTRL_PARAMS, _CTRL_RESERVED),
                plant=c.overrides(a.get("plant", {}), f"{p}.plant", _PLANT_PARAMS, _PLANT_RESERVED),
                avoid=c.boolean(a.get("avoid", True), f"{p}.avoid"),
                sees=c.names(a["sees"], f"{p}.sees") if "sees" in a else None,
                safety_distance=sim.safety_distance,
            )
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
            nm = o.get("name", f"{role}{i + 1}")
            if not isinstance(nm, str) or not nm.isidentifier():
                c.fail(f"{p}.name", nm, "must be an identifier (letters, digits, underscore)")
            if nm in names:
                c.fail(f"{p}.name", nm, "must be unique among aircraft, intruders and obstacles")
            names.add(nm)
            kind = c.choice(o.get("kind", "sphere"), f"{p}.kind", ("sphere", "cylinder"))
            objects.append(
                MovingObject(
                    name=nm,
                    kind=kind,
                    position_ned=c.vector3(o["position_ned"], f"{p}.position_ned"),
                    velocity_ned=c.vector3(o.get("velocity_ned", [0.0, 0.0, 0.0]), f"{p}.velocity_ned"),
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
    _check_initial_separation(c, aircraft, objects, sim.safety_distance)
    return Scenario(
        name=name, description=description, simulation=sim, aircraft=aircraft, objects=objects, source=source
    )


def surface_distance(p: tuple, o: MovingObject, t: float = 0.0) -> float:
    """Distance from a point to an object's surface at time ``t`` (horizontal for a cylinder), m."""
    q = o.position(t)
    dz = 0.0 if o.kind == "cylinder" else p[2] - q[2]
    return math.sqrt((p[0] - q[0]) ** 2 + (p[1] - q[1]) ** 2 + dz * dz) - o.radius


def _check_initial_separation(c: _Checker, aircraft: list[Aircraft], objects: list[MovingObject], d: float) -> None:
    """Nothing may start inside the safety distance of an aircraft (the conflict would be unavoidable)."""
    for i, a in enumerate(aircraft):
        for o in objects:
            sep = surface_distance(a.position_ned, o)
            if sep < d:
                c.fail(
                    f"{o.role}[{[x for x in objects if x.role == o.role].index(o)}].position_ned",
                    list(o.position_ned),
                    f"starts {sep:.1f} m from aircraft '{a.name}', inside the safety distance {d} m",
                )
        for b in aircraft[i + 1 :]:
            sep = math.dist(a.position_ned, b.position_ned)
            if sep < d:
                c.fail(
                    f"aircraft[{aircraft.index(b)}].position_ned",
                    list(b.position_ned),
                    f"starts {sep:.1f} m from aircraft '{a.name}', inside the safety distance {d} m",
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
        Missing file, TOML syntax error or invalid field.
    """
    shipped = shipped_scenarios()
    path = Path(name_or_path)
    if str(name_or_path) in shipped and not path.exists():
        path = shipped[str(name_or_path)]
    if not path.is_file():
        raise ScenarioError(
            f"{name_or_path}: no such scenario file, and not a shipped scenario; shipped: {sorted(shipped)}"
        )
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: not valid TOML: {exc}") from None
    return parse_scenario(data, str(path))
