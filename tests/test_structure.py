"""The architecture holds: the maths never reads the FMI layer, shared constants have one home,
and the typed settings carry every parameter of the variable table."""

from __future__ import annotations

import ast
import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

import fmu_src
from fmu_src.fmi.config import CONTROLLER_PARAMETERS, controller_config
from fmu_src.fmi.variables import CONTROLLER_VARIABLES, OBSTACLE_INPUTS, value_problem
from fmu_src.mpc import qp as qp_mod
from fmu_src.mpc.settings import MAX_WAYPOINTS, ConfigError, ControllerConfig
from fmu_src.mpc.slots import COLUMN_RANGES, MAX_OBSTACLES, SLOT_COLUMNS, slot_input_names
from fmu_src.mpc.status import Status, status_label

MPC = Path(fmu_src.__file__).resolve().parent / "mpc"


def _imported_modules(path: Path) -> set[str]:
    """Every module a source file imports, at any depth of the file (absolute names)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


@pytest.mark.parametrize("path", sorted(MPC.glob("*.py")), ids=lambda p: p.name)
def test_the_controller_library_never_imports_the_fmi_layer(path: Path) -> None:
    bad = {m for m in _imported_modules(path) if m.startswith(("fmu_src.fmi", "fmu_src.export", "orchestrator"))}
    assert not bad, f"{path.name} imports {sorted(bad)}"


def test_osqp_status_names_are_osqps_own() -> None:
    solver_status = pytest.importorskip("osqp").SolverStatus
    ours = {f"OSQP_{s.name}": int(s) for s in qp_mod.OsqpStatus}
    theirs = {s.name: int(s.value) for s in solver_status}
    assert ours == theirs


def test_status_codes_have_one_home() -> None:
    var = next(v for v in CONTROLLER_VARIABLES if v.name == "status")
    assert (var.min, var.max, var.start) == (min(Status), max(Status), Status.NO_SAMPLE)
    for s in Status:
        assert f"{int(s)}: {s.description}" in var.description
        assert status_label(int(s)) == s.description
    assert status_label(99) == "unknown status 99"


def test_obstacle_slot_inputs_follow_the_layout() -> None:
    assert tuple(v.name for v in OBSTACLE_INPUTS) == slot_input_names()
    assert len(OBSTACLE_INPUTS) == MAX_OBSTACLES * len(SLOT_COLUMNS)
    for v in OBSTACLE_INPUTS:
        column = v.name.split("_", 1)[1]
        if column in COLUMN_RANGES:
            assert (v.min, v.max) == COLUMN_RANGES[column]


def _leaves(config: ControllerConfig) -> dict[str, object]:
    """Every field of the typed settings, by dotted path."""
    out = {}
    for group in dataclasses.fields(config):
        value = getattr(config, group.name)
        for f in dataclasses.fields(value):
            out[f"{group.name}.{f.name}"] = getattr(value, f.name)
    return out


def test_every_parameter_reaches_the_typed_settings() -> None:
    """Changing any one controller parameter changes exactly one field of the settings (the
    waypoint table only for waypoints in use)."""
    base = _leaves(controller_config({}))
    n_wp = MAX_WAYPOINTS
    mission = {"wp_count": n_wp}
    for i in range(n_wp):
        mission |= {f"wp{i:02d}_n_x": 1000.0 * (i + 1), f"wp{i:02d}_n_y": 0.0, f"wp{i:02d}_n_z": -1000.0}
    full = _leaves(controller_config(mission))
    assert len(full["mission.waypoints_ned"]) == n_wp
    for name, var in CONTROLLER_PARAMETERS.items():
        ref, values = (full, dict(mission)) if name.startswith("wp") else (base, {})
        if name == "wp_count":
            values[name] = n_wp - 1
        elif var.type == "Integer":
            values[name] = var.max if var.start != var.max else var.min
        else:
            lo, hi = var.min, var.max
            candidates = [var.start * 1.01 if var.start else 0.5 * (lo + hi), 0.5 * (lo + var.start)]
            values[name] = next(c for c in candidates if lo <= c <= hi and c != var.start)
        try:
            changed = _leaves(controller_config(values))
        except ConfigError:  # a cross-check refused the change: try the other side of the start value
            values[name] = 0.5 * (var.start + var.max) if var.type == "Real" else var.min
            changed = _leaves(controller_config(values))
        diff = [k for k in ref if not np.array_equal(np.asarray(ref[k], object), np.asarray(changed[k], object))]
        # wp_count is the length of both per-waypoint fields: the points and their fly-over flags.
        expected = {"mission.waypoints_ned", "mission.fly_over"} if name == "wp_count" else None
        assert (set(diff) == expected) if expected else len(diff) == 1, f"{name} = {values[name]!r} changed {diff}"


@pytest.mark.parametrize(
    "value, exact, clause",
    [
        (31, True, None),
        (31.0, True, "must be an Integer"),
        (31.0, False, None),
        (31.5, False, "must be an integer"),
        (math.nan, False, "must be finite"),
        (10**400, True, "must be finite"),
        (True, False, "must be an Integer"),
        (1, True, "outside the allowed range [2, 200]"),
    ],
)
def test_one_check_of_a_value(value: object, exact: bool, clause: str | None) -> None:
    var = CONTROLLER_PARAMETERS["horizon_steps"]
    problem = value_problem(var, value, exact_type=exact)
    assert problem == clause if clause is None else clause in problem
