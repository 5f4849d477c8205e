"""Build the controller and plant FMUs: pythonfmu, then a completed model description.

The logic behind ``build_fmu.py`` and ``uavmpc build``, one job per module:

* :mod:`.specs`: what each FMU is (adapter, model name, variable table, data files,
  capability flags, default experiment);
* :mod:`.sources`: which files each FMU ships (the static import closure of its adapter in
  the packages ``plant`` and ``fmu_src``, located from the imported modules so that an
  installed, non-editable project builds too, plus its data files), their digest, and
  whether a built FMU is stale;
* :mod:`.pyenv`: the build interpreter (shared libpython, site-packages), recorded for hosts;
* :mod:`.native_steps`: the two C steps, the native-host proxy (Linux; compiled from
  ``fmu_src/export/native/pythonfmu_proxy.c``, so that a C/C++ host can load the FMU) and the
  controller's kernels (``fmu_src/mpc/native/mpc_kernels.c``, loaded with ctypes); without a C
  compiler each is skipped with a :class:`NativeHostWarning` or :class:`KernelsWarning`;
* :mod:`.model_description`: completes the ``modelDescription.xml`` pythonfmu wrote;
* :mod:`.native_build`: the native build (``--backend native``): the generic FMI 2.0 C wrapper
  ``native/fmi2_cs.c`` around a model's C sources, headers generated from the variable table,
  compiled with the system C compiler, with the sources in the FMU's ``sources/``;
* :mod:`.builder`: stages each FMU's files, runs the steps and validates the result;
* :mod:`.cli`: the command line.

Besides its sources under ``resources/``, each FMU gets ``resources/build_info.json`` (the
SHA-256 over the files it ships, used by :func:`fmu_is_stale`, and the outcome of the C
steps), ``resources/requirements.txt`` (the runtime packages, for ``pythonfmu deploy``) and
``resources/python_env.json`` (the interpreter that built it). No FMU ships this package.

Examples
--------
>>> from pathlib import Path
>>> from fmu_src.export import build_fmus
>>> build_fmus(Path("dist"), which=("plant",))  # doctest: +SKIP
{'plant': PosixPath('dist/UavPlant.fmu')}
"""

from __future__ import annotations

from fmu_src.export.builder import PYTHON_ENV, REQUIREMENTS, build_fmus, check_sources
from fmu_src.export.cli import main, make_parser
from fmu_src.export.errors import BuildError, KernelsWarning, NativeHostWarning
from fmu_src.export.native_build import NATIVE_SUBDIR, build_native_fmu, build_native_fmus, has_native_model
from fmu_src.export.native_steps import (
    COMPILE_TIMEOUT,
    LINUX_PLATFORM,
    NATIVE_HOST_MODES,
    NATIVE_PROXY_SOURCE,
    NativeHostResult,
    find_c_compiler,
    kernels_step,
    native_host_step,
    proxy_variables_header,
)
from fmu_src.export.pyenv import RUNTIME_REQUIREMENTS, find_libpython, python_environment, site_package_dirs
from fmu_src.export.sources import (
    BUILD_INFO,
    PACKAGES,
    fmu_is_stale,
    import_closure,
    package_dirs,
    read_build_info,
    source_digest,
    source_files,
)
from fmu_src.export.specs import DEFAULT_STEP, DEFAULT_STOP_TIME, SPECS, FmuSpec

__all__ = [
    "BUILD_INFO",
    "COMPILE_TIMEOUT",
    "DEFAULT_STEP",
    "DEFAULT_STOP_TIME",
    "LINUX_PLATFORM",
    "NATIVE_HOST_MODES",
    "NATIVE_PROXY_SOURCE",
    "NATIVE_SUBDIR",
    "PACKAGES",
    "PYTHON_ENV",
    "REQUIREMENTS",
    "RUNTIME_REQUIREMENTS",
    "SPECS",
    "BuildError",
    "FmuSpec",
    "KernelsWarning",
    "NativeHostResult",
    "NativeHostWarning",
    "build_fmus",
    "build_native_fmu",
    "build_native_fmus",
    "check_sources",
    "find_c_compiler",
    "find_libpython",
    "fmu_is_stale",
    "has_native_model",
    "import_closure",
    "kernels_step",
    "main",
    "make_parser",
    "native_host_step",
    "package_dirs",
    "proxy_variables_header",
    "python_environment",
    "read_build_info",
    "site_package_dirs",
    "source_digest",
    "source_files",
]
