"""The native plant FMU against the Python plant: dynamics, integrator, turbulence, FMU states, hosts.

The C plant (``fmu_src/export/native/``) is written by hand in the operation order of
``plant/dynamics.py``, ``plant/integrators.py`` and ``plant/turbulence.py``; these tests hold it
equal to them: the right-hand side and one RK4 step bit for bit on random states, 60 s of a
seeded command sequence within 1e-9 relative (with wind and each turbulence branch), numpy's
seeding and normals bit for bit, the FMU in fmpy, in the C host of ``tests/test_native_host.py``
under an empty environment, compiled from its own ``sources/``, and with two instances in one
process. Each C artefact is compiled once per module.
"""

from __future__ import annotations

import ctypes
import math
import subprocess
import zipfile
from pathlib import Path
from xml.etree import ElementTree as ET

import fmpy
import numpy as np
import pytest
from fmpy import read_model_description
from fmpy.fmi2 import FMU2Slave
from test_native_host import HOST_C

from fmu_src.export import SPECS, build_native_fmu, find_c_compiler
from fmu_src.export.native_build import CFLAGS, NATIVE_DIR, binary_platform, native_sources
from plant.dynamics import f_quat, internal_from_state
from plant.integrators import OUTPUT_NAMES, plant_from_parameters, plant_outputs, rk4_step
from plant.params import AirframeParams
from plant.state import INPUT_NAMES

SPEC = SPECS["plant"]
H = 0.1  # communication step, s
STEPS_60S = 600


def _cc() -> list[str]:
    try:
        binary_platform()
    except Exception as e:  # noqa: BLE001 - the reason is the skip message
        pytest.skip(str(e))
    cc = find_c_compiler()
    if cc is None:
        pytest.skip("no C compiler (cc, gcc or clang on PATH, or $CC): the native build needs one")
    return cc


@pytest.fixture(scope="module")
def native_fmu(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The native plant FMU, built once for this module."""
    _cc()
    return build_native_fmu(SPEC, tmp_path_factory.mktemp("native_plant"))


@pytest.fixture(scope="module")
def c_host(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The C FMI host of tests/test_native_host.py, compiled once for this module."""
    cc = _cc()
    d = tmp_path_factory.mktemp("c_host_plant")
    (d / "host.c").write_text(HOST_C, encoding="utf-8")
    r = subprocess.run(
        [*cc, "-std=c99", "-o", str(d / "host"), str(d / "host.c"), "-ldl"], capture_output=True, text=True
    )
    assert r.returncode == 0, r.stderr
    return d / "host"


# --- the dynamics and numpy's random numbers, through a test library of the same C files -----

RNG_MAIN = r"""
#include <stdio.h>
#include <stdlib.h>
#include "numpy_random.h"
#include "rigid_body.h"

/* seeds: the PCG64 state after seeding; normals: N standard normals of one seed. */
void seed_state(unsigned seed, unsigned long long out[4])
{
    Pcg64 g;
    pcg64_seed(&g, seed);
    out[0] = g.state_hi, out[1] = g.state_lo, out[2] = g.inc_hi, out[3] = g.inc_lo;
}

void normals(unsigned seed, long n, double *out)
{
    Pcg64 g;
    pcg64_seed(&g, seed);
    for (long k = 0; k < n; ++k) out[k] = numpy_standard_normal(&g);
}

void rhs(const double s[13], const double u[6], const Airframe *af, const double *wind, const double *gust,
         double out[13])
{
    Forcing f = {af, wind, gust};
    f_quat(s, u, &f, out);
}

void rk4(double s[13], const double u[6], const Airframe *af, const double *wind, const double *gust, double dt)
{
    Forcing f = {af, wind, gust};
    rk4_substep(s, u, &f, dt);
}
"""


class _Airframe(ctypes.Structure):
    _fields_ = [(n, ctypes.c_double) for n in ("mass", "J_xx", "J_yy", "J_zz", "g", "rho", "CdA_x", "CdA_y", "CdA_z")]
    _fields_ += [("u_min", ctypes.c_double * 6), ("u_max", ctypes.c_double * 6)]


@pytest.fixture(scope="module")
def testlib(tmp_path_factory: pytest.TempPathFactory) -> ctypes.CDLL:
    """``numpy_random.c``, ``rigid_body.c`` (from the native sources) and :data:`RNG_MAIN` as a library."""
    cc = _cc()
    d = tmp_path_factory.mktemp("native_testlib")
    for name, data in native_sources(SPEC).items():
        (d / name).write_bytes(data)
    (d / "main.c").write_text(RNG_MAIN, encoding="utf-8")
    flags = [f for f in CFLAGS if f != "-fvisibility=hidden"]
    cmd = [*cc, *flags, "-I.", "-o", "libt.so", "main.c", "numpy_random.c", "rigid_body.c", "-lm"]
    r = subprocess.run(cmd, cwd=d, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    return ctypes.CDLL(str(d / "libt.so"))


def _doubles(x) -> ctypes.Array:
    x = np.asarray(x, float)
    return (ctypes.c_double * len(x))(*x)


def _airframe(p: AirframeParams) -> _Airframe:
    a = _Airframe(*(getattr(p, n) for n, _ in _Airframe._fields_[:9]))
    a.u_min[:] = list(p.u_min)
    a.u_max[:] = list(p.u_max)
    return a


def test_seeding_is_numpys_seed_sequence_and_pcg64(testlib: ctypes.CDLL) -> None:
    for seed in (0, 1, 7, 12345, 2**31 - 1):
        out = (ctypes.c_ulonglong * 4)()
        testlib.seed_state(ctypes.c_uint(seed), out)
        st = np.random.PCG64(seed).state["state"]
        assert (out[0] << 64 | out[1], out[2] << 64 | out[3]) == (st["state"], st["inc"]), seed


def test_standard_normals_are_numpys_bit_for_bit_including_the_tail_and_the_wedges(testlib: ctypes.CDLL) -> None:
    n = 1_000_000
    out = np.empty(n)
    testlib.normals(ctypes.c_uint(3), ctypes.c_long(n), out.ctypes.data_as(ctypes.POINTER(ctypes.c_double)))
    ref = np.random.Generator(np.random.PCG64(3)).standard_normal(n)
    assert np.array_equal(out, ref)
    assert np.sum(np.abs(ref) > 3.6541528853610088) > 50  # the tail branch (idx 0) was taken


def test_right_hand_side_and_rk4_step_equal_plant_dynamics_bit_for_bit(testlib: ctypes.CDLL) -> None:
    rng = np.random.default_rng(11)
    p = AirframeParams()
    af = _airframe(p)
    for k in range(300):
        x = rng.uniform(-1, 1, 12) * [1e3, 1e3, 1e3, 80, 10, 10, 3, 1.4, 3, 2, 2, 2]
        s = internal_from_state(x)
        u = rng.uniform(p.u_min, p.u_max)
        wind = rng.normal(size=3) * 10 if k % 3 else None
        gust = tuple(rng.normal(size=3) * 3) if k % 2 else None
        got = (ctypes.c_double * 13)()
        w = None if wind is None else _doubles(wind)
        g = None if gust is None else _doubles(gust)
        testlib.rhs(_doubles(s), _doubles(u), ctypes.byref(af), w, g, got)
        ref = f_quat(s, u, p, wind, True, gust)
        assert np.array_equal(np.array(got[:]), ref), k
        cs = _doubles(s)
        testlib.rk4(cs, _doubles(u), ctypes.byref(af), w, g, ctypes.c_double(0.025))
        ref_s = rk4_step(lambda z, u=u, wind=wind, gust=gust: f_quat(z, u, p, wind, True, gust), s, 0.025)
        ref_s[6:10] /= np.linalg.norm(ref_s[6:10])
        np.testing.assert_allclose(np.array(cs[:]), ref_s, rtol=1e-15, atol=1e-12)


# --- the FMU in fmpy ------------------------------------------------------------------------


def _commands(n: int, seed: int = 5) -> np.ndarray:
    """A seeded sequence of commands at the communication step: trim plus steps and noise, some saturated."""
    rng = np.random.default_rng(seed)
    p = AirframeParams()
    trim = np.array([163.0, 0.0, -p.mass * p.g, 0.0, 0.0, 0.0])
    steps = np.repeat(rng.uniform(-1, 1, (n // 50 + 1, 6)), 50, axis=0)[:n]
    u = trim + steps * [500, 80, 3000, 150, 100, 100] + rng.normal(size=(n, 6)) * [50, 10, 200, 10, 10, 10]
    u[n // 3, 0] = 5e4  # beyond the airframe's limit: saturated
    return u


class _Slave:
    """The native plant FMU through fmpy's FMU2Slave."""

    def __init__(self, fmu: Path, unzipped: str, params: dict, ints: dict | None = None, name: str = "plant") -> None:
        md = read_model_description(str(fmu))
        self.vr = {v.name: v.valueReference for v in md.modelVariables}
        self.s = FMU2Slave(
            guid=md.guid, unzipDirectory=unzipped, modelIdentifier=md.coSimulation.modelIdentifier, instanceName=name
        )
        self.s.instantiate()
        self.s.setupExperiment(startTime=0.0)
        self.s.enterInitializationMode()
        self.s.setReal([self.vr[k] for k in params], list(params.values()))
        if ints:
            self.s.setInteger([self.vr[k] for k in ints], list(ints.values()))
        self.s.exitInitializationMode()
        self.t = 0.0

    def step(self, u: np.ndarray) -> None:
        self.s.setReal([self.vr[n] for n in INPUT_NAMES], list(u))
        self.s.doStep(self.t, H)
        self.t += H

    def outputs(self) -> np.ndarray:
        return np.array(self.s.getReal([self.vr[n] for n in OUTPUT_NAMES]))


CASES = {
    "calm": ({"v_b_x_0": 75.0, "p_n_z_0": -1000.0, "psi_0": 0.3}, {}),
    "wind, moderate turbulence at 1000 m": (
        {"v_b_x_0": 75.0, "p_n_z_0": -1000.0, "wind_n_x": 8.0, "wind_n_y": -12.0, "phi_0": 0.2},
        {"turbulence": 2, "turbulence_seed": 7},
    ),
    "severe turbulence at 100 m (low altitude)": (
        {"v_b_x_0": 70.0, "p_n_z_0": -100.0, "max_substep": 0.01},
        {"turbulence": 3, "turbulence_seed": 123},
    ),
    "light turbulence at 450 m (transition band)": (
        {"v_b_x_0": 80.0, "p_n_z_0": -450.0, "wind_n_z": 1.0},
        {"turbulence": 1, "turbulence_seed": 2**31 - 1},
    ),
}


@pytest.fixture(scope="module")
def unzipped(native_fmu: Path, tmp_path_factory: pytest.TempPathFactory) -> str:
    return fmpy.extract(str(native_fmu), unzipdir=str(tmp_path_factory.mktemp("native_plant_unzipped")))


@pytest.mark.parametrize("case", list(CASES))
def test_native_plant_equals_the_python_plant_after_60_s_of_commands(
    native_fmu: Path, unzipped: str, case: str
) -> None:
    reals, ints = CASES[case]
    fmu = _Slave(native_fmu, unzipped, reals, ints)
    py = plant_from_parameters({**reals, **ints})
    for u in _commands(STEPS_60S):
        fmu.step(u)
        py.step(u, H)
    got, ref = fmu.outputs(), plant_outputs(py)
    fmu.s.terminate()
    fmu.s.freeInstance()
    assert np.all(np.isfinite(ref))
    assert np.max(np.abs(got - ref) / np.maximum(np.abs(ref), 1.0)) <= 1e-9, dict(zip(OUTPUT_NAMES, got - ref))
    assert math.hypot(got[0], got[1]) > 1000.0  # it flew (and tumbled: the moments are large steps)


def test_non_finite_inputs_are_held_at_their_last_finite_value(native_fmu: Path, unzipped: str) -> None:
    reals = {"v_b_x_0": 75.0, "p_n_z_0": -1000.0}
    fmu = _Slave(native_fmu, unzipped, reals)
    py = plant_from_parameters(reals)
    u = _commands(30)
    held = u[9].copy()
    for k in range(30):
        v = u[k].copy()
        if 10 <= k < 15:
            v[[0, 4]] = [math.nan, math.inf]  # the plant flies F_b_x and M_b_y of step 9 meanwhile
        fmu.step(v)
        py.step(np.where(np.isfinite(v), v, held) if 10 <= k < 15 else v, H)
    np.testing.assert_allclose(fmu.outputs(), plant_outputs(py), rtol=1e-14, atol=1e-12)
    fmu.s.freeInstance()


def test_fmu_state_round_trip_is_bit_identical_with_turbulence(native_fmu: Path, unzipped: str) -> None:
    reals, ints = CASES["wind, moderate turbulence at 1000 m"]
    u = _commands(300)
    a = _Slave(native_fmu, unzipped, reals, ints, "a")
    for k in range(100):
        a.step(u[k])
    state = a.s.getFMUstate()
    data = a.s.serializeFMUstate(state)
    first = []
    for k in range(100, 300):
        a.step(u[k])
        first.append(a.outputs())
    # the same instance, from the state in memory
    a.s.setFMUstate(state)
    a.t = 100 * H
    for k in range(100, 300):
        a.step(u[k])
        np.testing.assert_array_equal(a.outputs(), first[k - 100])
    # a new instance, from the bytes
    b = _Slave(native_fmu, unzipped, {}, None, "b")
    restored = b.s.deSerializeFMUstate(data)
    b.s.setFMUstate(restored)
    b.t = 100 * H
    for k in range(100, 300):
        b.step(u[k])
        np.testing.assert_array_equal(b.outputs(), first[k - 100])
    assert b.s.serializeFMUstate(restored) == data
    for s, st in ((a, state), (b, restored)):
        s.s.freeFMUstate(st)
        s.s.freeInstance()


# --- the FMU in other hosts -------------------------------------------------------------------


def _host_args(so: Path, root: Path, md, pairs: dict[str, float], outputs: list[str]) -> list[str]:
    vr = {v.name: v.valueReference for v in md.modelVariables}
    args = ["fmu", str(so), (root / "resources").as_uri(), md.guid]
    return args + [f"r{vr[k]}={v!r}" for k, v in pairs.items()] + [f"y{vr[n]}" for n in outputs]


def _run_host(host: Path, args: list[str], steps: int, cwd: Path) -> dict[tuple[int, int], float]:
    r = subprocess.run(
        [str(host), str(steps), str(H), *args], env={}, cwd=cwd, capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 0 and r.stdout.rstrip().endswith("DONE"), f"{r.returncode}\n{r.stdout}\n{r.stderr}"
    out = {}
    for line in r.stdout.splitlines():
        if line.startswith("OUT "):
            _, i, _, vr, value = line.split()
            out[(int(i), int(vr))] = float(value)
    return out


def _python_outputs(params: dict, steps: int) -> np.ndarray:
    """The Python plant flown ``steps`` steps with the input's start values (trim)."""
    md_inputs = {v.name: v.start for v in SPEC.table if v.causality == "input"}
    py = plant_from_parameters(params)
    for _ in range(steps):
        py.step(np.array([md_inputs[n] for n in INPUT_NAMES]), H)
    return plant_outputs(py)


def test_two_instances_in_a_c_host_with_an_empty_environment_are_independent(
    native_fmu: Path, unzipped: str, c_host: Path, tmp_path: Path
) -> None:
    md = read_model_description(str(native_fmu))
    so = Path(unzipped) / "binaries" / binary_platform()[0] / f"{SPEC.model_name}.so"
    first = {"v_b_x_0": 75.0, "p_n_z_0": -1000.0, "psi_0": 0.3}
    second = {"v_b_x_0": 60.0, "p_n_z_0": -500.0, "psi_0": -1.0, "wind_n_y": 10.0}
    a = _host_args(so, Path(unzipped), md, first, list(OUTPUT_NAMES))
    b = _host_args(so, Path(unzipped), md, second, list(OUTPUT_NAMES))
    both = _run_host(c_host, a + b, 20, tmp_path)
    vr = [v.valueReference for v in md.modelVariables if v.name in OUTPUT_NAMES]
    for i, params in enumerate((first, second)):
        got = np.array([both[(i, r)] for r in vr])
        np.testing.assert_allclose(got, _python_outputs(params, 20), rtol=1e-12, atol=1e-9)
    alone = _run_host(c_host, b, 20, tmp_path)
    assert [alone[(0, r)] for r in vr] == [both[(1, r)] for r in vr]


def test_the_source_fmu_compiles_from_its_sources_and_steps(native_fmu: Path, c_host: Path, tmp_path: Path) -> None:
    """Unzip only the FMU, compile the files its SourceFiles list (sources/) with plain flags, step the result."""
    cc = _cc()
    root = tmp_path / "unzipped"
    with zipfile.ZipFile(native_fmu) as z:
        z.extractall(root)
    md = read_model_description(str(native_fmu))
    cosim = ET.fromstring((root / "modelDescription.xml").read_bytes()).find("CoSimulation")
    listed = [f.get("name") for f in cosim.iter("File")]
    assert listed and all((root / "sources" / f).is_file() for f in listed)
    so = tmp_path / "from_sources.so"
    cmd = [*cc, "-std=c99", "-O2", "-shared", "-fPIC", "-Isources", "-o", str(so), *(f"sources/{f}" for f in listed)]
    r = subprocess.run([*cmd, "-lm"], cwd=root, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    params = {"v_b_x_0": 75.0, "p_n_z_0": -1000.0, "psi_0": 0.3}
    out = _run_host(c_host, _host_args(so, root, md, params, list(OUTPUT_NAMES)), 20, tmp_path)
    got = np.array([out[(0, v.valueReference)] for v in md.modelVariables if v.name in OUTPUT_NAMES])
    np.testing.assert_allclose(got, _python_outputs(params, 20), rtol=1e-12, atol=1e-9)


def test_fmpy_simulates_the_native_plant_on_its_default_experiment(native_fmu: Path) -> None:
    res = fmpy.simulate_fmu(str(native_fmu), output=["p_n_x", "p_n_z", "airspeed"])
    py = _python_outputs({"v_b_x_0": 75.0, "p_n_z_0": -1000.0}, int(round(res["time"][-1] / H)))
    assert res["time"][-1] == pytest.approx(20.0)
    assert res["p_n_x"][-1] == pytest.approx(py[0], rel=1e-12)
    assert res["p_n_z"][-1] == pytest.approx(py[2], rel=1e-12)
    assert res["airspeed"][-1] == pytest.approx(75.0, abs=0.5)  # trim in level flight


def test_native_sources_folder_holds_every_file_it_names() -> None:
    """The hand-written sources the spec names exist, and the wrapper is generic (no model name in it)."""
    for name in SPEC.native_sources:
        assert (NATIVE_DIR / name).is_file(), name
    assert "UavPlant" not in (NATIVE_DIR / "fmi2_cs.c").read_text(encoding="utf-8")
