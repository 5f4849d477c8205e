"""``uavmpc run [SCENARIO]``: co-simulate one scenario, print the summary, write results and plots.

Results go to ``<out>/<scenario>/`` (CSV per aircraft, ``results.npz``, ``metrics.json``,
plots, optionally the animation), written beside it and moved into place at the end, so
that a failed or killed run leaves the previous results as they were.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

#: Sub-commands this module handles.
COMMANDS = ("run",)
#: Place in ``uavmpc --help``.
ORDER = 20


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``run`` parser.

    Parameters
    ----------
    subparsers : argparse._SubParsersAction
        The ``uavmpc`` sub-command parsers.
    """
    from orchestrator.commands.shared import add_backend_argument

    r = subparsers.add_parser("run", help="co-simulate a scenario (default: the built-in default scenario)")
    r.add_argument(
        "scenario", nargs="?", default="default", help="shipped scenario name or TOML file (default: %(default)s)"
    )
    r.add_argument("--out", type=Path, default=Path("results"), help="results folder (default: %(default)s/<scenario>)")
    r.add_argument(
        "--dist", type=Path, default=Path("dist"), help="FMU folder, built if missing or stale (default: %(default)s)"
    )
    add_backend_argument(r)
    r.add_argument("--plant", choices=("fmu", "python"), help="override the scenario's plant kind")
    r.add_argument("--ordering", choices=("gauss-seidel", "jacobi"), help="override the scenario's ordering")
    r.add_argument("--stop-time", type=float, help="override the scenario's stop time, s")
    r.add_argument("--no-plots", action="store_true", help="write no plots")
    r.add_argument("--quiet", action="store_true", help="no progress output")
    r.add_argument(
        "--animate",
        action="store_true",
        help="also write an animated GIF of the encounter (top view, altitude, safety circles, MPC plans)",
    )
    r.add_argument("--no-avoid", action="store_true", help="switch collision avoidance off for every aircraft")
    r.add_argument(
        "--set",
        action="append",
        metavar="NAME=VALUE",
        help="controller parameter for every aircraft, e.g. --set prediction_model=2 (repeatable)",
    )


def main(args: argparse.Namespace) -> int:
    """Co-simulate one scenario, print the summary, write results and plots.

    Returns
    -------
    int
        0 on success, 1 when the co-simulation or the writing fails, 2 on bad input.
    """
    from orchestrator.commands.shared import _apply_overrides, ensure_fmus_or_none, error, resolve_backend
    from orchestrator.master import MasterError, StderrProgress, run, write_results
    from orchestrator.metrics import format_summary, run_metrics, write_metrics
    from orchestrator.results import ResultsError, check_destination, staged_results
    from orchestrator.scenario import ScenarioError, check_speed_envelope, check_stop_time, load_scenario

    try:
        scn = load_scenario(args.scenario)
        if args.plant:
            scn.simulation.plant = args.plant
        if args.ordering:
            scn.simulation.ordering = args.ordering
        if args.stop_time is not None:
            scn.simulation.stop_time = check_stop_time(args.stop_time, scn.simulation.step)
        if args.no_avoid:
            scn.set_avoidance(False)
        _apply_overrides(scn, args.set)
        for i, ac in enumerate(scn.aircraft):  # the FMU would refuse it only after the build
            check_speed_envelope(ac, f"{scn.source}: field 'aircraft[{i}].controller.speed_cmd'")
        out = args.out / scn.name
        check_destination(out)  # before the run, not after it
    except (ScenarioError, ResultsError) as exc:
        error("run", exc)
        return 2
    backend = resolve_backend(args.backend, args.quiet)
    fmus = ensure_fmus_or_none(args.dist, "run", backend)
    if fmus is None:
        return 2
    if not args.quiet:
        print(
            f"co-simulating '{scn.name}' ({scn.simulation.ordering}, plant: {scn.simulation.plant}, "
            f"{backend} FMUs) ...",
            file=sys.stderr,
        )
    try:
        result = run(scn, fmus["controller"], fmus["plant"], progress=None if args.quiet else StderrProgress(scn))
    except MasterError as exc:
        error("run", exc)
        return 1
    metrics = run_metrics(result)
    metrics["backend"] = backend
    try:
        # Written beside `out` and moved into place at the end: a failed or killed run
        # leaves the previous results as they were.
        with staged_results(out, scn.name) as tmp:
            files = write_results(result, tmp)
            files.append(write_metrics(metrics, tmp / "metrics.json"))
            if not args.no_plots:
                from orchestrator.plots import plot_run

                files += plot_run(result, tmp)
            if args.animate:
                from orchestrator.animation import animate_run

                if not args.quiet:
                    print("writing the animation ...", file=sys.stderr)
                files.append(animate_run(result, tmp / f"{scn.name}.gif"))
    except (ResultsError, OSError) as exc:
        error("run", exc)
        return 1
    print(format_summary(metrics))
    print(f"results written to {out}/: " + ", ".join(p.name for p in files))
    return 0
