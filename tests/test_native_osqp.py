"""OSQP code generation for the native controller (a spike, issue 15): the controller's real QP, solved in C.

The installed ``osqp`` (1.x) generates standalone C for a set-up solver
(``OSQP.codegen(folder, parameters="matrices", ...)``, offline: the sources ship inside the
package). This test sets up the controller's own QP (``fmu_src/mpc/qp.py`` with its default
settings: N = 30, 8 keep-out rows per node, 600 variables, 1020 rows), records the values the
controller writes in a closed loop against a head-on intruder, generates the C solver from the
first recorded sample, compiles it with a small C program that applies the next samples'
updates (``osqp_update_data_vec``, ``osqp_update_data_mat``, ``osqp_update_rho``,
``osqp_warm_start``, ``osqp_solve``), and compares with the Python OSQP on the same sequence. It
also checks that the generated solver keeps the controller's settings, and that it needs
nothing but libc and libm. Findings: docs/native_build.md.
"""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import numpy as np
import osqp
import pytest

from fmu_src.export import find_c_compiler
from fmu_src.fmi.config import build_controller
from fmu_src.mpc.qp import OSQP_SETTINGS
from fmu_src.mpc.slots import MAX_OBSTACLES
from plant.integrators import plant_from_parameters

#: Samples recorded; the C solver is generated from the first of the last three.
SAMPLES = 24

MAIN_C = r"""
#include <stdio.h>
#include <stdlib.h>

#include "osqp.h"
#include "workspace.h"

/* data.bin: int32 n, m, nnzA, count; then per sample q[n], l[m], u[m], Ax[nnzA], rho, x0[n], y0[m] (doubles).
 * out.bin: per sample x[n], y[m]; stdout: status, iterations and the settings. */
static double *read_doubles(FILE *f, size_t k)
{
    double *p = malloc(k * sizeof *p);
    if (p == NULL || fread(p, sizeof *p, k, f) != k) exit(4);
    return p;
}

int main(void)
{
    FILE *f = fopen("data.bin", "rb"), *o = fopen("out.bin", "wb");
    int hdr[4];
    if (f == NULL || o == NULL || fread(hdr, sizeof(int), 4, f) != 4) return 3;
    int n = hdr[0], m = hdr[1], nnz = hdr[2], count = hdr[3];
    OSQPInt dn, dm;
    osqp_get_dimensions(&solver, &dm, &dn);
    if (dn != n || dm != m) return 5;
    const OSQPSettings *s = solver.settings;
    printf("SETTINGS eps_abs=%.17g eps_rel=%.17g max_iter=%d adaptive_rho=%d adaptive_rho_interval=%d "
           "scaling=%d polishing=%d warm_starting=%d check_termination=%d rho=%.17g\n",
           s->eps_abs, s->eps_rel, (int)s->max_iter, (int)s->adaptive_rho, (int)s->adaptive_rho_interval,
           (int)s->scaling, (int)s->polishing, (int)s->warm_starting, (int)s->check_termination, s->rho);
    for (int k = 0; k < count; ++k) {
        double *q = read_doubles(f, n), *l = read_doubles(f, m), *u = read_doubles(f, m);
        double *Ax = read_doubles(f, nnz), *rho = read_doubles(f, 1);
        double *x0 = read_doubles(f, n), *y0 = read_doubles(f, m);
        int e1 = (int)osqp_update_data_vec(&solver, q, l, u);
        int e2 = (int)osqp_update_data_mat(&solver, OSQP_NULL, OSQP_NULL, 0, Ax, OSQP_NULL, nnz);
        int e3 = (int)osqp_update_rho(&solver, rho[0]);
        int e4 = (int)osqp_warm_start(&solver, x0, y0);
        int e5 = (int)osqp_solve(&solver);
        printf("SAMPLE %d codes=%d,%d,%d,%d,%d status=%d iter=%d rho_estimate=%.17g\n", k, e1, e2, e3, e4, e5,
               (int)solver.info->status_val, (int)solver.info->iter, solver.info->rho_estimate);
        fwrite(solver.solution->x, sizeof(double), (size_t)n, o);
        fwrite(solver.solution->y, sizeof(double), (size_t)m, o);
        free(q), free(l), free(u), free(Ax), free(rho), free(x0), free(y0);
    }
    fclose(o);
    printf("DONE\n");
    return 0;
}
"""


@pytest.fixture(scope="module")
def recorded() -> dict:
    """The controller's QP at setup (scaled P, A, settings) and the scaled values of each sample."""
    setup: dict = {}
    original = osqp.OSQP.setup

    def spy(self, P, q, A, lower, upper, **settings):  # noqa: ANN001, ANN202 - osqp's own signature
        setup.update(P=P.copy(), A=A.copy(), settings=dict(settings))
        return original(self, P, q, A, lower, upper, **settings)

    osqp.OSQP.setup = spy
    try:
        ctrl = build_controller({"daa_enabled": 0})  # the keep-out rows in the recorded QPs
    finally:
        osqp.OSQP.setup = original
    qp, samples = ctrl.qp, []
    update, warm = qp._update_solver, qp.solver.warm_start

    def record_update(q, lower, upper, Ax):  # noqa: ANN001, ANN202
        samples.append({"q": q.copy(), "l": lower.copy(), "u": upper.copy(), "Ax": Ax.copy(), "rho": qp.rho})
        return update(q, lower, upper, Ax)

    def record_warm(x=None, y=None):  # noqa: ANN001, ANN202
        samples[-1].update(x0=np.array(x), y0=np.array(y))
        return warm(x=x, y=y)

    qp._update_solver, qp.solver.warm_start = record_update, record_warm
    plant = plant_from_parameters({"v_b_x_0": 75.0, "p_n_z_0": -1000.0})
    slots = np.zeros((MAX_OBSTACLES, 9))
    slots[0] = [1, 0, 2500.0, 30.0, -1000.0, -75.0, 0.0, 0.0, 0.0]  # head-on intruder, 30 m to the right
    for k in range(SAMPLES):
        res = ctrl.step(0.1 * k, plant.x, slots)
        plant.step(res.u, 0.1)
        slots[0, 2] -= 75.0 * 0.1
    assert res.status == 0 and res.avoidance_active  # the keep-out rows shape the plan
    return {"setup": setup, "samples": samples[-3:], "n_z": qp.n_z, "n_c": qp.n_c}


def _solver_at(rec: dict, sample: dict) -> osqp.OSQP:
    """A fresh OSQP with the controller's scaled problem and the values of ``sample``."""
    A = rec["setup"]["A"].copy()
    A.data[:] = sample["Ax"]
    s = osqp.OSQP()
    s.setup(rec["setup"]["P"], sample["q"], A, sample["l"], sample["u"], **rec["setup"]["settings"])
    s.update_settings(rho=sample["rho"])
    return s


@pytest.fixture(scope="module")
def generated(recorded: dict, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """The generated solver (from the first sample) and the test program, compiled and run once."""
    cc = find_c_compiler()
    if cc is None:
        pytest.skip("no C compiler (cc, gcc or clang on PATH, or $CC)")
    d = tmp_path_factory.mktemp("osqp_codegen")
    gen = d / "gen"
    _solver_at(recorded, recorded["samples"][0]).codegen(
        str(gen), parameters="matrices", force_rewrite=True, compile=False, extension_name=None
    )
    (gen / "main.c").write_text(MAIN_C, encoding="utf-8")
    n, m, nnz = recorded["n_z"], recorded["n_c"], recorded["setup"]["A"].nnz
    later = recorded["samples"][1:]
    with open(gen / "data.bin", "wb") as f:
        np.array([n, m, nnz, len(later)], "<i4").tofile(f)
        for s in later:
            for key in ("q", "l", "u", "Ax"):
                np.asarray(s[key], "<f8").tofile(f)
            np.array([s["rho"]], "<f8").tofile(f)
            np.asarray(s["x0"], "<f8").tofile(f)
            np.asarray(s["y0"], "<f8").tofile(f)
    sources = ["main.c", "workspace.c", *sorted(f"src/{p.name}" for p in (gen / "src").glob("*.c"))]
    cmd = [*cc, "-std=c99", "-O1", "-Iinc/public", "-Iinc/private", "-I.", "-o", "qp", *sources, "-lm"]
    r = subprocess.run(cmd, cwd=gen, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    r = subprocess.run([str(gen / "qp")], cwd=gen, env={}, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.rstrip().endswith("DONE"), f"{r.returncode}\n{r.stdout}\n{r.stderr}"
    return gen, r.stdout


def test_generated_solver_updates_values_and_solves_like_python_osqp(recorded: dict, generated) -> None:
    gen, stdout = generated
    n, m = recorded["n_z"], recorded["n_c"]
    out = np.fromfile(gen / "out.bin", "<f8").reshape(-1, n + m)
    lines = [line for line in stdout.splitlines() if line.startswith("SAMPLE ")]
    ref = _solver_at(recorded, recorded["samples"][0])
    for k, sample in enumerate(recorded["samples"][1:]):
        A = recorded["setup"]["A"]
        ref.update(q=sample["q"], l=sample["l"], u=sample["u"], Ax=sample["Ax"])
        ref.update_settings(rho=sample["rho"])
        ref.warm_start(x=sample["x0"], y=sample["y0"])
        res = ref.solve(raise_error=False)
        info = dict(re.findall(r"(\w+)=(\S+)", lines[k]))
        assert info["codes"] == "0,0,0,0,0", lines[k]
        assert int(info["status"]) == int(res.info.status_val) == 1, lines[k]
        assert int(info["iter"]) == int(res.info.iter), lines[k]
        x, y = out[k, :n], out[k, n:]
        assert np.max(np.abs(x - res.x)) <= 1e-9 * max(1.0, np.max(np.abs(res.x)))
        assert np.max(np.abs(y - res.y)) <= 1e-9 * max(1.0, np.max(np.abs(res.y)))
        assert A.nnz == sample["Ax"].size


def test_generated_solver_keeps_the_controllers_settings(recorded: dict, generated) -> None:
    _, stdout = generated
    line = next(line for line in stdout.splitlines() if line.startswith("SETTINGS "))
    got = {k: float(v) for k, v in re.findall(r"(\w+)=(\S+)", line)}
    for key in ("eps_abs", "eps_rel", "max_iter", "adaptive_rho_interval", "scaling", "check_termination"):
        assert got[key] == float(OSQP_SETTINGS[key]), key
    for key in ("adaptive_rho", "polishing", "warm_starting"):
        assert got[key] == float(bool(OSQP_SETTINGS[key])), key
    assert got["scaling"] == 0  # the fixed equilibration stays the controller's own (done before OSQP)
    assert got["rho"] == recorded["samples"][0]["rho"]


def test_generated_solver_needs_only_libc_and_libm(generated) -> None:
    gen, _ = generated
    r = subprocess.run(["readelf", "-d", str(gen / "qp")], capture_output=True, text=True)
    if r.returncode != 0 and "No such file" in r.stderr:
        pytest.skip("readelf (binutils) is not installed")
    needed = set(re.findall(r"\(NEEDED\)\s+Shared library: \[([^\]]+)\]", r.stdout))
    assert needed and needed <= {"libc.so.6", "libm.so.6"}, needed
    text = (gen / "workspace.c").read_text(encoding="utf-8")
    assert re.search(r"^OSQPSolver solver = \{", text, re.M)  # one global solver: see docs/native_build.md
