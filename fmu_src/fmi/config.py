"""From FMU parameter values to the controller's typed settings: the one validator.

Every value that reaches the controller or the plant as a parameter (from the FMU, a
scenario file, ``--set`` on the command line, or a library call) is checked here, against
its entry of the variable table (:mod:`fmu_src.fmi.variables`): type, finiteness and
range by :func:`value_problem`, then the checks that span several parameters (the
speed band, the stall margin of the minimum airspeed, the waypoints). The result is a
:class:`fmu_src.mpc.settings.ControllerConfig`; the maths never sees the table.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import fields

import numpy as np

from fmu_src.fmi.variables import CONTROLLER_VARIABLES, FmuVar, shown_value, value_problem
from fmu_src.mpc.controller import MpcController
from fmu_src.mpc.kernels import Kernels
from fmu_src.mpc.nn import NnModel
from fmu_src.mpc.settings import (
    MAX_WAYPOINTS,
    AvoidanceSettings,
    ConfigError,
    ControllerConfig,
    DaaSettings,
    Limits,
    Mission,
    MpcSettings,
    Weights,
)
from plant.params import AirframeParams

#: Controller parameters by name.
CONTROLLER_PARAMETERS: dict[str, FmuVar] = {v.name: v for v in CONTROLLER_VARIABLES if v.causality == "parameter"}


#: FMU parameter of each field of the typed settings whose name differs from the field's.
_PARAMETER_NAMES: dict[type, dict[str, str]] = {
    Weights: {f: f"w_{f}" for f in ("altitude", "speed", "sideslip", "heave", "attitude", "heading", "rate", "input")}
    | {"avoid_slack": "w_avoid_slack"},
    AvoidanceSettings: {"enabled": "avoidance_enabled"},
    DaaSettings: {f: f"daa_{f}" for f in ("enabled", "dmod", "hmd", "tau_mod", "z_thr", "look_ahead")},
}
#: Python type of a settings field, by its annotation.
_CASTS = {"float": float, "int": int, "bool": bool}


def _settings(cls: type, values: Mapping[str, object]) -> object:
    """One settings dataclass from checked parameter values: each field from its FMU parameter."""
    names = _PARAMETER_NAMES.get(cls, {})
    return cls(**{f.name: _CASTS[f.type](values[names.get(f.name, f.name)]) for f in fields(cls)})


def controller_values(values: Mapping[str, object]) -> dict[str, float | int | bool]:
    """Every controller parameter: the given values over the table's start values, each checked.

    Integer parameters accept an integral float (a scenario file or the command line gives
    floats).

    Raises
    ------
    ConfigError
        An unknown name, or the first value that is not a finite number within the table's
        range (an integer for an Integer parameter); the message names the variable, the
        value and what is allowed.
    """
    full: dict[str, object] = {k: var.start for k, var in CONTROLLER_PARAMETERS.items()}
    for name, value in values.items():
        if name not in CONTROLLER_PARAMETERS:
            raise ConfigError(f"unknown controller parameter {name!r}")
        full[name] = value
    for name, value in full.items():
        var = CONTROLLER_PARAMETERS[name]
        problem = value_problem(var, value, exact_type=False)
        if problem is not None:
            raise ConfigError(f"{shown_value(var, value)}: {problem}")
    return full  # type: ignore[return-value]


def controller_config(values: Mapping[str, object]) -> ControllerConfig:
    """The controller's typed settings from FMU parameter values (missing names take the start value).

    Parameters
    ----------
    values : mapping of str to number
        Controller parameter values by FMU variable name.

    Returns
    -------
    ControllerConfig

    Raises
    ------
    ConfigError
        As :func:`controller_values`; also an inconsistent airframe, ``wp_count`` above
        :data:`MAX_WAYPOINTS`, two consecutive waypoints less than 1 m apart horizontally, a
        ``speed_cmd`` outside the open band ``(speed_min, speed_max)``, or a ``speed_min`` below
        ``stall_margin * stall_speed / sqrt(cos bank_max)`` (the stall margin at the bank limit).
    """
    v = controller_values(values)
    try:
        airframe = AirframeParams(**{f.name: float(v[f.name]) for f in fields(AirframeParams)})
    except ValueError as exc:
        raise ConfigError(f"airframe parameters: {exc}") from None
    n_wp = int(v["wp_count"])
    if n_wp > MAX_WAYPOINTS:
        raise ConfigError(f"wp_count = {v['wp_count']}: at most {MAX_WAYPOINTS} waypoints")
    waypoints = tuple(tuple(float(v[f"wp{i:02d}_n_{a}"]) for a in "xyz") for i in range(n_wp))
    for i in range(1, n_wp):
        if np.hypot(waypoints[i][0] - waypoints[i - 1][0], waypoints[i][1] - waypoints[i - 1][1]) < 1.0:
            raise ConfigError(
                f"wp{i:02d}_n_x/wp{i:02d}_n_y: waypoint {i} is {list(waypoints[i][:2])} m, "
                f"less than 1 m horizontally from waypoint {i - 1}; consecutive waypoints must differ"
            )
    speed_cmd = float(v["speed_cmd"])
    if not float(v["speed_min"]) < speed_cmd < float(v["speed_max"]):
        raise ConfigError(
            f"speed_cmd = {speed_cmd} m/s must lie strictly between speed_min = {v['speed_min']} "
            f"and speed_max = {v['speed_max']} m/s"
        )
    limits = _settings(Limits, v)
    stall_floor = limits.speed_floor
    if limits.speed_min < stall_floor:
        raise ConfigError(
            f"speed_min = {v['speed_min']} m/s is below stall_margin x the stall speed at the bank limit, "
            f"stall_margin * stall_speed / sqrt(cos bank_max) = {v['stall_margin']} * {v['stall_speed']} / "
            f"sqrt(cos {v['bank_max']}) = {stall_floor:.2f} m/s: raise speed_min, or lower bank_max, "
            "stall_margin or stall_speed"
        )
    return ControllerConfig(
        airframe=airframe,
        mpc=_settings(MpcSettings, v),
        weights=_settings(Weights, v),
        limits=limits,
        avoidance=_settings(AvoidanceSettings, v),
        daa=_settings(DaaSettings, v),
        mission=Mission(
            waypoints_ned=waypoints,
            speed_cmd=speed_cmd,
            speed_mode=int(v["speed_mode"]),
            acceptance_radius=float(v["acceptance_radius"]),
            los_distance=float(v["los_distance"]),
            fly_over=tuple(bool(int(v[f"wp{i:02d}_fly_over"])) for i in range(n_wp)),
        ),
    )


def build_controller(
    values: Mapping[str, object], nn: NnModel | None = None, kernels: Kernels | None | str = "auto"
) -> MpcController:
    """:class:`fmu_src.mpc.controller.MpcController` from FMU parameter values (:func:`controller_config`).

    Raises
    ------
    ConfigError
        As :func:`controller_config`, or a network that does not fit the prediction model.
    """
    return MpcController(controller_config(values), nn, kernels)
