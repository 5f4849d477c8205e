"""pythonfmu co-simulation adapter of the 6-DoF UAV plant (:class:`plant.integrators.RigidBodyPlant`).

Wiring only: the variables come from :data:`fmu_src.variables.PLANT_VARIABLES`, the maths
from :mod:`plant`. Inputs are the body force and moment ``F_b``, ``M_b`` (held over a
communication step); outputs are the 12 states, the NED velocity and the airspeed, valid from the end of
initialisation on.

Errors
------
* A parameter outside its table range, or an invalid airframe, is logged with
  ``fmi2Error`` status naming the variable, its value and the allowed range, and
  ``exit_initialization_mode`` raises :class:`PlantConfigError`. pythonfmu turns any
  Python exception there into ``fmi2Fatal`` (its C wrapper ignores the return value of
  ``exit_initialization_mode``), so the master sees the call fail; the exception text,
  which repeats every problem, is what the wrapper hands to the FMI logger.
* A parameter set after initialisation is ignored with a warning (all are fixed).
* ``do_step`` never raises: a non-finite input element is replaced by its last finite
  value and logged as a warning; an unexpected failure is logged as an error and
  ``do_step`` returns False (pythonfmu: ``fmi2Discard``).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from pythonfmu import Fmi2Slave
from pythonfmu.enums import Fmi2Status

from fmu_src.model_description import register_table
from fmu_src.variables import PLANT_VARIABLES, FmuVar, by_causality
from plant.integrators import OUTPUT_NAMES, RigidBodyPlant, plant_from_parameters, plant_outputs


class PlantConfigError(ValueError):
    """A plant FMU parameter is out of range or the airframe is invalid."""


def parameter_problems(table: tuple[FmuVar, ...], values: dict[str, Any]) -> list[str]:
    """Range and finiteness problems of the parameters of a table.

    Parameters
    ----------
    table : tuple of FmuVar
    values : dict
        Current values by name.

    Returns
    -------
    list of str
        One message per bad parameter, naming the variable, its value and the allowed range.
    """
    problems = []
    for v in by_causality(table, "parameter"):
        value = values[v.name]
        if v.type == "Boolean":
            continue
        lo = "-inf" if v.min is None else f"{v.min:g}"
        hi = "inf" if v.max is None else f"{v.max:g}"
        unit = f" {v.unit}" if v.unit else ""
        if v.type == "Real" and not math.isfinite(value):
            problems.append(f"parameter {v.name} = {value!r}{unit}: must be finite, allowed range [{lo}, {hi}]")
        elif (v.min is not None and value < v.min) or (v.max is not None and value > v.max):
            problems.append(f"parameter {v.name} = {value!r}{unit}: outside the allowed range [{lo}, {hi}]")
    return problems


class UavPlant(Fmi2Slave):
    """6-DoF rigid-body UAV plant, quaternion state, RK4 with sub-steps (FMI 2.0 co-simulation)."""

    author = "UAV MPC project"
    description = "6-DoF rigid-body UAV plant in NED/FRD with quadratic drag; inputs F_b, M_b; outputs the 12 states"

    _INPUTS = tuple(v.name for v in by_causality(PLANT_VARIABLES, "input"))
    _PARAMS = tuple(by_causality(PLANT_VARIABLES, "parameter"))

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self._values: dict[str, Any] = {}
        register_table(self, PLANT_VARIABLES, self._values, on_set=self._on_set)
        self._plant: RigidBodyPlant | None = None
        self._u_held = np.array([self._values[n] for n in self._INPUTS], dtype=float)
        self._bad_inputs: frozenset[str] = frozenset()

    # --- life cycle ---------------------------------------------------------------------

    def _build_plant(self) -> RigidBodyPlant:
        """Plant from the current parameter values; raises PlantConfigError on bad values."""
        problems = parameter_problems(PLANT_VARIABLES, self._values)
        plant = None
        if not problems:
            try:
                plant = plant_from_parameters({v.name: self._values[v.name] for v in self._PARAMS})
            except ValueError as e:
                problems.append(f"invalid airframe parameters: {e}")
        if problems:
            for msg in problems:
                self.log(msg, Fmi2Status.error)
            raise PlantConfigError("; ".join(problems))
        return plant

    def exit_initialization_mode(self) -> None:
        """Build the plant from the parameters and publish the initial outputs.

        Raises
        ------
        PlantConfigError
            A parameter is out of range or the airframe is invalid (logged first).
        """
        self._plant = self._build_plant()
        u = np.array([self._values[n] for n in self._INPUTS], dtype=float)
        self._u_held = np.where(np.isfinite(u), u, 0.0)
        self._update_outputs()

    def do_step(self, current_time: float, step_size: float) -> bool:
        """Advance the plant by ``step_size`` s with the inputs held; never raises.

        Returns
        -------
        bool
            True on success; False (``fmi2Discard``) on an invalid step size or a failure.
        """
        try:
            if self._plant is None:
                self.log("do_step called before initialisation", Fmi2Status.error)
                return False
            if not (math.isfinite(step_size) and step_size >= 0.0):
                self.log(
                    f"do_step at t = {current_time!r} s: step size {step_size!r} s must be finite and >= 0",
                    Fmi2Status.error,
                )
                return False
            u = self._finite_inputs(current_time)
            if step_size > 0.0:
                self._plant.step(u, step_size)
            self._update_outputs()
            return True
        except Exception as e:  # noqa: BLE001 - an exception here would become fmi2Fatal
            self.log(f"do_step at t = {current_time!r} s failed: {type(e).__name__}: {e}", Fmi2Status.error)
            return False

    # --- wiring ---------------------------------------------------------------------------

    def _finite_inputs(self, t: float) -> np.ndarray:
        """Current inputs, each non-finite element replaced by its last finite value."""
        u = np.array([self._values[n] for n in self._INPUTS], dtype=float)
        ok = np.isfinite(u)
        bad = frozenset(n for n, good in zip(self._INPUTS, ok) if not good)
        new_bad = bad - self._bad_inputs
        if new_bad:
            detail = ", ".join(f"{n} = {self._values[n]!r}" for n in self._INPUTS if n in new_bad)
            held = ", ".join(f"{n} = {self._u_held[i]:g}" for i, n in enumerate(self._INPUTS) if n in new_bad)
            self.log(
                f"t = {t:.6g} s: non-finite input {detail}; holding the last finite value ({held})", Fmi2Status.warning
            )
        if self._bad_inputs - bad:
            self.log(f"t = {t:.6g} s: input(s) {sorted(self._bad_inputs - bad)} finite again", Fmi2Status.ok)
        self._bad_inputs = bad
        u = np.where(ok, u, self._u_held)
        self._u_held = u
        return u

    def _on_set(self, var: FmuVar, value: Any) -> None:
        if self._plant is not None and var.causality == "parameter":
            self.log(
                f"parameter {var.name} is {var.variability}: setting it to {value!r} after initialisation "
                f"is ignored (it stays {self._values[var.name]!r})",
                Fmi2Status.warning,
            )
            return
        self._values[var.name] = value

    def _update_outputs(self) -> None:
        for name, value in zip(OUTPUT_NAMES, plant_outputs(self._plant)):
            self._values[name] = float(value)

    # --- FMU state (includes the hidden 13-vector of the integrator) ----------------------

    def _get_fmu_state(self) -> dict[str, Any]:
        """All variable values, the integrator state ``plant.s`` and the held input; JSON-serialisable."""
        return {
            "values": dict(self._values),
            "plant_s": None if self._plant is None else [float(e) for e in self._plant.s],
            "u_held": [float(e) for e in self._u_held],
            "bad_inputs": sorted(self._bad_inputs),
        }

    def _set_fmu_state(self, state: dict[str, Any]) -> None:
        """Restore a state of :meth:`_get_fmu_state` (also after a JSON round trip)."""
        self._values.update(state["values"])
        self._u_held = np.array(state["u_held"], dtype=float)
        self._bad_inputs = frozenset(state["bad_inputs"])
        if state["plant_s"] is None:
            self._plant = None
            return
        if self._plant is None:
            self._plant = self._build_plant()
        self._plant.s = np.array(state["plant_s"], dtype=float)
