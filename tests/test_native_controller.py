"""The native controller FMU (``--backend native``) against the pythonfmu one: the same commands, the FMI behaviour.

Both native FMUs are built once for the module. The pythonfmu controller's inputs and outputs
are recorded from fmpy-master runs of the pythonfmu FMUs (B1, and two suite scenarios: head-on
into its avoidance turn, and the default mission's first 80 s); the native
controller is given the same input sequence sample by sample and must give the same commands.
What can make them differ: where numpy hands a product to its BLAS (``Ad_0 x_0``, the plan
shift, ``Bd d_hat``, the network's layers) the C sums in index order, a rounding apart
(measured: the commands agree to 1e-11 .. 3e-9 relative); OSQP's iterations then agree. Then
closed loops through both native FMUs, the FMI functions (parameters, states, instances) and
the binary's dependencies.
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

from fmu_src.fmi.config import controller_config
from fmu_src.fmi.variables import CONTROLLER_VARIABLES, by_causality
from fmu_src.mpc.nn import load_default
from fmu_src.mpc.settings import ConfigError
from orchestrator.master import components, run
from orchestrator.metrics import run_metrics
from orchestrator.scenario import load_scenario
from plant.state import INPUT_NAMES

#: Replayed encounter scenarios and how long, s: B1 past the balloon (30 s), with the crossing intruder's
#: avoidance under way; head_on well into its avoidance turn (the intruder is in the horizon from 6 s, the
#: closest approach at 60 s); crossing_right through its well-clear resolution, which passes behind the
#: intruder from the right (from the first sample). The default scenario's recorded run is replayed too.
REPLAYS = {"b1": 40.0, "head_on": 45.0, "crossing_right": 40.0}
#: Commands agree within this, relative to max(1, |u|) (measured: about 1e-11; the QP stage is bit for bit, the
#: rest of the sample's last bits differ where numpy hands a product to BLAS).
COMMAND_TOLERANCE = 1e-8
#: Where the two builds' inputs to the QP are not bit-identical (numpy hands the network's products to BLAS)
#: or the solves start from a glitch's iterates, those last-bit differences grow through OSQP's factorisation
#: (measured, relative to max(1, |u|): 1.8e-8 with the network, 1.3e-7 after a believed glitch). Far below
#: anything physical (1e-6 N against forces of 1e3 N); an error in the port shows as far larger ones.
LOOSE_COMMAND_TOLERANCE = 1e-6
#: The default scenario's closed loop is compared over its first 80 s (the first leg and the first 90-degree
#: turn): the pythonfmu run of the whole 260 s would take half of these tests' time budget.
DEFAULT_STOP = 80.0

INPUTS = [v.name for v in by_causality(CONTROLLER_VARIABLES, "input")]


def _load_benchmark(name: str):  # noqa: ANN202 - the module benchmarks/NAME.py (benchmarks/ is no package)
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "benchmarks" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


b1 = _load_benchmark("b1")
OUTPUTS = [v.name for v in by_causality(CONTROLLER_VARIABLES, "output")]
TYPES = {v.name: v.type for v in CONTROLLER_VARIABLES}


@pytest.fixture(scope="module")
def native(native_fmus: dict[str, Path]) -> dict[str, Path]:
    """The session's native FMUs (tests/conftest.py)."""
    return native_fmus


def _shortened(name: str, stop: float):
    """The scenario ``name`` (``"b1"`` or a shipped one) ending at ``stop`` s."""
    import dataclasses

    if name == "b1":
        return b1.scenario(duration=stop)
    sc = load_scenario(name)
    return dataclasses.replace(sc, simulation=dataclasses.replace(sc.simulation, stop_time=stop))


def _recorded_run(fmus: dict[str, Path], name: str, stop: float):  # noqa: ANN202 - (record, RunResult)
    """A pythonfmu run of ``name`` up to ``stop`` s, and its controller's parameters and, per doStep, time,
    step, inputs and outputs (recorded around the master's component calls)."""
    cls = components.FmuComponent
    init, set_inputs, do_step = cls.__init__, cls.set_inputs, cls.do_step
    log: dict = {}

    def rec_init(self, fmu_path, instance_name, parameters, table):  # noqa: ANN001, ANN202
        init(self, fmu_path, instance_name, parameters, table)
        if table is CONTROLLER_VARIABLES:
            log.update(params=dict(parameters), values={}, steps=[], self=self)

    def rec_set(self, names, values, t):  # noqa: ANN001, ANN202
        set_inputs(self, names, values, t)
        if log.get("self") is self:
            log["values"].update(zip(names, np.asarray(values, float).tolist()))

    def rec_step(self, t, h):  # noqa: ANN001, ANN202
        do_step(self, t, h)
        if log.get("self") is self:
            log["steps"].append((t, h, [log["values"][n] for n in INPUTS], self.get_outputs(t)))

    cls.__init__, cls.set_inputs, cls.do_step = rec_init, rec_set, rec_step
    try:
        result = run(_shortened(name, stop), fmus["controller"], fmus["plant"], progress=False)
    finally:
        cls.__init__, cls.set_inputs, cls.do_step = init, set_inputs, do_step
    return {"params": log["params"], "steps": log["steps"]}, result


@pytest.fixture(scope="module")
def default_run(fmus: dict[str, Path]) -> tuple:
    """The pythonfmu run of the default scenario's first :data:`DEFAULT_STOP` s, recorded."""
    return _recorded_run(fmus, "default", DEFAULT_STOP)


@pytest.fixture(scope="module")
def recorded(fmus: dict[str, Path], default_run: tuple) -> dict[str, dict]:
    """Per replayed scenario: the pythonfmu controller's parameters, and per doStep its time, step, inputs, outputs."""
    out = {name: _recorded_run(fmus, name, stop)[0] for name, stop in REPLAYS.items()}
    out["default"] = default_run[0]
    return out


class Native:
    """One native controller instance through fmpy, with its log."""

    def __init__(self, fmu: Path, params: dict, name: str = "native", start: float = 0.0) -> None:
        md = read_model_description(str(fmu))
        self.vr = {v.name: v.valueReference for v in md.modelVariables}
        self.messages: list[tuple[int, str]] = []
        from fmpy.fmi2 import fmi2CallbackFunctions, fmi2CallbackLoggerTYPE

        _LAST_LOG[0] = self.messages  # also when the constructor raises

        def logger(env, instance, status, category, message):  # noqa: ANN001, ANN202
            self.messages.append((int(status), message.decode()))

        self._cb = fmi2CallbackFunctions()
        self._cb.logger = fmi2CallbackLoggerTYPE(logger)
        from fmpy.fmi2 import calloc, fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE, free

        self._cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        self._cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        self.s = FMU2Slave(
            guid=md.guid,
            unzipDirectory=_unzipped(fmu),
            modelIdentifier=md.coSimulation.modelIdentifier,
            instanceName=name,
        )
        self.s.instantiate(callbacks=self._cb, loggingOn=True)
        try:
            self.s.setupExperiment(startTime=start)
            self.s.enterInitializationMode()
            for n, value in params.items():
                self.set(n, value)
            self.s.exitInitializationMode()
        except FMICallException:
            self.s.freeInstance()
            raise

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
#: The log of the last native instance made (a list of (status, message)).
_LAST_LOG: list[list[tuple[int, str]]] = [[]]


def _unzipped(fmu: Path) -> str:
    if fmu not in _UNZIPPED:
        _UNZIPPED[fmu] = extract(str(fmu))
    return _UNZIPPED[fmu]


CMD = [OUTPUTS.index(n) for n in INPUT_NAMES]
STATUS = OUTPUTS.index("status")
NOT_TIMING = [i for i, n in enumerate(OUTPUTS) if n not in ("qp_solve_time", "step_time")]


def _replay(fmu: Path, rec: dict, name: str) -> float:
    """Replay the recorded pythonfmu run ``rec`` through the native controller ``fmu``: the same status and every
    output but the wall times within COMMAND_TOLERANCE at every sample; returns the largest relative command
    difference."""
    c = Native(fmu, rec["params"])
    worst = 0.0
    statuses = set()
    for t, h, inputs, py_out in rec["steps"]:
        out = c.step(t, h, inputs)
        assert out[STATUS] == py_out[STATUS], (name, t)
        u, u_py = out[CMD], py_out[CMD]
        worst = max(worst, float(np.max(np.abs(u - u_py) / np.maximum(1.0, np.abs(u_py)))))
        # every other output (guidance, plan points, separation report) too, but the wall times
        other, other_py = out[NOT_TIMING], py_out[NOT_TIMING]
        assert np.all(np.abs(other - other_py) <= COMMAND_TOLERANCE * np.maximum(1.0, np.abs(other_py))), (name, t)
        statuses.add(int(out[STATUS]))
    c.free()
    print(f"{name}: {len(rec['steps'])} samples, largest relative command difference {worst:.3g}, statuses {statuses}")
    return worst


@pytest.mark.parametrize("name", [*REPLAYS, "default"])
def test_commands_agree_sample_by_sample(native: dict[str, Path], recorded: dict, name: str) -> None:
    rec = recorded[name]
    worst = _replay(native["controller"], rec, name)
    assert worst <= COMMAND_TOLERANCE
    assert len(rec["steps"]) >= 0.99 * REPLAYS.get(name, DEFAULT_STOP) / 0.1
    if name in REPLAYS:  # an encounter was flown: a well-clear resolution, or the keep-out rows shaped the plans
        kind, keepout = OUTPUTS.index("daa_kind"), OUTPUTS.index("avoidance_active")
        assert any(py_out[kind] or py_out[keepout] for *_, py_out in rec["steps"])


def test_the_controller_source_fmu_compiles_from_its_sources_and_flies_as_python(
    native: dict[str, Path], recorded: dict, tmp_path: Path
) -> None:
    """Unzip only the native controller FMU, compile the C files its SourceFiles list with plain flags (C99, -O2,
    libm) in place of its binary, zip it again and replay the recorded head-on: the Python controller's statuses
    and outputs within COMMAND_TOLERANCE, as the shipped binary (what a host on another platform builds)."""
    import xml.etree.ElementTree as ET

    from fmu_src.mpc.kernels import find_c_compiler

    cc = find_c_compiler()
    fmu = native["controller"]
    root = tmp_path / "unzipped"
    with zipfile.ZipFile(fmu) as z:
        z.extractall(root)
    cosim = ET.fromstring((root / "modelDescription.xml").read_bytes()).find("CoSimulation")
    listed = [f.get("name") for f in cosim.iter("File")]
    assert listed and all((root / "sources" / f).is_file() for f in listed)
    (binary,) = (root / "binaries").rglob("*.so")
    binary.unlink()
    cmd = [*cc, "-std=c99", "-O2", "-shared", "-fPIC", "-I.", "-o", str(binary), *listed, "-lm"]
    r = subprocess.run(cmd, cwd=root / "sources", capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    rebuilt = Path(shutil.make_archive(str(tmp_path / "from_sources"), "zip", root))
    rebuilt = rebuilt.rename(rebuilt.with_suffix(".fmu"))
    assert _replay(rebuilt, recorded["head_on"], "head_on (from sources)") <= COMMAND_TOLERANCE


def _positions(result) -> list[np.ndarray]:  # noqa: ANN001 - orchestrator.master.RunResult
    return [np.stack([a.signal(f"p_n_{c}") for c in "xyz"], axis=1) for a in result.aircraft]


def test_closed_loop_of_both_native_fmus_flies_the_default_scenario_as_pythonfmu(
    default_run: tuple, native: dict[str, Path]
) -> None:
    """Within 1 m of the pythonfmu run over the first 80 s of the default scenario (measured over 100 s: 4e-11 m)."""
    py = default_run[1]
    nat = run(_shortened("default", DEFAULT_STOP), native["controller"], native["plant"], progress=False)
    (p_py,), (p_nat,) = _positions(py), _positions(nat)
    assert p_py.shape == p_nat.shape and p_py.shape[0] >= DEFAULT_STOP / 0.1
    gap = float(np.max(np.linalg.norm(p_py - p_nat, axis=1)))
    print(f"default, {DEFAULT_STOP:g} s: largest position difference {gap:.3g} m")
    assert gap <= 1.0
    m = run_metrics(nat)["aircraft"]["uav1"]
    assert m["solver_failures"] == 0 and m["waypoints_reached"] >= 1


def test_native_pair_keeps_the_safety_distance_head_on(native: dict[str, Path]) -> None:
    result = run(_shortened("head_on", 75.0), native["controller"], native["plant"], progress=False)  # CPA at 60 s
    pairs = [p for p in run_metrics(result)["pairs"] if p["kind"] == "intruder"]
    assert pairs and all(not p["loss_of_separation"] and p["min_keepout_excess"] >= 0.0 for p in pairs), pairs
    assert min(p["min_separation"] for p in pairs) >= result.scenario.simulation.safety_distance
    status = result.aircraft[0].signal("status")
    assert set(np.unique(status[1:])) <= {0.0, 1.0}  # solved in every sample


def _python_message(params: dict) -> str:
    with pytest.raises(ConfigError) as e:
        controller_config(params)
    return f"invalid parameter: {e.value}"


@pytest.mark.parametrize(
    "params",
    [
        {"speed_cmd": 120.0},  # outside the speed band
        {"speed_min": 30.0},  # below the stall margin at the bank limit
        {"wp_count": 2, "wp00_n_x": 1000.0, "wp01_n_x": 1000.5},  # consecutive waypoints less than 1 m apart
        {"F_x_min": 900.0},  # an inconsistent airframe
    ],
)
def test_bad_parameters_give_fmi2error_with_the_python_message(native: dict[str, Path], params: dict) -> None:
    expected = _python_message(params)
    with pytest.raises(FMICallException) as e:
        Native(native["controller"], params)
    assert e.value.status == 3  # fmi2Error
    messages = [m for _, m in _LAST_LOG[0]]
    assert any(m == expected for m in messages), (expected, messages)


@pytest.mark.parametrize("params", [{"daa_dmod": -5.0}, {"daa_look_ahead": 0.5}, {"daa_enabled": 2}])
def test_well_clear_parameters_out_of_range_give_fmi2error_naming_the_table_range(
    native: dict[str, Path], params: dict
) -> None:
    """The layer's parameters are range-checked by the wrapper from the variable table, as every parameter:
    fmi2Error, and the message of the Python's check (fmu_src/fmi/variables.py value_problem)."""
    with pytest.raises(ConfigError) as e:
        controller_config(params)
    with pytest.raises(FMICallException) as f:
        Native(native["controller"], params)
    assert f.value.status == 3  # fmi2Error
    assert any(m == f"parameter {e.value}" for _, m in _LAST_LOG[0]), (str(e.value), _LAST_LOG[0])


def test_a_horizon_other_than_the_generated_one_is_refused(native: dict[str, Path]) -> None:
    with pytest.raises(FMICallException):
        Native(native["controller"], {"horizon_steps": 40})
    assert any(
        "horizon_steps = 40: this native FMU's QP solver was generated for horizon_steps = 30" in m
        for _, m in _LAST_LOG[0]
    )


def test_fmu_state_round_trip_is_bit_identical_and_instances_are_independent(
    native: dict[str, Path], recorded: dict
) -> None:
    """A serialised state restored into a new instance replays bit for bit; two interleaved instances
    give what each gives alone."""
    rec = recorded["b1"]
    steps = rec["steps"][250:330]  # the balloon encounter: plan, duals, estimator, gate all in use
    a = Native(native["controller"], rec["params"], "a")
    for t, h, inputs, _ in rec["steps"][:250]:
        a.step(t, h, inputs)
    state = a.s.getFMUstate()
    blob = a.s.serializeFMUstate(state)
    first = [a.step(t, h, inputs) for t, h, inputs, _ in steps]
    b = Native(native["controller"], rec["params"], "b")
    b.s.setFMUstate(b.s.deSerializeFMUstate(blob))
    other = Native(native["controller"], recorded["head_on"]["params"], "other")  # interleaved, another scenario
    again = []
    for (t, h, inputs, _), (t2, h2, inputs2, _) in zip(steps, recorded["head_on"]["steps"]):
        again.append(b.step(t, h, inputs))
        other.step(t2, h2, inputs2)
    timing = [OUTPUTS.index("qp_solve_time"), OUTPUTS.index("step_time")]
    keep = [i for i in range(len(OUTPUTS)) if i not in timing]
    for x, y in zip(first, again):
        assert np.array_equal(x[keep], y[keep])
    # the state was taken mid-resolution: the resolution's hysteresis and held class are in the replay
    assert first[0][OUTPUTS.index("daa_kind")] != 0 and first[0][OUTPUTS.index("encounter_class")] != 0
    t, h, inputs, _ = steps[0]
    fresh = Native(native["controller"], rec["params"], "fresh", start=t)  # without the state the replay differs
    assert not np.array_equal(fresh.step(t, h, inputs)[keep], first[0][keep])
    fresh.free()
    # the same state into the same instance, after it went on: the same replay again
    a.s.setFMUstate(state)
    assert all(np.array_equal(a.step(t, h, inputs)[keep], x[keep]) for (t, h, inputs, _), x in zip(steps[:20], first))
    for c in (a, b, other):
        c.free()


def test_binary_needs_only_libc_and_libm_and_names_no_build_path(native: dict[str, Path]) -> None:
    fmu = native["controller"]
    assert validate_fmu(str(fmu)) == []
    with zipfile.ZipFile(fmu) as z:
        names = z.namelist()
        binary = z.read("binaries/linux64/UavMpcController.so")
        blobs = {n: z.read(n) for n in names}
    assert any(n.startswith("sources/") and n.endswith("osqp_instance.c") for n in names)
    readelf = shutil.which("readelf")
    if readelf is None:
        pytest.skip("no readelf")
    tmp = Path(_unzipped(fmu)) / "binaries" / "linux64" / "UavMpcController.so"
    assert tmp.read_bytes() == binary
    out = subprocess.run([readelf, "-d", str(tmp)], capture_output=True, text=True, check=True).stdout
    needed = sorted(line.split("[")[1].split("]")[0] for line in out.splitlines() if "(NEEDED)" in line)
    assert needed == ["libc.so.6", "libm.so.6"], needed
    import sys

    here = str(Path(__file__).resolve().parents[1])
    for needle in {here, sys.prefix, sys.base_prefix, str(Path.home()), "libpython"}:
        hits = [n for n, b in blobs.items() if needle.encode() in b]
        assert not hits, (needle, hits)


def test_prediction_model_2_network_commands_agree(native: dict[str, Path]) -> None:
    """The residual network of the shipped weights (prediction_model = 2) in C: the Python controller
    (the pythonfmu FMU's code) in the loop against a head-on intruder, the native one given the same inputs."""
    from fmu_src.fmi.config import build_controller
    from fmu_src.mpc.slots import MAX_OBSTACLES, slot_input_names
    from plant.integrators import plant_from_parameters

    params = {"prediction_model": 2, "daa_enabled": 0}  # the keep-out alone: its rows along the network's plan
    ctrl = build_controller(params, load_default())  # the weights the pythonfmu FMU loads without --nn
    c = Native(native["controller"], params)
    plant = plant_from_parameters({"v_b_x_0": 75.0, "p_n_z_0": -1000.0})
    slots = np.zeros((MAX_OBSTACLES, 9))
    slots[0] = [1, 0, 2500.0, 30.0, -1000.0, -75.0, 0.0, 0.0, 0.0]
    slot_values = dict.fromkeys(slot_input_names(), 0.0)
    worst, active = 0.0, False
    for k in range(60):
        res = ctrl.step(0.1 * k, plant.x, slots)
        slot_values.update(zip(slot_input_names(), slots.ravel().tolist()))
        inputs = [dict(zip(INPUTS[:12], plant.x.tolist())).get(n, slot_values.get(n, 0.0)) for n in INPUTS]
        out = c.step(0.1 * k, 0.1, inputs)
        assert out[STATUS] == res.status
        worst = max(worst, float(np.max(np.abs(out[CMD] - res.u) / np.maximum(1.0, np.abs(res.u)))))
        active |= res.avoidance_active
        plant.step(res.u, 0.1)
        slots[0, 2] -= 7.5
    c.free()
    print(f"prediction_model 2: largest relative command difference {worst:.3g}")
    assert active and worst <= LOOSE_COMMAND_TOLERANCE


def test_prediction_model_1_needs_a_full_network(native: dict[str, Path]) -> None:
    from fmu_src.fmi.config import build_controller

    with pytest.raises(ConfigError) as e:
        build_controller({"prediction_model": 1}, load_default())
    with pytest.raises(FMICallException):
        Native(native["controller"], {"prediction_model": 1})
    assert any(m == f"invalid parameter: {e.value}" for _, m in _LAST_LOG[0]), _LAST_LOG[0]


def _glitched_loop(native: dict[str, Path], n: int, glitch, params: dict | None = None) -> tuple[set, int]:  # noqa: ANN001
    """The Python controller (the pythonfmu FMU's code) flies a head-on encounter, ``glitch(k, x, wind, raw)``
    spoils the inputs of some samples; the native controller is given the same inputs. Statuses, commands and
    the logged messages (fmi2Warning) must agree at every sample, except the size of a plan check's residual
    (see the solver-failure test). Returns the statuses seen and the number of samples with messages."""
    import re

    from fmu_src.fmi.config import build_controller
    from fmu_src.mpc.slots import MAX_OBSTACLES, slot_input_names
    from plant.integrators import plant_from_parameters

    params = params or {}
    ctrl = build_controller(params)
    c = Native(native["controller"], params)
    plant = plant_from_parameters({"v_b_x_0": 75.0, "p_n_z_0": -1000.0})
    slots = np.zeros((MAX_OBSTACLES, 9))
    slots[0] = [1, 0, 2500.0, 30.0, -1000.0, -75.0, 0.0, 0.0, 0.0]
    statuses, with_messages = set(), 0
    residual = re.compile(r"breaks the model by \S+ ")
    for k in range(n):
        x, wind, raw = plant.x.copy(), np.zeros(3), slots.copy()
        glitch(k, x, wind, raw)
        res = ctrl.step(0.1 * k, x, raw, wind)
        values = dict(zip(INPUTS[:12], x.tolist()))
        values.update(zip(slot_input_names(), raw.ravel().tolist()))
        values.update(zip(["wind_n_x", "wind_n_y", "wind_n_z"], wind.tolist()))
        n_log = len(c.messages)
        out = c.step(0.1 * k, 0.1, [values[name] for name in INPUTS])
        logged = [m for s, m in c.messages[n_log:] if s == 1]  # fmi2Warning
        assert out[STATUS] == res.status, k
        mask = [residual.sub("breaks the model by # ", m) for m in logged]
        assert mask == [residual.sub("breaks the model by # ", m) for m in res.messages], (k, logged, res.messages)
        assert np.allclose(out[CMD], res.u, rtol=LOOSE_COMMAND_TOLERANCE, atol=LOOSE_COMMAND_TOLERANCE), k
        statuses.add(int(res.status))
        with_messages += bool(res.messages)
        plant.step(res.u, 0.1)
        slots[0, 2] -= 7.5
    c.free()
    return statuses, with_messages


def test_bad_inputs_give_the_python_statuses_commands_and_messages(native: dict[str, Path]) -> None:
    """Non-finite and out-of-envelope measurements, a jump, a non-finite wind and broken obstacle slots."""
    glitches = {
        12: ("x", 3, np.nan),  # non-finite v_b_x
        13: ("x", 3, np.nan),
        20: ("x", 8, 7.0),  # psi out of the envelope
        30: ("x", 0, 5000.0),  # a position jump: unreachable from the last trusted measurement
        40: ("wind", 1, np.inf),  # a non-finite wind: flown as calm air
        45: ("slot", (1, 1), 3.0),  # an active slot of an unknown kind
        46: ("slot", (2, 2), np.nan),  # an active slot with a non-finite position
    }

    def glitch(k, x, wind, raw):  # noqa: ANN001, ANN202
        what = glitches.get(k)
        if what and what[0] == "x":
            x[what[1]] = what[2] if what[1] != 0 else x[0] + what[2]
        elif what and what[0] == "wind":
            wind[what[1]] = what[2]
        elif what:
            (i, col), value = what[1], what[2]
            raw[i] = [1, 0, 3000.0, 500.0, -1000.0, 0.0, 0.0, 0.0, 0.0]
            raw[i, col] = value

    statuses, with_messages = _glitched_loop(native, 55, glitch)
    assert with_messages >= len(glitches)  # every glitch was reported (the same text in both)
    assert {0, 4} <= statuses  # solved, and the shifted plan flown over the bad measurements


def test_solver_failures_fall_back_to_the_plan_then_the_recovery_as_python(native: dict[str, Path]) -> None:
    """A phantom sphere of 1000 km around the aircraft for 32 samples: the plan check, then OSQP's iteration
    cap (50 here, to keep the test short); the shifted plan is flown until it is used up, then the wings-level
    recovery; then solved again. The residual a plan check reports for such a solve (1.34 against 1.38 m/s in
    one sample) is not compared: with data of 1e6 m the roundings of the two builds grow to that size in an
    unconverged solve; the verdicts, statuses and commands agree. The well-clear layer is off: with the
    intruder 2.5 km ahead it flies a recovery turn from the first sample, whose QPs hit the cap of 50 before
    the phantom appears, and commands warm-started from unconverged iterates agree only to 1e-7."""

    def glitch(k, x, wind, raw):  # noqa: ANN001, ANN202
        if 10 <= k < 42:
            raw[3] = [1, 0, x[0], x[1], x[2], 0.0, 0.0, 0.0, 1e6]

    statuses, with_messages = _glitched_loop(native, 50, glitch, {"qp_max_iter": 50, "daa_enabled": 0})
    assert {0, 2, 3} <= statuses and with_messages >= 30


def _python_adapter_run(params: dict, steps: list[tuple[float, float]], changes: dict | None = None) -> list:
    """The pythonfmu adapter's timing and tunables (fmu_src/fmi/uav_mpc_controller_fmu.py do_step) around the
    Python controller, flying the Python plant: per step the commands and status after it, and the inputs."""
    import math

    from fmu_src.fmi.config import build_controller
    from plant.integrators import plant_from_parameters

    ctrl, applied = build_controller(params), dict(params)
    plant = plant_from_parameters({"v_b_x_0": 75.0, "p_n_z_0": -1000.0})
    ts, k_next, u, status, rows = 0.1, 0, ctrl.trim_output().u, -1, []
    for t, h in steps:
        new = (changes or {}).get(round(t, 6))
        if new is not None:
            try:
                fresh = build_controller({**applied, **new})
            except ConfigError:
                fresh = None
            if fresh is not None:
                fresh.set_state(ctrl.get_state())
                ctrl, applied = fresh, {**applied, **new}
        x = plant.x.copy()
        if t >= k_next * ts - 1e-9 * ts:
            res = ctrl.step(t, x)
            u, status = res.u, res.status
            k_next = max(k_next + 1, math.floor(t / ts + 1e-9) + 1)
        rows.append((x, u.copy(), status))
        plant.step(u, h)
    return rows


@pytest.mark.parametrize("h", [0.05, 0.25])
def test_sample_and_hold_for_other_communication_steps(native: dict[str, Path], h: float) -> None:
    """Half the sample period: samples every other step, holds in between; 2.5 periods: samples once per step,
    warned once."""
    steps = [(round(k * h, 12), h) for k in range(int(round(3.0 / h)))]
    rows = _python_adapter_run({}, steps)
    c = Native(native["controller"], {})
    for (t, step), (x, u, status) in zip(steps, rows):
        out = c.step(t, step, x.tolist() + [0.0] * (len(INPUTS) - 12))
        assert out[STATUS] == status and np.allclose(out[CMD], u, rtol=COMMAND_TOLERANCE, atol=COMMAND_TOLERANCE), t
    long = [m for s, m in c.messages if "is longer than sample_period" in m]
    c.free()
    assert long == (
        []
        if h < 0.1
        else [f"communication step {h:g} s is longer than sample_period = 0.1 s: the controller samples once per step"]
    )


def test_tunable_speed_cmd_rebuilds_and_a_bad_value_is_kept_out(native: dict[str, Path]) -> None:
    steps = [(round(0.1 * k, 12), 0.1) for k in range(50)]
    changes = {1.5: {"speed_cmd": 70.0}, 3.5: {"speed_cmd": 200.0}}  # 200 m/s is beyond speed_max: rejected
    rows = _python_adapter_run({}, steps, changes)
    c = Native(native["controller"], {})
    for (t, step), (x, u, status) in zip(steps, rows):
        new = changes.get(round(t, 6))
        if new is not None:
            c.set("speed_cmd", new["speed_cmd"])
        out = c.step(t, step, x.tolist() + [0.0] * (len(INPUTS) - 12))
        assert out[STATUS] == status and np.allclose(out[CMD], u, rtol=COMMAND_TOLERANCE, atol=COMMAND_TOLERANCE), t
    assert c.s.getReal([c.vr["speed_cmd"]]) == [70.0]
    with pytest.raises(ConfigError) as e:
        controller_config({"speed_cmd": 200.0})
    assert any(
        m == f"rejected new value(s) of ['speed_cmd']: {e.value}; keeping speed_cmd = 70.0" for _, m in c.messages
    )
    c.free()


def _md_text(el) -> str:  # noqa: ANN001 - an ElementTree element or None
    """An element with its attributes in sorted order, recursively (the order in the XML has no meaning)."""
    if el is None:
        return ""
    attrs = " ".join(f"{k}={v!r}" for k, v in sorted(el.attrib.items()))
    return f"<{el.tag} {attrs}>" + "".join(_md_text(c) for c in el) + f"</{el.tag}>"


def test_native_and_pythonfmu_controller_model_descriptions_agree(
    fmus: dict[str, Path], native: dict[str, Path]
) -> None:
    """The same names, value references, units, ranges, starts and structure: the builds are interchangeable."""
    from xml.etree import ElementTree as ET

    def md(fmu: Path) -> ET.Element:
        with zipfile.ZipFile(fmu) as z:
            return ET.fromstring(z.read("modelDescription.xml"))

    nat, py = md(native["controller"]), md(fmus["controller"])
    nv, pv = nat.find("ModelVariables"), py.find("ModelVariables")
    assert len(nv) == len(pv) == len(CONTROLLER_VARIABLES)
    for a, b, var in zip(nv, pv, CONTROLLER_VARIABLES):
        assert _md_text(a) == _md_text(b), var.name
    for tag in ("UnitDefinitions", "LogCategories", "DefaultExperiment", "ModelStructure"):
        assert _md_text(nat.find(tag)) == _md_text(py.find(tag)), tag
    nc, pc = nat.find("CoSimulation"), py.find("CoSimulation")
    assert nc.get("needsExecutionTool") == "false" and pc.get("needsExecutionTool") == "true"
    with zipfile.ZipFile(native["controller"]) as z:
        c_files = sorted(
            n.removeprefix("sources/") for n in z.namelist() if n.startswith("sources/") and n.endswith(".c")
        )
    assert [f.get("name") for f in nc.find("SourceFiles")] == c_files and "osqp_instance.c" in c_files


#: The suite's encounters flown closed loop with the well-clear layer (the default), and how long, s: each
#: resolution is over (clear of conflict, the mission's references again) 6 to 8 s before the stop.
DAA_REPLAYS = {
    "head_on": (70.0, 1),  # (stop, the encounter class of the conflict)
    "crossing_right": (60.0, 2),
    "crossing_left": (87.0, 3),
    "being_overtaken": (112.0, 5),
    "climbing_intruder": (60.0, 2),
}
DAA_SERIES = ("daa_kind", "encounter_class", "ownship_role", "daa_conflict", "status")


@pytest.mark.parametrize("name", DAA_REPLAYS)
def test_well_clear_encounters_fly_as_the_python_controller(
    fmus: dict[str, Path], native: dict[str, Path], name: str
) -> None:
    """The native controller against the pythonfmu one, each flying the native plant through the master: the
    trajectories within 1e-8 m (measured: 2e-12 to 6e-11 m, the QP's sums in BLAS order; the DAA stage itself
    is bit-identical, tests/test_native_stages.py), the same resolution kind, encounter
    class, role, conflict and status at every sample; and the physical outcome: the rule's class, a resolution
    flown (the right-of-way aircraft once the other has not given way), well clear regained, the keep-out held,
    every sample solved."""
    from orchestrator.metrics import run_metrics

    stop, enc_class = DAA_REPLAYS[name]
    sc = _shortened(name, stop)
    py = run(sc, fmus["controller"], native["plant"], progress=False)
    nat = run(sc, native["controller"], native["plant"], progress=False)
    (p_py,), (p_nat,) = _positions(py), _positions(nat)
    assert p_py.shape == p_nat.shape and p_py.shape[0] >= stop / 0.1
    gap = float(np.max(np.linalg.norm(p_py - p_nat, axis=1)))
    print(f"{name}, {stop:g} s: largest position difference {gap:.3g} m")
    assert gap <= 1e-8
    a_py, a_nat = py.aircraft[0], nat.aircraft[0]
    for signal in DAA_SERIES:
        assert np.array_equal(a_py.signal(signal), a_nat.signal(signal)), signal
    kind, cls = a_nat.signal("daa_kind"), a_nat.signal("encounter_class")
    assert set(np.unique(cls)) == {0.0, float(enc_class)}
    assert np.any(kind == (2.0 if name == "climbing_intruder" else 1.0))  # vertical first against a climber
    assert kind[-1] == 0.0 and not a_nat.signal("daa_conflict")[-60:].any()  # resolved, back on the mission
    assert set(np.unique(a_nat.signal("status")[1:])) <= {0.0, 1.0}
    pairs = [p for p in run_metrics(nat)["pairs"] if p["kind"] == "intruder"]
    assert pairs and all(not p["loss_of_separation"] and p["min_keepout_excess"] >= 0.0 for p in pairs), pairs


#: The two builds' positions in the Monte Carlo encounter of test_monte_carlo_recovery_tie_flies_as_python stay
#: within this, m (measured: 1.0e-3 m; 7.4e-6 m before the QP's sparsity pattern changed the factorisation's
#: roundings; the last bits of the two builds' inputs grown through the 35 samples where OSQP stops at its
#: iteration limit; 12.8 m before the recovery's tie rule).
MC_TIE_TOLERANCE = 1e-2


def test_monte_carlo_recovery_tie_flies_as_python(fmus: dict[str, Path], native: dict[str, Path]) -> None:
    """The Monte Carlo encounter where the two builds parted (benchmarks/native_agreement.py ISSUE_MODEL, seed 9,
    index 3: a crossing intruder that turns toward us, 8 m/s of wind): at t = 1.5 s well clear is lost and the
    recovery's candidates tie (tests/test_native_stages.py test_daa_recovery_tie_of_the_monte_carlo_encounter_is_
    decided_alike). The pythonfmu and the native controller, each flying the native plant through the master:
    the same resolution (the mission's track) at that sample, the same DAA kind, class, role and status series,
    the trajectories within MC_TIE_TOLERANCE; and the outcome: no NMAC, at least 140 m of separation (measured
    149.3 m against a 46 m miss unequipped), every sample solved or on the shifted plan."""
    from orchestrator.montecarlo.construct import encounter_scenario
    from orchestrator.montecarlo.model import parse_model
    from orchestrator.montecarlo.sampler import sample_encounter

    agreement = _load_benchmark("native_agreement")
    sc = encounter_scenario(sample_encounter(parse_model(agreement.ISSUE_MODEL), 9, 3))
    py = run(sc, fmus["controller"], native["plant"], progress=False)
    nat = run(sc, native["controller"], native["plant"], progress=False)
    gap = max(float(np.max(np.linalg.norm(a - b, axis=1))) for a, b in zip(_positions(py), _positions(nat)))
    print(f"Monte Carlo seed 9 index 3: largest position difference {gap:.3g} m")
    assert gap <= MC_TIE_TOLERANCE
    for a_py, a_nat in zip(py.aircraft, nat.aircraft):
        for signal in DAA_SERIES:
            assert np.array_equal(a_py.signal(signal), a_nat.signal(signal)), (a_py.name, signal)
    own_py, own = py.aircraft[0], nat.aircraft[0]
    k = int(np.argmin(np.abs(nat.time - 1.6)))  # the outputs of the sample at t = 1.5 s
    assert own.signal("daa_kind")[k - 1] == 2.0 and own.signal("daa_kind")[k] == 1.0  # vertical -> heading
    assert abs(own.signal("heading_ref")[k] - own_py.signal("heading_ref")[k]) <= 1e-9
    pairs = [p for p in run_metrics(nat)["pairs"] if {p["a"], p["b"]} == {"own", "intruder1"}]
    assert len(pairs) == 1 and not pairs[0]["nmac"] and pairs[0]["min_separation"] >= 140.0, pairs
    assert set(np.unique(own.signal("status")[1:])) <= {0.0, 1.0, 2.0}


def test_believed_glitches_recover_as_python(native: dict[str, Path], monkeypatch: pytest.MonkeyPatch) -> None:
    """Issue 11's recovery in C: a bank 1.5 rad off with a -5 rad/s pitch rate, stuck for 0.7 s, is believed
    at its last sample (the rate bound reaches 5.3 rad/s after 0.7 s), and the true state after it is taken
    back at once (the gate's previous reference); a velocity glitch of 23 m/s within the gate's
    bounds, stuck for 0.5 s, makes the aircraft pull up for real, and the envelope rows' recovery funnel
    lets the solver converge from the climb beyond the limit. Statuses, commands and messages as the
    Python's at every sample, and both mechanisms used. (With -4 rad/s, believed at 0.6 s, the two builds'
    QP roundings, 1e-12 before, grow to 2e-4 relative by 4.4 s: measured, not a gate difference, whose
    verdicts and state tests/test_native_stages.py holds bit-identical.)"""
    from fmu_src.mpc import controller as ctrl_mod
    from fmu_src.mpc import gate as gate_mod

    used = {"funnel": 0, "back": 0}
    funnel, check = ctrl_mod.recovery_funnel, gate_mod.MeasurementGate.check

    def counting_funnel(lo, hi, y0, tau):  # noqa: ANN001, ANN202
        f_lo, f_hi = funnel(lo, hi, y0, tau)
        used["funnel"] += int(np.any(f_lo != lo) or np.any(f_hi != hi))
        return f_lo, f_hi

    def counting_check(self, t, x):  # noqa: ANN001, ANN202
        verdict = check(self, t, x)
        used["back"] += int("before the last hold" in verdict[1])
        return verdict

    monkeypatch.setattr(ctrl_mod, "recovery_funnel", counting_funnel)
    monkeypatch.setattr(gate_mod.MeasurementGate, "check", counting_check)

    def glitch(k, x, wind, raw):  # noqa: ANN001, ANN202
        if 10 <= k < 17:
            x[6] += 1.5
            x[10] = -5.0
        if 30 <= k < 35:
            x[3:6] += [-6.3, -13.4, 17.4]

    # (the well-clear layer off, as in the solver-failure test: its turn's unconverged warm starts agree to 1e-7)
    statuses, _ = _glitched_loop(native, 45, glitch, {"daa_enabled": 0})
    assert used["funnel"] > 5 and used["back"] >= 1, used
    assert {0, 4} <= statuses
