"""The native controller FMU (``--backend native``) against the pythonfmu one: the same commands, the FMI behaviour.

Both native FMUs are built once for the module. The pythonfmu controller's inputs and outputs
are recorded from fmpy-master runs of the pythonfmu FMUs (B1 and two suite scenarios, head-on
and crossing, each up to just past its closest approach); the native controller is given the
same input sequence sample by sample and must give the same commands. What can make them
differ: where numpy hands a product to its BLAS (``Ad_0 x_0``, the plan shift, ``Bd d_hat``, the
network's layers) the C sums in index order, a rounding apart (measured: the commands agree to
about 1e-11 relative); OSQP's iterations then agree. Then closed loops through both native
FMUs, the FMI functions (parameters, states, instances) and the binary's dependencies.
"""

from __future__ import annotations

import shutil
import subprocess
import zipfile
from pathlib import Path

import numpy as np
import pytest
from fmpy import extract, read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import FMU2Slave
from fmpy.validation import validate_fmu

from benchmarks import b1
from fmu_src.export import find_c_compiler
from fmu_src.export.native_build import build_native_fmus
from fmu_src.fmi.config import controller_config
from fmu_src.fmi.variables import CONTROLLER_VARIABLES, by_causality
from fmu_src.mpc.settings import ConfigError
from orchestrator.master import components, run
from orchestrator.metrics import run_metrics
from orchestrator.scenario import load_scenario, parse_scenario
from plant.state import INPUT_NAMES

#: Replayed scenarios and how long: each up to just past its closest approach, s.
REPLAYS = {"b1": 70.0, "head_on": 65.0, "crossing_right": 65.0}
#: Commands agree within this, relative to max(1, |u|) (measured: about 1e-11).
COMMAND_TOLERANCE = 1e-8
#: The default scenario's closed loop is compared over its first half (the first turn and the climb).
DEFAULT_STOP = 130.0

INPUTS = [v.name for v in by_causality(CONTROLLER_VARIABLES, "input")]
OUTPUTS = [v.name for v in by_causality(CONTROLLER_VARIABLES, "output")]
TYPES = {v.name: v.type for v in CONTROLLER_VARIABLES}


@pytest.fixture(scope="module")
def native(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    if find_c_compiler() is None:
        pytest.skip("no C compiler (cc, gcc or clang on PATH, or $CC)")
    return build_native_fmus(tmp_path_factory.mktemp("native_fmus"), ("controller", "plant"))


def _shortened(name: str, stop: float):
    """The scenario ``name`` (``"b1"`` or a shipped one) ending at ``stop`` s."""
    import dataclasses

    if name == "b1":
        return b1.scenario(duration=stop)
    sc = load_scenario(name)
    return dataclasses.replace(sc, simulation=dataclasses.replace(sc.simulation, stop_time=stop))


@pytest.fixture(scope="module")
def recorded(fmus: dict[str, Path]) -> dict[str, dict]:
    """Per replayed scenario: the pythonfmu controller's parameters, and per doStep its time, step, inputs, outputs."""
    out: dict[str, dict] = {}
    init, set_inputs, do_step = components.FmuComponent.__init__, components.FmuComponent.set_inputs, components.FmuComponent.do_step
    log: dict = {}

    def rec_init(self, fmu_path, instance_name, parameters, table):  # noqa: ANN001, ANN202
        init(self, fmu_path, instance_name, parameters, table)
        if table is CONTROLLER_VARIABLES:
            log["params"] = dict(parameters)
            log["values"] = {}
            log["steps"] = []
            log["self"] = self

    def rec_set(self, names, values, t):  # noqa: ANN001, ANN202
        set_inputs(self, names, values, t)
        if log.get("self") is self:
            log["values"].update(zip(names, np.asarray(values, float).tolist()))

    def rec_step(self, t, h):  # noqa: ANN001, ANN202
        do_step(self, t, h)
        if log.get("self") is self:
            log["steps"].append((t, h, [log["values"][n] for n in INPUTS], self.get_outputs(t)))

    components.FmuComponent.__init__ = rec_init
    components.FmuComponent.set_inputs = rec_set
    components.FmuComponent.do_step = rec_step
    try:
        for name, stop in REPLAYS.items():
            log.clear()
            run(_shortened(name, stop), fmus["controller"], fmus["plant"], progress=False)
            out[name] = {"params": log["params"], "steps": log["steps"]}
    finally:
        components.FmuComponent.__init__, components.FmuComponent.set_inputs = init, set_inputs
        components.FmuComponent.do_step = do_step
    return out


class Native:
    """One native controller instance through fmpy, with its log."""

    def __init__(self, fmu: Path, params: dict, name: str = "native") -> None:
        md = read_model_description(str(fmu))
        self.vr = {v.name: v.valueReference for v in md.modelVariables}
        self.messages: list[tuple[int, str]] = []
        from fmpy.fmi2 import fmi2CallbackFunctions, fmi2CallbackLoggerTYPE

        def logger(env, instance, status, category, message):  # noqa: ANN001, ANN202
            self.messages.append((int(status), message.decode()))

        self._cb = fmi2CallbackFunctions()
        self._cb.logger = fmi2CallbackLoggerTYPE(logger)
        from fmpy.fmi2 import fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE, calloc, free

        self._cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        self._cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        self.s = FMU2Slave(
            guid=md.guid, unzipDirectory=_unzipped(fmu), modelIdentifier=md.coSimulation.modelIdentifier, instanceName=name
        )
        self.s.instantiate(callbacks=self._cb, loggingOn=True)
        self.s.setupExperiment(startTime=0.0)
        self.s.enterInitializationMode()
        for n, value in params.items():
            self.set(n, value)
        self.s.exitInitializationMode()

    def set(self, name: str, value: float) -> None:
        typ = TYPES[name]
        if typ == "Real":
            self.s.setReal([self.vr[name]], [float(value)])
        elif typ == "Integer":
            self.s.setInteger([self.vr[name]], [int(value)])
        else:
            self.s.setBoolean([self.vr[name]], [bool(value)])

    def step(self, t: float, h: float, inputs: list[float]) -> np.ndarray:
        for n, value in zip(INPUTS, inputs):
            self.set(n, value)
        self.s.doStep(t, h)
        return self.outputs()

    def outputs(self) -> np.ndarray:
        out = []
        for n in OUTPUTS:
            typ = TYPES[n]
            get = {"Real": self.s.getReal, "Integer": self.s.getInteger, "Boolean": self.s.getBoolean}[typ]
            out.append(float(get([self.vr[n]])[0]))
        return np.array(out)

    def free(self) -> None:
        self.s.freeInstance()


_UNZIPPED: dict[Path, str] = {}


def _unzipped(fmu: Path) -> str:
    if fmu not in _UNZIPPED:
        _UNZIPPED[fmu] = extract(str(fmu))
    return _UNZIPPED[fmu]


CMD = [OUTPUTS.index(n) for n in INPUT_NAMES]
STATUS = OUTPUTS.index("status")


@pytest.mark.parametrize("name", list(REPLAYS))
def test_commands_agree_sample_by_sample(native: dict[str, Path], recorded: dict, name: str) -> None:
    rec = recorded[name]
    c = Native(native["controller"], rec["params"])
    worst = 0.0
    statuses = set()
    for t, h, inputs, py_out in rec["steps"]:
        out = c.step(t, h, inputs)
        assert out[STATUS] == py_out[STATUS], (name, t)
        u, u_py = out[CMD], py_out[CMD]
        worst = max(worst, float(np.max(np.abs(u - u_py) / np.maximum(1.0, np.abs(u_py)))))
        statuses.add(int(out[STATUS]))
    c.free()
    print(f"{name}: {len(rec['steps'])} samples, largest relative command difference {worst:.3g}, statuses {statuses}")
    assert worst <= COMMAND_TOLERANCE
    assert len(rec["steps"]) >= 0.99 * REPLAYS[name] / 0.1
