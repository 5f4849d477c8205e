"""The FMUs in an FMI 2.0 host that is not Python: a minimal host in C, run in an empty environment.

The host below is compiled with the system C compiler into ``tmp_path``. It ``dlopen``s
``binaries/linux64/<model>.so`` of an extracted FMU, instantiates it with a logger,
initialises it, sets a few real inputs, steps it at a fixed communication step, prints the
requested outputs, then terminates and frees the instances. It links nothing but libc and
libdl, and runs with ``env={}`` (as ``env -i``: no PATH, PYTHONHOME, PYTHONPATH or
LD_PRELOAD), so everything Python must come from the FMU's native-host proxy.

Skipped, with the reason, without a C compiler or on a platform other than Linux x86-64.
The other tests here check that a build without a compiler still gives a working FMU.
"""

from __future__ import annotations

import json
import math
import os
import platform
import shlex
import shutil
import subprocess
import sys
import warnings
import zipfile
from pathlib import Path

import fmpy
import pytest
from fmpy import read_model_description

from fmu_src import export as build
from plant.state import INPUT_NAMES

# The host loads every FMU given on the command line (keeping all instances alive at once),
# steps them all, then prints the outputs. Arguments:
#   host STEPS DT  fmu SO_PATH RESOURCE_URI GUID [rVR=VALUE | nVR=VALUE | yVR | iVR | e | q | d]...  [fmu ...]...
# rVR=VALUE / nVR=VALUE set a real / an integer before fmi2ExitInitializationMode; yVR / iVR
# print a real / integer output after the last step as "OUT <fmu index> y|i <vr> <value>".
# It also reports whether its SIGINT disposition is still its own ("SIGINT host") or was taken
# by the FMU.
# e: the initialisation of that FMU is expected to fail. The host prints
# "EXIT <fmu index> status=N" for fmi2ExitInitializationMode; on fmi2Error it then tries
# fmi2Reset and fmi2DoStep ("AFTER <fmu index> <call> status=N"), calls fmi2FreeInstance and
# prints "FREED <fmu index>"; on fmi2Fatal it tries fmi2DoStep and fmi2Reset (which the proxy
# refuses with fmi2Error), then frees the instance the same way (safe behind the proxy).
# Either way the instance is left out of the steps.
# q: instantiate with loggingOn = fmi2False (else fmi2True); d: then call fmi2SetDebugLogging
# with loggingOn = fmi2True and the single category logStatusError.
# c: first run a throw-away instance of that FMU through initialisation and STEPS steps (the
# same settings), free it and instantiate again; the host prints "RECYCLED <fmu index> same=1"
# when fmi2Instantiate handed back the freed instance (the proxy's recycling), else same=0.
HOST_C = r"""
#define _POSIX_C_SOURCE 200809L
#include <dlfcn.h>
#include <signal.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

typedef void *fmi2Component;
typedef void *fmi2ComponentEnvironment;
typedef unsigned int fmi2ValueReference;
typedef int fmi2Status; /* 0 OK, 1 Warning, 2 Discard, 3 Error, 4 Fatal, 5 Pending */
typedef struct {
    void (*logger)(fmi2ComponentEnvironment, const char *, fmi2Status, const char *, const char *, ...);
    void *(*allocateMemory)(size_t, size_t);
    void (*freeMemory)(void *);
    void (*stepFinished)(fmi2ComponentEnvironment, fmi2Status);
    fmi2ComponentEnvironment componentEnvironment;
} fmi2CallbackFunctions;

typedef const char *(*GetStr)(void);
typedef fmi2Component (*Instantiate)(const char *, int, const char *, const char *, const fmi2CallbackFunctions *,
                                     int, int);
typedef fmi2Status (*Setup)(fmi2Component, int, double, double, int, double);
typedef fmi2Status (*Mode)(fmi2Component);
typedef fmi2Status (*SetDebugLogging)(fmi2Component, int, size_t, const char *const[]);
typedef fmi2Status (*SetReal)(fmi2Component, const fmi2ValueReference *, size_t, const double *);
typedef fmi2Status (*SetInteger)(fmi2Component, const fmi2ValueReference *, size_t, const int *);
typedef fmi2Status (*GetReal)(fmi2Component, const fmi2ValueReference *, size_t, double *);
typedef fmi2Status (*GetInteger)(fmi2Component, const fmi2ValueReference *, size_t, int *);
typedef fmi2Status (*DoStep)(fmi2Component, double, double, int);
typedef void (*FreeInstance)(fmi2Component);

static void logger(fmi2ComponentEnvironment env, const char *name, fmi2Status status, const char *category,
                   const char *message, ...)
{
    va_list ap;
    (void)env;
    printf("LOG [%s] status=%d category=%s: ", name ? name : "?", status, category ? category : "");
    va_start(ap, message);
    vprintf(message, ap);
    va_end(ap);
    printf("\n");
    fflush(stdout);
}

static void *sym(void *lib, const char *name)
{
    void *p = dlsym(lib, name);
    if (p == NULL) {
        printf("FAIL missing symbol %s: %s\n", name, dlerror());
        exit(2);
    }
    return p;
}

#define CHECK(call, what)                                         \
    do {                                                          \
        fmi2Status s_ = (call);                                   \
        if (s_ > 1) {                                             \
            printf("FAIL %s returned status %d\n", what, s_);     \
            return 3;                                             \
        }                                                         \
    } while (0)

#define MAX_FMUS 6

typedef struct {
    void *lib;
    fmi2Component c;
    char **tokens;
    int ntokens;
    int failed; /* its initialisation failed as expected: no steps, no outputs */
} Fmu;

int main(int argc, char **argv)
{
    static const fmi2CallbackFunctions callbacks = {logger, calloc, free, NULL, NULL};
    Fmu fmus[MAX_FMUS];
    int nfmu = 0;
    if (argc < 4) {
        printf("usage: %s STEPS DT fmu SO URI GUID [rVR=VALUE|yVR|iVR]... [fmu ...]\n", argv[0]);
        return 1;
    }
    int steps = atoi(argv[1]);
    double dt = atof(argv[2]);
    for (int a = 3; a < argc;) {
        if (strcmp(argv[a], "fmu") != 0 || a + 3 >= argc || nfmu == MAX_FMUS) {
            printf("FAIL bad arguments at %s\n", argv[a]);
            return 1;
        }
        Fmu *f = &fmus[nfmu];
        const char *so = argv[a + 1], *uri = argv[a + 2], *guid = argv[a + 3];
        a += 4;
        f->tokens = &argv[a];
        f->ntokens = 0;
        f->failed = 0;
        while (a < argc && strcmp(argv[a], "fmu") != 0) {
            ++a;
            ++f->ntokens;
        }
        f->lib = dlopen(so, RTLD_NOW | RTLD_LOCAL);
        if (f->lib == NULL) {
            printf("FAIL dlopen %s: %s\n", so, dlerror());
            return 2;
        }
        printf("FMU %d version=%s platform=%s\n", nfmu, ((GetStr)sym(f->lib, "fmi2GetVersion"))(),
               ((GetStr)sym(f->lib, "fmi2GetTypesPlatform"))());
        char name[32];
        snprintf(name, sizeof name, "fmu%d", nfmu);
        int logging_on = 1, categories = 0, cycle = 0;
        for (int t = 0; t < f->ntokens; ++t) {
            if (strcmp(f->tokens[t], "q") == 0) logging_on = 0;
            if (strcmp(f->tokens[t], "d") == 0) categories = 1;
            if (strcmp(f->tokens[t], "c") == 0) cycle = 1;
        }
        if (cycle) { /* a throw-away instance that flies STEPS steps and is freed */
            void *old = ((Instantiate)sym(f->lib, "fmi2Instantiate"))(name, 1, guid, uri, &callbacks, 0, logging_on);
            if (old == NULL) {
                printf("FAIL fmi2Instantiate (throw-away) returned NULL\n");
                return 3;
            }
            CHECK(((Setup)sym(f->lib, "fmi2SetupExperiment"))(old, 0, 0.0, 0.0, 0, 0.0), "fmi2SetupExperiment");
            CHECK(((Mode)sym(f->lib, "fmi2EnterInitializationMode"))(old), "fmi2EnterInitializationMode");
            for (int t = 0; t < f->ntokens; ++t) {
                if (f->tokens[t][0] == 'r') {
                    fmi2ValueReference vr = (fmi2ValueReference)strtoul(f->tokens[t] + 1, NULL, 10);
                    double v = atof(strchr(f->tokens[t], '=') + 1);
                    CHECK(((SetReal)sym(f->lib, "fmi2SetReal"))(old, &vr, 1, &v), "fmi2SetReal");
                }
            }
            CHECK(((Mode)sym(f->lib, "fmi2ExitInitializationMode"))(old), "fmi2ExitInitializationMode");
            for (int k = 0; k < steps; ++k)
                CHECK(((DoStep)sym(f->lib, "fmi2DoStep"))(old, k * dt, dt, 1), "fmi2DoStep");
            ((FreeInstance)sym(f->lib, "fmi2FreeInstance"))(old);
            f->c = ((Instantiate)sym(f->lib, "fmi2Instantiate"))(name, 1, guid, uri, &callbacks, 0, logging_on);
            printf("RECYCLED %d same=%d\n", nfmu, f->c == old);
        } else {
            f->c = ((Instantiate)sym(f->lib, "fmi2Instantiate"))(name, 1 /* fmi2CoSimulation */, guid, uri,
                                                                  &callbacks, 0, logging_on);
        }
        if (f->c == NULL) {
            printf("FAIL fmi2Instantiate returned NULL\n");
            return 3;
        }
        if (categories) {
            static const char *const only_errors[] = {"logStatusError"};
            CHECK(((SetDebugLogging)sym(f->lib, "fmi2SetDebugLogging"))(f->c, 1, 1, only_errors),
                  "fmi2SetDebugLogging");
        }
        CHECK(((Setup)sym(f->lib, "fmi2SetupExperiment"))(f->c, 0, 0.0, 0.0, 0, 0.0), "fmi2SetupExperiment");
        CHECK(((Mode)sym(f->lib, "fmi2EnterInitializationMode"))(f->c), "fmi2EnterInitializationMode");
        int expect_failure = 0;
        for (int t = 0; t < f->ntokens; ++t) {
            if (f->tokens[t][0] == 'r') {
                fmi2ValueReference vr = (fmi2ValueReference)strtoul(f->tokens[t] + 1, NULL, 10);
                double v = atof(strchr(f->tokens[t], '=') + 1);
                CHECK(((SetReal)sym(f->lib, "fmi2SetReal"))(f->c, &vr, 1, &v), "fmi2SetReal");
            } else if (f->tokens[t][0] == 'n') {
                fmi2ValueReference vr = (fmi2ValueReference)strtoul(f->tokens[t] + 1, NULL, 10);
                int v = atoi(strchr(f->tokens[t], '=') + 1);
                CHECK(((SetInteger)sym(f->lib, "fmi2SetInteger"))(f->c, &vr, 1, &v), "fmi2SetInteger");
            } else if (strcmp(f->tokens[t], "e") == 0) {
                expect_failure = 1;
            }
        }
        if (expect_failure) {
            fmi2Status s = ((Mode)sym(f->lib, "fmi2ExitInitializationMode"))(f->c);
            printf("EXIT %d status=%d\n", nfmu, s);
            fflush(stdout);
            if (s == 3) { /* fmi2Error: fmi2Reset or fmi2FreeInstance are allowed */
                printf("AFTER %d fmi2Reset status=%d\n", nfmu, ((Mode)sym(f->lib, "fmi2Reset"))(f->c));
                printf("AFTER %d fmi2DoStep status=%d\n", nfmu,
                       ((DoStep)sym(f->lib, "fmi2DoStep"))(f->c, 0.0, dt, 1));
                fflush(stdout);
                ((FreeInstance)sym(f->lib, "fmi2FreeInstance"))(f->c);
                printf("FREED %d\n", nfmu);
                fflush(stdout);
            } else if (s < 3) {
                printf("FAIL fmi2ExitInitializationMode was expected to fail\n");
                return 3;
            } else { /* fmi2Fatal: the proxy refuses every call but fmi2FreeInstance, which is safe */
                printf("AFTER %d fmi2DoStep status=%d\n", nfmu,
                       ((DoStep)sym(f->lib, "fmi2DoStep"))(f->c, 0.0, dt, 1));
                printf("AFTER %d fmi2Reset status=%d\n", nfmu, ((Mode)sym(f->lib, "fmi2Reset"))(f->c));
                fflush(stdout);
                ((FreeInstance)sym(f->lib, "fmi2FreeInstance"))(f->c);
                printf("FREED %d\n", nfmu);
                fflush(stdout);
            }
            f->failed = 1;
        } else {
            CHECK(((Mode)sym(f->lib, "fmi2ExitInitializationMode"))(f->c), "fmi2ExitInitializationMode");
        }
        ++nfmu;
    }
    for (int k = 0; k < steps; ++k)
        for (int i = 0; i < nfmu; ++i)
            if (!fmus[i].failed)
                CHECK(((DoStep)sym(fmus[i].lib, "fmi2DoStep"))(fmus[i].c, k * dt, dt, 1), "fmi2DoStep");
    printf("STEPPED %d\n", steps);
    struct sigaction sigint;
    sigaction(SIGINT, NULL, &sigint);
    printf("SIGINT %s\n", sigint.sa_handler == SIG_DFL ? "host" : "taken");
    for (int i = 0; i < nfmu; ++i) {
        Fmu *f = &fmus[i];
        if (f->failed) continue;
        for (int t = 0; t < f->ntokens; ++t) {
            char kind = f->tokens[t][0];
            fmi2ValueReference vr = (fmi2ValueReference)strtoul(f->tokens[t] + 1, NULL, 10);
            if (kind == 'y') {
                double v;
                CHECK(((GetReal)sym(f->lib, "fmi2GetReal"))(f->c, &vr, 1, &v), "fmi2GetReal");
                printf("OUT %d y %u %.17g\n", i, vr, v);
            } else if (kind == 'i') {
                int v;
                CHECK(((GetInteger)sym(f->lib, "fmi2GetInteger"))(f->c, &vr, 1, &v), "fmi2GetInteger");
                printf("OUT %d i %u %d\n", i, vr, v);
            }
        }
    }
    for (int i = 0; i < nfmu; ++i) {
        if (fmus[i].failed) continue;
        CHECK(((Mode)sym(fmus[i].lib, "fmi2Terminate"))(fmus[i].c), "fmi2Terminate");
        ((FreeInstance)sym(fmus[i].lib, "fmi2FreeInstance"))(fmus[i].c);
    }
    printf("DONE\n");
    fflush(stdout);
    return 0;
}
"""

STEPS, DT = 20, 0.1


def _compiler_or_skip() -> list[str]:
    if not sys.platform.startswith("linux") or platform.machine().lower() not in ("x86_64", "amd64"):
        pytest.skip(
            f"the native-host proxy is built for Linux x86-64 only (this is {sys.platform} {platform.machine()})"
        )
    cc = build.find_c_compiler()
    if cc is None:
        pytest.skip("no C compiler (cc, gcc or clang on PATH, or $CC): cannot compile the C FMI host")
    return cc


@pytest.fixture(scope="module")
def host(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The C host program, compiled with the system C compiler."""
    cc = _compiler_or_skip()
    d = tmp_path_factory.mktemp("c_host")
    (d / "host.c").write_text(HOST_C, encoding="utf-8")
    exe = d / "host"
    r = subprocess.run(
        [*cc, "-std=c99", "-Wall", "-o", str(exe), str(d / "host.c"), "-ldl"], capture_output=True, text=True
    )
    assert r.returncode == 0, f"compiling the C host failed:\n{r.stderr}"
    return exe


def _native_or_skip(fmu: Path) -> None:
    """Skip if the build could not do the native-host step here; fail if it tried and failed."""
    info = build.read_build_info(fmu)
    assert info is not None
    native = info["native_host"]
    if native["status"] != "proxy" and not any(w in native["reason"] for w in ("failed", "missing")):
        pytest.skip(f"the build skipped the native-host step on this machine: {native['reason']}")
    assert native["status"] == "proxy", native["reason"]


def _fmu_args(fmu: Path, where: Path) -> tuple[list[str], dict[str, int], dict]:
    """``fmu SO URI GUID`` of an extracted copy of ``fmu``; value references and start values by name."""
    md = read_model_description(str(fmu))
    unzipped = Path(fmpy.extract(str(fmu), unzipdir=str(where)))
    so = unzipped / "binaries" / build.LINUX_PLATFORM / f"{md.coSimulation.modelIdentifier}.so"
    args = ["fmu", str(so), (unzipped / "resources").as_uri(), md.guid]
    return args, {v.name: v.valueReference for v in md.modelVariables}, {v.name: v.start for v in md.modelVariables}


def _run_host(host: Path, args: list[str], cwd: Path) -> tuple[dict[tuple[int, str, int], float], str]:
    """Run the host in an empty environment; the printed outputs by (fmu index, kind, vr), and stdout."""
    r = subprocess.run(
        [str(host), str(STEPS), str(DT), *args], env={}, cwd=cwd, capture_output=True, text=True, timeout=180
    )
    report = f"exit {r.returncode}\n--- stdout\n{r.stdout}\n--- stderr\n{r.stderr}"
    assert r.returncode == 0, report
    assert f"STEPPED {STEPS}" in r.stdout and r.stdout.rstrip().endswith("DONE"), report
    assert "SIGINT host" in r.stdout, report  # Ctrl-C still stops the host
    out = {}
    for line in r.stdout.splitlines():
        if line.startswith("OUT "):
            _, i, kind, vr, value = line.split()
            out[(int(i), kind, int(vr))] = float(value)
    return out, r.stdout


def _run(host: Path, args: list[str], cwd: Path) -> dict[tuple[int, str, int], float]:
    """Run the host in an empty environment; the printed outputs by (fmu index, kind, vr)."""
    return _run_host(host, args, cwd)[0]


def _log(stdout: str, fmu_index: int) -> list[tuple[int, str]]:
    """(status, text) of every message the host's logger printed for instance ``fmu<fmu_index>``."""
    prefix = f"LOG [fmu{fmu_index}] status="
    return [(int(line[len(prefix)]), line) for line in stdout.splitlines() if line.startswith(prefix)]


def test_controller_steps_in_a_c_host_with_an_empty_environment(
    fmus: dict[str, Path], host: Path, tmp_path: Path
) -> None:
    fmu = fmus["controller"]
    _native_or_skip(fmu)
    args, vr, start = _fmu_args(fmu, tmp_path / "ctrl")
    args += [f"r{vr['v_b_x']}=75", f"r{vr['p_n_z']}=-1000"]
    args += [f"y{vr[n]}" for n in INPUT_NAMES] + [f"i{vr['status']}", f"i{vr['qp_iterations']}"]
    out, stdout = _run_host(host, args, tmp_path)
    # The controller runs its compiled kernels here too (loaded with ctypes by the embedded interpreter).
    if build.read_build_info(fmu)["kernels"]["status"] == "compiled":
        assert any("controller arithmetic: compiled kernels" in text for _, text in _log(stdout, 0)), stdout

    u = {n: out[(0, "y", vr[n])] for n in INPUT_NAMES}
    assert all(math.isfinite(v) for v in u.values()), u
    p = {k: float(start[k]) for k in ("F_x_min", "F_x_max", "F_y_max", "F_z_min", "F_z_max")}
    p.update({k: float(start[k]) for k in ("M_x_max", "M_y_max", "M_z_max")})
    tol = 1e-6
    assert p["F_x_min"] - tol <= u["F_b_x"] <= p["F_x_max"] + tol, u
    assert abs(u["F_b_y"]) <= p["F_y_max"] + tol, u
    assert p["F_z_min"] - tol <= u["F_b_z"] <= p["F_z_max"] + tol, u
    for axis in "xyz":
        assert abs(u[f"M_b_{axis}"]) <= p[f"M_{axis}_max"] + tol, u
    weight = float(start["mass"]) * float(start["g"])
    assert -2.0 * weight < u["F_b_z"] < -0.5 * weight, u  # level flight at 75 m/s: lift about the weight
    assert out[(0, "i", vr["status"])] in (0, 1)  # solved (1: inaccurate, used)
    assert out[(0, "i", vr["qp_iterations"])] > 0


def test_a_recycled_controller_in_a_c_host_is_a_fresh_one(fmus: dict[str, Path], host: Path, tmp_path: Path) -> None:
    """Free a controller after 20 steps, instantiate again: the proxy hands back the same
    (reset) instance, and it gives the outputs of a fresh process bit for bit."""
    fmu = fmus["controller"]
    _native_or_skip(fmu)
    args, vr, _ = _fmu_args(fmu, tmp_path / "ctrl")
    args += [f"r{vr['v_b_x']}=75", f"r{vr['p_n_z']}=-1000", f"r{vr['psi']}=0.3"]
    args += [f"y{vr[n]}" for n in INPUT_NAMES] + [f"i{vr['status']}", f"i{vr['wp_index']}"]
    fresh = _run(host, args, tmp_path)
    recycled, stdout = _run_host(host, args + ["c"], tmp_path)
    assert "RECYCLED 0 same=1" in stdout, stdout
    assert recycled == fresh


def test_controller_and_plant_together_in_one_c_host(fmus: dict[str, Path], host: Path, tmp_path: Path) -> None:
    # The second FMU finds Python already started by the first one and only forwards.
    for key in ("controller", "plant"):
        _native_or_skip(fmus[key])
    c_args, cvr, _ = _fmu_args(fmus["controller"], tmp_path / "ctrl")
    p_args, pvr, _ = _fmu_args(fmus["plant"], tmp_path / "plant")
    c_args += [f"r{cvr['v_b_x']}=75", f"r{cvr['p_n_z']}=-1000", f"i{cvr['status']}"]
    p_args += [f"r{pvr['v_b_x_0']}=75", f"r{pvr['p_n_z_0']}=-1000", f"y{pvr['p_n_x']}", f"y{pvr['airspeed']}"]
    out = _run(host, c_args + p_args, tmp_path)
    assert out[(0, "i", cvr["status"])] in (0, 1)
    x, airspeed = out[(1, "y", pvr["p_n_x"])], out[(1, "y", pvr["airspeed"])]
    assert 100.0 < x < STEPS * DT * 75.0 + 1e-6  # no thrust: drag slows it down a little
    assert 40.0 < airspeed <= 75.0 + 1e-9


def test_bad_parameter_fails_initialisation_with_fmi2error_in_a_c_host(
    fmus: dict[str, Path], host: Path, tmp_path: Path
) -> None:
    # horizon_steps = 1 is outside [2, 200]: fmi2ExitInitializationMode returns fmi2Error (3),
    # the logger names the variable, the value and the range, the instance can be freed, and
    # a second instance of the same FMU in the same process initialises and steps normally.
    fmu = fmus["controller"]
    _native_or_skip(fmu)
    args, vr, _ = _fmu_args(fmu, tmp_path / "ctrl")
    bad = [*args, f"n{vr['horizon_steps']}=1", "e"]
    good = [*args, f"r{vr['v_b_x']}=75", f"r{vr['p_n_z']}=-1000", f"i{vr['status']}", f"y{vr['F_b_z']}"]
    out, stdout = _run_host(host, bad + good, tmp_path)

    assert "EXIT 0 status=3" in stdout, stdout
    log = _log(stdout, 0)
    named = [text for status, text in log if status == 3 and "horizon_steps = 1" in text and "[2, 200]" in text]
    assert named, stdout
    assert all(status < 4 for status, _ in log), stdout  # no fmi2Fatal message either
    # only fmi2FreeInstance is left: the others return fmi2Error and say why
    assert "AFTER 0 fmi2Reset status=3" in stdout and "AFTER 0 fmi2DoStep status=3" in stdout, stdout
    assert any("fmi2Reset is not possible" in text for _, text in log), stdout
    assert any("fmi2DoStep refused: the initialisation of this instance failed" in text for _, text in log), stdout
    assert "FREED 0" in stdout, stdout
    # the second instance
    assert out[(1, "i", vr["status"])] in (0, 1)
    assert math.isfinite(out[(1, "y", vr["F_b_z"])])


PROBE_SLAVE = """
from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability, Integer
from pythonfmu.enums import Fmi2Status


class ProxyProbe(Fmi2Slave):
    \"\"\"mode 0: initialises; 1: logs an fmi2Error message and raises; 2: raises without a message.\"\"\"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.mode = 0
        self.steps = 0
        self.register_variable(
            Integer("mode", causality=Fmi2Causality.parameter, variability=Fmi2Variability.fixed, start=0)
        )
        self.register_variable(Integer("steps", causality=Fmi2Causality.output, variability=Fmi2Variability.discrete))

    def exit_initialization_mode(self):
        self.log("probe: exit_initialization_mode", Fmi2Status.ok)
        if self.mode == 1:
            self.log("parameter mode = 1: outside the allowed range [0, 0]", Fmi2Status.error)
            raise ValueError("mode = 1")
        if self.mode == 2:
            raise RuntimeError("an unexpected failure")

    def do_step(self, current_time, step_size):
        self.steps += 1
        return True
"""


def _probe_fmu(where: Path) -> Path:
    """A one-class pythonfmu FMU (:data:`PROBE_SLAVE`) with the native-host proxy in front."""
    where.mkdir()
    (where / "proxy_probe.py").write_text(PROBE_SLAVE, encoding="utf-8")
    code = "import sys; from pythonfmu import FmuBuilder; FmuBuilder.build_FMU(sys.argv[1], dest=sys.argv[2])"
    r = subprocess.run(
        [sys.executable, "-c", code, str(where / "proxy_probe.py"), str(where)],
        cwd=where,
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    built = where / "ProxyProbe.fmu"
    native = build.native_host_step(built, "ProxyProbe", build.python_environment())
    assert native.status == "proxy", native.reason
    fmu = where / "ProxyProbeProxy.fmu"
    with zipfile.ZipFile(built) as src, zipfile.ZipFile(fmu, "w", zipfile.ZIP_DEFLATED) as dst:
        for name in src.namelist():
            if name not in native.files:
                dst.writestr(name, src.read(name))
        for name, data in native.files.items():
            dst.writestr(name, data)
    return fmu


def test_only_a_logged_error_turns_a_fatal_initialisation_into_fmi2error(host: Path, tmp_path: Path) -> None:
    # An exception after an fmi2Error message: fmi2Error, and the instance can be freed, with
    # debug logging on or off. An exception without one (a genuine fatal) stays fmi2Fatal; the
    # proxy then refuses every call on that instance but fmi2FreeInstance, which is safe.
    # Healthy instances of the same FMU step in the same process, and the host's logging
    # settings still filter the other messages.
    fmu = _probe_fmu(tmp_path / "probe")
    args, vr, _ = _fmu_args(fmu, tmp_path / "unzipped")
    mode = f"n{vr['mode']}"
    _, stdout = _run_host(
        host,
        [*args, f"{mode}=1", "e"]  # 0: an error, then the exception
        + [*args, f"{mode}=1", "e", "q"]  # 1: the same with loggingOn = fmi2False
        + [*args, f"{mode}=2", "e"]  # 2: the exception alone
        + [*args, f"i{vr['steps']}"]  # 3: healthy
        + [*args, "q"]  # 4: healthy, loggingOn = fmi2False
        + [*args, "d"],  # 5: healthy, only the category logStatusError
        tmp_path,
    )
    log = {i: _log(stdout, i) for i in range(6)}
    for i in (0, 1):
        assert f"EXIT {i} status=3" in stdout and f"FREED {i}" in stdout, stdout
        assert any(s == 3 and "mode = 1: outside the allowed range [0, 0]" in t for s, t in log[i]), stdout
        assert all(s < 4 for s, _ in log[i]), stdout
    assert "EXIT 2 status=4" in stdout, stdout
    assert any(s == 4 for s, _ in log[2]), stdout  # pythonfmu's report of the exception
    # a fatal instance refuses every call but fmi2FreeInstance, and freeing it does not crash
    assert "AFTER 2 fmi2DoStep status=3" in stdout and "AFTER 2 fmi2Reset status=3" in stdout, stdout
    assert any(s == 3 and "fmi2DoStep refused: the instance had a fatal error" in t for s, t in log[2]), stdout
    assert "FREED 2" in stdout, stdout
    assert f"OUT 3 i {vr['steps']} {STEPS}" in stdout, stdout
    # the fmi2OK message of exit_initialization_mode only where debug logging asks for it
    info = {i for i in range(6) if any("probe: exit_initialization_mode" in t for _, t in log[i])}
    assert info == {0, 2, 3}, stdout
    assert log[4] == [] and log[5] == [], stdout


FMPY_FAILED_INIT = """
import ctypes
import math
import sys

import fmpy
from fmpy import read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import (FMU2Slave, calloc, fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE,
                       fmi2CallbackFunctions, fmi2CallbackLoggerTYPE, free)
from fmpy.logging import addLoggerProxy

path = sys.argv[1]
md = read_model_description(path)
vr = {v.name: v.valueReference for v in md.modelVariables}
unzip = fmpy.extract(path)


def logger(env, instance, status, category, message):
    print("LOG", instance.decode(), status, message.decode().replace("\\n", " "), flush=True)


cb = fmi2CallbackFunctions()
cb.logger = fmi2CallbackLoggerTYPE(logger)
cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
addLoggerProxy(ctypes.byref(cb))


def slave(name, logging_on=True):
    s = FMU2Slave(guid=md.guid, unzipDirectory=unzip, modelIdentifier=md.coSimulation.modelIdentifier,
                  instanceName=name)
    s.instantiate(callbacks=cb, loggingOn=logging_on)
    s.setupExperiment(startTime=0.0)
    s.enterInitializationMode()
    return s


bad = slave("bad", logging_on=False)  # pythonfmu alone would then not even log the error
bad.setInteger([vr["horizon_steps"]], [1])
try:
    bad.exitInitializationMode()
    print("RESULT ok")
except FMICallException as e:
    print("RESULT", e.status, flush=True)
for what, call in (("reset", bad.reset), ("doStep", lambda: bad.doStep(0.0, 0.1))):
    try:
        call()
        print("AFTER", what, "ok", flush=True)
    except FMICallException as e:
        print("AFTER", what, e.status, flush=True)
bad.freeInstance()
print("FREED", flush=True)

good = slave("good")
good.setReal([vr["v_b_x"], vr["p_n_z"]], [75.0, -1000.0])
good.exitInitializationMode()
for k in range(5):
    good.doStep(currentCommunicationPoint=0.1 * k, communicationStepSize=0.1)
f_z = good.getReal([vr["F_b_z"]])[0]
print("GOOD", good.getInteger([vr["status"]])[0], f_z, math.isfinite(f_z), flush=True)
good.terminate()
good.freeInstance()
print("DONE", flush=True)
"""


def test_bad_parameter_gives_fmi2error_in_fmpy_and_the_instance_can_be_freed(fmus: dict[str, Path]) -> None:
    # Through fmpy's FMU2Slave directly, in a subprocess: before the proxy handled it,
    # fmi2FreeInstance after the failed initialisation could crash the process.
    fmu = fmus["controller"]
    _native_or_skip(fmu)
    r = subprocess.run([sys.executable, "-c", FMPY_FAILED_INIT, str(fmu)], capture_output=True, text=True, timeout=180)
    report = f"exit {r.returncode}\n--- stdout\n{r.stdout}\n--- stderr\n{r.stderr}"
    assert r.returncode == 0, report
    lines = r.stdout.splitlines()
    assert "RESULT 3" in lines, report
    assert any(
        line.startswith("LOG bad 3 ") and "horizon_steps = 1" in line and "[2, 200]" in line for line in lines
    ), report
    assert not [line for line in lines if line.startswith("LOG bad 4 ")], report
    assert "AFTER reset 3" in lines and "AFTER doStep 3" in lines, report
    assert "FREED" in lines and lines[-1] == "DONE", report
    good = next(line.split() for line in lines if line.startswith("GOOD "))
    assert good[1] in ("0", "1") and good[3] == "True", report


def test_fmu_records_its_python_and_requirements(fmus: dict[str, Path]) -> None:
    for key, fmu in fmus.items():
        name = build.SPECS[key].model_name
        with zipfile.ZipFile(fmu) as z:
            names = set(z.namelist())
            req = z.read(build.REQUIREMENTS).decode().split()
            env = json.loads(z.read(build.PYTHON_ENV))
        assert req == list(build.RUNTIME_REQUIREMENTS)
        assert env["python"]["executable"] == sys.executable
        assert env["python"]["version"] == platform.python_version()
        assert env["site_packages"] and all(Path(d).is_dir() for d in env["site_packages"])
        assert all(env["packages"][n] for n in ("numpy", "scipy", "osqp"))
        assert f"binaries/{build.LINUX_PLATFORM}/{name}.so" in names
        if build.read_build_info(fmu)["native_host"]["status"] == "proxy":
            assert f"binaries/{build.LINUX_PLATFORM}/{name}.pythonfmu.so" in names


def test_build_without_a_c_compiler_warns_and_still_works_in_fmpy(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.setattr(build.native_steps, "find_c_compiler", lambda: None)
    with pytest.warns(build.NativeHostWarning, match="native-host step skipped: .*no C compiler"):
        fmu = build.build_fmus(tmp_path, which=("plant",))["plant"]
    native = build.read_build_info(fmu)["native_host"]
    assert native["status"] == "skipped" and "no C compiler" in native["reason"]
    assert not build.fmu_is_stale(fmu)  # still no compiler: nothing to gain from a rebuild
    with zipfile.ZipFile(fmu) as z:
        assert not [n for n in z.namelist() if n.endswith(".pythonfmu.so")]
        assert build.PYTHON_ENV in z.namelist() and build.REQUIREMENTS in z.namelist()
    res = fmpy.simulate_fmu(
        str(fmu), stop_time=1.0, step_size=0.1, start_values={"v_b_x_0": 75.0, "p_n_z_0": -1000.0}, output=["p_n_x"]
    )
    assert 70.0 < res["p_n_x"][-1] <= 75.0 + 1e-9
    with pytest.raises(build.BuildError, match="native-host step is required but not possible: no C compiler"):
        build.build_fmus(tmp_path / "strict", which=("plant",), native_host="require")
    assert not (tmp_path / "strict").exists()
    with warnings.catch_warnings():
        warnings.simplefilter("error", build.NativeHostWarning)
        off = build.build_fmus(tmp_path / "off", which=("plant",), native_host="off")["plant"]
    assert build.read_build_info(off)["native_host"]["status"] == "skipped"
    with pytest.raises(build.BuildError, match="native_host = 'sometimes'"):
        build.build_fmus(tmp_path, which=("plant",), native_host="sometimes")
    monkeypatch.undo()  # a compiler again (if this machine has one): now a rebuild adds the proxy
    assert build.fmu_is_stale(fmu) == (build.find_c_compiler() is not None)
    assert not build.fmu_is_stale(off)  # turned off on purpose: not stale


def test_controller_build_without_a_c_compiler_leaves_the_kernels_out_with_a_warning(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.setattr(build.native_steps, "find_c_compiler", lambda: None)
    with pytest.warns(build.KernelsWarning, match="kernels step skipped: no C compiler.*numpy"):
        with pytest.warns(build.NativeHostWarning):
            fmu = build.build_fmus(tmp_path, which=("controller",))["controller"]
    info = build.read_build_info(fmu)["kernels"]
    assert info["status"] == "skipped" and "no C compiler" in info["reason"]
    with zipfile.ZipFile(fmu) as z:
        assert not [n for n in z.namelist() if "uavmpc_kernels" in n]
    with pytest.raises(build.BuildError, match="kernels are required but not compiled: no C compiler"):
        build.build_fmus(tmp_path / "strict", which=("controller",), native_host="off", kernels="require")
    with pytest.raises(build.BuildError, match="kernels = 'maybe'"):
        build.build_fmus(tmp_path, which=("controller",), kernels="maybe")
    assert build.main(["--out", str(tmp_path / "cli"), "--only", "controller", "--kernels", "off"]) == 0
    assert build.read_build_info(tmp_path / "cli" / fmu.name)["kernels"]["reason"] == "disabled (kernels='off')"


def _python_installation_dirs() -> list[str]:
    """The folders of this interpreter's installation and virtual environment (to hide)."""
    import sysconfig

    dirs = {sys.prefix}
    if sys.base_prefix in ("/", "/usr", "/usr/local"):  # a system Python: its library folder, not all of /usr
        dirs.add(sysconfig.get_paths()["stdlib"])
    else:
        dirs.add(sys.base_prefix)
    return sorted(dirs)


def test_native_fmus_run_in_a_c_host_with_python_hidden(
    native_fmus: dict[str, Path], host: Path, tmp_path: Path
) -> None:
    """The native FMUs, copied to a fresh folder, step in the C host (empty environment) inside a mount
    namespace where this interpreter's installation and its virtual environment are empty tmpfs mounts
    (``unshare -m``): the same outputs as outside it. Skipped where the machine does not allow the namespace."""
    if shutil.which("unshare") is None or shutil.which("mount") is None:
        pytest.skip("no unshare or mount on this machine")
    probe = subprocess.run(["unshare", "-m", "true"], capture_output=True, text=True)
    if probe.returncode != 0:
        pytest.skip(f"unshare -m is not permitted here: {probe.stderr.strip()}")
    fresh = tmp_path / "fresh"
    fresh.mkdir()
    copies = {k: Path(shutil.copy(native_fmus[k], fresh / native_fmus[k].name)) for k in ("controller", "plant")}
    c_args, cvr, _ = _fmu_args(copies["controller"], fresh / "ctrl")
    p_args, pvr, _ = _fmu_args(copies["plant"], fresh / "plant")
    c_args += [f"r{cvr['v_b_x']}=75", f"r{cvr['p_n_z']}=-1000", f"i{cvr['status']}"]
    c_args += [f"y{cvr[n]}" for n in INPUT_NAMES]
    p_args += [f"r{pvr['v_b_x_0']}=75", f"r{pvr['p_n_z_0']}=-1000", f"y{pvr['p_n_x']}", f"y{pvr['airspeed']}"]
    args = [str(host), str(STEPS), str(DT), *c_args, *p_args]
    outside = _run(host, c_args + p_args, fresh)
    hidden = _python_installation_dirs()
    mounts = " && ".join(f"mount -t tmpfs none {shlex.quote(d)}" for d in hidden)
    # Inside, this interpreter and its standard library (os.py) must be gone.
    gone = " && ".join(f"[ ! -e {shlex.quote(p)} ]" for p in (sys.executable, os.__file__))
    script = f"{mounts} && {gone} && exec env -i {' '.join(shlex.quote(a) for a in args)}"
    r = subprocess.run(
        ["unshare", "-m", "/bin/sh", "-c", script], cwd=fresh, capture_output=True, text=True, timeout=180
    )
    report = f"exit {r.returncode}\n--- stdout\n{r.stdout}\n--- stderr\n{r.stderr}"
    assert r.returncode == 0, report
    assert f"STEPPED {STEPS}" in r.stdout and r.stdout.rstrip().endswith("DONE"), report
    inside = {}
    for line in r.stdout.splitlines():
        if line.startswith("OUT "):
            _, i, kind, vr, value = line.split()
            inside[(int(i), kind, int(vr))] = float(value)
    assert inside == outside  # bit for bit: nothing of Python was used
    assert inside[(0, "i", cvr["status"])] in (0, 1)
    assert 100.0 < inside[(1, "y", pvr["p_n_x"])] and 40.0 < inside[(1, "y", pvr["airspeed"])] <= 75.0 + 1e-9
