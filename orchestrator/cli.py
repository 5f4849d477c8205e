"""The ``uavmpc`` console script: ``build``, ``run`` and friends."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from orchestrator.scenario import ScenarioError, load_scenario, shipped_scenarios


def ensure_fmus(dist: Path, quiet: bool = False) -> dict[str, Path]:
    """Build the FMUs into ``dist`` if they are missing or older than the sources."""
    from fmu_src.build import SPECS, build_fmus, fmu_is_stale

    paths = {k: dist / spec.fmu_name for k, spec in SPECS.items()}
    stale = [k for k, p in paths.items() if fmu_is_stale(p)]
    if stale:
        if not quiet:
            print(f"building {', '.join(paths[k].name for k in stale)} into {dist}/ ...", file=sys.stderr)
        build_fmus(dist, stale)
    return paths


def cmd_run(args: argparse.Namespace) -> int:
    """Co-simulate one scenario, print the summary, write results and plots."""
    from orchestrator.master import MasterError, run, write_results
    from orchestrator.metrics import format_summary, run_metrics, write_metrics

    try:
        scn = load_scenario(args.scenario)
    except ScenarioError as exc:
        print(f"uavmpc run: error: {exc}", file=sys.stderr)
        return 2
    if args.plant:
        scn.simulation.plant = args.plant
    if args.ordering:
        scn.simulation.ordering = args.ordering
    if args.stop_time is not None:
        scn.simulation.stop_time = args.stop_time
    if args.no_avoid:
        scn.set_avoidance(False)
    try:
        _apply_overrides(scn, args.set)
    except ScenarioError as exc:
        print(f"uavmpc run: error: {exc}", file=sys.stderr)
        return 2
    fmus = ensure_fmus(args.dist)
    out = args.out / scn.name
    print(f"co-simulating '{scn.name}' ({scn.simulation.ordering}, plant: {scn.simulation.plant}) ...", file=sys.stderr)
    try:
        result = run(scn, fmus["controller"], fmus["plant"], progress=not args.quiet)
    except MasterError as exc:
        print(f"uavmpc run: error: {exc}", file=sys.stderr)
        return 1
    metrics = run_metrics(result)
    files = write_results(result, out)
    files.append(write_metrics(metrics, out / "metrics.json"))
    if not args.no_plots:
        from orchestrator.plots import plot_run

        files += plot_run(result, out)
    if args.animate:
        from orchestrator.animation import animate_run

        print("writing the animation ...", file=sys.stderr)
        files.append(animate_run(result, out / f"{scn.name}.gif"))
    print(format_summary(metrics))
    print(f"results written to {out}/: " + ", ".join(p.name for p in files))
    return 0


def _suite_one(job: tuple) -> dict:
    """Run one suite scenario (in a worker process) and return its row."""
    from orchestrator.master import MasterError, run
    from orchestrator.metrics import run_metrics, suite_row

    name, path, avoid, controller_fmu, plant_fmu, overrides = job
    scn = load_scenario(path)
    scn.set_avoidance(avoid)
    _apply_overrides(scn, overrides)
    try:
        res = run(scn, controller_fmu, plant_fmu, progress=False)
    except MasterError as exc:
        return {"scenario": name, "error": str(exc), "pass": False}
    return suite_row(run_metrics(res), avoid)


def cmd_suite(args: argparse.Namespace) -> int:
    """Run every shipped encounter scenario and print one table."""
    import json
    from concurrent.futures import ProcessPoolExecutor

    from orchestrator.metrics import format_suite

    fmus = ensure_fmus(args.dist)
    shipped = sorted(shipped_scenarios().items())
    chosen = [(n, p) for n, p in shipped if (not args.only or n in args.only)]
    encounters = [(n, p) for n, p in chosen if load_scenario(p).is_encounter]
    if not encounters:
        print(f"uavmpc suite: error: no encounter scenario matches {args.only}", file=sys.stderr)
        return 2
    avoid = not args.no_avoid
    jobs = [(n, str(p), avoid, fmus["controller"], fmus["plant"], args.set) for n, p in encounters]
    print(
        f"running {len(jobs)} scenarios with avoidance {'on' if avoid else 'OFF'} ({args.jobs} workers) ...",
        file=sys.stderr,
    )
    rows = []
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        for row in pool.map(_suite_one, jobs):
            rows.append(row)
            print(f"  {row['scenario']}: {'pass' if row['pass'] else 'FAIL'}", file=sys.stderr)
    print(format_suite(rows, avoid))
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / f"suite_{'avoid' if avoid else 'no_avoid'}.json"
    path.write_text(json.dumps(rows, indent=2))
    print(f"written to {path}")
    return 0 if all(r["pass"] for r in rows) else 1


def _apply_overrides(scn, settings: list[str] | None) -> None:
    """Apply ``NAME=VALUE`` controller-parameter overrides to every aircraft (validated)."""
    from fmu_src.variables import CONTROLLER_VARIABLES

    table = {v.name: v for v in CONTROLLER_VARIABLES if v.causality == "parameter"}
    for item in settings or []:
        name, sep, text = item.partition("=")
        if not sep or name not in table or name == "wp_count" or name.startswith("wp"):
            raise ScenarioError(
                f"--set {item!r}: expected NAME=VALUE with NAME a controller parameter (not the mission)"
            )
        try:
            value = float(text)
        except ValueError:
            raise ScenarioError(f"--set {item!r}: {text!r} is not a number") from None
        var = table[name]
        if (var.min is not None and value < var.min) or (var.max is not None and value > var.max):
            raise ScenarioError(f"--set {item!r}: outside the allowed range [{var.min}, {var.max}]")
        for ac in scn.aircraft:
            ac.controller[name] = value


def cmd_build(argv: Sequence[str]) -> int:
    """Same job as ``build_fmu.py``."""
    from fmu_src.build import main

    return main(list(argv), prog="uavmpc build")


def cmd_scenarios(args: argparse.Namespace) -> int:
    """List the shipped scenarios."""
    for name, path in sorted(shipped_scenarios().items()):
        try:
            desc = load_scenario(path).description
        except ScenarioError as exc:
            desc = f"INVALID: {exc}"
        print(f"{name:24s} {desc}")
    return 0


def make_parser() -> argparse.ArgumentParser:
    """Argument parser of ``uavmpc``."""
    p = argparse.ArgumentParser(
        prog="uavmpc",
        description="SDC-MPC collision-avoidance controller for a 6-DoF UAV, "
        "as FMI 2.0 co-simulation FMUs, with an fmpy master.",
    )
    sub = p.add_subparsers(dest="command", required=True)
    sub.add_parser("build", help="build the FMUs (same as build_fmu.py; see 'uavmpc build --help')", add_help=False)
    r = sub.add_parser("run", help="co-simulate a scenario (default: the built-in default scenario)")
    r.add_argument(
        "scenario", nargs="?", default="default", help="shipped scenario name or TOML file (default: %(default)s)"
    )
    r.add_argument("--out", type=Path, default=Path("results"), help="results folder (default: %(default)s/<scenario>)")
    r.add_argument(
        "--dist", type=Path, default=Path("dist"), help="FMU folder, built if missing or stale (default: %(default)s)"
    )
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
    su = sub.add_parser("suite", help="run every shipped encounter scenario and print one table")
    su.add_argument("--no-avoid", action="store_true", help="avoidance off: every scenario must then show a conflict")
    su.add_argument("--only", nargs="+", metavar="NAME", help="run only these scenarios")
    su.add_argument("--jobs", type=int, default=2, help="parallel worker processes (default: %(default)s)")
    su.add_argument(
        "--set",
        action="append",
        metavar="NAME=VALUE",
        help="controller parameter for every aircraft of every scenario, e.g. --set prediction_model=2 (repeatable)",
    )
    su.add_argument("--out", type=Path, default=Path("results"), help="folder of the suite JSON (default: %(default)s)")
    su.add_argument("--dist", type=Path, default=Path("dist"), help="FMU folder, built if missing or stale")
    sub.add_parser("scenarios", help="list the shipped scenarios")
    for module in _plugins().values():
        module.register(sub)
    return p


def _plugins() -> dict:
    """Sub-command modules in :mod:`orchestrator.commands`, each with ``register(sub)`` and ``main(args)``."""
    import importlib
    import pkgutil

    import orchestrator.commands as pkg

    return {
        m.name: importlib.import_module(f"orchestrator.commands.{m.name}")
        for m in sorted(pkgutil.iter_modules(pkg.__path__), key=lambda m: m.name)
    }


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``uavmpc`` console script."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "build":
        return cmd_build(argv[1:])
    args = make_parser().parse_args(argv)
    if args.command == "run":
        return cmd_run(args)
    if args.command == "scenarios":
        return cmd_scenarios(args)
    if args.command == "suite":
        return cmd_suite(args)
    for module in _plugins().values():
        if args.command in getattr(module, "COMMANDS", ()):
            return int(module.main(args))
    return 2


if __name__ == "__main__":
    sys.exit(main())
