"""Build the controller and plant FMUs: pythonfmu, then a completed model description.

The logic behind ``build_fmu.py``. Each FMU bundles the packages ``plant`` and
``fmu_src`` (located from the imported modules, so an installed, non-editable project
builds too) under ``resources/``, plus:

* ``resources/build_info.json``: a SHA-256 over the sources (every ``.py`` file of
  ``plant/`` and ``fmu_src/``), used by :func:`fmu_is_stale`;
* ``resources/requirements.txt``: the runtime packages, for ``pythonfmu deploy``.

Examples
--------
>>> from pathlib import Path
>>> from fmu_src.build import build_fmus
>>> build_fmus(Path("dist"), which=("plant",))  # doctest: +SKIP
{'plant': PosixPath('dist/UavPlant.fmu')}
"""

from __future__ import annotations

import argparse
import datetime
import hashlib
import importlib.util
import json
import shutil
import sys
import tempfile
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import fmu_src
import plant
from fmu_src.model_description import complete_model_description
from fmu_src.variables import CONTROLLER_VARIABLES, PLANT_VARIABLES, FmuVar, by_causality, defaults
from plant.state import STATE_NAMES

#: Archive names of the files the build adds to ``resources/``.
BUILD_INFO = "resources/build_info.json"
REQUIREMENTS = "resources/requirements.txt"

#: Runtime packages of the FMUs (the Python that runs them must have these).
RUNTIME_REQUIREMENTS = ("numpy>=1.24", "scipy>=1.10", "osqp>=1.0")


class BuildError(RuntimeError):
    """An FMU cannot be built: a missing source, a failed build or an invalid result."""


@dataclass(frozen=True)
class FmuSpec:
    """What to build for one FMU.

    Attributes
    ----------
    key : str
        Short name used by ``--only``.
    script : str
        Adapter script in the ``fmu_src`` package.
    model_name : str
        Name of the Fmi2Slave class = FMU model identifier and file stem.
    table : tuple of FmuVar
        The variable table the slave registers.
    description : str
        Model description text.
    requires : tuple of str
        Modules of ``fmu_src`` the adapter needs besides the tables.
    capabilities : dict
        CoSimulation flags written to the model description.
    initial_dependencies : dict
        Output name -> parameters its initial value depends on.
    """

    key: str
    script: str
    model_name: str
    table: tuple[FmuVar, ...]
    description: str
    requires: tuple[str, ...] = ()
    capabilities: dict[str, bool] = field(default_factory=dict)
    initial_dependencies: dict[str, list[str]] = field(default_factory=dict)

    @property
    def fmu_name(self) -> str:
        """File name of the FMU."""
        return f"{self.model_name}.fmu"


def _plant_initial_dependencies() -> dict[str, list[str]]:
    """Initial outputs of the plant: each state from the initial-state parameters, airspeed also from wind."""
    angles = ["phi_0", "theta_0", "psi_0"]  # the Euler -> quaternion -> Euler round trip couples them
    deps = {name: [f"{name}_0"] for name in STATE_NAMES}
    for a in ("phi", "theta", "psi"):
        deps[a] = angles
    velocity = ["v_b_x_0", "v_b_y_0", "v_b_z_0", *angles]
    for a in "xyz":
        deps[f"v_n_{a}"] = velocity
    deps["airspeed"] = [*velocity, "wind_n_x", "wind_n_y", "wind_n_z"]
    return deps


def _controller_initial_dependencies() -> dict[str, list[str]]:
    """Initial outputs of the controller (the trim output): parameters only, no inputs."""
    params = [v.name for v in by_causality(CONTROLLER_VARIABLES, "parameter")]
    return {v.name: params for v in by_causality(CONTROLLER_VARIABLES, "output")}


_COMMON_FLAGS = {
    "needsExecutionTool": True,  # a Python interpreter with numpy, scipy and osqp
    "canHandleVariableCommunicationStepSize": True,
    "canInterpolateInputs": False,
    "canRunAsynchronuously": False,
    "canBeInstantiatedOnlyOncePerProcess": False,
    "canNotUseMemoryManagementFunctions": True,
    "providesDirectionalDerivative": False,
    "canGetAndSetFMUstate": True,
    "canSerializeFMUstate": True,
}

SPECS: dict[str, FmuSpec] = {
    "controller": FmuSpec(
        key="controller",
        script="uav_mpc_controller_fmu.py",
        model_name="UavMpcController",
        table=CONTROLLER_VARIABLES,
        description="MPC waypoint-following and collision-avoidance controller of a 6-DoF UAV (SDC model, OSQP); "
        "samples the state at sample_period and outputs the body force and moment",
        requires=("fmu_src.controller",),
        capabilities=dict(_COMMON_FLAGS),
        initial_dependencies=_controller_initial_dependencies(),
    ),
    "plant": FmuSpec(
        key="plant",
        script="uav_plant_fmu.py",
        model_name="UavPlant",
        table=PLANT_VARIABLES,
        description="6-DoF rigid-body UAV plant in NED/FRD with quadratic drag (RK4, quaternion state); "
        "inputs F_b, M_b; outputs the 12 states and the airspeed",
        capabilities=dict(_COMMON_FLAGS),
        initial_dependencies=_plant_initial_dependencies(),
    ),
}

#: Default communication step of both FMUs: the controller's default sample period, s.
DEFAULT_STEP = float(defaults(CONTROLLER_VARIABLES)["sample_period"])


# --- sources and staleness ----------------------------------------------------------------


def package_dirs() -> tuple[Path, Path]:
    """Folders of the imported packages ``plant`` and ``fmu_src`` (works for installed copies)."""
    return Path(plant.__file__).resolve().parent, Path(fmu_src.__file__).resolve().parent


def source_files(roots: Sequence[Path] | None = None) -> dict[str, Path]:
    """The ``.py`` source files that go into the hash, by ``<package>/<relative path>``.

    Parameters
    ----------
    roots : sequence of pathlib.Path, optional
        Package folders; default :func:`package_dirs`.
    """
    files: dict[str, Path] = {}
    for root in roots if roots is not None else package_dirs():
        root = Path(root)
        for p in sorted(root.rglob("*.py")):
            if "__pycache__" in p.parts:
                continue
            files[f"{root.name}/{p.relative_to(root).as_posix()}"] = p
    return files


def source_digest(roots: Sequence[Path] | None = None) -> tuple[str, dict[str, str]]:
    """SHA-256 over the sources: of each file, and of the sorted list of (name, file hash).

    Returns
    -------
    (str, dict)
        Overall hex digest, and the hex digest of every file by name.
    """
    per_file = {name: hashlib.sha256(p.read_bytes()).hexdigest() for name, p in source_files(roots).items()}
    h = hashlib.sha256()
    for name in sorted(per_file):
        h.update(f"{name}\0{per_file[name]}\n".encode())
    return h.hexdigest(), per_file


def read_build_info(fmu_path: Path) -> dict | None:
    """The ``build_info.json`` of an FMU, or None if the FMU or the file is missing or unreadable."""
    try:
        with zipfile.ZipFile(fmu_path) as z:
            return json.loads(z.read(BUILD_INFO).decode("utf-8"))
    except (OSError, KeyError, ValueError, zipfile.BadZipFile):
        return None


def fmu_is_stale(fmu_path: Path, roots: Sequence[Path] | None = None) -> bool:
    """Whether an FMU must be rebuilt: missing, without build info, or built from other sources.

    Parameters
    ----------
    fmu_path : pathlib.Path
    roots : sequence of pathlib.Path, optional
        Package folders to hash; default :func:`package_dirs`.
    """
    info = read_build_info(Path(fmu_path))
    if info is None:
        return True
    return info.get("source_sha256") != source_digest(roots)[0]


# --- build --------------------------------------------------------------------------------


def check_sources(which: Sequence[str]) -> None:
    """Fail early, with a clear message, when a source an FMU needs is missing.

    Raises
    ------
    BuildError
    """
    unknown = [w for w in which if w not in SPECS]
    if unknown:
        raise BuildError(f"unknown FMU(s) {unknown}; choose from {sorted(SPECS)}")
    src = package_dirs()[1]
    for key in which:
        spec = SPECS[key]
        if not (src / spec.script).is_file():
            raise BuildError(f"missing source for the {key} FMU: {src / spec.script}")
        for mod in spec.requires:
            if importlib.util.find_spec(mod) is None:
                rel = mod.replace(".", "/") + ".py"
                raise BuildError(f"missing source for the {key} FMU: module {mod} ({rel}) not found")


def _stage_sources(stage: Path) -> list[Path]:
    """Copy the packages ``plant`` and ``fmu_src`` into ``stage`` without caches; return the copies."""
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.pyo")
    copies = []
    for d in package_dirs():
        shutil.copytree(d, stage / d.name, ignore=ignore)
        copies.append(stage / d.name)
    return copies


def _build_one(spec: FmuSpec, out_dir: Path, project: list[Path], tmp: Path) -> Path:
    """Build one FMU from the staged package copies ``project`` and move it into ``out_dir``."""
    from pythonfmu import FmuBuilder
    from pythonfmu import __version__ as pythonfmu_version

    digest, per_file = source_digest(project)  # exactly what goes into the FMU
    script = next(p for p in project if p.name == "fmu_src") / spec.script
    dest = out_dir / spec.fmu_name
    saved_path = list(sys.path)
    module = script.stem
    had_module = module in sys.modules
    try:
        built = Path(FmuBuilder.build_FMU(script, dest=tmp / spec.fmu_name, project_files=project))
        info = {
            "fmu": spec.model_name,
            "source_sha256": digest,
            "source_files": per_file,
            "pythonfmu": pythonfmu_version,
            "python": sys.version.split()[0],
            "built_utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        }
        complete_model_description(
            built,
            spec.table,
            description=spec.description,
            step_size=DEFAULT_STEP,
            capabilities=spec.capabilities,
            initial_dependencies=spec.initial_dependencies,
            extra_files={
                BUILD_INFO: json.dumps(info, indent=2, sort_keys=True).encode("utf-8"),
                REQUIREMENTS: ("\n".join(RUNTIME_REQUIREMENTS) + "\n").encode("utf-8"),
            },
        )
        _validate(built)
        out_dir.mkdir(parents=True, exist_ok=True)
        shutil.move(str(built), dest)
    except BuildError:
        raise
    except Exception as e:
        raise BuildError(f"building {spec.fmu_name} failed: {type(e).__name__}: {e}") from e
    finally:
        # pythonfmu puts the script folder on sys.path and imports the script as a top-level
        # module; undo both so that a later FMU load in this process finds its own copy.
        sys.path[:] = saved_path
        if not had_module:
            sys.modules.pop(module, None)
    return dest


def _validate(fmu_path: Path) -> None:
    """fmpy's validation of the FMU, when fmpy is installed; BuildError on any problem."""
    try:
        from fmpy.validation import validate_fmu
    except ImportError:  # fmpy is a test/master dependency, not a build requirement
        return
    problems = validate_fmu(str(fmu_path))
    if problems:
        raise BuildError(f"{fmu_path.name} fails fmpy validation:\n  " + "\n  ".join(problems))


def build_fmus(out_dir: Path, which: Sequence[str] = ("controller", "plant")) -> dict[str, Path]:
    """Build FMUs into ``out_dir``.

    Parameters
    ----------
    out_dir : pathlib.Path
        Destination folder (created).
    which : sequence of {"controller", "plant"}

    Returns
    -------
    dict of str to pathlib.Path
        FMU path by key.

    Raises
    ------
    BuildError
        A source is missing, pythonfmu failed, or the result does not validate.
    """
    out_dir = Path(out_dir)
    check_sources(which)
    with tempfile.TemporaryDirectory(prefix="uav_fmu_build_") as tmp:
        stage = Path(tmp) / "src"
        stage.mkdir()
        project = _stage_sources(stage)
        return {key: _build_one(SPECS[key], out_dir, project, Path(tmp)) for key in which}


# --- CLI ----------------------------------------------------------------------------------


def make_parser(prog: str = "build_fmu.py") -> argparse.ArgumentParser:
    """Argument parser of the build CLI."""
    p = argparse.ArgumentParser(
        prog=prog,
        description="Build the FMI 2.0 co-simulation FMUs of the UAV MPC project (UavMpcController.fmu and "
        "UavPlant.fmu) with pythonfmu, complete their modelDescription.xml (units, ranges, model structure) "
        "and check them with fmpy's validation. An FMU whose recorded source hash matches the current "
        "sources of plant/ and fmu_src/ is left alone unless --force is given.",
    )
    p.add_argument(
        "--out",
        metavar="DIR",
        type=Path,
        default=Path("dist"),
        help="folder the FMUs are written to (default: %(default)s)",
    )
    p.add_argument("--only", choices=sorted(SPECS), default=None, help="build only this FMU (default: both)")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--force", action="store_true", help="rebuild even when the FMU is up to date with the sources")
    mode.add_argument(
        "--check",
        action="store_true",
        help="build nothing; report which FMUs are stale and exit with 1 if any is, else 0",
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
    if args.check:
        stale = [k for k in which if fmu_is_stale(out / SPECS[k].fmu_name)]
        for k in which:
            print(f"{out / SPECS[k].fmu_name}: {'stale' if k in stale else 'up to date'}")
        return 1 if stale else 0
    try:
        check_sources(which)
        todo = [k for k in which if args.force or fmu_is_stale(out / SPECS[k].fmu_name)]
        for k in which:
            if k not in todo:
                print(f"{out / SPECS[k].fmu_name}: up to date (use --force to rebuild)")
        for path in build_fmus(out, todo).values():
            print(f"{path}: built")
    except BuildError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    return 0
