"""pythonfmu co-simulation adapter of the MPC controller (:class:`fmu_src.mpc.controller.MpcController`).

Wiring only: the variables come from :data:`fmu_src.fmi.variables.CONTROLLER_VARIABLES`, the
controller from :mod:`fmu_src.mpc.controller`.

Timing
------
The controller samples at ``sample_period`` ``Ts`` on the grid ``t_start + k Ts``
(``t_start`` from ``fmi2SetupExperiment``). In ``do_step(t, h)`` it samples, with the
inputs as they are at ``t``, whenever ``t`` has reached the next grid time (tolerance
``1e-9 Ts``), and holds the outputs until the next sample: the outputs never depend
directly on the inputs of the same instant. A communication step longer than ``Ts``
samples once per step (warned once). Before the first sample the outputs are the
controller's trim output.

Errors
------
* Invalid parameters: the :class:`~fmu_src.mpc.settings.ConfigError` message is logged with
  ``fmi2Error`` status and the error re-raised from ``exit_initialization_mode``, which
  pythonfmu reports as ``fmi2Fatal`` (the return value of that method is ignored by its
  C wrapper, so an exception is the only way to fail the call).
* ``do_step`` never raises; the controller's own messages (solver failure, non-finite
  input) go to the FMI logger with ``fmi2Warning`` status. An unexpected exception is
  logged as an error and ``do_step`` returns False (``fmi2Discard``).
* Time: the communication points must follow on: the first ``fmi2DoStep`` starts at the
  start time of ``fmi2SetupExperiment`` and every other one where the previous one ended
  (tolerance :data:`fmu_src.fmi.model_description.TIME_TOLERANCE`; a restored FMU state brings its own time). A point
  that goes back in time, skips ahead or is non-finite, and a negative or non-finite step
  size, are logged as an ``fmi2Error`` message naming both times, nothing is computed, and
  ``do_step`` returns False: pythonfmu reports ``fmi2Discard``, which the native-host proxy
  turns into ``fmi2Error`` (an illegal argument).
* FMU states: serialised with a header (format tag and version, model identifier, source
  digest, lengths, CRC-32; :func:`fmu_src.fmi.model_description.encode_fmu_state`). A state
  given to ``fmi2DeSerializeFMUstate`` / ``fmi2SetFMUstate`` is checked whole before
  anything is applied: the header, then every variable value against the table (type;
  parameters finite and within ``[min, max]``), the hidden state against the structure of
  a freshly built controller's (keys, lengths, finite numbers), and the parameters by
  building the controller. Anything invalid is logged as an ``fmi2Error`` message and the
  instance is left unchanged; the call never raises (pythonfmu would turn that into
  ``fmi2Fatal`` and corrupt its instance), so the native-host proxy returns ``fmi2Error``.
* ``speed_cmd`` is tunable: a new value set after initialisation takes effect at the next
  step, by rebuilding the controller from the parameters and carrying its hidden state
  over; a rejected value is logged and the previous one kept. A set of a fixed parameter
  after initialisation is ignored with a warning.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
from pythonfmu import Fmi2Slave
from pythonfmu.enums import Fmi2Status

from fmu_src.fmi import share_packages

# Before the other project imports: this FMU may not be the first one in the interpreter.
share_packages(__file__)

from fmu_src.fmi.config import build_controller
from fmu_src.fmi.model_description import (
    LOG_CATEGORIES,
    SerialisedState,
    like_template,
    register_table,
    source_digest_of,
    state_values_problem,
    time_refusal,
)
from fmu_src.fmi.types import FMI_TYPES
from fmu_src.fmi.variables import (
    CONTROLLER_VARIABLES,
    NN_WEIGHTS_RESOURCE,
    PLAN_POINTS,
    WIND_INPUTS,
    FmuVar,
    by_causality,
    value_problems,
)
from fmu_src.mpc.controller import MpcController
from fmu_src.mpc.kernels import Kernels, from_fmu
from fmu_src.mpc.nn import NnModel, NnWeightsError, load_default
from fmu_src.mpc.settings import ConfigError
from fmu_src.mpc.slots import MAX_OBSTACLES, slot_input_names
from plant.state import INPUT_NAMES, STATE_NAMES

#: The sources this FMU was built from (``""`` when the adapter is imported from the project).
_SOURCE_DIGEST = source_digest_of(__file__)
#: Keys of the payload of a serialised state (format version 1).
_STATE_KEYS = frozenset(
    {"initialised", "values", "t_start", "t_next", "k_next", "applied", "warned_long_step", "controller"}
)


#: Output variable -> attribute of the controller's step result (the six commands come from ``u``).
_RESULT_FIELDS = {
    "status": "status",
    "qp_iterations": "iterations",
    "qp_solve_time": "solve_time",
    "step_time": "step_time",
    "wp_index": "wp_index",
    "mission_complete": "mission_complete",
    "cross_track_error": "cross_track_error",
    "heading_ref": "heading_ref",
    "altitude_ref": "altitude_ref",
    "min_predicted_separation": "min_predicted_separation",
    "critical_slot": "critical_slot",
    "avoidance_active": "avoidance_active",
    "daa_conflict": "daa_conflict",
    "daa_time_to_lowc": "daa_time_to_lowc",
    "daa_kind": "daa_kind",
    "encounter_class": "encounter_class",
    "ownship_role": "ownship_role",
}
#: Plan-point outputs ``planJJ_n_A`` -> (point index, axis index) into ``plan_points``.
_PLAN_FIELDS = {f"plan{j:02d}_n_{a}": (j, i) for j in range(PLAN_POINTS) for i, a in enumerate("xyz")}


class UavMpcController(SerialisedState, Fmi2Slave):
    """SDC-MPC waypoint and avoidance controller of a 6-DoF UAV (FMI 2.0 co-simulation)."""

    _source_digest = _SOURCE_DIGEST

    author = "UAV MPC project"
    description = "SDC-MPC waypoint controller of a 6-DoF UAV; inputs the 12 states, outputs F_b, M_b"
    log_categories = dict(LOG_CATEGORIES)

    _PARAMS = tuple(by_causality(CONTROLLER_VARIABLES, "parameter"))
    _TUNABLE = tuple(v.name for v in _PARAMS if v.variability == "tunable")
    _INPUTS = STATE_NAMES
    _OBS_INPUTS = slot_input_names()
    _WIND_INPUTS = tuple(v.name for v in WIND_INPUTS)
    _OUTPUTS = tuple(by_causality(CONTROLLER_VARIABLES, "output"))
    _COMMANDS = INPUT_NAMES
    #: (output name, StepResult field, cast) of every output that is not a command or a plan point.
    _RESULT_OUTPUTS = tuple(
        (v.name, _RESULT_FIELDS[v.name], FMI_TYPES[v.type].python) for v in _OUTPUTS if v.name in _RESULT_FIELDS
    )

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self._values: dict[str, Any] = {}
        register_table(self, CONTROLLER_VARIABLES, self._values, on_set=self._on_set)
        names = {v.name for v in CONTROLLER_VARIABLES}
        expected = set(self._COMMANDS) | set(_RESULT_FIELDS) | set(_PLAN_FIELDS)
        if expected != {v.name for v in self._OUTPUTS} or not set(self._OBS_INPUTS) <= names:
            raise RuntimeError("controller outputs of the variable table do not match the adapter")
        self._ctrl: MpcController | None = None
        self._nn: NnModel | None = None
        self._kernels: Kernels | None = None
        self._kernels_loaded = False
        self._t_start = 0.0
        self._t_next = 0.0  # the communication point the next do_step must start at, s
        self._h_prev = 0.0  # the last step size, s (scales the time tolerance)
        self._k_next = 0  # index of the next sample time t_start + k Ts
        self._applied: dict[str, Any] = {}  # tunable values the controller was built with
        self._warned_long_step = False

    # --- life cycle -------------------------------------------------------------------------

    def setup_experiment(
        self, start_time: float, stop_time: float | None = None, tolerance: float | None = None
    ) -> None:
        """Anchor the sample grid, and the first communication point, at ``start_time`` s."""
        self._t_start = float(start_time)
        self._t_next = self._t_start

    def _parameters(self) -> dict[str, Any]:
        return {v.name: self._values[v.name] for v in self._PARAMS}

    def exit_initialization_mode(self) -> None:
        """Build the controller from the parameters and publish the trim output.

        Raises
        ------
        ConfigError
            A parameter is invalid (logged first with fmi2Error status).
        """
        try:
            self._nn = self._load_nn()
            self._ctrl = build_controller(self._parameters(), self._nn, self._load_kernels())
        except (ConfigError, NnWeightsError) as e:
            self.log(f"invalid parameter: {e}", Fmi2Status.error)
            raise
        except Exception as e:
            self.log(f"controller construction failed: {type(e).__name__}: {e}", Fmi2Status.error)
            raise
        self._applied = {n: self._values[n] for n in self._TUNABLE}
        self._k_next = 0
        self._t_next = self._t_start
        self._publish(self._ctrl.trim_output())

    def _load_nn(self, prediction_model: int | None = None) -> NnModel | None:
        """The network of ``prediction_model`` 1 or 2 (default: the current value):
        ``resources/nn_weights.npz`` if the build put one there (``build_fmu.py --nn``), else
        the project's shipped default weights."""
        model = int(self._values["prediction_model"] if prediction_model is None else prediction_model)
        if model == 0:
            return None
        own = Path(self.resources or ".") / NN_WEIGHTS_RESOURCE
        return NnModel.load(own) if own.is_file() else load_default()

    def _load_kernels(self) -> Kernels | None:
        """The compiled kernels this FMU ships for the platform (numpy if none), loaded once."""
        if not self._kernels_loaded:
            self._kernels, why = from_fmu(self.resources)
            self._kernels_loaded = True
            self.log(f"controller arithmetic: {why}", Fmi2Status.ok)
        return self._kernels

    @property
    def _period(self) -> float:
        return float(self._values["sample_period"])

    def do_step(self, current_time: float, step_size: float) -> bool:
        """Sample when a sample time is reached, else hold the outputs; never raises.

        Returns
        -------
        bool
            True on success; False (``fmi2Discard``) before initialisation, on an invalid
            step size or on an unexpected failure.
        """
        try:
            if self._ctrl is None:
                self.log("do_step called before initialisation", Fmi2Status.error)
                return False
            if not (math.isfinite(current_time) and math.isfinite(step_size) and step_size >= 0.0):
                self.log(
                    f"do_step(t = {current_time!r} s, h = {step_size!r} s): time and step size must be "
                    "finite and h >= 0",
                    Fmi2Status.error,
                )
                return False
            refused = time_refusal(current_time, step_size, self._t_next, self._h_prev)
            if refused:
                self.log(refused, Fmi2Status.error)
                return False
            self._apply_tunables()
            ts = self._period
            if step_size > ts * (1.0 + 1e-9) and not self._warned_long_step:
                self._warned_long_step = True
                self.log(
                    f"communication step {step_size:g} s is longer than sample_period = {ts:g} s: "
                    "the controller samples once per step",
                    Fmi2Status.warning,
                )
            if current_time >= self._t_start + self._k_next * ts - 1e-9 * ts:
                x = np.array([self._values[n] for n in self._INPUTS], dtype=float)
                obs = np.array([float(self._values[n]) for n in self._OBS_INPUTS]).reshape(MAX_OBSTACLES, -1)
                wind = np.array([self._values[n] for n in self._WIND_INPUTS], dtype=float)
                res = self._ctrl.step(float(current_time), x, obs, wind)
                for msg in res.messages:
                    self.log(msg, Fmi2Status.warning)
                self._publish(res)
                k_now = math.floor((current_time - self._t_start) / ts + 1e-9)
                self._k_next = max(self._k_next + 1, k_now + 1)
            self._t_next = current_time + step_size
            self._h_prev = step_size
            return True
        except Exception as e:  # noqa: BLE001 - an exception here would become fmi2Fatal
            self.log(f"do_step at t = {current_time!r} s failed: {type(e).__name__}: {e}", Fmi2Status.error)
            return False

    # --- wiring -----------------------------------------------------------------------------

    def _publish(self, res: Any) -> None:
        """Copy a controller result to the output variables."""
        values = self._values
        for name, value in zip(self._COMMANDS, np.asarray(res.u, dtype=float).tolist()):
            values[name] = value
        for name, field, cast in self._RESULT_OUTPUTS:
            values[name] = cast(getattr(res, field))
        points = np.asarray(res.plan_points, dtype=float).tolist()  # plain floats, once
        for name, (j, i) in _PLAN_FIELDS.items():
            values[name] = points[j][i]

    def _on_set(self, var: FmuVar, value: Any) -> None:
        if self._ctrl is not None and var.causality == "parameter" and var.variability == "fixed":
            self.log(
                f"parameter {var.name} is fixed: setting it to {value!r} after initialisation is ignored "
                f"(it stays {self._values[var.name]!r})",
                Fmi2Status.warning,
            )
            return
        self._values[var.name] = value

    def _apply_tunables(self) -> None:
        """Rebuild the controller, keeping its hidden state, when a tunable parameter changed."""
        changed = [n for n in self._TUNABLE if self._values[n] != self._applied.get(n)]
        if not changed:
            return
        try:
            new = build_controller(self._parameters(), self._nn, self._load_kernels())
        except ConfigError as e:
            old = ", ".join(f"{n} = {self._applied[n]!r}" for n in changed)
            self.log(f"rejected new value(s) of {changed}: {e}; keeping {old}", Fmi2Status.warning)
            for n in changed:
                self._values[n] = self._applied[n]
            return
        new.set_state(self._ctrl.get_state())
        self._ctrl = new
        self._applied = {n: self._values[n] for n in self._TUNABLE}

    # --- FMU state (includes the controller's hidden state) ---------------------------------

    def _get_fmu_state(self) -> dict[str, Any]:
        """Variable values, sample counter, time and the controller's hidden state; JSON-serialisable."""
        return {
            "initialised": self._ctrl is not None,
            "values": dict(self._values),
            "t_start": self._t_start,
            "t_next": self._t_next,
            "k_next": self._k_next,
            "applied": dict(self._applied),
            "warned_long_step": self._warned_long_step,
            "controller": None if self._ctrl is None else self._ctrl.get_state(),
        }

    def _state_problem(self, state: Any) -> tuple[str | None, MpcController | None, dict[str, Any]]:
        """Check a state whole; (problem or None, the controller to use, the applied tunables)."""
        why = state_values_problem(state, _STATE_KEYS, self._values, CONTROLLER_VARIABLES)
        if why:
            return why, None, {}
        values = state["values"]
        for key, kind in (("t_start", float), ("t_next", float), ("k_next", int), ("warned_long_step", bool)):
            why = like_template(state[key], kind(0), key)
            if why:
                return why, None, {}
        if state["k_next"] < 0:
            return f"k_next = {state['k_next']}: must be >= 0", None, {}
        if not isinstance(state["initialised"], bool) or state["initialised"] != (state["controller"] is not None):
            return "initialised and controller disagree", None, {}
        if not state["initialised"]:
            return None, None, {}
        applied = state["applied"]
        if not isinstance(applied, dict) or set(applied) != set(self._TUNABLE):
            return f"applied = {applied!r}: expected the tunable parameters {list(self._TUNABLE)}", None, {}
        params = {v.name: values[v.name] for v in self._PARAMS} | applied
        problems = value_problems(CONTROLLER_VARIABLES, params)
        if problems:
            return "applied tunable parameters: " + "; ".join(problems), None, {}
        try:  # a fresh controller from the state's parameters: validates them, and the hidden state's shape
            ctrl = build_controller(
                params, self._load_nn(params["prediction_model"]), self._load_kernels()
            )
        except (ConfigError, NnWeightsError) as e:
            return f"invalid parameter: {e}", None, {}
        why = like_template(state["controller"], ctrl.get_state(), "controller")
        if why:
            return why, None, {}
        try:
            ctrl.set_state(state["controller"])
        except Exception as e:  # noqa: BLE001 - reported, the instance is left as it was
            return f"controller state: {type(e).__name__}: {e}", None, {}
        return None, ctrl, dict(applied)

    def _set_fmu_state(self, state: dict[str, Any]) -> None:
        """Restore a state of :meth:`_get_fmu_state` (also after a serialisation round trip).

        Checked whole first; an invalid state is logged with fmi2Error status and changes
        nothing. Never raises.
        """
        try:
            problem, ctrl, applied = self._state_problem(state)
        except Exception as e:  # noqa: BLE001 - an exception here would become fmi2Fatal
            problem, ctrl, applied = f"{type(e).__name__}: {e}", None, {}
        if problem is not None:
            self.log(
                f"fmi2SetFMUstate: invalid {type(self).__name__} state: {problem}; nothing changed", Fmi2Status.error
            )
            return
        self._values.update(state["values"])
        self._t_start = float(state["t_start"])
        self._t_next = float(state["t_next"])
        self._k_next = int(state["k_next"])
        self._warned_long_step = bool(state["warned_long_step"])
        self._ctrl = ctrl
        self._applied = applied
        if ctrl is not None:
            self._nn = ctrl.nn
