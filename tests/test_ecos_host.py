"""Ecos (``pip install ecospy``, NTNU's C++ co-simulation engine) as a third-party FMI host.

Ecos loads both FMUs through its own C++ FMI layer (fmi4c) and runs the closed loop
controller + plant: the 12 plant outputs ``p_n_x … omega_b_z`` go to the controller inputs
of the same name, the controller outputs ``F_b_x … M_b_z`` to the plant inputs of the same
name, with a short mission (two waypoints, the second 100 m higher), 60 s at 0.1 s.

Two ways, both tested: in the Python process that drives Ecos (``add_model(name, path)``; the
FMUs then run in its interpreter and the native-host proxy only forwards), and with each FMU in its own
``proxyfmu`` process (``proxyfmu://localhost?file=PATH``), a C++ host without Python, where
the native-host proxy starts the interpreter that built the FMU. Both give the same numbers.
Both ways run both builds: the pythonfmu FMUs and the native ones (C, no Python anywhere),
which give the same numbers too (within the 1e-6 m of the comparison below).

Ecos's fixed-step algorithm is Jacobi: every instance steps on the values of the previous
communication point, then all connections transfer. It matches ``orchestrator.master.run``
with ``ordering = "jacobi"``: stated tolerance 1e-6 m at every communication point
(measured: bit-identical, 0 m). Against Gauss-Seidel it differs by about 17 m after 60 s.

Notes on the host (ecospy 0.7.2): the wheel is ``py3-none-any`` with a prebuilt
``libecosc.so`` that needs ``libtbb.so.12``: the system's (Debian/Ubuntu: ``libtbb12``) or
PyPI's ``tbb`` (in the test extra), which this module loads by path first; without either,
``import ecospy`` raises ``OSError`` and this module is skipped. The wheel ships
its ``proxyfmu`` executable without the execute bit ("sh: 1: proxyfmu: Permission denied",
"Unable to create/bind proxyfmu process!"), so the test puts an executable copy first on
``PATH``. Ecos does not act on FMI status codes (an ``fmi2Error`` from
``fmi2ExitInitializationMode`` or ``fmi2DoStep`` neither raises nor stops the run) and
shows the FMU's log messages only at its ``debug`` log level, so these tests check the
controller's ``status`` output and the physics rather than rely on Ecos to report errors.

Ecos runs in a child process, which exits normally, so that a crash at exit fails the test.
Behind the native-host proxy pythonfmu's binary stays loaded until the process exits, and
pythonfmu 0.7 then releases its global ``std::shared_ptr<PyState>`` twice (a C++ static
destructor, then its ``__attribute__((destructor))`` on the destroyed object): with the FMUs
run by Ecos that aborted the process at exit (``free(): corrupted unsorted chunks``, SIGABRT;
measured 30 of 30 runs of a short Ecos script fed on stdin, 1 pytest run in 20). The proxy now
empties that pointer from an exit handler that runs before both (0 of 40 runs).
"""

from __future__ import annotations

import ctypes
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from fmpy import read_model_description

from orchestrator.master import run as master_run
from orchestrator.scenario import parse_scenario

#: The wheel's libecosc.so links libtbb.so.12. The test extra installs PyPI's ``tbb``, which puts
#: it in ``<prefix>/lib``, outside the loader's search path: load it by path first (into this
#: process and the Ecos child), so that no system package is needed.
_TBB = Path(sys.prefix) / "lib" / "libtbb.so.12"
if _TBB.exists():
    ctypes.CDLL(str(_TBB), mode=ctypes.RTLD_GLOBAL)
#: The same, first thing in the Ecos child process.
_PRELOAD = f"import ctypes; ctypes.CDLL({str(_TBB)!r}, mode=ctypes.RTLD_GLOBAL)\n" if _TBB.exists() else ""
try:
    ecospy = pytest.importorskip("ecospy")
except OSError as exc:  # no libtbb.so.12 anywhere
    pytest.skip(f"ecospy is installed but its native library does not load: {exc}", allow_module_level=True)


STEP = 0.1  # s
STOP = 60.0  # s
N_STEPS = int(round(STOP / STEP))
WAYPOINTS = [(3000.0, 0.0, -1000.0), (3000.0, 3000.0, -1100.0)]  # NED, m
# The first waypoint is flown over (a controller parameter set through the host), so the switch
# is on arrival within the acceptance radius.
CONTROLLER_PARAMETERS = (
    {"wp_count": len(WAYPOINTS), "wp00_fly_over": 1}
    | {f"wp{i:02d}_n_{axis}": c for i, wp in enumerate(WAYPOINTS) for axis, c in zip("xyz", wp)}
)
PLANT_PARAMETERS = {"p_n_z_0": -1000.0, "v_b_x_0": 75.0}
SPEED, SPEED_BAND = 75.0, 0.05 * 75.0  # m/s: 75 ± 3.75 after the first 5 s
ALTITUDE_TOL = 30.0  # m
POSITION_TOL = 1e-6  # m, against the fmpy master in Jacobi mode
ACCEPTANCE_RADIUS = 150.0  # m, the controller's default ``acceptance_radius``

POSITION = ("p_n_x", "p_n_y", "p_n_z")


def _variables(fmu: Path) -> dict[str, tuple[str, str]]:
    """Variable name -> (causality, type), from the FMU's modelDescription.xml."""
    return {v.name: (v.causality, v.type) for v in read_model_description(str(fmu)).modelVariables}


def _typed(table: dict[str, tuple[str, str]], name: str, value):
    return {"Real": float, "Integer": int, "Boolean": bool}[table[name][1]](value)


#: The Ecos run, in a child process (see the module docstring): argv = controller, plant, out.npz, JSON.
#: The model arguments are FMU paths, or ``proxyfmu://localhost?file=PATH`` for an external process each.
_ECOS_DRIVER = r"""
import json, sys, time
import numpy as np
import ecospy

def main(controller, plant, out, spec):
    spec = json.loads(spec)
    rows, seen = [], []
    with ecospy.EcosSimulationStructure() as ss:
        ss.add_model("controller", controller)
        ss.add_model("plant", plant)
        for n in spec["states"]:
            ss.make_real_connection(f"plant::{n}", f"controller::{n}")
        for n in spec["commands"]:
            ss.make_real_connection(f"controller::{n}", f"plant::{n}")
        ss.add_parameter_set("mission", spec["parameters"])
        with ecospy.EcosSimulation(structure=ss, step_size=spec["step"]) as sim:
            if not sim.init(parameter_set="mission"):
                raise RuntimeError("init failed: " + ecospy.EcosLib.get_last_error())

            def record():
                rows.append(
                    [sim.get_time()]
                    + [sim.get_real(f"plant::{n}") for n in ("p_n_x", "p_n_y", "p_n_z", "airspeed")]
                    + [sim.get_integer("controller::status"), sim.get_integer("controller::wp_index")]
                )
                seen.append([sim.get_real(f"controller::{n}") - sim.get_real(f"plant::{n}") for n in spec["states"]])

            record()
            t0 = time.perf_counter()
            for _ in range(spec["n_steps"]):
                sim.step(1)
                record()
            wall = time.perf_counter() - t0
            sim.terminate()
    np.savez(out, rows=np.array(rows), seen=np.array(seen), wall=wall)

main(*sys.argv[1:])
"""


@pytest.fixture(
    scope="module",
    params=[("in_process", "python"), ("proxyfmu", "python"), ("in_process", "native"), ("proxyfmu", "native")],
    ids=["in_process-pythonfmu", "proxyfmu-pythonfmu", "in_process-native", "proxyfmu-native"],
)
def ecos_run(request, fmus: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> dict[str, np.ndarray]:
    """The closed loop in Ecos, recorded at every communication point (601 rows).

    ``in_process``: both FMUs in the Ecos process (Python); ``proxyfmu``: each FMU in its own
    ``proxyfmu`` process (C++, no Python until the native-host proxy starts it). The build is
    the pythonfmu one or the native one (C, no Python at all; ``native_fmus``, skipped without a
    C compiler).
    """
    mode, build = request.param
    if build == "native":
        fmus = request.getfixturevalue("native_fmus")
    cv, pv = _variables(fmus["controller"]), _variables(fmus["plant"])
    states = [n for n, (c, _) in pv.items() if c == "output" and cv.get(n, ("",))[0] == "input"]
    commands = [n for n, (c, _) in cv.items() if c == "output" and pv.get(n, ("",))[0] == "input"]
    assert len(states) == 12 and len(commands) == 6, (states, commands)
    parameters = {f"controller::{k}": _typed(cv, k, v) for k, v in CONTROLLER_PARAMETERS.items()}
    parameters |= {f"plant::{k}": _typed(pv, k, v) for k, v in PLANT_PARAMETERS.items()}
    spec = {"states": states, "commands": commands, "parameters": parameters, "step": STEP, "n_steps": N_STEPS}
    tmp = tmp_path_factory.mktemp("ecos")
    out = tmp / "ecos_run.npz"
    env = dict(os.environ)
    models = [str(fmus["controller"]), str(fmus["plant"])]
    if mode == "proxyfmu":
        shipped = Path(ecospy.__file__).parent / "binaries" / "proxyfmu"
        shutil.copy(shipped, tmp / "proxyfmu")
        (tmp / "proxyfmu").chmod(0o755)  # the wheel ships it without the execute bit
        env["PATH"] = f"{tmp}{os.pathsep}{env.get('PATH', '')}"
        models = [f"proxyfmu://localhost?file={m}" for m in models]
    args = [*models, str(out), json.dumps(spec)]
    proc = subprocess.run(  # in tmp: proxyfmu writes logs/<instance>.txt into its working directory
        [sys.executable, "-c", _PRELOAD + _ECOS_DRIVER, *args],
        capture_output=True, text=True, timeout=300, env=env, cwd=tmp,
    )
    assert proc.returncode == 0 and out.exists(), f"Ecos run failed ({proc.returncode}):\n{proc.stderr[-3000:]}"
    with np.load(out) as z:
        a, seen, wall = z["rows"], z["seen"], z["wall"]
    return {
        "t": a[:, 0],
        "pos": a[:, 1:4],
        "airspeed": a[:, 4],
        "status": a[:, 5].astype(int),
        "wp_index": a[:, 6].astype(int),
        "input_minus_output": seen,
        "wall": wall,
        "build": build,
    }


@pytest.fixture(scope="module")
def master_jacobi(fmus: dict[str, Path]):
    """The same closed loop through the project's fmpy master, Jacobi ordering."""
    scenario = parse_scenario(
        {
            "name": "ecos_host",
            "simulation": {"stop_time": STOP, "step": STEP, "ordering": "jacobi", "plant": "fmu"},
            "aircraft": [
                {
                    "name": "uav1",
                    "position_ned": [0.0, 0.0, PLANT_PARAMETERS["p_n_z_0"]],
                    "speed": PLANT_PARAMETERS["v_b_x_0"],
                    "heading": 0.0,
                    "waypoints_ned": [{"position_ned": list(WAYPOINTS[0]), "fly_over": True}, list(WAYPOINTS[1])],
                }
            ],
        }
    )
    return master_run(scenario, fmus["controller"], fmus["plant"], progress=False).aircraft[0]


def test_ecos_runs_the_closed_loop_to_the_end(ecos_run):
    assert len(ecos_run["t"]) == N_STEPS + 1
    assert ecos_run["t"][-1] == pytest.approx(STOP, abs=1e-9)  # Ecos adds up the steps: 60 + 6e-13 s
    assert np.all(np.isfinite(ecos_run["pos"]))
    # Ecos ignores FMI status codes, so a failing instance would show as frozen values: it moved 3.7 km.
    assert np.linalg.norm(ecos_run["pos"][-1] - ecos_run["pos"][0]) > 3000.0


def test_connections_carry_the_plant_state_to_the_controller(ecos_run):
    """After every transfer the controller's 12 inputs equal the plant's outputs exactly."""
    assert np.array_equal(ecos_run["input_minus_output"], np.zeros_like(ecos_run["input_minus_output"]))


def test_every_sample_is_solved(ecos_run):
    status = ecos_run["status"]
    # -1 ("no sample yet") only before the first sample, at the first record
    assert status[0] in (-1, 0, 1) and set(status[1:].tolist()) <= {0, 1}, np.unique(status)


def test_speed_stays_in_the_band(ecos_run):
    va = ecos_run["airspeed"][ecos_run["t"] >= 5.0]
    assert np.all(np.abs(va - SPEED) <= SPEED_BAND), (va.min(), va.max())


def test_altitude_is_held_and_then_climbs_towards_the_second_waypoint(ecos_run):
    alt = -ecos_run["pos"][:, 2]
    leg1 = ecos_run["wp_index"] == 0
    assert leg1.sum() > 300  # the first leg is 3 km at 75 m/s (about 38 s)
    assert np.all(np.abs(alt[leg1] - 1000.0) <= ALTITUDE_TOL), (alt[leg1].min(), alt[leg1].max())
    # On the second leg it climbs towards 1100 m, never below 1000 - 30 m nor above 1100 + 30 m.
    assert np.all((alt >= 1000.0 - ALTITUDE_TOL) & (alt <= 1100.0 + ALTITUDE_TOL)), (alt.min(), alt.max())
    assert alt[-1] > alt[~leg1][0]


def test_flies_to_the_first_waypoint_and_switches(ecos_run):
    pos, wp = ecos_run["pos"], ecos_run["wp_index"]
    leg1 = wp == 0
    assert np.all(np.abs(pos[leg1, 1]) < 50.0)  # straight north along the leg (y = 0)
    assert np.all(np.diff(pos[leg1, 0]) > 0.0)
    k = int(np.argmax(wp > 0))
    assert k > 0 and np.all(wp[k:] == 1)  # switched once, to the second waypoint
    distance = np.hypot(*(pos[k, :2] - np.array(WAYPOINTS[0][:2])))
    assert distance <= ACCEPTANCE_RADIUS + SPEED * STEP


def test_matches_the_fmpy_master_in_jacobi_mode(ecos_run, master_jacobi):
    """Ecos's fixed-step algorithm is Jacobi; same closed loop, same numbers (measured: 0 m)."""
    ours = np.stack([master_jacobi.signal(n) for n in POSITION], axis=1)
    assert ours.shape == ecos_run["pos"].shape
    assert np.max(np.linalg.norm(ours - ecos_run["pos"], axis=1)) <= POSITION_TOL
    assert np.array_equal(master_jacobi.signal("status").astype(int), ecos_run["status"])
    assert np.array_equal(master_jacobi.signal("wp_index").astype(int), ecos_run["wp_index"])
