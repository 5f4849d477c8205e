"""What the remain-well-clear layer costs per controller step, on benchmark B1.

B1's closed loop (``benchmarks/run.py``: 8 slots, moving intruders, one head-on) with the
library controller, flown with the layer on (``daa_enabled = 1``, the default) and off,
interleaved ``--repeats`` times. Prints a markdown table: the controller step (median and p99,
all samples), the layer's own time per step (:meth:`fmu_src.mpc.daa.DaaStage.step`, timed
around the call, median and p99 over the samples with traffic in the slots), the samples in
conflict, and the ratio of the step medians. The two runs fly different trajectories (the
layer resolves the head-on a minute earlier), so the step ratio is what the layer costs in
B1's closed loop, and the layer's own time is what it costs where it runs.

Usage::

    python benchmarks/daa_cost.py [--duration 90] [--repeats 3]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import run as bench  # noqa: E402  (benchmarks/run.py: B1's closed loop)

from fmu_src.mpc import daa as daa_mod  # noqa: E402


def _timed_loop(duration: float, enabled: int) -> tuple[np.ndarray, np.ndarray, int]:
    """B1 with the layer ``enabled``: the step times (s), the layer's times (s) and the samples in conflict."""
    layer: list[float] = []
    conflicts = [0]
    original = daa_mod.DaaStage.step

    def step(self, *args, **kwargs):
        t0 = time.perf_counter()
        out = original(self, *args, **kwargs)
        layer.append(time.perf_counter() - t0)
        conflicts[0] += bool(out.conflict)
        return out

    daa_mod.DaaStage.step = step
    try:
        trace = bench.library_closed_loop(duration, daa_enabled=enabled)
    finally:
        daa_mod.DaaStage.step = original
    return trace.step, np.array(layer), conflicts[0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=90.0, help="simulated seconds per run")
    ap.add_argument("--repeats", type=int, default=3, help="interleaved runs per setting")
    args = ap.parse_args()
    steps: dict[int, list] = {1: [], 0: []}
    layer: dict[int, list] = {1: [], 0: []}
    conflicts = {1: 0, 0: 0}
    for r in range(args.repeats):
        for enabled in (1, 0):
            s, lay, c = _timed_loop(args.duration, enabled)
            steps[enabled].append(s)
            layer[enabled].append(lay)
            conflicts[enabled] += c
            print(f"run {r + 1}/{args.repeats}, layer {'on' if enabled else 'off'}: done", file=sys.stderr)
    print("| B1, library | step p50 [ms] | step p99 [ms] | layer p50 [ms] | layer p99 [ms] | samples in conflict |")
    print("|---|---|---|---|---|---|")
    med = {}
    for enabled in (1, 0):
        st = np.concatenate(steps[enabled]) * 1e3
        lay = np.concatenate(layer[enabled]) * 1e3
        med[enabled] = float(np.median(st))
        lay_cells = f"{np.median(lay):.3f} | {np.percentile(lay, 99):.3f}" if enabled else "- | -"
        print(
            f"| well clear {'on' if enabled else 'off'} | {med[enabled]:.2f} | {np.percentile(st, 99):.2f} "
            f"| {lay_cells} | {conflicts[enabled] // args.repeats} |"
        )
    print(f"\nstep median ratio on / off: {med[1] / med[0]:.2f}")


if __name__ == "__main__":
    main()
