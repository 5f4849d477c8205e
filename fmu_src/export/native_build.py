"""The native build: an FMU whose binary is C compiled with the system C compiler, no Python inside.

Each native FMU is the generic FMI 2.0 co-simulation wrapper ``native/fmi2_cs.c`` around one
model's C sources (:attr:`~fmu_src.export.specs.FmuSpec.native_sources`), with headers written
here at build time from the Python definitions, so that the two builds cannot disagree:

* ``fmu_variables.h``: the variable table (:mod:`fmu_src.fmi.variables`): names, value
  references (= table index), types, causalities, variabilities, start values, ranges, units;
* ``fmu_guid.h``: the GUID of the model description, which ``fmi2Instantiate`` checks;
* ``fmu_model.h``: which model header the wrapper includes;
* the model's own generated headers (the plant: ``plant_constants.h`` from
  :mod:`plant.turbulence` and :mod:`plant.integrators`, ``numpy_ziggurat.h`` from numpy).

The model description comes from the same code as the pythonfmu one
(:func:`fmu_src.export.model_description.completed_model_description` over a skeleton with the
table's variables), with ``needsExecutionTool="false"`` and a ``SourceFiles`` list: the FMU
also carries its C sources under ``sources/``, so that a tool on another platform can compile it.
The GUID hashes the model description and the sources.
"""

from __future__ import annotations

import datetime
import hashlib
import json
import math
import platform
import shlex
import shutil
import struct
import subprocess
import sys
import tempfile
import zipfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from xml.etree import ElementTree as ET

import numpy as np

from fmu_src.export.errors import BuildError
from fmu_src.export.model_description import completed_model_description
from fmu_src.export.native_steps import COMPILE_TIMEOUT, LINUX_PLATFORM, _c_string, find_c_compiler
from fmu_src.export.specs import DEFAULT_STEP, DEFAULT_STOP_TIME, SPECS, FmuSpec
from fmu_src.fmi.model_description import LOG_CATEGORIES

#: Folder of the hand-written C sources.
NATIVE_DIR = Path(__file__).resolve().parent / "native"
#: The generic wrapper and its model interface, shipped in every native FMU.
WRAPPER_SOURCES = ("fmi2_cs.c", "fmi2_model.h")
#: Archive folder of the C sources (FMI 2.0 source FMU).
SOURCES = "sources"
#: Archive name of the build record (the same member as the pythonfmu build's).
BUILD_INFO = "resources/build_info.json"
#: Backend recorded in ``build_info.json``.
BACKEND = "native"
#: Sub-folder of the build's output folder that receives the native FMUs (same file names as the
#: pythonfmu ones, so that both builds sit side by side).
NATIVE_SUBDIR = "native"
#: Tool name written to the model description.
GENERATION_TOOL = "uavmpc native build (fmu_src/export/native_build.py)"
#: Flags of the binary build. ``-ffp-contract=off``: no fused multiply-add, so that the C does
#: the floating-point operations of the Python it mirrors; ``-s``: no symbol table (and so no
#: file names); the sources are compiled from their own folder under relative names.
CFLAGS = ("-std=c99", "-O2", "-fPIC", "-shared", "-fvisibility=hidden", "-ffp-contract=off", "-Wall", "-Wextra")
LDFLAGS = ("-s", "-Wl,-z,defs", "-lm")

#: The CoSimulation flags of a native FMU.
NATIVE_CAPABILITIES = {
    "needsExecutionTool": False,  # a compiled binary: nothing to install
    "canHandleVariableCommunicationStepSize": True,
    "canInterpolateInputs": False,
    "canRunAsynchronuously": False,
    "canBeInstantiatedOnlyOncePerProcess": False,
    "canNotUseMemoryManagementFunctions": True,
    "providesDirectionalDerivative": False,
    "canGetAndSetFMUstate": True,
    "canSerializeFMUstate": True,
}


def _c_double(x: float) -> str:
    """A C literal of ``x`` that reads back as the same double (Python's shortest repr)."""
    if not math.isfinite(x):
        raise BuildError(f"non-finite constant {x!r} cannot be written to C")
    text = repr(float(x))
    return text if any(c in text for c in ".e") else text + ".0"


def variables_header(spec: FmuSpec) -> str:
    """``fmu_variables.h``: the variable table of ``spec`` for the wrapper and the model.

    Value reference = table index, as in the pythonfmu build. Each variable gets its index in
    the array of its type (``R_<name>``, ``I_<name>``, ``B_<name>``).

    Raises
    ------
    BuildError
        A type without a C representation (only Real, Integer and Boolean are), or a name that
        is not a C identifier.
    """
    counts = {"Real": 0, "Integer": 0, "Boolean": 0}
    rows, macros = [], []
    for v in spec.table:
        if v.type not in counts:
            raise BuildError(
                f"variable {v.name}: type {v.type!r} has no native representation; allowed: {list(counts)}"
            )
        if not v.name.isidentifier():
            raise BuildError(f"variable {v.name!r} is not a C identifier")
        index = counts[v.type]
        counts[v.type] += 1
        macros.append(f"#define {v.type[0]}_{v.name} {index}")
        lo, hi = (v.min, v.max) if v.type != "Boolean" else (None, None)
        rows.append(
            "    {"
            + ", ".join(
                [
                    _c_string(v.name),
                    f"'{v.type[0]}'",
                    f"'{v.causality[0]}'",
                    f"'{v.variability[0]}'",
                    str(index),
                    _c_double(float(v.start)),
                    str(int(lo is not None)),
                    str(int(hi is not None)),
                    _c_double(float(lo)) if lo is not None else "0.0",
                    _c_double(float(hi)) if hi is not None else "0.0",
                    _c_string(v.unit),
                ]
            )
            + "},"
        )
    return "\n".join(
        [
            f"/* Written by fmu_src/export/native_build.py from fmu_src/fmi/variables.py for {spec.model_name}. */",
            "#ifndef FMU_VARIABLES_H",
            "#define FMU_VARIABLES_H",
            f"#define MODEL_IDENTIFIER {_c_string(spec.model_name)}",
            f"#define MODEL_NVARS {len(spec.table)}",
            f"#define MODEL_NR {counts['Real']}",
            f"#define MODEL_NI {counts['Integer']}",
            f"#define MODEL_NB {counts['Boolean']}",
            "#define MODEL_LOG_CATEGORIES " + ", ".join(_c_string(c) for c in LOG_CATEGORIES),
            f"#define MODEL_LOG_CATEGORY_LIST {_c_string(', '.join(LOG_CATEGORIES))}",
            *macros,
            "static const ModelVariable model_variables[MODEL_NVARS] = {",
            *rows,
            "};",
            "#endif",
            "",
        ]
    )


def plant_constants_header() -> str:
    """``plant_constants.h``: the constants of :mod:`plant.turbulence` and :mod:`plant.integrators` the C plant uses."""
    from plant import integrators, turbulence

    def array(values: tuple[float, ...] | list[float]) -> str:
        return "{" + ", ".join(_c_double(float(x)) for x in values) + "}"

    poe = turbulence.POE_SIGMA_FT_S
    n = len(turbulence.POE_ALTITUDES_FT)
    sigma_rows = [array([0.0] * n)] + [array(poe[turbulence.Intensity(k)]) for k in (1, 2, 3)]
    w20 = [0.0] + [turbulence.W20_KNOTS[turbulence.Intensity(k)] for k in (1, 2, 3)]
    return "\n".join(
        [
            "/* Written by fmu_src/export/native_build.py from plant/turbulence.py and plant/integrators.py. */",
            "#ifndef PLANT_CONSTANTS_H",
            "#define PLANT_CONSTANTS_H",
            f"#define TURB_FT {_c_double(turbulence.FT)}",
            f"#define TURB_KNOT {_c_double(turbulence.KNOT)}",
            f"#define TURB_LOW_ALTITUDE_FT {_c_double(turbulence.LOW_ALTITUDE_FT)}",
            f"#define TURB_MEDIUM_ALTITUDE_FT {_c_double(turbulence.MEDIUM_ALTITUDE_FT)}",
            f"#define TURB_HIGH_ALTITUDE_SCALE_FT {_c_double(turbulence.HIGH_ALTITUDE_SCALE_FT)}",
            f"#define TURB_MIN_HEIGHT_FT {_c_double(turbulence.MIN_HEIGHT_FT)}",
            f"#define TURB_MIN_AIRSPEED {_c_double(turbulence.MIN_AIRSPEED)}",
            f"#define PLANT_QUATERNION_TOLERANCE {_c_double(integrators.QUATERNION_TOLERANCE)}",
            f"#define TURB_POE_N {n}",
            f"static const double TURB_W20_KNOTS[4] = {array(w20)};",
            f"static const double TURB_POE_ALTITUDES_FT[TURB_POE_N] = {array(turbulence.POE_ALTITUDES_FT)};",
            "static const double TURB_POE_SIGMA_FT_S[4][TURB_POE_N] = {" + ", ".join(sigma_rows) + "};",
            "#endif",
            "",
        ]
    )


# --- numpy's ziggurat tables --------------------------------------------------------------

#: numpy's constants of the normal ziggurat (numpy/random/src/distributions/ziggurat_constants.h:
#: ziggurat_nor_r and ziggurat_nor_inv_r), as numpy writes them.
ZIGGURAT_R = "3.6541528853610087963519472518"
ZIGGURAT_INV_R = "0.27366123732975827203338247596"


def _ar_members(data: bytes) -> dict[str, bytes]:
    """The members of a Unix ``ar`` archive (GNU format: ``/`` names and a ``//`` name table)."""
    if not data.startswith(b"!<arch>\n"):
        raise BuildError("not an ar archive")
    out, names, pos = {}, b"", 8
    while pos + 60 <= len(data):
        header = data[pos : pos + 60]
        name, size = header[:16].decode().strip(), int(header[48:58].decode().strip())
        body = data[pos + 60 : pos + 60 + size]
        if name == "//":
            names = body
        elif name.startswith("/") and name[1:].isdigit():
            start = int(name[1:])
            out[names[start : names.index(b"/\n", start)].decode()] = body
        elif name not in ("/", "/SYM64/"):
            out[name.rstrip("/")] = body
        pos += 60 + size + (size & 1)
    return out


def _elf_symbols(obj: bytes, wanted: tuple[str, ...]) -> dict[str, bytes]:
    """The bytes of the named data symbols of an ELF64 little-endian relocatable object."""
    if obj[:4] != b"\x7fELF" or obj[4] != 2 or obj[5] != 1:
        raise BuildError("not an ELF64 little-endian object")
    shoff = struct.unpack_from("<Q", obj, 0x28)[0]
    shentsize, shnum = struct.unpack_from("<HH", obj, 0x3A)
    sections = [struct.unpack_from("<IIQQQQIIQQ", obj, shoff + i * shentsize) for i in range(shnum)]
    found = {}
    for symtab in (s for s in sections if s[1] == 2):  # SHT_SYMTAB
        strtab = sections[symtab[6]]
        for off in range(symtab[4], symtab[4] + symtab[5], 24):
            name, _info, _other, shndx, value, size = struct.unpack_from("<IBBHQQ", obj, off)
            end = obj.index(b"\0", strtab[4] + name)
            symbol = obj[strtab[4] + name : end].decode()
            if symbol in wanted and 0 < shndx < len(sections):
                base = sections[shndx][4]
                found[symbol] = obj[base + value : base + value + size]
    return found


def numpy_ziggurat_tables() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """numpy's own ziggurat tables ``ki_double``, ``wi_double``, ``fi_double`` (256 each).

    Read from the ``libnpyrandom.a`` that numpy ships for C extensions, so that the native
    plant's normals are numpy's bit for bit (tests/test_native_plant.py checks the draws).

    Raises
    ------
    BuildError
        The library or the tables are not where numpy keeps them.
    """
    lib = Path(np.__file__).resolve().parent / "random" / "lib" / "libnpyrandom.a"
    wanted = ("ki_double", "wi_double", "fi_double")
    try:
        members = _ar_members(lib.read_bytes())
        found: dict[str, bytes] = {}
        for obj in members.values():
            if obj[:4] == b"\x7fELF":
                found.update(_elf_symbols(obj, wanted))
    except (OSError, BuildError, ValueError, struct.error) as e:
        raise BuildError(
            f"the native plant needs numpy's ziggurat tables from {lib} (numpy's C library for "
            f"extensions, installed with numpy {np.__version__}): {e}"
        ) from None
    if set(found) != set(wanted) or any(len(found[k]) != 256 * 8 for k in wanted):
        raise BuildError(
            f"{lib}: the ziggurat tables {list(wanted)} of 256 entries were not found (got {sorted(found)})"
        )
    return (
        np.frombuffer(found["ki_double"], "<u8").copy(),
        np.frombuffer(found["wi_double"], "<f8").copy(),
        np.frombuffer(found["fi_double"], "<f8").copy(),
    )


def ziggurat_header() -> str:
    """``numpy_ziggurat.h``: numpy's normal ziggurat tables (:func:`numpy_ziggurat_tables`)."""
    ki, wi, fi = numpy_ziggurat_tables()

    def rows(values: list[str]) -> list[str]:
        return ["    " + ", ".join(values[i : i + 4]) + "," for i in range(0, len(values), 4)]

    return "\n".join(
        [
            f"/* Written by fmu_src/export/native_build.py: numpy {np.__version__}'s ziggurat tables. */",
            "#ifndef NUMPY_ZIGGURAT_H",
            "#define NUMPY_ZIGGURAT_H",
            "#include <stdint.h>",
            f"#define NUMPY_ZIGGURAT_R {ZIGGURAT_R}",
            f"#define NUMPY_ZIGGURAT_INV_R {ZIGGURAT_INV_R}",
            "static const uint64_t numpy_ki[256] = {",
            *rows([f"{int(k)}ull" for k in ki]),
            "};",
            "static const double numpy_wi[256] = {",
            *rows([_c_double(float(x)) for x in wi]),
            "};",
            "static const double numpy_fi[256] = {",
            *rows([_c_double(float(x)) for x in fi]),
            "};",
            "#endif",
            "",
        ]
    )


#: Headers a model's sources need besides the table, written at build time, by spec key.
_GENERATED = {"plant": {"plant_constants.h": plant_constants_header, "numpy_ziggurat.h": ziggurat_header}}


def has_native_model(spec: FmuSpec) -> bool:
    """Whether ``spec`` has a C model for the native build (the controller's C port comes later)."""
    return bool(spec.native_sources)


def native_sources(spec: FmuSpec) -> dict[str, bytes]:
    """Every file of ``sources/`` but ``fmu_guid.h``, by file name.

    Raises
    ------
    BuildError
        ``spec`` has no native model, or a C source is missing.
    """
    if not has_native_model(spec):
        raise BuildError(
            f"{spec.fmu_name}: there is no native build of this FMU yet (its C model is not written: issue 15); "
            "build it with --backend python"
        )
    files = {}
    for name in (*WRAPPER_SOURCES, *spec.native_sources):
        path = NATIVE_DIR / name
        try:
            files[name] = path.read_bytes()
        except OSError as e:
            raise BuildError(f"{spec.fmu_name}: missing C source {path} ({e.strerror})") from None
    header = next((n for n in spec.native_sources if n.endswith("_model.h")), None)
    if header is None:
        raise BuildError(f"{spec.fmu_name}: native_sources name no <model>_model.h")
    files["fmu_model.h"] = f'/* Written by fmu_src/export/native_build.py. */\n#include "{header}"\n'.encode()
    files["fmu_variables.h"] = variables_header(spec).encode()
    for name, make in _GENERATED.get(spec.key, {}).items():
        files[name] = make().encode()
    return dict(sorted(files.items()))


def native_digest(files: Mapping[str, bytes]) -> str:
    """SHA-256 over the sources (name and content of each), the source part of the GUID."""
    h = hashlib.sha256()
    for name in sorted(files):
        h.update(f"{name}\0{hashlib.sha256(files[name]).hexdigest()}\n".encode())
    return h.hexdigest()


def _skeleton(spec: FmuSpec, source_names: list[str]) -> bytes:
    """A model description with the table's variables, as pythonfmu writes one, for the completion."""
    root = ET.Element(
        "fmiModelDescription",
        fmiVersion="2.0",
        modelName=spec.model_name,
        guid="",
        generationTool=GENERATION_TOOL,
        generationDateAndTime="",
        author="UAV MPC project",
    )
    cosim = ET.SubElement(root, "CoSimulation", modelIdentifier=spec.model_name)
    files = ET.SubElement(cosim, "SourceFiles")
    for name in source_names:
        ET.SubElement(files, "File", name=name)
    variables = ET.SubElement(root, "ModelVariables")
    for i, v in enumerate(spec.table):
        sv = ET.SubElement(
            variables,
            "ScalarVariable",
            name=v.name,
            valueReference=str(i),
            causality=v.causality,
            variability=v.variability,
        )
        ET.SubElement(sv, v.type)
    return ET.tostring(root, encoding="UTF-8", xml_declaration=True)


def native_model_description(spec: FmuSpec, files: Mapping[str, bytes]) -> bytes:
    """The completed model description of the native FMU (GUID from it and the sources' digest)."""
    c_files = sorted(n for n in (*files, "fmu_guid.h") if n.endswith(".c"))
    return completed_model_description(
        _skeleton(spec, c_files),
        spec.table,
        description=spec.description,
        step_size=DEFAULT_STEP,
        stop_time=DEFAULT_STOP_TIME,
        capabilities=NATIVE_CAPABILITIES,
        initial_dependencies=spec.initial_dependencies,
        source_digest=native_digest(files),
    )


def binary_platform() -> tuple[str, str]:
    """``(FMI platform folder, file suffix)`` of the binary this machine builds.

    Raises
    ------
    BuildError
        Not Linux x86-64, the one platform the binary build supports here (the FMU's
        ``sources/`` compile elsewhere).
    """
    if sys.platform.startswith("linux") and platform.machine().lower() in ("x86_64", "amd64"):
        return LINUX_PLATFORM, ".so"
    raise BuildError(
        f"the native binary build is for Linux x86-64 (this is {sys.platform} {platform.machine()}); "
        "the FMU's sources/ compile on other platforms"
    )


def compile_sources(sources_dir: Path, out: Path, cc: list[str] | None = None) -> str:
    """Compile the ``.c`` files of ``sources_dir`` into the shared library ``out``; the compiler used.

    Raises
    ------
    BuildError
        No C compiler, or compiling failed (the command and the compiler's last lines).
    """
    cc = find_c_compiler() if cc is None else cc
    if cc is None:
        raise BuildError(
            "the native build needs a C compiler (C99 with libm): none found; set CC, or install cc, gcc or clang "
            "(the pythonfmu build, --backend python, needs none)"
        )
    c_files = sorted(p.name for p in sources_dir.glob("*.c"))
    cmd = [*cc, *CFLAGS, "-I.", "-o", str(out.resolve()), *c_files, *LDFLAGS]
    try:
        r = subprocess.run(cmd, cwd=sources_dir, capture_output=True, text=True, timeout=COMPILE_TIMEOUT)
    except (OSError, subprocess.TimeoutExpired) as e:
        raise BuildError(f"running the C compiler {shlex.join(cc)} failed: {e}") from None
    if r.returncode != 0 or not out.is_file():
        tail = "\n".join((r.stderr or r.stdout).strip().splitlines()[-20:])
        raise BuildError(f"compiling the native FMU failed (exit {r.returncode}): {shlex.join(cmd)}\n{tail}")
    return Path(cc[0]).name


def guid_of(model_description: bytes) -> str:
    """The GUID attribute of a model description."""
    return ET.fromstring(model_description).get("guid", "")


def build_native_fmu(spec: FmuSpec, out_dir: Path) -> Path:
    """Build ``<out_dir>/<model>.fmu`` natively: the binary for this machine, its sources, the model description.

    Returns
    -------
    pathlib.Path
        The FMU.

    Raises
    ------
    BuildError
        No native model, a missing source, no C compiler, a failed compile, or an FMU that
        fmpy's validation rejects.
    """
    files = native_sources(spec)
    xml = native_model_description(spec, files)
    guid = guid_of(xml)
    files = dict(files)
    files["fmu_guid.h"] = (
        f"/* Written by fmu_src/export/native_build.py: the GUID of modelDescription.xml. */\n"
        f"#define MODEL_GUID {_c_string(guid)}\n"
    ).encode()
    folder, suffix = binary_platform()
    with tempfile.TemporaryDirectory(prefix="uav_fmu_native_build_") as tmp:
        src = Path(tmp) / SOURCES
        src.mkdir()
        for name, data in files.items():
            (src / name).write_bytes(data)
        binary = Path(tmp) / f"{spec.model_name}{suffix}"
        compiler = compile_sources(src, binary)
        info = {
            "fmu": spec.model_name,
            "backend": BACKEND,
            "source_sha256": native_digest({k: v for k, v in files.items() if k != "fmu_guid.h"}),
            "guid": guid,
            "compiler": compiler,
            "cflags": [*CFLAGS, *LDFLAGS],
            "python": sys.version.split()[0],
            "numpy": np.__version__,
            "built_utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        }
        members = {
            "modelDescription.xml": xml,
            f"binaries/{folder}/{spec.model_name}{suffix}": binary.read_bytes(),
            **{f"{SOURCES}/{n}": data for n, data in files.items()},
            BUILD_INFO: json.dumps(info, indent=2, sort_keys=True).encode(),
        }
        fmu = Path(tmp) / spec.fmu_name
        with zipfile.ZipFile(fmu, "w", zipfile.ZIP_DEFLATED) as z:
            for name, data in members.items():
                zi = zipfile.ZipInfo(name, date_time=(1980, 1, 1, 0, 0, 0))
                zi.compress_type = zipfile.ZIP_DEFLATED
                zi.external_attr = 0o100644 << 16
                zi.create_system = 3
                z.writestr(zi, data)
        _validate(fmu)
        out_dir.mkdir(parents=True, exist_ok=True)
        dest = out_dir / spec.fmu_name
        shutil.move(str(fmu), dest)
    return dest


def build_native_fmus(out_dir: Path, which: Sequence[str] = ("plant",)) -> dict[str, Path]:
    """Build the native FMUs ``which`` (keys of :data:`~fmu_src.export.specs.SPECS`) into ``out_dir``.

    Returns
    -------
    dict of str to pathlib.Path
        FMU path by key.

    Raises
    ------
    BuildError
        An unknown key, or as :func:`build_native_fmu`.
    """
    unknown = [k for k in which if k not in SPECS]
    if unknown:
        raise BuildError(f"unknown FMU(s) {unknown}; choose from {sorted(SPECS)}")
    return {k: build_native_fmu(SPECS[k], Path(out_dir)) for k in which}


def _validate(fmu: Path) -> None:
    """fmpy's validation of the FMU, when fmpy is installed; BuildError on any problem."""
    try:
        from fmpy.validation import validate_fmu
    except ImportError:
        return
    problems = validate_fmu(str(fmu))
    if problems:
        raise BuildError(f"{fmu.name} (native) fails fmpy validation:\n  " + "\n  ".join(problems))


def native_is_stale(info: Mapping, spec: FmuSpec) -> bool:
    """Whether a native FMU with this ``build_info.json`` is older than its sources (or not buildable now)."""
    try:
        return info.get("source_sha256") != native_digest(native_sources(spec))
    except BuildError:
        return True
