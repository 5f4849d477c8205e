"""Which files each FMU ships, their digest, and whether a built FMU is stale.

An FMU ships the import closure of its adapter script, found statically: every module of the
packages ``plant`` and ``fmu_src`` that the script imports, directly or through the modules it
imports (``import x``, ``from x import y``, relative imports, also inside functions), with the
``__init__.py`` of every package on the way, plus the data files of its spec
(:attr:`~fmu_src.export.specs.FmuSpec.data`). A module added later and imported from an adapter
is picked up without editing a list; what no adapter imports (the build, the other adapter, the
library modules this FMU does not use) stays out.

The digest recorded in ``build_info.json`` (and hashed into the GUID) covers exactly those
files, so that an edit marks only the FMUs that ship the edited file stale.
"""

from __future__ import annotations

import ast
import functools
import hashlib
import json
import zipfile
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path

import fmu_src
import plant
from fmu_src.export import native_steps
from fmu_src.export.errors import BuildError
from fmu_src.export.specs import SPECS, FmuSpec

#: The packages an FMU's modules come from; imports of anything else are the host Python's.
PACKAGES = ("plant", "fmu_src")

#: Archive name of the build record in an FMU.
BUILD_INFO = "resources/build_info.json"


def package_dirs() -> tuple[Path, Path]:
    """Folders of the imported packages ``plant`` and ``fmu_src`` (works for installed copies)."""
    return Path(plant.__file__).resolve().parent, Path(fmu_src.__file__).resolve().parent


def _root_map(roots: Sequence[Path] | None) -> dict[str, Path]:
    """Package folder by package name, of :data:`PACKAGES` only."""
    dirs = package_dirs() if roots is None else roots
    return {Path(d).name: Path(d) for d in dirs if Path(d).name in PACKAGES}


def _archive_name(path: Path, roots: Mapping[str, Path]) -> str:
    """``<package>/<relative path>`` of a file under one of ``roots``."""
    for name, root in roots.items():
        if path.is_relative_to(root):
            return f"{name}/{path.relative_to(root).as_posix()}"
    raise BuildError(f"{path} is not in the packages {sorted(roots)} ({', '.join(map(str, roots.values()))})")


def _candidates(module: str, roots: Mapping[str, Path]) -> list[Path]:
    """The files that can hold ``module``, in Python's order (a package before a module)."""
    top, *rest = module.split(".")
    base = roots[top].joinpath(*rest)
    return [base / "__init__.py"] + ([base.with_name(rest[-1] + ".py")] if rest else [])


def _module_file(module: str, roots: Mapping[str, Path]) -> Path | None:
    """The file of ``module`` under ``roots``, None if there is none (or not one of :data:`PACKAGES`)."""
    if module.split(".")[0] not in roots:
        return None
    return next((p for p in _candidates(module, roots) if p.is_file()), None)


def _imports(path: Path, module: str) -> Iterator[tuple[str, bool, int]]:
    """``(module name, must exist, line)`` of every import in the file of ``module``.

    ``from x import y`` gives ``x`` (must exist) and ``x.y`` (a submodule if there is such a
    file, else a name defined in ``x``). Every statement counts, also inside functions and
    ``if TYPE_CHECKING:`` blocks: shipping a module too many is harmless, one too few is not.
    """
    try:
        st = path.stat()
        found = _parsed_imports(str(path), module, st.st_mtime_ns, st.st_size)
    except OSError as e:
        raise BuildError(f"cannot read the imports of {path}: {type(e).__name__}: {e}") from None
    yield from found


@functools.lru_cache(maxsize=1024)
def _parsed_imports(path: str, module: str, mtime_ns: int, size: int) -> tuple[tuple[str, bool, int], ...]:
    """:func:`_imports` of one version of a file (the key holds its modification time and size, so
    an edited file is parsed again): a build checks its sources more than once, and each parse of
    the whole closure costs about 0.4 s."""
    return tuple(_parse_imports(Path(path), module))


def _parse_imports(path: Path, module: str) -> Iterator[tuple[str, bool, int]]:
    """The imports of ``path`` (see :func:`_imports`), parsed from the file."""
    try:
        tree = ast.parse(path.read_bytes(), filename=str(path))
    except (OSError, SyntaxError, ValueError) as e:
        raise BuildError(f"cannot read the imports of {path}: {type(e).__name__}: {e}") from None
    package = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, True, node.lineno
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - (node.level - 1)] if node.level <= len(package) else []
                if not base:
                    raise BuildError(f"{path}, line {node.lineno}: relative import beyond the top-level package")
                source = ".".join([*base, *([node.module] if node.module else [])])
            else:
                source = node.module or ""
            yield source, True, node.lineno
            for alias in node.names:
                if alias.name != "*":
                    yield f"{source}.{alias.name}", False, node.lineno


def import_closure(script: Path, roots: Sequence[Path] | None = None) -> dict[str, Path]:
    """The modules of :data:`PACKAGES` that ``script`` needs at run time, by module name.

    Parameters
    ----------
    script : pathlib.Path
        A module file under one of ``roots`` (an adapter script).
    roots : sequence of pathlib.Path, optional
        Package folders; default :func:`package_dirs`.

    Returns
    -------
    dict of str to pathlib.Path
        ``script`` itself, every module it imports directly or indirectly, and the
        ``__init__.py`` of every package on the way.

    Raises
    ------
    BuildError
        A module is imported that has no file (naming the importing file and line), or a file
        cannot be parsed.
    """
    root_map = _root_map(roots)
    rel = _archive_name(Path(script), root_map)
    start = rel.removesuffix(".py").removesuffix("/__init__").replace("/", ".")
    found: dict[str, Path] = {}
    todo: list[tuple[str, bool, str]] = [(start, True, str(script))]
    while todo:
        module, must_exist, where = todo.pop()
        top = module.split(".")[0]
        if module in found or top not in PACKAGES:
            continue
        path = _module_file(module, root_map)
        if path is None:
            if not must_exist:
                continue  # a name defined in the package, not a submodule
            if top not in root_map:
                raise BuildError(f"{where} imports {module}, but the package folders {sorted(root_map)} have no {top}")
            tried = " or ".join(_archive_name(p, root_map) for p in _candidates(module, root_map))
            raise BuildError(f"{where} imports {module}, but there is no {tried}")
        found[module] = path
        parts = module.split(".")
        todo += [(".".join(parts[:i]), False, where) for i in range(1, len(parts))]  # the packages on the way
        here = _archive_name(path, root_map)
        todo += [(name, must, f"{here}, line {line},") for name, must, line in _imports(path, module)]
    return dict(sorted(found.items()))


def _spec(spec: FmuSpec | str) -> FmuSpec:
    if isinstance(spec, FmuSpec):
        return spec
    if spec not in SPECS:
        raise BuildError(f"unknown FMU {spec!r}; choose from {sorted(SPECS)}")
    return SPECS[spec]


def source_files(spec: FmuSpec | str, roots: Sequence[Path] | None = None) -> dict[str, Path]:
    """The files one FMU ships under ``resources/``, by ``<package>/<relative path>``.

    The import closure of the adapter (:func:`import_closure`) and the spec's data files.

    Parameters
    ----------
    spec : FmuSpec or str
        The FMU, or its key in :data:`~fmu_src.export.specs.SPECS`.
    roots : sequence of pathlib.Path, optional
        Package folders; default :func:`package_dirs`.

    Raises
    ------
    BuildError
        The adapter script, a module it imports or a declared data file is missing.
    """
    spec = _spec(spec)
    root_map = _root_map(roots)
    script = root_map["fmu_src"] / spec.script
    if not script.is_file():
        raise BuildError(f"missing source for the {spec.key} FMU: {script}")
    try:
        files = {_archive_name(p, root_map): p for p in import_closure(script, roots).values()}
    except BuildError as e:
        raise BuildError(f"missing source for the {spec.key} FMU: {e}") from None
    for pattern in spec.data:
        package, _, rest = pattern.partition("/")
        found = sorted(p for p in root_map[package].glob(rest) if p.is_file()) if package in root_map else []
        if not found:
            where = root_map.get(package, f"the packages {sorted(root_map)}")
            raise BuildError(f"missing source for the {spec.key} FMU: data file {pattern!r} matches nothing in {where}")
        files.update({_archive_name(p, root_map): p for p in found})
    return dict(sorted(files.items()))


def source_digest(spec: FmuSpec | str, roots: Sequence[Path] | None = None) -> tuple[str, dict[str, str]]:
    """SHA-256 over the files one FMU ships: of each file, and of the sorted list of (name, file hash).

    Parameters
    ----------
    spec, roots
        As in :func:`source_files`.

    Returns
    -------
    (str, dict)
        Overall hex digest, and the hex digest of every file by name.
    """
    per_file = {name: hashlib.sha256(p.read_bytes()).hexdigest() for name, p in source_files(spec, roots).items()}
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
    """Whether an FMU must be rebuilt: missing, without build info, built from other sources than
    the ones it ships now, with a binary compiled from another C source, or built without a C
    compiler where there is one now.

    A native FMU (``"backend": "native"`` in its build info) is compared with its C sources and
    the headers generated from the variable table (:func:`fmu_src.export.native_build.native_is_stale`).

    The sources compared are that FMU's own (:func:`source_files`, the FMU found by the model
    name in its ``build_info.json``): an edit of a file the FMU does not ship leaves it fresh.
    The C sources of the proxy and the kernels are not shipped; each step records the hash of
    the one it compiled. A compiler where there was none: the native-host proxy and the
    controller's kernels were left out for want of one, and a rebuild adds them. Steps skipped
    for other reasons (turned off, no Python headers) do not make it stale.

    Parameters
    ----------
    fmu_path : pathlib.Path
    roots : sequence of pathlib.Path, optional
        Package folders to hash; default :func:`package_dirs`.
    """
    info = read_build_info(Path(fmu_path))
    spec = next((s for s in SPECS.values() if info and s.model_name == info.get("fmu")), None)
    if info is None or spec is None:
        return True
    if info.get("backend") == "native":  # compiled C: its sources are the C files and generated headers
        from fmu_src.export.native_build import native_is_stale

        return native_is_stale(info, spec)
    try:
        if info.get("source_sha256") != source_digest(spec, roots)[0]:
            return True
    except BuildError:  # the sources are broken now: the rebuild says how
        return True
    src = _root_map(roots).get("fmu_src", package_dirs()[1])
    steps = {k: info.get(k) or {} for k in native_steps.COMPILED_SOURCES}
    for key, rel in native_steps.COMPILED_SOURCES.items():
        compiled = steps[key].get("status") in ("proxy", "compiled")
        if compiled and steps[key].get("source_sha256") != native_steps.compiled_sha256(src, rel):
            return True
    no_compiler = any(st.get("status") == "skipped" and st.get("reason", "").startswith("no C compiler")
                      for st in steps.values())  # fmt: skip
    return no_compiler and native_steps.find_c_compiler() is not None
