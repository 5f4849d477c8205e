"""The native build: its model description, its binary, its files, its command line, and the FMI wrapper's honesty.

* The native plant's ``modelDescription.xml`` agrees with the pythonfmu one element by element
  (variables, units, structure, experiment, log categories), apart from the tool, the GUID
  and the CoSimulation flags: ``needsExecutionTool="false"`` and a ``SourceFiles`` list.
* The binary needs only libc and libm; no file of the FMU names libpython or a path of the
  build machine.
* ``--backend native|both`` builds side by side, ``--check`` knows native FMUs, and a missing
  C compiler is a clear error.
* The generic wrapper ``fmi2_cs.c``: bad calls return fmi2Error with a message (in a child
  process, a C program that makes them), the parameter messages are the Python FMU's, and
  damaged or crafted serialised states are refused.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import zipfile
from pathlib import Path
from xml.etree import ElementTree as ET

import numpy as np
import pytest
from fmpy import read_model_description
from fmpy.validation import validate_fmu

from fmu_src import export as build
from fmu_src.export import native_build
from fmu_src.fmi.variables import PLANT_VARIABLES, defaults, value_problems
from plant.integrators import plant_from_parameters

SPEC = build.SPECS["plant"]


def _cc() -> list[str]:
    try:
        native_build.binary_platform()
    except build.BuildError as e:
        pytest.skip(str(e))
    cc = build.find_c_compiler()
    if cc is None:
        pytest.skip("no C compiler (cc, gcc or clang on PATH, or $CC): the native build needs one")
    return cc


@pytest.fixture(scope="module")
def native_fmu(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The native plant FMU, built once for this module."""
    _cc()
    return build.build_native_fmu(SPEC, tmp_path_factory.mktemp("native_build"))


def _xml(fmu: Path) -> ET.Element:
    with zipfile.ZipFile(fmu) as z:
        return ET.fromstring(z.read("modelDescription.xml"))


def _text(el: ET.Element | None) -> str:
    """An element with its attributes in sorted order, recursively (the order in the XML has no meaning)."""
    if el is None:
        return ""
    attrs = " ".join(f"{k}={v!r}" for k, v in sorted(el.attrib.items()))
    return f"<{el.tag} {attrs}>" + "".join(_text(c) for c in el) + f"</{el.tag}>"


def test_native_and_pythonfmu_model_descriptions_agree_variable_by_variable(
    native_fmu: Path, fmus: dict[str, Path]
) -> None:
    native, python = _xml(native_fmu), _xml(fmus["plant"])
    nv, pv = native.find("ModelVariables"), python.find("ModelVariables")
    assert len(nv) == len(pv) == len(SPEC.table)
    for a, b, var in zip(nv, pv, SPEC.table):
        assert _text(a) == _text(b), var.name  # name, value reference, causality, variability, unit, range, start
    for tag in ("UnitDefinitions", "LogCategories", "DefaultExperiment", "ModelStructure"):
        assert _text(native.find(tag)) == _text(python.find(tag)), tag
    for key in ("fmiVersion", "modelName", "description", "author", "variableNamingConvention"):
        assert native.get(key) == python.get(key), key
    nc, pc = native.find("CoSimulation"), python.find("CoSimulation")
    assert nc.get("needsExecutionTool") == "false" and pc.get("needsExecutionTool") == "true"
    assert {k: v for k, v in nc.attrib.items() if k != "needsExecutionTool"} == {
        k: v for k, v in pc.attrib.items() if k != "needsExecutionTool"
    }
    assert native.get("guid") != python.get("guid")  # two builds, two GUIDs


def test_source_files_lists_the_c_files_of_sources_and_fmpy_validates(native_fmu: Path) -> None:
    listed = [f.get("name") for f in _xml(native_fmu).find("CoSimulation").find("SourceFiles")]
    with zipfile.ZipFile(native_fmu) as z:
        names = z.namelist()
    in_sources = sorted(n.removeprefix("sources/") for n in names if n.startswith("sources/") and n.endswith(".c"))
    assert listed == in_sources and "fmi2_cs.c" in listed
    assert validate_fmu(str(native_fmu)) == []
    assert f"binaries/linux64/{SPEC.model_name}.so" in names
    info = build.read_build_info(native_fmu)
    assert info["backend"] == "native" and info["guid"] == read_model_description(str(native_fmu)).guid


def test_binary_needs_only_libc_and_libm_and_no_file_names_the_build_machine(native_fmu: Path, tmp_path: Path) -> None:
    with zipfile.ZipFile(native_fmu) as z:
        members = {n: z.read(n) for n in z.namelist()}
    so = tmp_path / "plant.so"
    so.write_bytes(members[f"binaries/linux64/{SPEC.model_name}.so"])
    r = subprocess.run(["readelf", "-d", str(so)], capture_output=True, text=True)
    if r.returncode != 0 and "No such file" in r.stderr:
        pytest.skip("readelf (binutils) is not installed")
    needed = re.findall(r"\(NEEDED\)\s+Shared library: \[([^\]]+)\]", r.stdout)
    assert needed and set(needed) <= {"libc.so.6", "libm.so.6"}, needed
    machine = {
        "the worktree": str(Path(__file__).resolve().parents[1]),
        "the venv": sys.prefix,
        "the interpreter": sys.executable,
        "the home folder": str(Path.home()),
        "the build's temporary folder": "uav_fmu_native_build_",
    }
    for name, data in members.items():
        assert b"libpython" not in data, name
        for what, path in machine.items():
            assert path.encode() not in data, f"{name} names {what} ({path})"


def test_cli_builds_both_side_by_side_and_checks_them(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    _cc()
    out = tmp_path / "dist"
    assert build.main(["--out", str(out), "--backend", "both", "--only", "plant"]) == 0
    assert (out / "UavPlant.fmu").is_file() and (out / build.NATIVE_SUBDIR / "UavPlant.fmu").is_file()
    assert build.read_build_info(out / "UavPlant.fmu").get("backend") is None  # the pythonfmu one
    assert build.read_build_info(out / "native" / "UavPlant.fmu")["backend"] == "native"
    capsys.readouterr()
    assert build.main(["--out", str(out), "--backend", "both", "--only", "plant", "--check"]) == 0
    assert capsys.readouterr().out.count("up to date") == 2
    # a native FMU whose recorded sources differ from today's is stale
    native = out / "native" / "UavPlant.fmu"
    info = build.read_build_info(native)
    info["source_sha256"] = "0" * 64
    from fmu_src.export.model_description import rewrite_fmu

    rewrite_fmu(native, {build.BUILD_INFO: json.dumps(info).encode()})
    assert build.fmu_is_stale(native)
    assert build.main(["--out", str(out), "--backend", "native", "--check"]) == 1
    # both FMUs have a native model now: the controller's is a target of --backend native
    # (missing here, so stale; tests/test_native_controller.py builds and flies it)
    capsys.readouterr()
    assert build.main(["--out", str(out), "--backend", "native", "--only", "controller", "--check"]) == 1
    assert f"{out / 'native' / 'UavMpcController.fmu'}: stale" in capsys.readouterr().out
    assert build.main(["--out", str(out), "--backend", "native", "--only", "plant"]) == 0  # fresh again
    # uavmpc build forwards the flag to the same parser (the rebuild above made the native FMU fresh)
    from orchestrator.cli import main as uavmpc

    capsys.readouterr()
    assert uavmpc(["build", "--out", str(out), "--backend", "native", "--only", "plant", "--check"]) == 0
    assert f"{out / 'native' / 'UavPlant.fmu'}: up to date" in capsys.readouterr().out


def test_native_build_without_a_c_compiler_is_a_clear_error(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    monkeypatch.setattr(native_build, "find_c_compiler", lambda: None)
    with pytest.raises(build.BuildError, match=r"needs a C compiler \(C99 with libm\): none found; set CC"):
        build.build_native_fmu(SPEC, tmp_path)
    assert build.main(["--out", str(tmp_path), "--backend", "native"]) == 2
    assert "needs a C compiler" in capsys.readouterr().err
    assert not (tmp_path / "native" / "UavPlant.fmu").exists()


def test_generated_variable_header_holds_the_table(native_fmu: Path) -> None:
    with zipfile.ZipFile(native_fmu) as z:
        header = z.read("sources/fmu_variables.h").decode()
    rows = re.findall(r'^    \{"(\w+)", \'(\w)\', \'(\w)\', \'(\w)\', (\d+), ([^,]+),', header, re.M)
    assert [r[0] for r in rows] == [v.name for v in SPEC.table]
    for (name, t, c, var, _, start), v in zip(rows, SPEC.table):
        assert (t, c, var) == (v.type[0], v.causality[0], v.variability[0]), name
        assert float(start) == float(v.start), name


# --- the wrapper's honesty: bad calls in a child process ------------------------------------------

BAD_CALLS_C = r"""
#include <dlfcn.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

typedef void *C;
typedef unsigned int VR;
typedef struct {
    void (*logger)(void *, const char *, int, const char *, const char *, ...);
    void *(*allocateMemory)(size_t, size_t);
    void (*freeMemory)(void *);
    void (*stepFinished)(void *, int);
    void *componentEnvironment;
} Callbacks;

/* A host whose logger formats the message (vprintf): the FMU must never hand it a '%' of its own. */
static void logger(void *env, const char *name, int status, const char *category, const char *message, ...)
{
    va_list ap;
    (void)env;
    printf("LOG %d %s [%s] ", status, category ? category : "(null)", name ? name : "");
    va_start(ap, message);
    vprintf(message, ap);
    va_end(ap);
    printf("\n");
    fflush(stdout);
}

static void *lib;
static void *f(const char *name)
{
    void *p = dlsym(lib, name);
    if (p == NULL) {
        printf("MISSING %s\n", name);
        exit(2);
    }
    return p;
}

#define CALL(label, expr)                              \
    do {                                               \
        int s_ = (expr);                               \
        printf("R %s %d\n", label, s_);                \
        fflush(stdout);                                \
    } while (0)

typedef C (*Inst)(const char *, int, const char *, const char *, const Callbacks *, int, int);
typedef int (*Mode)(C);
typedef int (*Setup)(C, int, double, double, int, double);
typedef int (*SetR)(C, const VR *, size_t, const double *);
typedef int (*GetR)(C, const VR *, size_t, double *);
typedef int (*SetI)(C, const VR *, size_t, const int *);
typedef int (*SetS)(C, const VR *, size_t, const char *const *);
typedef int (*Step)(C, double, double, int);
typedef int (*GetState)(C, void **);
typedef int (*SetState)(C, void *);
typedef int (*FreeState)(C, void **);
typedef int (*Debug)(C, int, size_t, const char *const *);
typedef int (*Dir)(C, const VR *, size_t, const VR *, size_t, const double *, double *);
typedef int (*Ser)(C, void *, char *, size_t);
typedef int (*SerSize)(C, void *, size_t *);
typedef int (*DeSer)(C, const char *, size_t, void **);
typedef void (*Free)(C);

int main(int argc, char **argv)
{
    static const Callbacks cb = {logger, calloc, free, NULL, NULL};
    const char *uri = argv[2], *guid = argv[3];
    VR mass = (VR)atoi(argv[4]), out = (VR)atoi(argv[5]), turb = (VR)atoi(argv[6]), vbx0 = (VR)atoi(argv[7]);
    lib = dlopen(argv[1], RTLD_NOW | RTLD_LOCAL);
    if (lib == NULL) {
        printf("DLOPEN %s\n", dlerror());
        return 2;
    }
    Inst inst = (Inst)f("fmi2Instantiate");
    printf("R instantiate_wrong_guid %d\n", inst("x", 1, "{0}", uri, &cb, 0, 1) == NULL ? 3 : 0);
    printf("R instantiate_model_exchange %d\n", inst("x", 0, guid, uri, &cb, 0, 1) == NULL ? 3 : 0);
    printf("R instantiate_no_callbacks %d\n", inst("x", 1, guid, uri, NULL, 0, 1) == NULL ? 3 : 0);
    C c = inst("plant %s%n%s", 1, guid, uri, &cb, 0, 1); /* a name with printf directives */
    if (c == NULL) return 3;
    double v = 0.0, bad = -5.0, h = 0.1;
    int iv = 5;
    void *state = NULL, *bogus = (void *)&v;
    const char *cats[] = {"logNoSuchThing"};
    CALL("do_step_before_init", ((Step)f("fmi2DoStep"))(c, 0.0, h, 1));
    CALL("exit_init_before_enter", ((Mode)f("fmi2ExitInitializationMode"))(c));
    CALL("get_real_when_instantiated", ((GetR)f("fmi2GetReal"))(c, &out, 1, &v));
    CALL("debug_unknown_category", ((Debug)f("fmi2SetDebugLogging"))(c, 1, 1, cats));
    CALL("setup", ((Setup)f("fmi2SetupExperiment"))(c, 0, 0.0, 0.0, 0, 0.0));
    CALL("enter_init", ((Mode)f("fmi2EnterInitializationMode"))(c));
    CALL("setup_in_init", ((Setup)f("fmi2SetupExperiment"))(c, 0, 0.0, 0.0, 0, 0.0));
    VR nine = 9999;
    CALL("set_real_unknown_vr", ((SetR)f("fmi2SetReal"))(c, &nine, 1, &v));
    CALL("set_real_output", ((SetR)f("fmi2SetReal"))(c, &out, 1, &v));
    CALL("set_integer_on_real", ((SetI)f("fmi2SetInteger"))(c, &mass, 1, &iv));
    CALL("set_real_on_integer", ((SetR)f("fmi2SetReal"))(c, &turb, 1, &v));
    CALL("set_real_null_vr", ((SetR)f("fmi2SetReal"))(c, NULL, 1, &v));
    const char *text = "x";
    CALL("set_string", ((SetS)f("fmi2SetString"))(c, &mass, 1, &text));
    CALL("set_bad_mass", ((SetR)f("fmi2SetReal"))(c, &mass, 1, &bad));
    CALL("set_bad_turbulence", ((SetI)f("fmi2SetInteger"))(c, &turb, 1, &iv));
    CALL("exit_init_bad_parameters", ((Mode)f("fmi2ExitInitializationMode"))(c));
    CALL("do_step_after_failed_init", ((Step)f("fmi2DoStep"))(c, 0.0, h, 1));
    CALL("get_real_after_failed_init", ((GetR)f("fmi2GetReal"))(c, &mass, 1, &v));
    CALL("reset_after_failed_init", ((Mode)f("fmi2Reset"))(c));
    CALL("setup_again", ((Setup)f("fmi2SetupExperiment"))(c, 0, 0.0, 0.0, 0, 0.0));
    CALL("enter_init_again", ((Mode)f("fmi2EnterInitializationMode"))(c));
    double vx = 75.0;
    CALL("set_v_b_x_0", ((SetR)f("fmi2SetReal"))(c, &vbx0, 1, &vx));
    CALL("exit_init", ((Mode)f("fmi2ExitInitializationMode"))(c));
    CALL("set_fixed_parameter_after_init", ((SetR)f("fmi2SetReal"))(c, &mass, 1, &vx));
    CALL("get_state", ((GetState)f("fmi2GetFMUstate"))(c, &state));
    CALL("do_step", ((Step)f("fmi2DoStep"))(c, 0.0, h, 1));
    CALL("do_step_back_in_time", ((Step)f("fmi2DoStep"))(c, 0.0, h, 1));
    CALL("do_step_in_error_state", ((Step)f("fmi2DoStep"))(c, 0.1, h, 1));
    CALL("get_real_in_error_state", ((GetR)f("fmi2GetReal"))(c, &out, 1, &v));
    CALL("set_state_bogus", ((SetState)f("fmi2SetFMUstate"))(c, bogus));
    CALL("set_state", ((SetState)f("fmi2SetFMUstate"))(c, state));
    CALL("do_step_after_restore", ((Step)f("fmi2DoStep"))(c, 0.0, h, 1));
    CALL("do_step_nan", ((Step)f("fmi2DoStep"))(c, 0.1, 0.0 / 0.0, 1));
    CALL("set_state_again", ((SetState)f("fmi2SetFMUstate"))(c, state));
    CALL("do_step_negative", ((Step)f("fmi2DoStep"))(c, 0.0, -h, 1));
    CALL("set_state_third", ((SetState)f("fmi2SetFMUstate"))(c, state));
    CALL("directional_derivative", ((Dir)f("fmi2GetDirectionalDerivative"))(c, &out, 1, &mass, 1, &v, &v));
    CALL("cancel_step", ((Mode)f("fmi2CancelStep"))(c));
    size_t size = 0;
    CALL("state_size_bogus", ((SerSize)f("fmi2SerializedFMUstateSize"))(c, bogus, &size));
    CALL("serialize_small_buffer", ((Ser)f("fmi2SerializeFMUstate"))(c, state, (char *)&v, 4));
    void *fresh = NULL;
    static char garbage[200] = "garbage!";
    CALL("deserialize_short", ((DeSer)f("fmi2DeSerializeFMUstate"))(c, garbage, 16, &fresh));
    CALL("deserialize_garbage", ((DeSer)f("fmi2DeSerializeFMUstate"))(c, garbage, sizeof garbage, &fresh));
    CALL("free_state_bogus", ((FreeState)f("fmi2FreeFMUstate"))(c, &bogus));
    CALL("free_state", ((FreeState)f("fmi2FreeFMUstate"))(c, &state));
    CALL("set_state_freed", ((SetState)f("fmi2SetFMUstate"))(c, state == NULL ? (void *)&size : state));
    CALL("terminate", ((Mode)f("fmi2Terminate"))(c));
    CALL("terminate_again", ((Mode)f("fmi2Terminate"))(c));
    CALL("do_step_terminated", ((Step)f("fmi2DoStep"))(c, 0.1, h, 1));
    CALL("reset", ((Mode)f("fmi2Reset"))(c));
    ((Free)f("fmi2FreeInstance"))(c);
    ((Free)f("fmi2FreeInstance"))(NULL);
    printf("DONE\n");
    return 0;
}
"""

#: The status each call of BAD_CALLS_C must return (0 OK, 3 fmi2Error).
EXPECTED = {
    "instantiate_wrong_guid": 3,
    "instantiate_model_exchange": 3,
    "instantiate_no_callbacks": 3,
    "do_step_before_init": 3,
    "exit_init_before_enter": 3,
    "get_real_when_instantiated": 3,
    "debug_unknown_category": 3,
    "setup": 0,
    "enter_init": 0,
    "setup_in_init": 3,
    "set_real_unknown_vr": 3,
    "set_real_output": 3,
    "set_integer_on_real": 3,
    "set_real_on_integer": 3,
    "set_real_null_vr": 3,
    "set_string": 3,
    "set_bad_mass": 0,
    "set_bad_turbulence": 0,
    "exit_init_bad_parameters": 3,
    "do_step_after_failed_init": 3,
    "get_real_after_failed_init": 0,
    "reset_after_failed_init": 0,
    "setup_again": 0,
    "enter_init_again": 0,
    "set_v_b_x_0": 0,
    "exit_init": 0,
    "set_fixed_parameter_after_init": 3,
    "get_state": 0,
    "do_step": 0,
    "do_step_back_in_time": 3,
    "do_step_in_error_state": 3,
    "get_real_in_error_state": 0,
    "set_state_bogus": 3,
    "set_state": 0,
    "do_step_after_restore": 0,
    "do_step_nan": 3,
    "set_state_again": 0,
    "do_step_negative": 3,
    "set_state_third": 0,
    "directional_derivative": 3,
    "cancel_step": 3,
    "state_size_bogus": 3,
    "serialize_small_buffer": 3,
    "deserialize_short": 3,
    "deserialize_garbage": 3,
    "free_state_bogus": 3,
    "free_state": 0,
    "set_state_freed": 3,
    "terminate": 0,
    "terminate_again": 3,
    "do_step_terminated": 3,
    "reset": 0,
}


@pytest.fixture(scope="module")
def bad_calls(native_fmu: Path, tmp_path_factory: pytest.TempPathFactory) -> str:
    """stdout of BAD_CALLS_C run on the native plant, compiled and run once."""
    cc = _cc()
    d = tmp_path_factory.mktemp("bad_calls")
    (d / "bad.c").write_text(BAD_CALLS_C, encoding="utf-8")
    r = subprocess.run([*cc, "-std=c99", "-o", "bad", "bad.c", "-ldl"], cwd=d, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    with zipfile.ZipFile(native_fmu) as z:
        z.extractall(d / "fmu")
    md = read_model_description(str(native_fmu))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    so = d / "fmu" / "binaries" / "linux64" / f"{SPEC.model_name}.so"
    args = [str(so), (d / "fmu" / "resources").as_uri(), md.guid]
    args += [str(vr[n]) for n in ("mass", "p_n_x", "turbulence", "v_b_x_0")]
    r = subprocess.run([str(d / "bad"), *args], env={}, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.rstrip().endswith("DONE"), f"exit {r.returncode}\n{r.stdout}\n{r.stderr}"
    return r.stdout


def test_every_bad_call_returns_fmi2error_and_the_instance_goes_on(bad_calls: str) -> None:
    got = dict(line.split()[1:3] for line in bad_calls.splitlines() if line.startswith("R "))
    assert {k: int(v) for k, v in got.items()} == EXPECTED, bad_calls


def test_every_refusal_logs_a_message_with_a_declared_category_and_no_fatal(bad_calls: str) -> None:
    logs = [line for line in bad_calls.splitlines() if line.startswith("LOG ")]
    declared = set(build.native_build.LOG_CATEGORIES)
    assert logs
    for line in logs:
        _, status, category, _ = line.split(" ", 3)
        assert category in declared and int(status) < 4, line
    # the instance name with printf directives comes out as text: the host's vprintf saw '%%'
    assert any("[plant %s%n%s] plant %s%n%s: fmi2DoStep refused: not allowed in the FMI 2.0 state instantiated" in x
               for x in logs)  # fmt: skip
    expected = [
        "GUID {0} does not match this binary's",
        "fmuType 0: UavPlant is a co-simulation FMU only",
        f"value reference 9999 (element 0) is not a variable of UavPlant (value references 0 to {len(SPEC.table) - 1})",
        "is p_n_x, an output: it cannot be set",
        "is mass, a Real, not an Integer: use fmi2SetReal",
        "is turbulence, an Integer, not a Real: use fmi2SetInteger",
        "category logNoSuchThing is not declared by UavPlant",
        "fmi2DoStep refused: the initialisation of this instance failed",
        "is mass, a fixed parameter: it can only be set before fmi2ExitInitializationMode",
        "it goes back in time",
        "step size nan s must be finite and >= 0",
        "fmi2GetDirectionalDerivative is not provided by this FMU",
        "fmi2DeSerializeFMUstate: the format tag is not UAVFMUNS",
        "fmi2DeSerializeFMUstate: 16 bytes, fewer than the 68-byte header of a UavPlant state",
        "is not a live state of this instance",
    ]
    for text in expected:
        assert any(text in line for line in logs), text


def test_bad_parameters_give_the_python_fmus_messages(bad_calls: str) -> None:
    values = defaults(PLANT_VARIABLES) | {"mass": -5.0, "turbulence": 5}
    logs = [line.split("] ", 1)[1] for line in bad_calls.splitlines() if line.startswith("LOG 3 ")]
    python = value_problems(PLANT_VARIABLES, values)
    assert python == [
        "parameter mass = -5.0 kg: outside the allowed range [0.001, 1e+06]",
        "parameter turbulence = 5: outside the allowed range [0, 3]",
    ]
    for message in python:
        assert message in logs, (message, logs)


CRAFTED_STATES = r"""
import json, sys, zlib, struct
import fmpy
from fmpy import read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import FMU2Slave

path = sys.argv[1]
md = read_model_description(path)
vr = {v.name: v.valueReference for v in md.modelVariables}
reals = [v.name for v in md.modelVariables if v.type == "Real"]
s = FMU2Slave(guid=md.guid, unzipDirectory=fmpy.extract(path), modelIdentifier="UavPlant", instanceName="p")
s.instantiate()
s.setupExperiment(startTime=0.0)
s.enterInitializationMode()
s.setReal([vr["v_b_x_0"], vr["p_n_z_0"]], [75.0, -1000.0])
s.exitInitializationMode()
s.doStep(0.0, 0.1)
good = bytes(s.serializeFMUstate(s.getFMUstate()))
HEADER = 8 + 4 + 4 + 40 + 8 + 4
PAYLOAD0 = HEADER + 3 * 8  # the Real values start here


def with_crc(b):
    return b[:HEADER - 4] + struct.pack("<I", zlib.crc32(b[HEADER:]) & 0xFFFFFFFF) + b[HEADER:]


def real_at(b, name, value):
    i = PAYLOAD0 + 8 * reals.index(name)
    return with_crc(b[:i] + struct.pack("<d", value) + b[i + 8:])


cases = {
    "good": good,
    "truncated": good[:-9],
    "bit_flipped": good[:200] + bytes([good[200] ^ 1]) + good[201:],
    "wrong_version": good[:8] + struct.pack("<I", 99) + good[12:],
    "foreign_guid": good[:16] + b"{00000000-0000-0000-0000-000000000000}".ljust(40, b"\0") + good[56:],
    "mass_negative": real_at(good, "mass", -5.0),
    "max_substep_nan": real_at(good, "max_substep", float("nan")),
    "output_inf": real_at(good, "p_n_x", float("inf")),
    "not_a_unit_quaternion": with_crc(good[:-7 * 8 - 24 * 8 + 6 * 8] + struct.pack("<d", 3.0)
                                      + good[-7 * 8 - 24 * 8 + 7 * 8:]),
}
for name, data in cases.items():
    try:
        st = s.deSerializeFMUstate(data)
        s.setFMUstate(st)
        print("CASE", name, 0, flush=True)
    except FMICallException as e:
        print("CASE", name, e.status, flush=True)
s.doStep(0.1, 0.1)
print("STEPPED", s.getReal([vr["p_n_x"]])[0], flush=True)
"""


def test_damaged_or_crafted_serialised_states_are_refused_and_change_nothing(native_fmu: Path, tmp_path: Path) -> None:
    r = subprocess.run(
        [sys.executable, "-c", CRAFTED_STATES, str(native_fmu)],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=tmp_path,
        env={**os.environ, "PYTHONPATH": ""},
    )
    assert r.returncode == 0, r.stdout + r.stderr
    got = dict(line.split()[1:3] for line in r.stdout.splitlines() if line.startswith("CASE "))
    assert got == {
        "good": "0",
        "truncated": "3",
        "bit_flipped": "3",
        "wrong_version": "3",
        "foreign_guid": "3",
        "mass_negative": "3",
        "max_substep_nan": "3",
        "output_inf": "3",
        "not_a_unit_quaternion": "3",
    }, r.stdout
    stepped = float(next(line.split()[1] for line in r.stdout.splitlines() if line.startswith("STEPPED")))
    py = plant_from_parameters({"v_b_x_0": 75.0, "p_n_z_0": -1000.0})
    trim = np.array([v.start for v in SPEC.table if v.causality == "input"])
    py.step(trim, 0.1)
    py.step(trim, 0.1)
    assert stepped == pytest.approx(py.x[0], rel=1e-12)  # the good state, then one more step


def test_airframe_and_turbulence_messages_are_the_python_ones(native_fmu: Path, tmp_path: Path) -> None:
    """Cross-parameter checks that the ranges leave open: the C message is the Python exception's text."""
    script = r"""
import sys, fmpy
from fmpy import read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import FMU2Slave
path = sys.argv[1]
md = read_model_description(path)
vr = {v.name: v.valueReference for v in md.modelVariables}
d = fmpy.extract(path)
def logger(env, name, status, category, message):
    print("LOG", status, message.decode(), flush=True)
from fmpy.fmi2 import fmi2CallbackFunctions, fmi2CallbackLoggerTYPE, fmi2CallbackAllocateMemoryTYPE
from fmpy.fmi2 import fmi2CallbackFreeMemoryTYPE, calloc, free
from fmpy.logging import addLoggerProxy
import ctypes
cb = fmi2CallbackFunctions()
cb.logger = fmi2CallbackLoggerTYPE(logger)
cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
addLoggerProxy(ctypes.byref(cb))
for reals, ints in (({"F_x_min": 900.0}, {}), ({"F_z_max": -2000.0}, {}), ({"v_b_x_0": 0.5}, {"turbulence": 1})):
    s = FMU2Slave(guid=md.guid, unzipDirectory=d, modelIdentifier="UavPlant", instanceName="p")
    s.instantiate(callbacks=cb)
    s.setupExperiment(startTime=0.0)
    s.enterInitializationMode()
    s.setReal([vr[k] for k in reals], list(reals.values()))
    if ints:
        s.setInteger([vr[k] for k in ints], list(ints.values()))
    try:
        s.exitInitializationMode()
        print("RESULT 0", flush=True)
    except FMICallException as e:
        print("RESULT", e.status, flush=True)
    s.freeInstance()
"""
    r = subprocess.run([sys.executable, "-c", script, str(native_fmu)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.count("RESULT 3") == 3, r.stdout
    for reals, ints in (({"F_x_min": 900.0}, {}), ({"F_z_max": -2000.0}, {}), ({"v_b_x_0": 0.5}, {"turbulence": 1})):
        with pytest.raises(ValueError) as e:
            plant_from_parameters({**defaults(PLANT_VARIABLES), **reals, **ints})
        prefix = "invalid turbulence parameters: " if ints else "invalid airframe parameters: "
        assert f"LOG 3 {prefix}{e.value}" in r.stdout, (str(e.value), r.stdout)


@pytest.mark.parametrize("key", ["plant", "controller"])
def test_fmutool_check_is_clean(native_fmus: dict[str, Path], key: str) -> None:
    """fmu-manipulation-toolbox's conformity and semantic checks of both native FMUs."""
    import shutil

    beside = Path(sys.executable).with_name("fmutool")  # the test extra installs it beside python
    exe = str(beside) if beside.exists() else shutil.which("fmutool")
    if exe is None:
        pytest.skip("fmutool (fmu-manipulation-toolbox, a test extra) is not installed")
    fmu = native_fmus[key]
    out = subprocess.run([exe, "-input", str(fmu), "-check"], capture_output=True, text=True, timeout=120)
    text = out.stdout + out.stderr
    assert out.returncode == 0, text
    assert "compliant with FMI-2.0" in text and "No semantic error" in text, text
    assert "ERROR" not in text.replace("No semantic error", ""), text
