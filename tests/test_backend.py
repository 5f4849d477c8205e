"""The ``--backend`` of the commands: which build of the FMUs flies, and what ``auto`` means.

``auto`` (the default) is the native build where a C compiler is found, the pythonfmu build
otherwise, with one line that says so; the chosen build is recorded in the results, and a Monte
Carlo store never mixes the two.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from fmu_src.mpc.kernels import find_c_compiler
from orchestrator import cli
from orchestrator.commands.shared import BACKENDS, DEFAULT_BACKEND, ensure_fmus, resolve_backend

HAS_CC = find_c_compiler() is not None


def test_auto_is_native_with_a_compiler_and_python_without(monkeypatch, capsys) -> None:
    assert DEFAULT_BACKEND == "auto" and set(BACKENDS) == {"auto", "native", "python"}
    assert resolve_backend("python") == "python" and resolve_backend("native") == "native"
    assert capsys.readouterr().err == ""
    if HAS_CC:
        assert resolve_backend("auto") == "native"
    monkeypatch.setenv("PATH", "/nonexistent")
    monkeypatch.delenv("CC", raising=False)
    assert find_c_compiler() is None
    assert resolve_backend("auto") == "python"
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no C compiler" in err and "--backend python" in err
    assert resolve_backend("auto", quiet=True) == "python" and capsys.readouterr().err == ""
    with pytest.raises(ValueError, match="'fortran'.*auto, native, python"):
        resolve_backend("fortran")


@pytest.mark.skipif(not HAS_CC, reason="no C compiler: the native build cannot be made here")
def test_run_records_the_build_that_flew(fmus: dict[str, Path], tmp_path: Path, capsys) -> None:
    dist = fmus["controller"].parent
    paths = {b: ensure_fmus(dist, quiet=True, backend=b) for b in ("python", "native")}
    assert paths["python"]["controller"] == fmus["controller"]
    assert paths["native"]["controller"] == dist / "native" / "UavMpcController.fmu"
    sep, err = {}, {}
    for backend, quiet in (("auto", []), ("python", ["--quiet"])):
        out = tmp_path / backend
        argv = ["run", "head_on", "--stop-time", "20", "--dist", str(dist), "--out", str(out), "--no-plots"]
        assert cli.main([*argv, "--backend", backend, *quiet]) == 0
        m = json.loads((out / "head_on" / "metrics.json").read_text())
        assert m["backend"] == ("native" if backend == "auto" else "python")
        sep[backend] = m["pairs"][0]["min_separation"]
        err[backend] = capsys.readouterr().err
    assert "(gauss-seidel, plant: fmu, native FMUs)" in err["auto"]  # the run names the build it flies
    # --quiet: neither the build line nor progress (metrics.json records the build); a stale FMU's rebuild is said
    assert "co-simulating" not in err["python"] and " t = " not in err["python"], err["python"]
    # the two builds fly the same encounter (tests/test_native_controller.py holds them within 1e-8 m)
    assert abs(sep["auto"] - sep["python"]) < 1e-6, sep


@pytest.mark.skipif(not HAS_CC, reason="no C compiler: the native build cannot be made here")
def test_a_monte_carlo_store_is_resumed_by_the_build_that_began_it(fmus: dict[str, Path], tmp_path: Path, capsys):
    from orchestrator.montecarlo.batch import open_batch
    from orchestrator.montecarlo.model import DEFAULT_MODEL
    from orchestrator.montecarlo.store import StoreError

    with open_batch(tmp_path, 3, DEFAULT_MODEL, resume=False, backend="native") as store:
        assert store.meta()["backend"] == "native"
    with pytest.raises(
        StoreError, match="flown by the native FMUs, not --backend python; resume with --backend native"
    ):
        open_batch(tmp_path, 3, DEFAULT_MODEL, resume=True, backend="python")
    open_batch(tmp_path, 3, DEFAULT_MODEL, resume=True, backend="native").close()
    argv = ["montecarlo", "run", "--n", "1", "--seed", "3", "--out", str(tmp_path), "--resume", "--backend", "python"]
    assert cli.main([*argv, "--dist", str(fmus["controller"].parent)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "resume with --backend native" in err and "Traceback" not in err
