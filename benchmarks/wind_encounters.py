"""Encounters in wind: separation and airspeed of shipped encounters in a steady wind from four quarters.

Prints a markdown table, one row per scenario, wind speed and direction: the minimum
separation of every pair (m), the airspeed band of the first aircraft after the first 5 s
(m/s) and its largest deviation from the command (percent), and its samples beyond the
protections (``limit_exceedances_total`` of the metrics: bank, pitch, airspeed band, stall,
climb and descent rate). The controller is told the plant's wind (the master's default feed).

Usage::

    python benchmarks/wind_encounters.py [--scenarios head_on crossing_right] [--speeds 10 20]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from orchestrator.cli import ensure_fmus
from orchestrator.master import run
from orchestrator.metrics import run_metrics
from orchestrator.scenario import load_scenario, shipped_scenarios

#: Directions the wind blows from, degrees from north.
QUARTERS = (0, 90, 180, 270)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenarios", nargs="+", default=["head_on", "crossing_right"])
    ap.add_argument("--speeds", nargs="+", type=float, default=[10.0, 20.0], help="wind speeds, m/s")
    ap.add_argument("--dist", type=Path, default=Path(tempfile.gettempdir()) / "uavmpc-bench-dist")
    args = ap.parse_args()
    fmus = ensure_fmus(args.dist, quiet=True)
    print(
        "| scenario | wind [m/s] | from [deg] | min separation [m] | airspeed [m/s] | max deviation [%] "
        "| limit exceedances |"
    )
    print("|---|---|---|---|---|---|---|")
    for name in args.scenarios:
        for speed in args.speeds:
            for frm in QUARTERS:
                scn = load_scenario(shipped_scenarios()[name])
                scn.simulation.plant = "python"
                scn.set_wind(speed, frm)
                res = run(scn, fmus["controller"], None, progress=False)
                m = run_metrics(res)
                pairs = m["pairs"]
                sep = min(p["min_separation"] for p in pairs) if pairs else float("nan")
                ac = res.aircraft[0]
                air = ac.signal("airspeed")[int(round(5.0 / scn.simulation.step)) :]
                cmd = float(ac.controller_parameters.get("speed_cmd", 75.0))
                dev = 100.0 * float(np.max(np.abs(air / cmd - 1.0)))
                band = f"{air.min():.1f}-{air.max():.1f}"
                beyond = m["aircraft"][ac.name]["limit_exceedances_total"]
                print(f"| {name} | {speed:g} | {frm} | {sep:.1f} | {band} | {dev:.1f} | {beyond} |", flush=True)


if __name__ == "__main__":
    main()
