"""The build's two C steps: the native-host proxy in front of pythonfmu's binary, and the controller's kernels.

The native-host step (Linux): pythonfmu's binary leaves every Python symbol undefined, so only
a Python process can load it. :func:`native_host_step` compiles ``fmu_src/export/native/pythonfmu_proxy.c``
with the system C compiler into ``binaries/linux64/<model>.so``, with the FMU's variables and
the build interpreter (:mod:`fmu_src.export.pyenv`) written into two generated headers, and keeps
pythonfmu's binary next to it as ``<model>.pythonfmu.so``.

The kernels step (controller FMU): :func:`kernels_step` compiles ``fmu_src/mpc/native/mpc_kernels.c``
(see :mod:`fmu_src.mpc.kernels`) into ``binaries/<platform>/uavmpc_kernels.<ext>``.

Neither raises for want of a compiler, headers or libpython: the result says ``skipped`` and why.
Each result records the SHA-256 of the C source it compiled, so that an FMU built from an older
C source is stale (:func:`fmu_src.export.sources.fmu_is_stale`) although it does not ship that source.
"""

from __future__ import annotations

import hashlib
import platform
import shlex
import subprocess
import sys
import sysconfig
import tempfile
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

from fmu_src.export.errors import BuildError
from fmu_src.fmi.model_description import LOG_CATEGORIES
from fmu_src.mpc import kernels
from fmu_src.mpc.kernels import KernelError, find_c_compiler

#: Folder of the ``fmu_src`` package this build belongs to.
_FMU_SRC = Path(__file__).resolve().parents[1]

#: The C source of the native-host proxy, relative to the ``fmu_src`` package.
NATIVE_PROXY_SOURCE = "export/native/pythonfmu_proxy.c"
#: The C source of the controller's kernels, relative to the ``fmu_src`` package.
KERNELS_SOURCE = kernels.SOURCE.relative_to(_FMU_SRC).as_posix()
#: The C source each step compiles, by its key in ``build_info.json``.
COMPILED_SOURCES = {"native_host": NATIVE_PROXY_SOURCE, "kernels": KERNELS_SOURCE}
#: The project's headers each compiled source includes: they count in its digest.
COMPILED_HEADERS = {NATIVE_PROXY_SOURCE: ("export/native/fmi2_types.h",)}


def compiled_sha256(fmu_src_dir: Path, rel: str) -> str | None:
    """SHA-256 of the compiled source ``rel`` (under ``fmu_src_dir``) and its project headers; None if missing."""
    h = hashlib.sha256()
    try:
        for r in (rel, *COMPILED_HEADERS.get(rel, ())):
            h.update((fmu_src_dir / r).read_bytes())
    except OSError:
        return None
    return h.hexdigest()

#: Modes of the native-host and kernels steps: try and warn on failure, fail the build, or leave it out.
NATIVE_HOST_MODES = ("auto", "require", "off")

#: FMI 2.0 platform folder of the Linux x86-64 binary (the one pythonfmu ships).
LINUX_PLATFORM = "linux64"

#: Seconds the C compiler may take for the proxy (and, in :mod:`.native_build`, for a native FMU: the
#: controller with OSQP's generated solver takes about 10 s at -O3 on an idle core, minutes on a machine
#: whose cores are shared ten ways; the bound only stops a compiler that hangs).
COMPILE_TIMEOUT = 600.0


def _c_string(text: str) -> str:
    """A C string literal of ``text`` (UTF-8 bytes; quotes, backslashes and non-ASCII escaped)."""
    out = []
    for b in text.encode("utf-8"):
        if b in b'"\\?':
            out.append("\\" + chr(b))
        elif 0x20 <= b < 0x7F:
            out.append(chr(b))
        else:
            out.append(f"\\{b:03o}")
    return '"' + "".join(out) + '"'


@dataclass(frozen=True)
class NativeHostResult:
    """Outcome of the native-host step or the kernels step for one FMU.

    Attributes
    ----------
    status : {"proxy", "compiled", "skipped"}
        ``proxy``: the FMU's Linux binary is the proxy; ``compiled``: the kernels are in the
        FMU; ``skipped``: left out (pythonfmu's binary as built; numpy arithmetic).
    reason : str
        Why it was skipped ("" for ``proxy``).
    files : dict of str to bytes
        Archive members to replace or add.
    compiler : str
        The compiler command used ("" if none).
    source_sha256 : str
        SHA-256 of the C source compiled into ``files`` ("" if nothing was compiled).
    """

    status: str
    reason: str = ""
    files: dict[str, bytes] = field(default_factory=dict)
    compiler: str = ""
    source_sha256: str = ""

    def record(self) -> dict[str, str]:
        """The entry of ``build_info.json``."""
        return {
            "status": self.status,
            "reason": self.reason,
            "compiler": self.compiler,
            "source_sha256": self.source_sha256,
        }


_C_TYPES = {"Real": "R", "Integer": "I", "Boolean": "B", "String": "S"}


def proxy_variables_header(model_description: bytes, source_digest: str = "", state_envelope: bool = False) -> str:
    """The C table of the FMU's variables for the native-host proxy (``proxy_variables.h``).

    Generated from the ``modelDescription.xml`` pythonfmu wrote, whose variables the build
    checks against the variable table (:mod:`fmu_src.fmi.variables`), so that the proxy's checks of
    value references, types, causalities and variabilities cannot disagree with either.

    Parameters
    ----------
    model_description : bytes
        ``modelDescription.xml``.
    source_digest : str
        SHA-256 of the sources, which a serialised FMU state must carry (see
        :func:`fmu_src.fmi.model_description.encode_fmu_state`).
    state_envelope : bool
        Whether the slave serialises its state in that format (the project's adapters do), so
        that the proxy checks the header of the bytes given to ``fmi2DeSerializeFMUstate``.

    Returns
    -------
    str
        C source: ``PROXY_NVARS``, ``proxy_vars[]`` (name, type, causality, variability, in
        value-reference order), ``PROXY_MODEL_IDENTIFIER``, ``PROXY_SOURCE_DIGEST``,
        ``PROXY_STATE_ENVELOPE``.

    Raises
    ------
    BuildError
        The value references are not ``0 .. n-1`` in order, or a type is unknown.
    """
    from xml.etree import ElementTree as ET

    root = ET.fromstring(model_description)
    cosim = root.find("CoSimulation")
    model = cosim.get("modelIdentifier", "") if cosim is not None else ""
    rows = []
    for i, sv in enumerate(root.iter("ScalarVariable")):
        kind = next((c.tag for c in sv if c.tag in _C_TYPES), None)
        if kind is None or sv.get("valueReference") != str(i):
            raise BuildError(f"variable {sv.get('name')!r}: value reference {sv.get('valueReference')} / type {kind}")
        causality = sv.get("causality", "local")
        variability = sv.get("variability", "continuous")
        rows.append(
            f"    {{{_c_string(sv.get('name', ''))}, '{_C_TYPES[kind]}', '{causality[0]}', '{variability[0]}'}},"
        )
    return "\n".join(
        [
            "/* Written by fmu_src/export/native_steps.py from modelDescription.xml; value reference = index. */",
            f"#define PROXY_MODEL_IDENTIFIER {_c_string(model)}",
            f"#define PROXY_SOURCE_DIGEST {_c_string(source_digest)}",
            f"#define PROXY_STATE_ENVELOPE {int(state_envelope)}",
            "#define PROXY_LOG_CATEGORIES " + "".join(f"{_c_string(c)}, " for c in LOG_CATEGORIES),
            f"#define PROXY_LOG_CATEGORY_LIST {_c_string(', '.join(LOG_CATEGORIES))}",
            f"#define PROXY_NVARS {len(rows)}",
            "static const ProxyVar proxy_vars[PROXY_NVARS + 1] = {",
            *rows,
            '    {"", 0, 0, 0},',
            "};",
            "",
        ]
    )


def native_host_step(
    fmu_path: Path, model_name: str, env: dict, source_digest: str = "", state_envelope: bool = False
) -> NativeHostResult:
    """Compile the native-host proxy for one FMU built by pythonfmu.

    Parameters
    ----------
    fmu_path : pathlib.Path
        The FMU as pythonfmu wrote it (read only).
    model_name : str
        Model identifier = file stem of the binary.
    env : dict
        :func:`fmu_src.export.pyenv.python_environment` of the build interpreter.
    source_digest, state_envelope
        See :func:`proxy_variables_header`.

    Returns
    -------
    NativeHostResult
        With ``status == "proxy"``, ``files`` holds ``binaries/linux64/<model>.so`` (the proxy)
        and ``binaries/linux64/<model>.pythonfmu.so`` (pythonfmu's binary). Otherwise
        ``status == "skipped"`` and ``reason`` says what is missing; nothing raises.
    """
    binary = f"binaries/{LINUX_PLATFORM}/{model_name}.so"
    backend = f"{model_name}.pythonfmu.so"
    if not sys.platform.startswith("linux"):
        return NativeHostResult("skipped", f"the native-host step is for Linux builds (this is {sys.platform})")
    if platform.machine().lower() not in ("x86_64", "amd64"):
        return NativeHostResult(
            "skipped", f"pythonfmu's {LINUX_PLATFORM} binary is x86-64, this is {platform.machine()}"
        )
    with zipfile.ZipFile(fmu_path) as z:
        if binary not in z.namelist():
            return NativeHostResult("skipped", f"the FMU has no {binary}")
        original = z.read(binary)
        model_description = z.read("modelDescription.xml")
    source = _FMU_SRC / NATIVE_PROXY_SOURCE
    if not source.is_file():
        return NativeHostResult(
            "skipped", f"missing {source} (fmu_src/export/native/*.c must be installed as package data)"
        )
    libpython = env["python"]["libpython"]
    if not libpython:
        return NativeHostResult(
            "skipped",
            f"the build interpreter {sys.executable} has no shared libpython (libpython"
            f"{sysconfig.get_python_version()}.so; Py_ENABLE_SHARED={sysconfig.get_config_var('Py_ENABLE_SHARED')})",
        )
    includes = list(dict.fromkeys(sysconfig.get_paths()[k] for k in ("include", "platinclude")))
    if not (Path(includes[0]) / "Python.h").is_file():
        return NativeHostResult(
            "skipped", f"no Python.h in {includes[0]} (install the Python development headers, e.g. python3-dev)"
        )
    cc = find_c_compiler()
    if cc is None:
        return NativeHostResult("skipped", "no C compiler found (set CC, or install cc, gcc or clang)")
    config = "\n".join(
        [
            "/* Written by fmu_src/export/native_steps.py for this FMU and this build interpreter. */",
            f"#define PROXY_LIBPYTHON {_c_string(libpython)}",
            f"#define PROXY_EXECUTABLE {_c_string(env['python']['executable'])}",
            f"#define PROXY_BACKEND {_c_string(backend)}",
            "#define PROXY_SITE_DIRS " + "".join(f"{_c_string(d)}, " for d in env["site_packages"]),
            "",
        ]
    )
    with tempfile.TemporaryDirectory(prefix="uav_fmu_native_") as tmp:
        (Path(tmp) / "proxy_config.h").write_text(config, encoding="utf-8")
        try:
            table = proxy_variables_header(model_description, source_digest, state_envelope)
        except (BuildError, ValueError) as e:  # ValueError: ElementTree's ParseError
            return NativeHostResult("skipped", f"cannot read the variables of {fmu_path.name}: {e}")
        (Path(tmp) / "proxy_variables.h").write_text(table, encoding="utf-8")
        out = Path(tmp) / f"{model_name}.so"
        cmd = [
            *cc,
            "-shared",
            "-fPIC",
            "-O2",
            "-std=gnu11",
            "-fvisibility=hidden",
            "-Wall",
            f"-I{tmp}",
            *(f"-I{d}" for d in includes),
            "-o",
            str(out),
            str(source),
            "-Wl,--no-undefined",  # no Python symbol may be linked: all are looked up at run time
            "-Wl,-z,nodelete",  # stays loaded after dlclose: the pool of recycled instances lives here
            "-ldl",
            "-lpthread",
        ]
        proxy_sha256 = compiled_sha256(_FMU_SRC, NATIVE_PROXY_SOURCE)
        try:
            r = subprocess.run(cmd, capture_output=True, text=True, timeout=COMPILE_TIMEOUT)
        except (OSError, subprocess.TimeoutExpired) as e:
            return NativeHostResult("skipped", f"running the C compiler failed: {e}", compiler=shlex.join(cc))
        if r.returncode != 0 or not out.is_file():
            tail = "\n".join((r.stderr or r.stdout).strip().splitlines()[-15:])
            return NativeHostResult(
                "skipped",
                f"compiling {source.name} failed (exit {r.returncode}): {shlex.join(cmd)}\n{tail}",
                compiler=shlex.join(cc),
            )
        proxy = out.read_bytes()
    return NativeHostResult(
        "proxy",
        files={binary: proxy, f"binaries/{LINUX_PLATFORM}/{backend}": original},
        compiler=shlex.join(cc),
        source_sha256=proxy_sha256,
    )


def kernels_step() -> NativeHostResult:
    """Compile the controller's kernels (:mod:`fmu_src.mpc.kernels`) for this platform.

    Returns
    -------
    NativeHostResult
        With ``status == "compiled"``, ``files`` holds ``binaries/<platform>/uavmpc_kernels.<ext>``;
        otherwise ``status == "skipped"`` and ``reason`` says why. Nothing raises.
    """
    plat = kernels.fmi_platform()
    if plat is None:
        return NativeHostResult("skipped", f"no FMI platform folder for {sys.platform}")
    cc = find_c_compiler()
    if cc is None:
        return NativeHostResult("skipped", "no C compiler found (set CC, or install cc, gcc or clang)")
    if not kernels.SOURCE.is_file():
        return NativeHostResult("skipped", f"missing {kernels.SOURCE} (fmu_src/mpc/native/*.c must be installed)")
    kernels_sha256 = compiled_sha256(_FMU_SRC, KERNELS_SOURCE)
    with tempfile.TemporaryDirectory(prefix="uav_fmu_kernels_") as tmp:
        out = kernels.fmu_library(Path(tmp))
        try:
            kernels.compile_library(out, cc)
            kernels.Kernels(out)  # loads, and has this source's ABI
        except KernelError as e:
            return NativeHostResult("skipped", str(e), compiler=shlex.join(cc))
        member = f"binaries/{plat}/{out.name}"
        return NativeHostResult(
            "compiled", files={member: out.read_bytes()}, compiler=shlex.join(cc), source_sha256=kernels_sha256
        )
