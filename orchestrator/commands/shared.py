"""Helpers of several sub-commands: the one-line error, the build backend, the FMUs built on demand, the
``--set`` overrides.

Not a sub-command itself (no ``COMMANDS``), so the CLI does not register it.
"""

from __future__ import annotations

import sys
from pathlib import Path

from orchestrator.scenario import ScenarioError, check_speed_envelope


def error(command: str, message: object) -> None:
    """Print one error line, ``uavmpc <command>: error: <message>``, to stderr (control characters escaped)."""
    text = "".join(c if c.isprintable() else repr(c)[1:-1] for c in str(message))
    print(f"uavmpc {command}: error: {text}", file=sys.stderr)


#: The ``--backend`` choices: which build of the FMUs a command flies.
BACKENDS = ("auto", "native", "python")
#: The default ``--backend``: the native build where a C compiler is found (it flies the pythonfmu
#: build's trajectories within 1e-8 m, at 2 to 3 times the speed: ``benchmarks/native_suite.py``),
#: the pythonfmu build otherwise.
DEFAULT_BACKEND = "auto"


def resolve_backend(backend: str, quiet: bool = False) -> str:
    """The build ``backend`` (one of :data:`BACKENDS`) stands for: ``"native"`` or ``"python"``.

    ``"auto"`` is ``"native"`` when a C compiler is found (``$CC``, cc, gcc or clang), else
    ``"python"``, with one line on stderr saying so unless ``quiet``.

    Raises
    ------
    ValueError
        ``backend`` is not one of :data:`BACKENDS`.
    """
    if backend not in BACKENDS:
        raise ValueError(f"--backend {backend!r}: choose one of {', '.join(BACKENDS)}")
    if backend != "auto":
        return backend
    from fmu_src.mpc.kernels import find_c_compiler

    if find_c_compiler() is not None:
        return "native"
    if not quiet:
        print(
            "uavmpc: no C compiler ($CC, cc, gcc or clang), so the pythonfmu FMUs fly this run "
            "(the same trajectories, 2 to 3 times slower); --backend python says so and hides this line",
            file=sys.stderr,
        )
    return "python"


def add_backend_argument(parser) -> None:  # noqa: ANN001 (an argparse parser or group)
    """Add ``--backend {auto,native,python}`` (default :data:`DEFAULT_BACKEND`) to ``parser``."""
    parser.add_argument(
        "--backend",
        choices=BACKENDS,
        default=DEFAULT_BACKEND,
        help="which build of the FMUs flies: native (C, no Python inside), python (pythonfmu), or auto, "
        "native where a C compiler is found (default: %(default)s)",
    )


def ensure_fmus(dist: Path, quiet: bool = False, backend: str = "python") -> dict[str, Path]:
    """The FMUs of ``backend`` (``"native"`` or ``"python"``) in ``dist``, built first if missing or stale.

    The pythonfmu FMUs sit in ``dist``, the native ones in ``dist/native`` (as ``build_fmu.py
    --backend both`` writes them).
    """
    from fmu_src.export import SPECS, build_fmus, fmu_is_stale
    from fmu_src.export.native_build import NATIVE_SUBDIR, build_native_fmus

    if backend not in ("native", "python"):
        raise ValueError(f"backend {backend!r}: 'native' or 'python' (resolve 'auto' with resolve_backend)")
    folder = dist / NATIVE_SUBDIR if backend == "native" else dist
    paths = {k: folder / spec.fmu_name for k, spec in SPECS.items()}
    stale = [k for k, p in paths.items() if fmu_is_stale(p)]
    if stale:
        if not quiet:
            print(f"building {', '.join(paths[k].name for k in stale)} ({backend}) into {folder}/ ...", file=sys.stderr)
        (build_native_fmus if backend == "native" else build_fmus)(folder, stale)
    return paths


def ensure_fmus_or_none(dist: Path, command: str, backend: str = "python") -> dict[str, Path] | None:
    """:func:`ensure_fmus`, with a build failure reported as one error line (then None)."""
    from fmu_src.export import BuildError

    try:
        return ensure_fmus(dist, backend=backend)
    except (BuildError, OSError) as exc:
        error(command, exc)
        return None


def _apply_overrides(scn, settings: list[str] | None) -> None:
    """Apply ``NAME=VALUE`` controller-parameter overrides to every aircraft (validated).

    Parameters
    ----------
    scn : Scenario or None
        None only validates the settings.
    settings : list of str or None
        The ``--set`` values.

    Raises
    ------
    ScenarioError
        Not ``NAME=VALUE``, an unknown or mission parameter, a value that is not a finite
        number within the parameter's range (an integer for an Integer parameter), or a
        speed band that no longer holds an aircraft's initial speed and speed command.
    """
    from fmu_src.fmi.variables import CONTROLLER_VARIABLES, value_problem
    from orchestrator.scenario import show

    table = {v.name: v for v in CONTROLLER_VARIABLES if v.causality == "parameter"}
    for item in settings or []:
        name, sep, text = item.partition("=")
        shown = show(item)
        if not sep or name not in table or name == "wp_count" or name.startswith("wp"):
            raise ScenarioError(
                f"--set {shown}: expected NAME=VALUE with NAME a controller parameter (not the mission)"
            )
        try:
            value = float(text)
        except ValueError:
            raise ScenarioError(f"--set {shown}: {show(text)} is not a number") from None
        problem = value_problem(table[name], value, exact_type=False)  # the FMU's own check of the value
        if problem is not None:
            raise ScenarioError(f"--set {shown}: {problem}")
        for ac in scn.aircraft if scn is not None else ():
            ac.controller[name] = value
            check_speed_envelope(ac, f"--set {shown}")
