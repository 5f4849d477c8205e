"""The native controller FMU on B1: fmi2DoStep p50 and p99, and the step against OSQP's own solve.

Runs B1 (:mod:`benchmarks.b1`, all eight slots active, 90 s) through the fmpy master with the
native controller and plant (``--backend native``, built into ``--dist/native`` where missing or
stale), and times every ``fmi2DoStep`` of the controller from the host (fmpy's call included).
Also prints the controller's own outputs ``step_time`` (the sample, clock_gettime) and
``qp_solve_time`` (``osqp_solve`` alone): their ratio is the share of the sample outside the
solver. The update of OSQP's values (and its refactorisation) is inside ``step_time`` and not
separately visible through FMI.

Usage: ``python benchmarks/native.py [--dist dist] [--duration 90]``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import b1  # noqa: E402

from fmu_src.export.native_build import NATIVE_SUBDIR, build_native_fmus  # noqa: E402
from fmu_src.export.sources import fmu_is_stale  # noqa: E402
from fmu_src.fmi.variables import CONTROLLER_VARIABLES  # noqa: E402
from orchestrator.master import components, run  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dist", type=Path, default=Path("dist"), help="FMU folder (default: %(default)s)")
    p.add_argument("--duration", type=float, default=b1.DURATION, help="closed-loop length, s (default: %(default)s)")
    args = p.parse_args(argv)
    out = args.dist / NATIVE_SUBDIR
    fmus = {k: out / f"{m}.fmu" for k, m in (("controller", "UavMpcController"), ("plant", "UavPlant"))}
    stale = [k for k, f in fmus.items() if fmu_is_stale(f)]
    if stale:
        build_native_fmus(out, stale)
    cls = components.FmuComponent
    init, do_step = cls.__init__, cls.do_step
    wall: list[float] = []
    ctrl: list[object] = []

    def timed_init(self, fmu_path, instance_name, parameters, table):  # noqa: ANN001, ANN202
        init(self, fmu_path, instance_name, parameters, table)
        if table is CONTROLLER_VARIABLES:
            ctrl.append(self)

    def timed_step(self, t, h):  # noqa: ANN001, ANN202
        t0 = time.perf_counter()
        do_step(self, t, h)
        if ctrl and self is ctrl[0]:
            wall.append(time.perf_counter() - t0)

    cls.__init__, cls.do_step = timed_init, timed_step
    try:
        result = run(b1.scenario(duration=args.duration), fmus["controller"], fmus["plant"], progress=False)
    finally:
        cls.__init__, cls.do_step = init, do_step
    ac = result.aircraft[0]
    step = ac.signal("step_time")[1:]
    solve = ac.signal("qp_solve_time")[1:]
    w = np.asarray(wall) * 1e3
    print(f"B1, {len(w)} samples, native controller and plant (statuses {sorted(set(ac.signal('status')[1:]))})")
    print(f"  fmi2DoStep (host side)   p50 {np.percentile(w, 50):.3f} ms  p99 {np.percentile(w, 99):.3f} ms")
    print(
        f"  step_time (the sample)   p50 {np.percentile(step, 50) * 1e3:.3f} ms  "
        f"p99 {np.percentile(step, 99) * 1e3:.3f} ms"
    )
    print(
        f"  qp_solve_time (OSQP)     p50 {np.percentile(solve, 50) * 1e3:.3f} ms  "
        f"p99 {np.percentile(solve, 99) * 1e3:.3f} ms"
    )
    print(f"  step / OSQP solve        median of the ratio {np.median(step / solve):.2f}")
    print(f"  real-time factor of the run (master in Python) {result.real_time_factor:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
