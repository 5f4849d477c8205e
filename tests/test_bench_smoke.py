"""Smoke test of the benchmark entry point (``benchmarks/run.py --quick``): it must keep running.

No timing is asserted: the benchmark reports numbers, it does not judge them in CI. The
IPOPT peer needs the ``bench`` extra (casadi); without it that part is skipped.
"""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
RUN = ROOT / "benchmarks" / "run.py"
HAS_CASADI = importlib.util.find_spec("casadi") is not None


def _has_cc() -> bool:
    from fmu_src.mpc.kernels import find_c_compiler

    return find_c_compiler() is not None


def _run(tmp_path: Path, fmus: dict[str, Path], *extra: str) -> dict:
    out = tmp_path / "bench"
    cmd = [sys.executable, str(RUN), "--quick", "--out", str(out), "--dist", str(fmus["controller"].parent), *extra]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "| library call |" in proc.stdout and "packages:" in proc.stdout
    for name in ("results.json", "tables.md", "benchmarks.png", "profile_controller_step.txt"):
        assert (out / name).is_file(), name
    return json.loads((out / "results.json").read_text())


def test_quick_benchmark_without_peer(tmp_path, fmus):
    r = _run(tmp_path, fmus, "--no-peer")
    lib = r["library"]
    assert lib["step_ms"]["n"] > 0 and lib["step_ms"]["p50"] > 0
    parts = sum(lib[k]["p50"] for k in ("model_ms", "update_ms", "solve_ms"))
    assert parts < lib["step_ms"]["p99"] * 3  # the breakdown is of the same order as the step
    assert r["fmu"]["doStep_ms"]["n"] > 0
    assert [h["N"] for h in r["scaling"]["horizon"]] == [10, 20]
    assert [s["scenario"] for s in r["rtf"]["scenarios"]] == ["default", "coop_2", "coop_4"]
    assert [s["uavs"] for s in r["rtf"]["scenarios"]] == [1, 2, 4]
    assert r["environment"]["packages"]["osqp"]
    assert "peer" not in r
    if _has_cc():  # the native rows: its doStep on B1 and its real-time factors
        nat = r["native"]
        assert nat["doStep_ms"]["n"] > 0 and nat["failures"] == 0 and nat["fmu"].endswith("native/UavMpcController.fmu")
        assert nat["doStep_ms"]["p50"] >= nat["inner_step_ms"]["p50"] > nat["solve_ms"]["p50"] > 0
        assert r["native_rtf"]["backend"] == "native"
        assert [s["scenario"] for s in r["native_rtf"]["scenarios"]] == ["default", "coop_2", "coop_4"]


@pytest.mark.skipif(not HAS_CASADI, reason="casadi is not installed (the bench extra): the IPOPT peer is skipped")
def test_quick_benchmark_peer(tmp_path, fmus):
    r = _run(tmp_path, fmus, "--no-fmu", "--no-rtf", "--no-scaling", "--tune-peer")
    peer = r["peer"]
    assert peer["model_check_max_rel_error"] < 1e-9  # the NLP's model is the plant's
    assert peer["replay"]["samples"] > 0 and peer["replay"]["step_ms"]["p50"] > 0
    assert "pair_ratio_step" in peer["replay"]
    if _has_cc():  # the peer against the native FMU, sample by sample
        assert peer["native_pairs"]["pairs"] == peer["replay"]["samples"] - 1
        assert peer["native_pairs"]["step"]["p50"] > 0 and peer["native_pairs"]["solver"]["p50"] > 0
    assert peer["closed_loop"]["quality"]["mean_speed"] > 70.0
    assert len(r["tuning"]) > 3


def test_b1_is_a_real_conflict():
    """B1 fills every slot, and its three conflicts lie on the unavoided straight path."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        import b1
    finally:
        sys.path.pop(0)
    from fmu_src.fmi.variables import MAX_OBSTACLES

    scn = b1.scenario()
    assert len(scn.objects) == MAX_OBSTACLES and b1.DURATION >= 60.0
    t = np.arange(0.0, b1.DURATION, b1.PERIOD)
    straight = np.column_stack([75.0 * t, np.zeros_like(t), np.full_like(t, -1000.0)])
    sep = b1.separations(t, straight)
    names = [o["name"] for o in b1.OBJECTS]
    for c in b1.CONFLICTS:
        assert sep[:, names.index(c)].min() < b1.SAFETY_DISTANCE, c
    slots = b1.slots(0.0, straight[0])
    assert np.all(slots[:, 0] == 1.0)
    assert np.all(b1.slots(0.0, straight[0], 2)[2:, 0] == 0.0)
