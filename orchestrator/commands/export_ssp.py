"""``uavmpc export-ssp SCENARIO``: write the closed loop of a scenario as an SSP 1.0 package.

The package (see :mod:`orchestrator.ssp`) holds both FMUs, the connections, one
parameter set per FMU instance and the default experiment; libcosim (libcosimpy) and
other SSP importers load it. ``--check`` runs it with libcosim and the scenario with
the fmpy master in Jacobi mode and prints the largest differences.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

#: Sub-commands this module handles.
COMMANDS = ("export-ssp",)
#: Place in ``uavmpc --help``.
ORDER = 50

#: Default of ``--tolerance``: ``--check`` fails when a position differs by more than this, m.
#: The runs differ only by libcosim's nanosecond clock (see docs/ssp.md): below 1e-10 m over
#: 20 s, about 3e-5 m over the full 260 s ``default`` mission.
CHECK_POSITION_TOLERANCE = 1e-3


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``export-ssp`` parser.

    Parameters
    ----------
    subparsers : argparse._SubParsersAction
        The ``uavmpc`` sub-command parsers.
    """
    from orchestrator.commands.shared import add_backend_argument

    p = subparsers.add_parser(
        "export-ssp",
        help="write the closed loop of a scenario as an SSP (.ssp) for libcosim and other SSP tools",
        description="Write the closed loop of one scenario as an SSP 1.0 package: SystemStructure.ssd, "
        "both FMUs under resources/, the connections, a parameter set per FMU instance and the default "
        "experiment. Scenarios whose aircraft see intruders, moving obstacles or other aircraft are rejected.",
    )
    p.add_argument("scenario", help="shipped scenario name or TOML file")
    p.add_argument("--out", type=Path, help="the .ssp file to write (default: results/<scenario>.ssp)")
    p.add_argument(
        "--dist", type=Path, default=Path("dist"), help="FMU folder, built if missing or stale (default: %(default)s)"
    )
    add_backend_argument(p)
    p.add_argument("--stop-time", type=float, help="override the scenario's stop time, s")
    p.add_argument("--no-avoid", action="store_true", help="switch collision avoidance off for every aircraft")
    p.add_argument(
        "--check",
        action="store_true",
        help="run the SSP with libcosim and the scenario with the fmpy master (Jacobi) and print the "
        "largest differences; fails if a position differs by more than --tolerance",
    )
    p.add_argument(
        "--tolerance",
        type=float,
        default=CHECK_POSITION_TOLERANCE,
        help="position tolerance of --check, m (default: %(default)g)",
    )


def main(args: argparse.Namespace) -> int:
    """Export the scenario; with ``--check`` also compare libcosim with the fmpy master.

    Parameters
    ----------
    args : argparse.Namespace
        Parsed ``export-ssp`` arguments.

    Returns
    -------
    int
        0 on success, 1 when ``--check`` finds a larger difference or libcosim fails,
        2 when the scenario is invalid or cannot be exported.
    """
    from orchestrator.commands.shared import ensure_fmus_or_none, resolve_backend
    from orchestrator.scenario import ScenarioError, check_stop_time, load_scenario
    from orchestrator.ssp import SspError, compare_with_master, export_ssp

    try:
        scn = load_scenario(args.scenario)
        if args.stop_time is not None:
            scn.simulation.stop_time = check_stop_time(args.stop_time, scn.simulation.step)
    except ScenarioError as exc:
        print(f"uavmpc export-ssp: error: {exc}", file=sys.stderr)
        return 2
    if args.no_avoid:
        scn.set_avoidance(False)
    out = args.out if args.out is not None else Path("results") / f"{scn.name}.ssp"
    fmus = ensure_fmus_or_none(args.dist, "export-ssp", resolve_backend(args.backend))
    if fmus is None:
        return 2
    try:
        path = export_ssp(scn, fmus["controller"], fmus["plant"], out)
    except SspError as exc:
        print(f"uavmpc export-ssp: error: {exc}", file=sys.stderr)
        return 2
    print(
        f"written {path}: {2 * len(scn.aircraft)} components, stop time {scn.simulation.stop_time:g} s, "
        f"step {scn.simulation.step:g} s (libcosim steps Jacobi, with the plant FMU)"
    )
    if scn.simulation.ordering != "jacobi" or scn.simulation.plant != "fmu":
        print(
            f"note: the scenario asks for {scn.simulation.ordering} with the {scn.simulation.plant} plant; "
            "the SSP reproduces the fmpy master in Jacobi mode with the plant FMU",
            file=sys.stderr,
        )
    if scn.objects:
        print(
            "note: the static obstacles are fixed inputs in their nearest-first order at t = 0; the fmpy master "
            "re-sorts its obstacle slots every step, so the runs part once that order changes",
            file=sys.stderr,
        )
    if not args.check:
        return 0
    print("checking: libcosim vs the fmpy master in Jacobi mode ...", file=sys.stderr)
    try:
        diffs, t_end = compare_with_master(scn, path, fmus["controller"], fmus["plant"])
    except SspError as exc:
        print(f"uavmpc export-ssp: error: {exc}", file=sys.stderr)
        return 1
    for name, d in diffs.items():
        print(f"  max |libcosim - master| {name:28s} {d:.3e}")
    worst = max(d for n, d in diffs.items() if n.rsplit(".", 1)[1] in ("p_n_x", "p_n_y", "p_n_z"))
    ok = worst <= args.tolerance
    print(
        f"{'PASS' if ok else 'FAIL'}: largest position difference over {t_end:g} s is {worst:.3e} m "
        f"(tolerance {args.tolerance:g} m)"
    )
    return 0 if ok else 1
