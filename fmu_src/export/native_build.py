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
import re
import shlex
import shutil
import struct
import subprocess
import sys
import tempfile
import zipfile
from collections.abc import Mapping, Sequence
from functools import partial
from pathlib import Path
from xml.etree import ElementTree as ET

import numpy as np

from fmu_src.export.errors import BuildError
from fmu_src.export.model_description import completed_model_description
from fmu_src.export.native_steps import COMPILE_TIMEOUT, LINUX_PLATFORM, _c_string, find_c_compiler
from fmu_src.export.specs import COMMON_FLAGS, DEFAULT_STEP, DEFAULT_STOP_TIME, SPECS, FmuSpec
from fmu_src.fmi.model_description import LOG_CATEGORIES

#: Folder of the hand-written C sources.
NATIVE_DIR = Path(__file__).resolve().parent / "native"
#: The generic wrapper and its model interface, shipped in every native FMU.
WRAPPER_SOURCES = ("fmi2_cs.c", "fmi2_model.h", "fmi2_types.h", "pyrepr.c", "pyrepr.h")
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
#: the floating-point operations of the Python it mirrors (``-O3`` vectorises, but without
#: ``-ffast-math`` it never reorders a sum, so the results are those of ``-O2``: the cross-check
#: tests hold both; B1's sample took 1.26 ms at ``-O2`` and 1.09 ms at ``-O3``); ``-s``: no symbol
#: table (and so no file names); the sources are compiled from their own folder under relative names.
CFLAGS = ("-std=c99", "-O3", "-fPIC", "-shared", "-fvisibility=hidden", "-ffp-contract=off", "-Wall", "-Wextra")
LDFLAGS = ("-s", "-Wl,-z,defs", "-lm")

#: The CoSimulation flags of a native FMU: the pythonfmu FMUs' flags, but a compiled binary needs
#: nothing installed.
NATIVE_CAPABILITIES = {**COMMON_FLAGS, "needsExecutionTool": False}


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


# --- the controller's OSQP solver, generated at build time ----------------------------------------

#: The osqp release whose generated C the workspace rewrite was written and tested against.
OSQP_VERSION = "1.1.3"
#: Arrays of the generated workspace that OSQP only reads in embedded mode 2 (patterns, permutations
#: and the index maps into the KKT matrix): shared by every instance as ``const`` data.
OSQP_SHARED_ARRAYS = frozenset(
    {
        "data_P_csc_p",
        "data_P_csc_i",
        "data_A_csc_p",
        "data_A_csc_i",
        "linsys_KKT_p",
        "linsys_KKT_i",
        "linsys_PtoKKT",
        "linsys_AtoKKT",
        "linsys_rhotoKKT",
        "linsys_P",
    }
)
_DECL = re.compile(r"^(?P<type>[A-Za-z_]\w*)\s+(?P<name>[A-Za-z_]\w*)(?:\[(?P<size>\d+)\])?\s*(?P<rest>=\s*\{.*|;)\s*$")


def _workspace_declarations(text: str) -> list[dict]:
    """The top-level declarations of OSQP's generated ``workspace.c``, in order.

    Each: ``type``, ``name``, ``size`` (None for a struct object), ``init`` (the initialiser's
    text between the braces, or None).

    Raises
    ------
    BuildError
        A line that is none of an array, a struct object, a comment or an include.
    """
    decls: list[dict] = []
    lines = text.splitlines()
    k = 0
    while k < len(lines):
        line = lines[k].rstrip()
        k += 1
        if not line or line.startswith(("#include", "/*", " *", "*/", "//")):
            continue
        m = _DECL.match(line)
        if m is None:
            raise BuildError(f"OSQP's generated workspace.c: unexpected line {k}: {line[:120]!r}")
        init = None
        if m["rest"] != ";":
            body = [m["rest"].split("{", 1)[1]]
            while not body[-1].rstrip().endswith("};"):
                if k >= len(lines):
                    raise BuildError(f"OSQP's generated workspace.c: {m['name']}'s initialiser does not end")
                body.append(lines[k])
                k += 1
            init = "\n".join(body).rstrip()[:-2]
        decls.append({"type": m["type"], "name": m["name"], "size": m["size"], "init": init})
    return decls


def osqp_instance_sources(workspace_c: str) -> dict[str, bytes]:
    """``osqp_instance.h`` and ``osqp_instance.c``: OSQP's generated workspace, one copy per instance.

    ``workspace.c`` defines the solver as global variables (one solver per process). This rewrite
    turns every global into a member of the struct ``OsqpInstance`` (the arrays OSQP only reads,
    :data:`OSQP_SHARED_ARRAYS`, stay shared ``const`` data, ``osqp_shared_<name>``), with

    * ``osqp_instance_init(w)``: the members as ``workspace.c`` initialises the globals, the
      struct objects' pointers bound to this instance's members, and the offsets of those
      pointers recorded (checked against the number of references the initialisers make);
    * ``osqp_instance_bind(w)``: after the struct was copied by value (an FMU state restored),
      every recorded pointer moved by the distance between the copy and the original.

    Raises
    ------
    BuildError
        An unexpected line in ``workspace.c`` (another osqp release).
    """
    decls = _workspace_declarations(workspace_c)
    names = {d["name"] for d in decls}
    types = {d["name"]: d["type"] for d in decls}
    ident = re.compile(r"\b(" + "|".join(sorted(names, key=len, reverse=True)) + r")\b")
    member_lines, const_lines, init_lines, scan_lines, shared_lines = [], [], [], [], []
    n_refs = 0
    for d in decls:
        t, name, size, init = d["type"], d["name"], d["size"], d["init"]
        if size is not None:
            if name in OSQP_SHARED_ARRAYS:
                if init is None:
                    raise BuildError(f"OSQP's generated workspace.c: shared array {name} has no initialiser")
                const_lines.append(f"const {t} osqp_shared_{name}[{size}] = {{{init}}};")
                shared_lines.append(f"extern const {t} osqp_shared_{name}[{size}];")
                continue
            member_lines.append(f"    {t} {name}[{size}];")
            if init is None:
                init_lines.append(f"    memset(w->{name}, 0, sizeof w->{name});")
            else:
                const_lines.append(f"static const {t} {name}_initial[{size}] = {{{init}}};")
                init_lines.append(f"    memcpy(w->{name}, {name}_initial, sizeof w->{name});")
            continue
        member_lines.append(f"    {t} {name};")
        if init is None:
            raise BuildError(f"OSQP's generated workspace.c: struct object {name} has no initialiser")

        def member(m: re.Match) -> str:
            ref = m[1]
            return f"({types[ref]} *)osqp_shared_{ref}" if ref in OSQP_SHARED_ARRAYS else f"w->{ref}"

        refs = [r for r in ident.findall(init) if r not in OSQP_SHARED_ARRAYS]
        n_refs += len(refs)
        body = ident.sub(member, init)
        init_lines.append(f"    w->{name} = ({t}){{{body}}};")
        scan_lines.append(f"    scan(w, offsetof(OsqpInstance, {name}), sizeof w->{name});")
    header = "\n".join(
        [
            "/* Written by fmu_src/export/native_build.py from the workspace.c that osqp "
            f"{OSQP_VERSION}'s code generation wrote",
            " * for the controller's QP: every global of workspace.c is a member of OsqpInstance, so that each",
            " * FMU instance has its own solver (the read-only patterns stay shared). */",
            "#ifndef OSQP_INSTANCE_H",
            "#define OSQP_INSTANCE_H",
            "#include <stddef.h>",
            '#include "types.h"',
            '#include "algebra_impl.h"',
            '#include "qdldl_interface.h"',
            f"#define OSQP_INSTANCE_POINTERS {n_refs}",
            "/* The read-only arrays, shared by every instance (OSQP_SHARED_ARRAYS of native_build.py). */",
            *shared_lines,
            "typedef struct {",
            *member_lines,
            "    /* where the pointers of the struct objects point to this instance's members */",
            "    const void *bound_to;",
            "    int n_pointers;",
            "    size_t pointer_offset[OSQP_INSTANCE_POINTERS];",
            "} OsqpInstance;",
            "/* A fresh solver, as workspace.c defines it; 0, or -1 if the pointers were not all found. */",
            "int osqp_instance_init(OsqpInstance *w);",
            "/* After w was copied from another instance's memory: its pointers to its own members. */",
            "void osqp_instance_bind(OsqpInstance *w);",
            "#endif",
            "",
        ]
    )
    source = "\n".join(
        [
            "/* Written by fmu_src/export/native_build.py: osqp's workspace per instance (osqp_instance.h) */",
            "#include <stdint.h>",
            "#include <string.h>",
            '#include "osqp_instance.h"',
            "",
            *const_lines,
            "",
            "/* Record every pointer-sized word of a struct member that points into the instance. */",
            "static void scan(OsqpInstance *w, size_t at, size_t size)",
            "{",
            "    uintptr_t lo = (uintptr_t)w, hi = lo + sizeof *w;",
            "    for (size_t k = 0; k + sizeof(void *) <= size; k += sizeof(void *)) {",
            "        uintptr_t p;",
            "        memcpy(&p, (char *)w + at + k, sizeof p);",
            "        if (p >= lo && p < hi && w->n_pointers < OSQP_INSTANCE_POINTERS)",
            "            w->pointer_offset[w->n_pointers] = at + k;",
            "        if (p >= lo && p < hi) ++w->n_pointers;",
            "    }",
            "}",
            "",
            "int osqp_instance_init(OsqpInstance *w)",
            "{",
            *init_lines,
            "    w->n_pointers = 0;",
            *scan_lines,
            "    w->bound_to = w;",
            "    return w->n_pointers == OSQP_INSTANCE_POINTERS ? 0 : -1;",
            "}",
            "",
            "void osqp_instance_bind(OsqpInstance *w)",
            "{",
            "    if (w->bound_to == (const void *)w) return;",
            "    uintptr_t from = (uintptr_t)w->bound_to, to = (uintptr_t)w;",
            "    for (int k = 0; k < w->n_pointers; ++k) {",
            "        uintptr_t p;",
            "        memcpy(&p, (char *)w + w->pointer_offset[k], sizeof p);",
            "        p = p - from + to;",
            "        memcpy((char *)w + w->pointer_offset[k], &p, sizeof p);",
            "    }",
            "    w->bound_to = w;",
            "}",
            "",
        ]
    )
    return {"osqp_instance.h": header.encode(), "osqp_instance.c": source.encode()}


def _c_array(ctype: str, name: str, values: Sequence[float] | np.ndarray, per_line: int = 12) -> list[str]:
    """A ``static const`` C array of ``values`` (doubles written to read back exactly)."""
    flat = np.asarray(values).ravel()
    fmt = _c_double if ctype == "double" else (lambda v: str(int(v)))
    items = [fmt(float(v)) if ctype == "double" else fmt(v) for v in flat]
    if not items:
        items = ["0"]
    rows = ["    " + ", ".join(items[i : i + per_line]) + "," for i in range(0, len(items), per_line)]
    return [f"static const {ctype} {name}[{max(len(flat), 1)}] = {{", *rows, "};"]


def qp_layout_header(qp: object) -> str:
    """``mpc_qp_layout.h``: the fixed sparsity layout of the controller's QP (:class:`fmu_src.mpc.qp_layout.QpLayout`).

    ``qp`` is the :class:`fmu_src.mpc.qp.LtvMpcQp` of the parameters' defaults. Besides the sizes,
    offsets, row ranges and the index maps ``pos_A``, ``pos_B``, ``pos_K``, the header gives the
    constant values of ``A``: most are fixed numbers, and the rate rows' coefficients are
    ``+-1 / dt_j`` of the grid, which the C computes from its own parameters (recorded as the
    node ``j`` and the sign; found by building the layout for two grids and comparing).
    """
    from fmu_src.mpc.qp_layout import QpLayout

    L = qp.layout
    N = L.N
    dt_a = np.ldexp(1.0, -(np.arange(N) + 1))  # 1 / dt_j = 2^(j + 1): exact, and distinct per node
    make = partial(QpLayout, L.n_x, L.n_u, N, qp.soft_index, qp.soft_scale, L.n_ko, (0, 1, 2), tuple(L.soft_rate))
    A_a = make(dt=dt_a, ad_mask=L.ad_mask, bd_mask=L.bd_mask).A
    A_b = make(dt=2.0 * dt_a, ad_mask=L.ad_mask, bd_mask=L.bd_mask).A
    if not (np.array_equal(A_a.indptr, L.A.indptr) and np.array_equal(A_a.indices, L.A.indices)):
        raise BuildError("the QP layout's pattern depends on the grid's step lengths: the native QP cannot hold it")
    varies = A_a.data != A_b.data
    dt_node = np.where(varies, np.log2(np.abs(np.where(varies, A_a.data, 1.0))).round().astype(int) - 1, -1)
    dt_sign = np.where(varies, np.sign(A_a.data), 0).astype(int)
    const = np.where(varies, 0.0, L.A.data)
    placeholders = np.zeros(L.A.nnz, bool)
    for pos in (L.pos_A, L.pos_B, L.pos_K):
        pos = np.asarray(pos).ravel()
        placeholders[pos[pos >= 0]] = True  # -1: an entry of Ad or Bd the pattern leaves out
    const[placeholders] = 0.0
    P = L.cost_matrix(qp._Q, qp._R, qp._P_N, 1.0, 1.0)
    if P.nnz != np.count_nonzero(P.diagonal()) or (P.indices != np.repeat(np.arange(L.n_z), np.diff(P.indptr))).any():
        raise BuildError("the QP's cost matrix of the defaults is not diagonal: the native QP cannot hold it")
    macros = {
        "QP_N": N,
        "QP_NX": L.n_x,
        "QP_NU": L.n_u,
        "QP_NSOFT": L.n_soft,
        "QP_NKO": L.n_ko,
        "QP_NZ": L.n_z,
        "QP_NC": L.n_c,
        "QP_NNZ_A": L.A.nnz,
        "QP_NNZ_P": P.nnz,
        "QP_IX": L.ix,
        "QP_IU": L.iu,
        "QP_ISL": L.isl,
        "QP_IA": L.ia,
        "QP_R_DYN0": L.r_dyn[0],
        "QP_R_DYN1": L.r_dyn[1],
        "QP_R_U0": L.r_u[0],
        "QP_R_U1": L.r_u[1],
        "QP_R_SOFT0": L.r_soft[0],
        "QP_R_SOFT1": L.r_soft[1],
        "QP_R_KO0": L.r_ko[0],
        "QP_R_KO1": L.r_ko[1],
        "QP_R_SLACK0": L.r_slack[0],
        "QP_R_SLACK1": L.r_slack[1],
    }
    return "\n".join(
        [
            "/* Written by fmu_src/export/native_build.py from fmu_src/mpc/qp_layout.py (QpLayout) for the",
            " * parameters' defaults: the QP's sizes, row ranges, index maps and constant values. */",
            "#ifndef MPC_QP_LAYOUT_H",
            "#define MPC_QP_LAYOUT_H",
            *(f"#define {k} {int(v)}" for k, v in macros.items()),
            *_c_array("int", "qp_soft_index", qp.soft_index),
            *_c_array("double", "qp_soft_scale", qp.soft_scale),
            *_c_array("int", "qp_soft_rate", L.soft_rate.astype(int)),
            "/* positions in A's CSC values of -Ad_j (j = 1..N-1), -Bd_j and the keep-out normals */",
            *_c_array("int", "qp_pos_A", L.pos_A),
            *_c_array("int", "qp_pos_B", L.pos_B),
            *_c_array("int", "qp_pos_K", L.pos_K),
            "/* A's constant values; where qp_A_dt_sign is +-1 the value is qp_A_dt_sign / dt[qp_A_dt_node] */",
            *_c_array("double", "qp_A_const", const),
            *_c_array("signed char", "qp_A_dt_sign", dt_sign, 40),
            *_c_array("short", "qp_A_dt_node", dt_node, 40),
            "/* the variable of each diagonal entry of P (the pattern of the defaults' weights) */",
            *_c_array("int", "qp_P_var", P.indices),
            "#endif",
            "",
        ]
    )


_OSQP_DATE = re.compile(rb"autogenerated by OSQP on [^\n]*")


def generated_osqp_solver(qp: object) -> dict[str, bytes]:
    """OSQP's C for the QP ``qp`` (a set-up :class:`fmu_src.mpc.qp.LtvMpcQp`), flat, with the per-instance workspace.

    ``codegen(..., parameters="matrices")`` of the installed osqp (offline: the sources ship inside
    the package) writes the solver's sources and ``workspace.c``; ``workspace.c`` becomes
    ``osqp_instance.c/.h`` (:func:`osqp_instance_sources`); the example ``emosqp.c`` and the
    Python wrapper are left out.

    Raises
    ------
    BuildError
        Another osqp release than :data:`OSQP_VERSION`, or the generation failed.
    """
    import osqp

    version = getattr(osqp, "__version__", "?")
    if version != OSQP_VERSION:
        raise BuildError(
            f"the native controller's solver is generated with osqp {OSQP_VERSION} (its workspace layout is "
            f"rewritten per instance); this is osqp {version}: install osqp=={OSQP_VERSION}"
        )
    files: dict[str, bytes] = {}
    with tempfile.TemporaryDirectory(prefix="uav_osqp_codegen_") as tmp:
        gen = Path(tmp) / "gen"
        try:
            qp.solver.codegen(str(gen), parameters="matrices", force_rewrite=True, compile=False, extension_name=None)
        except Exception as e:  # noqa: BLE001 - osqp raises several kinds; the build says which
            raise BuildError(f"OSQP's code generation failed: {type(e).__name__}: {e}") from None
        for path in sorted([*(gen / "src").glob("*.c"), *(gen / "inc").rglob("*.h"), gen / "osqp_configure.h"]):
            if path.name in files:
                raise BuildError(f"OSQP's generated sources hold two files named {path.name}")
            # No generation date: the same QP gives the same sources (and GUID).
            files[path.name] = _OSQP_DATE.sub(b"generated by OSQP", path.read_bytes())
        files.update(osqp_instance_sources((gen / "workspace.c").read_text(encoding="utf-8")))
    return files


def controller_constants_header() -> str:
    """``controller_constants.h``: the constants of ``fmu_src/mpc`` the C controller uses, from the Python.

    Status codes and their descriptions (:mod:`fmu_src.mpc.status`), the obstacle slots
    (:mod:`fmu_src.mpc.slots`), the plan outputs and waypoints (:mod:`fmu_src.mpc.settings`), the
    slack weights (:mod:`fmu_src.mpc.protection`), the recovery law (:mod:`fmu_src.mpc.fallback`),
    the guidance's default gains (:class:`fmu_src.mpc.guidance.GuidanceConfig`) and the SDC model's
    Taylor threshold (:mod:`fmu_src.mpc.sdc`).
    """
    from dataclasses import fields as dc_fields

    from fmu_src.mpc import fallback, guidance, protection, sdc, settings, slots, status

    gains = {f.name: f.default for f in dc_fields(guidance.GuidanceConfig) if f.name.endswith(("_gain", "_max"))}
    st = status.Status
    daa_lines = _daa_constants()
    lines = [
        "/* Written by fmu_src/export/native_build.py from fmu_src/mpc (status, slots, settings, protection,",
        " * fallback, guidance, sdc). */",
        "#ifndef CONTROLLER_CONSTANTS_H",
        "#define CONTROLLER_CONSTANTS_H",
        f"#define PLAN_POINTS {settings.PLAN_POINTS}",
        f"#define MAX_WAYPOINTS {settings.MAX_WAYPOINTS}",
        f"#define MAX_OBSTACLES {slots.MAX_OBSTACLES}",
        f"#define N_OBS_FIELDS {slots.N_OBS_FIELDS}",
        f"#define KIND_SPHERE {slots.KIND_SPHERE}",
        f"#define KIND_CYLINDER {slots.KIND_CYLINDER}",
        *_c_array("double", "slot_column_min", [slots.COLUMN_RANGES[c][0] for c in slots.REAL_COLUMNS]),
        *_c_array("double", "slot_column_max", [slots.COLUMN_RANGES[c][1] for c in slots.REAL_COLUMNS]),
        "static const char *const slot_real_columns[] = {" + ", ".join(_c_string(c) for c in slots.REAL_COLUMNS) + "};",
        f"#define SLACK_WEIGHT_QUAD {_c_double(protection.SLACK_WEIGHT[0])}",
        f"#define SLACK_WEIGHT_LIN {_c_double(protection.SLACK_WEIGHT[1])}",
        f"#define RECOVERY_OMEGA {_c_double(fallback.RECOVERY_OMEGA)}",
        f"#define RECOVERY_ZETA {_c_double(fallback.RECOVERY_ZETA)}",
        f"#define RECOVERY_SPEED_GAIN {_c_double(fallback.RECOVERY_SPEED_GAIN)}",
        f"#define GUIDANCE_HEADING_GAIN {_c_double(gains['heading_gain'])}",
        f"#define GUIDANCE_ALTITUDE_GAIN {_c_double(gains['altitude_gain'])}",
        f"#define SDC_TAYLOR_BELOW {_c_double(sdc.TAYLOR_BELOW)}",
        *daa_lines,
        *(f"#define STATUS_{s.name} ({int(s)})" for s in st),
        f"#define STATUS_MIN ({min(int(s) for s in st)})",
        f"#define STATUS_MAX ({max(int(s) for s in st)})",
        "/* Status descriptions, indexed by code - STATUS_MIN */",
        "static const char *const status_descriptions[] = {"
        + ", ".join(_c_string(st(k).description) for k in range(min(st), max(st) + 1))
        + "};",
        "#endif",
        "",
    ]
    return "\n".join(lines)


def _daa_constants() -> list[str]:
    """The remain-well-clear layer's settings that are no FMU parameters, as ``#define DAA_<NAME>`` lines.

    The defaults :class:`fmu_src.mpc.daa.DaaStage` builds its layer with: those of
    :class:`~fmu_src.mpc.bands.BandSettings` (but the look-ahead and the volume's four thresholds, which
    are parameters), :class:`~fmu_src.mpc.well_clear.WellClearVolume` (``t_coa``),
    :class:`~fmu_src.mpc.well_clear.NmacVolume`, :class:`~fmu_src.mpc.encounter.RulesOfTheAir`,
    :class:`~fmu_src.mpc.resolution.ResolutionSettings` and the keyword defaults of
    :func:`~fmu_src.mpc.resolution.performance_from_limits` (an infinite altitude limit is written as
    ``INFINITY``).
    """
    import inspect

    from fmu_src.mpc import bands, encounter, resolution, well_clear

    def literal(x: float) -> str:
        return f"({'-' if x < 0 else ''}INFINITY)" if math.isinf(x) else _c_double(float(x))

    b, rules, res = bands.BandSettings(), encounter.RulesOfTheAir(), resolution.ResolutionSettings()
    perf = {
        k: p.default
        for k, p in inspect.signature(resolution.performance_from_limits).parameters.items()
        if p.default is not inspect.Parameter.empty
    }
    reals = {
        "T_COA": well_clear.WellClearVolume().t_coa,
        "NMAC_HORIZONTAL": b.nmac.horizontal,
        "NMAC_VERTICAL": b.nmac.vertical,
        "VS_STEP": b.vs_step,
        "GS_STEP": b.gs_step,
        "PIECE_DT": b.piece_dt,
        "HEAD_ON_BAND": rules.head_on_band,
        "OVERTAKING_SECTOR": rules.overtaking_sector,
        "MAX_TRACK_CHANGE": res.max_track_change,
        "STAND_ON_TIME": res.stand_on_time,
        "CLEAR_HOLD": res.clear_hold,
        "CROSSING_RATE": res.crossing_rate,
        "RECOVERY_HYSTERESIS": res.recovery_hysteresis,
        "CLEAR_MISS_FACTOR": res.clear_miss_factor,
        **{k.upper(): v for k, v in perf.items()},
    }
    priority = [int(k) for k in res.priority]
    return [
        *(f"#define DAA_{name} {literal(value)}" for name, value in reals.items()),
        f"#define DAA_N_TRACKS {b.n_tracks}",
        f"#define DAA_EDGE_MARGIN {res.edge_margin}",
        f"#define DAA_N_PRIORITY {len(priority)}",
        "#define DAA_PRIORITY {" + ", ".join(map(str, priority + [0] * (3 - len(priority)))) + "}",
    ]


def nn_weights_header(nn: object) -> str:
    """``nn_weights.h``: the network of prediction models 1 and 2 (an :class:`fmu_src.mpc.nn.NnModel`) as C data.

    The weights are those the pythonfmu FMU would load: the ``.npz`` given to ``build_fmu.py --nn``,
    or the shipped default weights. Inference only: layer sizes, weights, biases, the
    normalisation, the kind, and the airframe the network was trained for (checked at
    initialisation as :func:`fmu_src.mpc.prediction.checked_network` does).
    """
    from fmu_src.mpc.nn import N_IN, N_OUT

    sizes = list(nn.layer_sizes)
    lines = [
        "/* Written by fmu_src/export/native_build.py from the network's .npz (fmu_src/mpc/nn.py NnModel). */",
        "#ifndef NN_WEIGHTS_H",
        "#define NN_WEIGHTS_H",
        f"#define NN_WEIGHTS_KIND {'NN_FULL' if nn.kind == 'full' else 'NN_RESIDUAL'}",
        f"#define NN_LAYERS {len(nn.weights)}",
        f"#define NN_IN {N_IN}",
        f"#define NN_OUT {N_OUT}",
        f"#define NN_MAX_WIDTH {max(sizes)}",
        *_c_array("int", "nn_sizes", sizes),
    ]
    for i, (W, b) in enumerate(zip(nn.weights, nn.biases)):
        lines += _c_array("double", f"nn_w{i}", W, 6) + _c_array("double", f"nn_b{i}", b, 6)
    layers = range(len(nn.weights))
    lines += [
        "static const double *const nn_weights[NN_LAYERS] = {" + ", ".join(f"nn_w{i}" for i in layers) + "};",
        "static const double *const nn_biases[NN_LAYERS] = {" + ", ".join(f"nn_b{i}" for i in layers) + "};",
        *_c_array("double", "nn_in_mean", nn.in_mean, 7),
        *_c_array("double", "nn_in_std", nn.in_std, 7),
        *_c_array("double", "nn_out_mean", nn.out_mean, 6),
        *_c_array("double", "nn_out_std", nn.out_std, 6),
        "/* mass, J_xx, J_yy, J_zz, g, rho, CdA_x, CdA_y, CdA_z of the training data's airframe */",
        *_c_array(
            "double",
            "nn_trained_for",
            [getattr(nn.params, n) for n in ("mass", "J_xx", "J_yy", "J_zz", "g", "rho", "CdA_x", "CdA_y", "CdA_z")],
            9,
        ),
        "#endif",
        "",
    ]
    return "\n".join(lines)


def _type_indices(table: Sequence) -> dict[str, int]:
    """Each variable's index in the array of its type, as :func:`variables_header` numbers them."""
    counts: dict[str, int] = {}
    out = {}
    for v in table:
        out[v.name] = counts.get(v.type, 0)
        counts[v.type] = out[v.name] + 1
    return out


def controller_io_header(spec: FmuSpec) -> str:
    """``controller_io.h``: where the controller model finds its repeated variables in the typed value arrays.

    The waypoints (``wpJJ_n_a``, ``wpJJ_fly_over``), the obstacle slots (``obsI_<column>``), the
    state and wind inputs, the commands and the plan points, by the variable table's names
    (:mod:`fmu_src.fmi.variables`, :mod:`fmu_src.mpc.slots`, :mod:`plant.state`).
    """
    from fmu_src.fmi.variables import WIND_INPUTS
    from fmu_src.mpc.settings import MAX_WAYPOINTS, PLAN_POINTS
    from fmu_src.mpc.slots import MAX_OBSTACLES, SLOT_COLUMNS
    from plant.state import INPUT_NAMES, STATE_NAMES

    idx = _type_indices(spec.table)
    types = {v.name: v.type for v in spec.table}

    def of(names: Sequence[str], kind: str) -> list[int]:
        wrong = [n for n in names if types.get(n) != kind]
        if wrong:
            raise BuildError(f"{spec.model_name}: variables {wrong} are not {kind} variables of the table")
        return [idx[n] for n in names]

    wp = [f"wp{j:02d}_n_{a}" for j in range(MAX_WAYPOINTS) for a in "xyz"]
    slot_real = [f"obs{i}_{c}" for i in range(MAX_OBSTACLES) for c in SLOT_COLUMNS[2:]]
    plan = [f"plan{j:02d}_n_{a}" for j in range(PLAN_POINTS) for a in "xyz"]
    return "\n".join(
        [
            "/* Written by fmu_src/export/native_build.py from fmu_src/fmi/variables.py: the controller's repeated",
            " * variables, as indices into the typed arrays of ModelValues. */",
            "#ifndef CONTROLLER_IO_H",
            "#define CONTROLLER_IO_H",
            *_c_array("int", "io_wp_r", of(wp, "Real")),
            *_c_array("int", "io_wp_fly_over_i", of([f"wp{j:02d}_fly_over" for j in range(MAX_WAYPOINTS)], "Integer")),
            *_c_array("int", "io_obs_active_b", of([f"obs{i}_active" for i in range(MAX_OBSTACLES)], "Boolean")),
            *_c_array("int", "io_obs_kind_i", of([f"obs{i}_kind" for i in range(MAX_OBSTACLES)], "Integer")),
            *_c_array("int", "io_obs_real_r", of(slot_real, "Real")),
            *_c_array("int", "io_state_r", of(list(STATE_NAMES), "Real")),
            *_c_array("int", "io_wind_r", of([v.name for v in WIND_INPUTS], "Real")),
            *_c_array("int", "io_command_r", of(list(INPUT_NAMES), "Real")),
            *_c_array("int", "io_plan_r", of(plan, "Real")),
            "#endif",
            "",
        ]
    )


def controller_generated_files(nn_weights: Path | None = None) -> dict[str, bytes]:
    """The generated sources of the native controller, by file name.

    From the Python controller of the parameters' defaults (:func:`fmu_src.fmi.config.build_controller`):
    OSQP's solver for its QP (:func:`generated_osqp_solver`: the sparsity pattern and the KKT
    factorisation's ordering, so ``horizon_steps`` is fixed to its default), the QP layout
    (:func:`qp_layout_header`); the constants (:func:`controller_constants_header`), the
    variable indices (:func:`controller_io_header`), the network of prediction models 1 and 2
    (:func:`nn_weights_header`: ``nn_weights``, else the shipped default weights, as the pythonfmu
    FMU loads them) and the compiled kernels' source ``fmu_src/mpc/native/mpc_kernels.c``.

    Raises
    ------
    BuildError
        The weights are not usable, or as :func:`generated_osqp_solver`.
    """
    from fmu_src.fmi.config import build_controller
    from fmu_src.mpc import kernels
    from fmu_src.mpc.nn import NnModel, NnWeightsError, load_default

    try:
        nn = load_default() if nn_weights is None else NnModel.load(nn_weights)
    except (OSError, NnWeightsError) as e:
        raise BuildError(f"the native controller's network weights {nn_weights or 'default'}: {e}") from None
    ctrl = build_controller({}, None, None)
    files = generated_osqp_solver(ctrl.qp)
    files["mpc_qp_layout.h"] = qp_layout_header(ctrl.qp).encode()
    files["controller_constants.h"] = controller_constants_header().encode()
    files["controller_io.h"] = controller_io_header(SPECS["controller"]).encode()
    files["nn_weights.h"] = nn_weights_header(nn).encode()
    files["mpc_kernels.c"] = kernels.SOURCE.read_bytes()
    return files


#: Headers a model's sources need besides the table, written at build time, by spec key.
_GENERATED = {"plant": {"plant_constants.h": plant_constants_header, "numpy_ziggurat.h": ziggurat_header}}


def has_native_model(spec: FmuSpec) -> bool:
    """Whether ``spec`` has a C model for the native build."""
    return bool(spec.native_sources)


def native_sources(spec: FmuSpec, nn_weights: Path | None = None) -> dict[str, bytes]:
    """Every file of ``sources/`` but ``fmu_guid.h``, by file name (``nn_weights``: the controller's network).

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
    if spec.key == "controller":
        generated = controller_generated_files(nn_weights)
        clash = sorted(set(generated) & set(files))
        if clash:
            raise BuildError(f"{spec.fmu_name}: generated sources {clash} clash with the hand-written ones")
        files.update(generated)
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


def build_native_fmu(spec: FmuSpec, out_dir: Path, nn_weights: Path | None = None) -> Path:
    """Build ``<out_dir>/<model>.fmu`` natively: the binary for this machine, its sources, the model description.

    ``nn_weights``: the controller's network weights (``--nn``; default: the shipped ones).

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
    files = native_sources(spec, nn_weights)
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
        if nn_weights is not None and spec.key == "controller":
            data = Path(nn_weights).read_bytes()
            info["nn_weights"] = {"file": Path(nn_weights).name, "sha256": hashlib.sha256(data).hexdigest()}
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


def build_native_fmus(
    out_dir: Path, which: Sequence[str] = ("controller", "plant"), nn_weights: Path | None = None
) -> dict[str, Path]:
    """Build the native FMUs ``which`` (keys of :data:`~fmu_src.export.specs.SPECS`) into ``out_dir``.

    ``nn_weights``: the controller's network weights (default: the shipped ones).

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
    return {k: build_native_fmu(SPECS[k], Path(out_dir), nn_weights) for k in which}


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
    """Whether a native FMU with this ``build_info.json`` is older than its sources (or not buildable now).

    The controller's sources include its generated solver (regenerated here, about 2 s); a controller
    built with other network weights than the shipped ones (``--nn``) counts as stale.
    """
    try:
        return info.get("source_sha256") != native_digest(native_sources(spec))
    except BuildError:
        return True
