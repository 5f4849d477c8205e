"""The encounter suite through both native FMUs against the pythonfmu FMUs: the numbers of issue 15.

Runs every shipped encounter scenario with the pythonfmu pair and with the native pair (both
built with ``--backend both`` into ``--dist``), with avoidance on, and with ``--no-avoid`` the
native pair alone; prints per scenario the suite verdicts, the minimum separations of both
builds and their difference, and the largest distance between the two builds' trajectories.
The goal: 15/15 pass natively, every minimum separation within 0.5 m of the pythonfmu run,
and every scenario still a conflict without avoidance.

Usage: ``python benchmarks/native_suite.py [--dist dist] [--only NAME ...] [--out results]``.
A script, not a test: the suite takes minutes.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from fmu_src.export import build_fmus
from fmu_src.export.native_build import NATIVE_SUBDIR, build_native_fmus
from fmu_src.export.sources import fmu_is_stale
from orchestrator.master import MasterError, run
from orchestrator.metrics import run_metrics, suite_row
from orchestrator.scenario import load_scenario, shipped_scenarios

#: The stated goal: minimum separations within this of the pythonfmu run, m.
SEPARATION_TOLERANCE = 0.5


def _fmus(dist: Path) -> tuple[dict[str, Path], dict[str, Path]]:
    """The pythonfmu and the native FMUs in ``dist`` and ``dist/native``, built where missing or stale."""
    py = {k: dist / f"{m}.fmu" for k, m in (("controller", "UavMpcController"), ("plant", "UavPlant"))}
    nat = {k: dist / NATIVE_SUBDIR / p.name for k, p in py.items()}
    stale = [k for k, p in py.items() if fmu_is_stale(p)]
    if stale:
        build_fmus(dist, stale)
    stale = [k for k, p in nat.items() if fmu_is_stale(p)]
    if stale:
        build_native_fmus(dist / NATIVE_SUBDIR, stale)
    return py, nat


def _positions(result) -> list[np.ndarray]:  # noqa: ANN001 - orchestrator.master.RunResult
    return [np.stack([a.signal(f"p_n_{c}") for c in "xyz"], axis=1) for a in result.aircraft]


def _run(path: Path, fmus: dict[str, Path], avoid: bool):  # noqa: ANN202 - (RunResult or None, row)
    sc = load_scenario(path)
    sc.set_avoidance(avoid)
    t0 = time.perf_counter()
    try:
        res = run(sc, fmus["controller"], fmus["plant"], progress=False)
    except MasterError as exc:
        return None, {"error": str(exc), "pass": False}, time.perf_counter() - t0
    return res, suite_row(run_metrics(res), avoid), time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dist", type=Path, default=Path("dist"), help="FMU folder (default: %(default)s)")
    p.add_argument("--only", nargs="*", default=None, help="scenario names (default: every encounter scenario)")
    p.add_argument("--out", type=Path, default=Path("results"), help="folder of the JSON (default: %(default)s)")
    args = p.parse_args(argv)
    py, nat = _fmus(args.dist)
    scenarios = [
        (n, path)
        for n, path in sorted(shipped_scenarios().items())
        if (not args.only or n in args.only) and load_scenario(path).is_encounter
    ]
    rows = []
    for name, path in scenarios:
        r_py, row_py, t_py = _run(path, py, True)
        r_nat, row_nat, t_nat = _run(path, nat, True)
        _, row_off, _ = _run(path, nat, False)
        gap = None
        if r_py is not None and r_nat is not None:
            gap = max(float(np.max(np.linalg.norm(a - b, axis=1))) for a, b in zip(_positions(r_py), _positions(r_nat)))
        sep_py, sep_nat = row_py.get("min_separation"), row_nat.get("min_separation")
        diff = None if sep_py is None or sep_nat is None else abs(sep_nat - sep_py)
        row = {
            "scenario": name,
            "pass_python": row_py["pass"],
            "pass_native": row_nat["pass"],
            "conflict_without_avoidance_native": row_off["pass"],
            "min_separation_python": sep_py,
            "min_separation_native": sep_nat,
            "separation_difference": diff,
            "max_position_difference": gap,
            "wall_python": t_py,
            "wall_native": t_nat,
        }
        rows.append(row)
        print(
            f"{name:18s} pass py/native {row_py['pass']!s:5}/{row_nat['pass']!s:5}  no-avoid conflict "
            f"{row_off['pass']!s:5}  min sep {sep_py:9.3f} / {sep_nat:9.3f} m  |d| {diff:.3g} m  "
            f"max |dp| {gap:.3g} m  wall {t_py:5.1f} / {t_nat:5.1f} s",
            flush=True,
        )
    n = len(rows)
    ok = (
        all(r["pass_native"] for r in rows)
        and all(r["conflict_without_avoidance_native"] for r in rows)
        and all(
            r["separation_difference"] is not None and r["separation_difference"] <= SEPARATION_TOLERANCE for r in rows
        )
    )
    print(
        f"native: {sum(r['pass_native'] for r in rows)}/{n} pass, "
        f"{sum(r['conflict_without_avoidance_native'] for r in rows)}/{n} conflicts without avoidance, largest "
        f"separation difference {max((r['separation_difference'] or 0.0) for r in rows):.3g} m, largest position "
        f"difference {max((r['max_position_difference'] or 0.0) for r in rows):.3g} m"
    )
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "native_suite.json").write_text(json.dumps(rows, indent=2))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
