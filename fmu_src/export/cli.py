"""The build's command line: ``python build_fmu.py`` and ``uavmpc build``."""

from __future__ import annotations

import argparse
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path

from fmu_src.export.builder import build_fmus, check_sources
from fmu_src.export.errors import BuildError, KernelsWarning, NativeHostWarning
from fmu_src.export.native_build import NATIVE_SUBDIR, build_native_fmus, has_native_model
from fmu_src.export.native_steps import NATIVE_HOST_MODES
from fmu_src.export.sources import fmu_is_stale
from fmu_src.export.specs import SPECS

#: Values of --backend: the pythonfmu FMUs, the native (compiled C) FMUs, or both side by side.
BACKENDS = ("python", "native", "both")


def make_parser(prog: str = "build_fmu.py") -> argparse.ArgumentParser:
    """Argument parser of the build CLI."""
    p = argparse.ArgumentParser(
        prog=prog,
        description="Build the FMI 2.0 co-simulation FMUs of the UAV MPC project (UavMpcController.fmu and "
        "UavPlant.fmu) with pythonfmu (or, with --backend native, compiled from C), complete their "
        "modelDescription.xml (units, ranges, model structure) and check them with fmpy's validation. An FMU "
        "whose recorded source hash matches the current sources is left alone unless --force is given.",
    )
    p.add_argument(
        "--out",
        metavar="DIR",
        type=Path,
        default=Path("dist"),
        help="folder the FMUs are written to (default: %(default)s)",
    )
    p.add_argument("--only", choices=sorted(SPECS), default=None, help="build only this FMU (default: both)")
    p.add_argument(
        "--backend",
        choices=BACKENDS,
        default="python",
        help="which build: 'python' the pythonfmu FMUs in DIR (the model runs in the host's Python with numpy, "
        f"scipy and osqp), 'native' FMUs compiled from C with the system C compiler into DIR/{NATIVE_SUBDIR} "
        "(no Python inside; they also carry their C sources), 'both' the two side by side (default: %(default)s)",
    )
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--force", action="store_true", help="rebuild even when the FMU is up to date with the sources")
    mode.add_argument(
        "--check",
        action="store_true",
        help="build nothing; report which FMUs are stale and exit with 1 if any is, else 0",
    )
    p.add_argument(
        "--native-host",
        choices=NATIVE_HOST_MODES,
        default="auto",
        help="Linux: compile a small proxy (system C compiler) so that C/C++ FMI hosts load the FMU with "
        "the build Python; 'auto' warns and skips it when no compiler, Python headers or shared libpython "
        "is found, 'require' fails the build instead, 'off' leaves it out (default: %(default)s)",
    )
    p.add_argument(
        "--kernels",
        choices=NATIVE_HOST_MODES,
        default="auto",
        help="compile the controller's kernels (SDC matrices, ZOH, keep-out rows; system C compiler) into the "
        "controller FMU; 'auto' warns and leaves them out when no compiler is found (the controller then "
        "computes the same with numpy, more slowly), 'require' fails the build instead, 'off' leaves them out "
        "(default: %(default)s)",
    )
    p.add_argument(
        "--nn",
        metavar="WEIGHTS",
        type=Path,
        default=None,
        help="neural-network weights (.npz from 'uavmpc train') to put into the controller FMU's resources "
        "for prediction_model 1 or 2 (default: the shipped default weights); implies a rebuild of the controller",
    )
    return p


def main(argv: Sequence[str] | None = None, prog: str = "build_fmu.py") -> int:
    """Run the build CLI.

    Parameters
    ----------
    argv : sequence of str, optional
        Arguments without the program name; default ``sys.argv[1:]``.
    prog : str
        Program name shown in messages.

    Returns
    -------
    int
        0 on success, 1 for ``--check`` with a stale FMU, 2 on a usage error or a failed build.
    """
    parser = make_parser(prog)
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # argparse has printed the usage and the error
        return int(e.code) if isinstance(e.code, int) else 2
    which = [args.only] if args.only else sorted(SPECS)
    out: Path = args.out
    python_keys = which if args.backend in ("python", "both") else []
    native_keys = [k for k in which if has_native_model(SPECS[k])] if args.backend in ("native", "both") else []
    if args.backend != "python":
        for k in which:
            if k not in native_keys:
                if args.only:
                    print(
                        f"{prog}: error: {SPECS[k].fmu_name} has no native build yet (its C model is still to be "
                        "written); use --backend python",
                        file=sys.stderr,
                    )
                    return 2
                print(f"{SPECS[k].fmu_name}: no native build yet (its C model is still to be written); skipped")
    native_out = out / NATIVE_SUBDIR
    targets = [out / SPECS[k].fmu_name for k in python_keys] + [native_out / SPECS[k].fmu_name for k in native_keys]
    if args.check:
        stale = [t for t in targets if fmu_is_stale(t)]
        for t in targets:
            print(f"{t}: {'stale' if t in stale else 'up to date'}")
        return 1 if stale else 0
    try:
        if native_keys:
            native_todo = [
                k
                for k in native_keys
                if args.force
                or (args.nn is not None and k == "controller")
                or fmu_is_stale(native_out / SPECS[k].fmu_name)
            ]
            for k in native_keys:
                if k not in native_todo:
                    print(f"{native_out / SPECS[k].fmu_name}: up to date (use --force to rebuild)")
            for path in build_native_fmus(native_out, native_todo, nn_weights=args.nn).values():
                print(f"{path}: built (native)")
        which = python_keys
        if not which:
            return 0
        check_sources(which)
        todo = [
            k
            for k in which
            if args.force or (args.nn is not None and k == "controller") or fmu_is_stale(out / SPECS[k].fmu_name)
        ]
        for k in which:
            if k not in todo:
                print(f"{out / SPECS[k].fmu_name}: up to date (use --force to rebuild)")
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", NativeHostWarning)
            warnings.simplefilter("always", KernelsWarning)
            built = build_fmus(out, todo, native_host=args.native_host, nn_weights=args.nn, kernels=args.kernels)
        for w in caught:
            if issubclass(w.category, (NativeHostWarning, KernelsWarning)):
                print(f"{prog}: warning: {w.message}", file=sys.stderr)
            else:
                warnings.showwarning(w.message, w.category, w.filename, w.lineno)
        for path in built.values():
            print(f"{path}: built")
    except BuildError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    return 0
