"""The native controller FMU on B1: fmi2DoStep p50 and p99, and the step against OSQP's own solve.

Runs B1 (:mod:`benchmarks.b1`, all eight slots active, 90 s) through the fmpy master with the
native controller and plant (``--backend native``, built into ``--dist/native`` where missing or
stale), and times every ``fmi2DoStep`` of the controller from the host (fmpy's call included).
Also prints the controller's own outputs ``step_time`` (the sample, clock_gettime) and
``qp_solve_time`` (``osqp_solve`` alone): their ratio is the share of the sample outside the
solver. The update of OSQP's values (and its refactorisation) is inside ``step_time`` and not
separately visible through FMI.

Then the cost of the remain-well-clear layer in C (``daa.c``, the stage the native controller runs in
every sample): the stage alone, compiled as ``tests/test_native_stages.py`` compiles it, called once per
0.1 s sample (``perf_counter_ns`` around each ctypes call) by a kinematic ownship flying its commands
through the suite's encounters (head-on, both crossings, being overtaken, three and eight intruders). A
sample in conflict is timed against the same sample with no traffic, where the stage returns at once:
that time is the harness's own (the ctypes call and its argument arrays, about 20 microseconds), and the
difference of the medians is the layer's cost.

Usage: ``python benchmarks/native.py [--dist dist] [--duration 90] [--no-b1]``.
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
    p.add_argument("--no-b1", action="store_true", help="only the detect-and-avoid table")
    args = p.parse_args(argv)
    if not args.no_b1:
        b1_table(args)
    daa_table()
    return 0


def b1_table(args: argparse.Namespace) -> None:
    """B1 through the native FMUs: the doStep, step and solve times."""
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


#: The suite's encounters the DAA table flies, and for how long, s.
DAA_SCENARIOS = {
    "head_on": 70.0,
    "crossing_right": 60.0,
    "crossing_left": 90.0,
    "being_overtaken": 115.0,
    "three_intruders": 90.0,
    "eight_intruders": 90.0,
}


def daa_table() -> None:
    """The C stage's time per sample in conflict and with no traffic, per scenario: median and p99."""
    import math
    import tempfile

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from test_native_stages import CDaa, _daa_stage, _obstacles, compile_stages

    from fmu_src.mpc.kernels import find_c_compiler
    from orchestrator.scenario import load_scenario

    cc = find_c_compiler()
    if cc is None:
        print("detect and avoid: no C compiler, not measured")
        return
    with tempfile.TemporaryDirectory() as tmp:
        lib = compile_stages(cc, Path(tmp) / "stages.so")
        rows, empty = [], _obstacles(np.zeros((0, 3)), np.zeros((0, 3)))
        for name, stop in DAA_SCENARIOS.items():
            sc = load_scenario(name)
            own = sc.aircraft[0]
            stage = CDaa(lib, _daa_stage())
            p_own = np.asarray(own.position_ned, float)
            psi = own.heading
            V, z_cmd = float(own.speed), float(p_own[2])
            traffic = [o for o in sc.objects if math.hypot(*o.velocity_ned) > 1.0]
            p_i = np.array([o.position_ned for o in traffic], float)
            v_i = np.array([o.velocity_ned for o in traffic], float)
            busy, idle = [], []
            for k in range(int(round(stop / 0.1))):
                v_n = np.array([V * math.cos(psi), V * math.sin(psi), float(np.clip(z_cmd - p_own[2], -5.0, 5.0))])
                obs = _obstacles(p_i - p_own, v_i)
                args = (0.1 * k, v_n, psi, own.heading, float(own.position_ned[2]), p_own[2])
                t0 = time.perf_counter_ns()
                out = stage.step(*args, obs, None)
                t1 = time.perf_counter_ns()
                if out.conflict:
                    busy.append(t1 - t0)
                    saved = stage.state()
                    t2 = time.perf_counter_ns()
                    stage.step(*args, empty, None)
                    idle.append(time.perf_counter_ns() - t2)
                    stage.set_state(saved)  # (no traffic forgets the resolution)
                turn = (out.psi_cmd - psi + math.pi) % (2 * math.pi) - math.pi
                psi += float(np.clip(turn, -0.1 * math.radians(3), 0.1 * math.radians(3)))
                z_cmd = out.z_target
                target = out.speed if out.has_speed else float(own.speed)
                V += float(np.clip(target - V, -0.1, 0.1))
                p_own = p_own + 0.1 * v_n
                p_i = p_i + 0.1 * v_i
            rows.append((name, len(traffic), len(busy), np.asarray(busy) / 1e3, np.asarray(idle) / 1e3))
    print("\nDetect and avoid in C (daa.c), per 0.1 s sample: the stage in conflict against no traffic, microseconds")
    head = ("scenario", "intruders", "samples", "conflict p50", "p99", "no traffic p50", "p99", "layer p50")
    print("  {:18s} {:>9s} {:>8s} {:>13s} {:>8s} {:>15s} {:>6s} {:>10s}".format(*head))
    for name, n, m, busy, idle in rows:
        if not m:
            print(f"  {name:18s} {n:9d} {m:8d}  (no conflict)")
            continue
        print(
            f"  {name:18s} {n:9d} {m:8d} {np.percentile(busy, 50):13.1f} {np.percentile(busy, 99):8.1f} "
            f"{np.percentile(idle, 50):15.1f} {np.percentile(idle, 99):6.1f} "
            f"{np.percentile(busy, 50) - np.percentile(idle, 50):10.1f}"
        )


if __name__ == "__main__":
    sys.exit(main())
