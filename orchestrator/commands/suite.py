"""``uavmpc suite``: run every shipped encounter scenario (in worker processes) and print one table.

The rows also go to ``<out>/suite_avoid.json`` (or ``suite_no_avoid.json``); the exit
code is 0 when every scenario passes, 1 otherwise, 2 on bad input.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

#: Sub-commands this module handles.
COMMANDS = ("suite",)
#: Place in ``uavmpc --help``.
ORDER = 30


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``suite`` parser.

    Parameters
    ----------
    subparsers : argparse._SubParsersAction
        The ``uavmpc`` sub-command parsers.
    """
    from orchestrator.commands.shared import add_backend_argument

    su = subparsers.add_parser("suite", help="run every shipped encounter scenario and print one table")
    su.add_argument("--no-avoid", action="store_true", help="avoidance off: every scenario must then show a conflict")
    su.add_argument("--only", nargs="+", metavar="NAME", help="run only these scenarios")
    su.add_argument("--jobs", type=int, default=2, help="parallel worker processes (default: %(default)s)")
    su.add_argument(
        "--set",
        action="append",
        metavar="NAME=VALUE",
        help="controller parameter for every aircraft of every scenario, e.g. --set prediction_model=2 (repeatable)",
    )
    su.add_argument(
        "--wind",
        type=float,
        metavar="SPEED",
        help="fly every scenario in a steady wind of SPEED m/s (replacing the scenarios' own), once per --wind-from; "
        "the stop time grows by the ground-speed ratio of a headwind, so that the missions can finish",
    )
    su.add_argument(
        "--wind-from",
        type=float,
        nargs="+",
        default=[0.0, 90.0, 180.0, 270.0],
        metavar="DEG",
        help="directions the --wind blows from, degrees from north (default: %(default)s)",
    )
    su.add_argument("--out", type=Path, default=Path("results"), help="folder of the suite JSON (default: %(default)s)")
    su.add_argument("--dist", type=Path, default=Path("dist"), help="FMU folder, built if missing or stale")
    add_backend_argument(su)


def headwind_stop_time(stop_time: float, speeds: list[float], wind_speed: float) -> float:
    """The stop time (s) of a scenario flown in a steady wind of ``wind_speed`` m/s.

    A headwind slows the missions down: the stop time grows by the worst ground-speed ratio (the
    slowest of the aircraft's ``speeds``, m/s, straight into the wind), rounded up to whole seconds,
    so that they can finish. Unchanged without wind, or when the wind is as fast as an aircraft.
    """
    v = min(speeds)
    if not 0.0 < wind_speed < v:
        return stop_time
    return float(math.ceil(stop_time * v / (v - wind_speed)))


def _suite_one(job: tuple) -> dict:
    """Run one suite scenario (in a worker process) and return its row."""
    from orchestrator.commands.shared import _apply_overrides
    from orchestrator.master import MasterError, run
    from orchestrator.metrics import run_metrics, suite_row
    from orchestrator.scenario import ScenarioError, check_time_grid, load_scenario

    name, path, avoid, controller_fmu, plant_fmu, overrides, wind = job
    scn = load_scenario(path)
    scn.set_avoidance(avoid)
    _apply_overrides(scn, overrides)
    if wind is not None:
        scn.set_wind(*wind)
        name = scn.name = f"{scn.name}_wind{wind[0]:g}_from{wind[1]:03.0f}"
        sim = scn.simulation
        sim.stop_time = headwind_stop_time(sim.stop_time, [a.speed for a in scn.aircraft], wind[0])
        try:  # a headwind close to the airspeed stretches the run beyond the step limit
            check_time_grid(sim.stop_time, sim.step, f"--wind {wind[0]:g}: the stretched stop time")
        except ScenarioError as exc:
            return {"scenario": name, "error": str(exc), "pass": False}
    try:
        res = run(scn, controller_fmu, plant_fmu, progress=False)
    except MasterError as exc:
        return {"scenario": name, "error": str(exc), "pass": False}
    return suite_row(run_metrics(res), avoid)


def main(args: argparse.Namespace) -> int:
    """Run every shipped encounter scenario and print one table."""
    import json
    from concurrent.futures import ProcessPoolExecutor

    from orchestrator.commands.shared import _apply_overrides, ensure_fmus_or_none, error, resolve_backend
    from orchestrator.master import Terminated
    from orchestrator.metrics import format_suite
    from orchestrator.scenario import ScenarioError, load_scenario, shipped_scenarios, wind_from

    try:
        _apply_overrides(None, args.set)  # validate the --set values before building anything
        if args.wind is not None:
            for d in args.wind_from:
                wind_from(args.wind, d, "--wind/--wind-from")
    except ScenarioError as exc:
        error("suite", exc)
        return 2
    backend = resolve_backend(args.backend)
    fmus = ensure_fmus_or_none(args.dist, "suite", backend)
    if fmus is None:
        return 2
    shipped = sorted(shipped_scenarios().items())
    chosen = [(n, p) for n, p in shipped if (not args.only or n in args.only)]
    encounters = [(n, p) for n, p in chosen if load_scenario(p).is_encounter]
    if not encounters:
        print(f"uavmpc suite: error: no encounter scenario matches {args.only}", file=sys.stderr)
        return 2
    avoid = not args.no_avoid
    winds = [None] if args.wind is None else [(args.wind, d) for d in args.wind_from]
    jobs = [(n, str(p), avoid, fmus["controller"], fmus["plant"], args.set, w) for n, p in encounters for w in winds]
    print(
        f"running {len(jobs)} scenarios with avoidance {'on' if avoid else 'OFF'} "
        f"({backend} FMUs, {args.jobs} workers) ...",
        file=sys.stderr,
    )
    rows = []
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        try:
            for row in pool.map(_suite_one, jobs):
                row["backend"] = backend
                rows.append(row)
                print(f"  {row['scenario']}: {'pass' if row['pass'] else 'FAIL'}", file=sys.stderr)
        except Terminated:
            # Queued scenarios are dropped; running ones finish and their workers exit normally,
            # which removes their extracted FMUs.
            pool.shutdown(wait=True, cancel_futures=True)
            raise
    print(format_suite(rows, avoid))
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / f"suite_{'avoid' if avoid else 'no_avoid'}.json"
    path.write_text(json.dumps(rows, indent=2))
    print(f"written to {path}")
    return 0 if all(r["pass"] for r in rows) else 1
