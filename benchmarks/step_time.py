"""Controller step time and real-time factor of the default scenario.

Prints a markdown table: controller step (library call, wall time) median and p99,
OSQP's own solve time, and the closed-loop real-time factor through the fmpy master
with both FMUs. Also compares the two prediction modes (frozen SDC vs SDC along the
shifted previous plan) on flight quality, which is how the default was chosen, and the
neural-network prediction model beside the SDC model.

Usage::

    python benchmarks/step_time.py [--stop-time 260] [--repeats 3]
"""

from __future__ import annotations

import argparse
import platform
import tempfile
from pathlib import Path

import numpy as np

from orchestrator.cli import ensure_fmus
from orchestrator.master import run
from orchestrator.metrics import run_metrics
from orchestrator.scenario import load_scenario


def _cross_track(ac) -> np.ndarray:
    return np.abs(ac.signal("cross_track_error")[1:])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--stop-time", type=float, default=260.0, help="simulated seconds per run")
    ap.add_argument("--repeats", type=int, default=3, help="runs per configuration (medians over runs)")
    ap.add_argument("--dist", type=Path, default=Path(tempfile.gettempdir()) / "uavmpc-bench-dist")
    args = ap.parse_args()
    import fmpy
    import osqp
    import scipy

    print(
        f"machine: {platform.processor() or platform.machine()}, {platform.system()}, "
        f"Python {platform.python_version()}, "
        f"numpy {np.__version__}, scipy {scipy.__version__}, osqp {osqp.__version__}, fmpy {fmpy.__version__}"
    )
    fmus = ensure_fmus(args.dist, quiet=True)
    rows = []
    configs = (
        ({"prediction_mode": 1}, "SDC along shifted plan (LTV, default)", ("fmu", "python")),
        ({"prediction_mode": 0}, "SDC frozen at x_k (paper)", ("fmu", "python")),
        ({"prediction_mode": 1, "prediction_model": 2}, "LTV, SDC + NN residual (shipped weights)", ("fmu",)),
    )
    for overrides, label, plants in configs:
        for plant in plants:
            rtf, steps, solves, xt, dev, miss, fails = [], [], [], [], [], [], []
            for _ in range(args.repeats):
                scn = load_scenario("default")
                scn.simulation.stop_time = args.stop_time
                scn.simulation.plant = plant
                for ac in scn.aircraft:
                    ac.controller.update(overrides)
                res = run(scn, fmus["controller"], fmus["plant"], progress=False)
                m = run_metrics(res)["aircraft"]["uav1"]
                rtf.append(res.real_time_factor)
                ac = res.aircraft[0]
                steps.append(ac.signal("step_time")[1:])
                solves.append(ac.signal("qp_solve_time")[1:])
                xt.append(float(np.mean(_cross_track(ac))))
                dev.append(max(m["max_dev_cruise"], m["max_dev_turn"]))
                miss.append(max(m["waypoint_miss"]))
                fails.append(m["solver_failures"])
            st, so = np.concatenate(steps), np.concatenate(solves)
            rows.append(
                (
                    label,
                    plant,
                    np.median(st) * 1e3,
                    np.percentile(st, 99) * 1e3,
                    np.median(so) * 1e3,
                    np.median(st) / np.median(so),
                    np.median(rtf),
                    np.median(xt),
                    np.median(dev),
                    np.median(miss),
                    int(np.max(fails)),
                )
            )
    print()
    print(
        "| prediction | plant | step p50 [ms] | step p99 [ms] | OSQP p50 [ms] | step/OSQP | real-time factor "
        "| mean |cross-track| [m] | max |speed-75| [m/s] | worst WP miss [m] | solver failures |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r[0]} | {r[1]} | {r[2]:.2f} | {r[3]:.2f} | {r[4]:.2f} | {r[5]:.1f} | {r[6]:.1f} | {r[7]:.1f} "
            f"| {r[8]:.2f} | {r[9]:.1f} | {r[10]} |"
        )


if __name__ == "__main__":
    main()
