"""Two controller FMUs on B1, pair by pair: which one is faster, robustly on a loaded machine.

Both FMUs (for example the native build of two commits, or a native and a pythonfmu one) are
instantiated in one process and given the same inputs at every sample of B1 (:mod:`benchmarks.b1`,
the Python plant flown by the first FMU's commands); their ``fmi2DoStep`` calls alternate in order
from sample to sample and are timed from the host. Other load on the machine slows both calls of a
pair alike, so the median of the per-sample ratio is a steadier figure than two medians taken in
separate runs. Also prints the largest difference of the two FMUs' commands (0 for the same code).

Usage::

    python benchmarks/paired_fmus.py A.fmu B.fmu [--duration 90] [--repeats 3]
"""

from __future__ import annotations

import argparse
import math
import sys
import time
import zipfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import b1  # noqa: E402
import run as bench  # noqa: E402  (benchmarks/run.py: B1's closed loop)

from fmu_src.fmi.variables import CONTROLLER_VARIABLES  # noqa: E402
from orchestrator.master import OBSTACLE_INPUTS, FmuComponent, MasterError  # noqa: E402
from plant.state import INPUT_NAMES, STATE_NAMES  # noqa: E402


def paired_run(fmu_a: Path, fmu_b: Path, duration: float) -> tuple[np.ndarray, np.ndarray, float]:
    """B1 through both FMUs: the doStep times of A and B (s, one per sample after the first) and the largest
    absolute command difference (N, N m)."""
    comps = [FmuComponent(f, f"paired_{i}", b1.controller_parameters(), CONTROLLER_VARIABLES) for i, f in
             enumerate((fmu_a, fmu_b))]  # fmt: skip
    names = list(STATE_NAMES) + list(OBSTACLE_INPUTS)
    i_u = [comps[0].outputs.index(n) for n in INPUT_NAMES]
    times: list[list[float]] = [[], []]
    diff = [0.0]

    def sample(t, x, slots):  # noqa: ANN001, ANN202
        values = np.concatenate([x, slots.ravel()])
        for c in comps:
            c.set_inputs(names, values, t)
        k = int(round(t / b1.PERIOD))
        for i in (0, 1) if k % 2 == 0 else (1, 0):
            t0 = time.perf_counter()
            comps[i].do_step(t, b1.PERIOD)
            times[i].append(time.perf_counter() - t0)
        u = [c.get_outputs(t + b1.PERIOD)[i_u] for c in comps]
        diff[0] = max(diff[0], float(np.max(np.abs(u[0] - u[1]))))
        return u[0], ()

    try:
        bench._fly_b1(duration, sample)
    finally:
        for c in comps:
            c.close()
    return np.array(times[0][1:]), np.array(times[1][1:]), diff[0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("fmu_a", type=Path, help="the reference controller FMU")
    ap.add_argument("fmu_b", type=Path, help="the controller FMU compared with it")
    ap.add_argument("--duration", type=float, default=b1.DURATION, help="simulated seconds (default %(default)s)")
    ap.add_argument("--repeats", type=int, default=3, help="runs (default %(default)s)")
    args = ap.parse_args()
    if not (math.isfinite(args.duration) and 1.0 <= args.duration <= 3600.0):
        ap.error(f"--duration {args.duration}: must be 1 to 3600 s")
    if not 1 <= args.repeats <= 100:
        ap.error(f"--repeats {args.repeats}: must be 1 to 100")
    for f in (args.fmu_a, args.fmu_b):
        if not zipfile.is_zipfile(f):
            ap.error(f"{f}: not an FMU (no such file, or not a zip archive)")
    print("| run | A doStep p50 [ms] | B doStep p50 [ms] | median of B / A per sample | largest command difference |")
    print("|---|---|---|---|---|")
    ratios = []
    for r in range(args.repeats):
        try:
            ta, tb, diff = paired_run(args.fmu_a, args.fmu_b, args.duration)
        except (MasterError, OSError, ValueError) as e:  # an FMU that is not a controller FMU of this project
            ap.error(f"{args.fmu_a} / {args.fmu_b}: {e}")
        ratios.append(tb / ta)
        print(
            f"| {r + 1} | {np.median(ta) * 1e3:.3f} | {np.median(tb) * 1e3:.3f} | {np.median(tb / ta):.3f} "
            f"| {diff:.2e} |"
        )
    print(f"\nall runs: median of B / A {np.median(np.concatenate(ratios)):.3f} over {sum(map(len, ratios))} samples")


if __name__ == "__main__":
    main()
