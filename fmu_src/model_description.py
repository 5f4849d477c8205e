"""Map the declarative variable tables onto FMI 2.0: pythonfmu variables and the model description.

Two uses, one mapping:

* at run time, :func:`register_table` registers every :class:`~fmu_src.variables.FmuVar`
  of a table on a pythonfmu slave, in table order (so value reference = table index);
* at build time, :func:`complete_model_description` rewrites the ``modelDescription.xml``
  that pythonfmu wrote (no units, no ranges, no ``InitialUnknowns``, no dependencies) so
  that ``fmpy.validation.validate_fmu`` finds no problem.

Only the standard library and pythonfmu are imported, so this module also runs inside an FMU.
"""

from __future__ import annotations

import math
import os
import tempfile
import zipfile
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any
from xml.etree import ElementTree as ET

from pythonfmu import Fmi2Slave
from pythonfmu.enums import Fmi2Causality, Fmi2Variability
from pythonfmu.variables import Boolean, Integer, Real, ScalarVariable

from fmu_src.variables import FmuVar

#: SI base-unit exponents of every unit a table may use (FMI 2.0 ``BaseUnit`` attributes).
UNIT_BASE: dict[str, dict[str, int]] = {
    "m": {"m": 1},
    "s": {"s": 1},
    "kg": {"kg": 1},
    "rad": {"rad": 1},
    "N": {"kg": 1, "m": 1, "s": -2},
    "N.m": {"kg": 1, "m": 2, "s": -2},
    "m/s": {"m": 1, "s": -1},
    "m/s2": {"m": 1, "s": -2},
    "rad/s": {"rad": 1, "s": -1},
    "kg.m2": {"kg": 1, "m": 2},
    "kg/m3": {"kg": 1, "m": -3},
    "m2": {"m": 2},
}

#: Display units offered to importing tools: ``(name, factor)`` with display = factor * value.
DISPLAY_UNITS: dict[str, tuple[tuple[str, float], ...]] = {
    "rad": (("deg", 180.0 / math.pi),),
    "rad/s": (("deg/s", 180.0 / math.pi),),
    "m/s": (("km/h", 3.6), ("kn", 3600.0 / 1852.0)),
}

#: Capability flags of the ``CoSimulation`` element of FMI 2.0 (boolean attributes only).
COSIM_FLAGS = frozenset(
    {
        "needsExecutionTool",
        "canHandleVariableCommunicationStepSize",
        "canInterpolateInputs",
        "canRunAsynchronuously",
        "canBeInstantiatedOnlyOncePerProcess",
        "canNotUseMemoryManagementFunctions",
        "canGetAndSetFMUstate",
        "canSerializeFMUstate",
        "providesDirectionalDerivative",
    }
)

_TYPES: dict[str, type[ScalarVariable]] = {"Real": Real, "Integer": Integer, "Boolean": Boolean}


class ModelDescriptionError(ValueError):
    """The model description written by pythonfmu does not match the variable table."""


# --- run time: register a table on a pythonfmu slave ---------------------------------------


def fmi_variable(var: FmuVar, getter: Callable[[], Any], setter: Callable[[Any], None] | None) -> ScalarVariable:
    """The pythonfmu scalar variable of one table entry.

    Parameters
    ----------
    var : FmuVar
        Table entry; ``type`` selects Real, Integer or Boolean.
    getter, setter : callable
        Accessors of the value; ``setter`` may be None for outputs.

    Returns
    -------
    pythonfmu.variables.ScalarVariable
    """
    try:
        cls = _TYPES[var.type]
    except KeyError:
        raise ModelDescriptionError(f"variable {var.name}: type {var.type!r} not in {sorted(_TYPES)}") from None
    return cls(
        var.name,
        causality=Fmi2Causality[var.causality],
        variability=Fmi2Variability[var.variability],
        description=var.description,
        getter=getter,
        setter=setter,
    )


def register_table(
    slave: Fmi2Slave,
    table: Sequence[FmuVar],
    values: dict[str, Any],
    on_set: Callable[[FmuVar, Any], None] | None = None,
) -> None:
    """Register every variable of ``table`` on ``slave``, in table order.

    The values live in ``values`` (a dict by variable name, filled with the start values
    here). Inputs and parameters get a setter; ``on_set(var, value)`` is called instead of
    storing when given, so the slave can refuse or log a set.

    Parameters
    ----------
    slave : pythonfmu.Fmi2Slave
    table : sequence of FmuVar
    values : dict
        Receives ``{name: start}``; the getters read from it.
    on_set : callable, optional
        ``on_set(var, value)`` handles a set of a parameter (it may refuse it); inputs are
        stored directly (dozens per communication step: no hook on that path).
    """
    for var in table:
        values[var.name] = var.start

        def getter(name: str = var.name) -> Any:
            return values[name]

        setter = None
        if var.causality in ("input", "parameter"):
            if on_set is None or var.causality == "input":

                def setter(value: Any, name: str = var.name) -> None:
                    values[name] = value

            else:

                def setter(value: Any, v: FmuVar = var) -> None:
                    on_set(v, value)

        slave.register_variable(fmi_variable(var, getter, setter))


# --- build time: complete modelDescription.xml ---------------------------------------------


def _fmt(value: float | bool, vtype: str) -> str:
    if vtype == "Boolean":
        return "true" if value else "false"
    if vtype == "Integer":
        return str(int(value))
    return repr(float(value))


def _check_table(table: Sequence[FmuVar]) -> None:
    names = [v.name for v in table]
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise ModelDescriptionError(f"duplicate variable names in the table: {dup}")
    for v in table:
        if v.unit and v.unit not in UNIT_BASE:
            raise ModelDescriptionError(
                f"variable {v.name}: unit {v.unit!r} has no definition; known: {sorted(UNIT_BASE)}"
            )
        if v.type == "Boolean" and (v.min is not None or v.max is not None):
            raise ModelDescriptionError(f"variable {v.name}: a Boolean cannot have min/max")
        if v.type == "Boolean" and v.unit:
            raise ModelDescriptionError(f"variable {v.name}: a Boolean cannot have a unit")
        if v.type == "Integer" and v.unit:
            raise ModelDescriptionError(f"variable {v.name}: an Integer cannot have a unit in FMI 2.0")
        if v.min is not None and v.max is not None and v.min > v.max:
            raise ModelDescriptionError(f"variable {v.name}: min {v.min} > max {v.max}")
        below = v.min is not None and v.start < v.min
        above = v.max is not None and v.start > v.max
        if v.type != "Boolean" and v.causality in ("parameter", "input") and (below or above):
            raise ModelDescriptionError(f"variable {v.name}: start {v.start} outside [{v.min}, {v.max}]")


def _match_variables(root: ET.Element, table: Sequence[FmuVar]) -> list[ET.Element]:
    """Check that pythonfmu wrote the table's variables in table order; return the elements."""
    mv = root.find("ModelVariables")
    if mv is None:
        raise ModelDescriptionError("modelDescription.xml has no ModelVariables")
    elems = list(mv.findall("ScalarVariable"))
    if len(elems) != len(table):
        raise ModelDescriptionError(f"modelDescription.xml has {len(elems)} variables, the table {len(table)}")
    for i, (el, var) in enumerate(zip(elems, table)):
        child = el.find(var.type)
        got = (el.get("name"), el.get("valueReference"), el.get("causality"), el.get("variability"))
        want = (var.name, str(i), var.causality, var.variability)
        if got != want or child is None:
            raise ModelDescriptionError(
                f"variable {i + 1} of modelDescription.xml is (name, valueReference, causality, variability) = "
                f"{got}, type {[c.tag for c in el]}; the table says {want}, type {var.type}"
            )
    return elems


def _unit_definitions(units: Iterable[str]) -> ET.Element:
    ud = ET.Element("UnitDefinitions")
    for name in sorted(set(units)):
        unit = ET.SubElement(ud, "Unit", name=name)
        ET.SubElement(unit, "BaseUnit", {k: str(e) for k, e in UNIT_BASE[name].items()})
        for dname, factor in DISPLAY_UNITS.get(name, ()):
            ET.SubElement(unit, "DisplayUnit", name=dname, factor=f"{factor:.16g}")
    return ud


def _model_structure(table: Sequence[FmuVar], initial_dependencies: Mapping[str, Sequence[str]] | None) -> ET.Element:
    index = {v.name: i + 1 for i, v in enumerate(table)}
    knowns = {v.name for v in table if v.causality in ("parameter", "input")}
    outputs = [v for v in table if v.causality == "output"]
    ms = ET.Element("ModelStructure")
    if outputs:
        out = ET.SubElement(ms, "Outputs")
        for v in outputs:
            # Outputs are computed in doStep from inputs sampled at the step start: no direct feedthrough.
            ET.SubElement(out, "Unknown", index=str(index[v.name]), dependencies="")
        init = ET.SubElement(ms, "InitialUnknowns")
        for v in outputs:  # every output has initial="calculated" (no initial attribute written)
            attrib = {"index": str(index[v.name])}
            if initial_dependencies is not None and v.name in initial_dependencies:
                deps = initial_dependencies[v.name]
                bad = [d for d in deps if d not in knowns]
                if bad:
                    raise ModelDescriptionError(
                        f"initial dependencies of {v.name}: {bad} are not parameters or inputs of the table"
                    )
                attrib["dependencies"] = " ".join(str(i) for i in sorted({index[d] for d in deps}))
            ET.SubElement(init, "Unknown", attrib)
    if initial_dependencies is not None:
        unknown = set(initial_dependencies) - {v.name for v in outputs}
        if unknown:
            raise ModelDescriptionError(f"initial dependencies given for non-outputs: {sorted(unknown)}")
    return ms


def completed_model_description(
    xml: bytes,
    table: Sequence[FmuVar],
    *,
    description: str | None = None,
    step_size: float | None = None,
    stop_time: float | None = None,
    capabilities: Mapping[str, bool] | None = None,
    initial_dependencies: Mapping[str, Sequence[str]] | None = None,
) -> bytes:
    """Complete a pythonfmu ``modelDescription.xml`` from a variable table.

    Parameters
    ----------
    xml : bytes
        The model description pythonfmu wrote.
    table : sequence of FmuVar
        The variable table the slave registered, in the same order.
    description : str, optional
        ``description`` attribute of the model.
    step_size, stop_time : float, optional
        ``DefaultExperiment`` attributes, s (``startTime`` is 0).
    capabilities : mapping of str to bool, optional
        ``CoSimulation`` capability flags to set (names from :data:`COSIM_FLAGS`).
    initial_dependencies : mapping of str to sequence of str, optional
        For an output name, the parameters and inputs its initial value depends on. An
        output not listed gets no ``dependencies`` attribute (depends on all knowns).

    Returns
    -------
    bytes
        The new model description, UTF-8. The GUID, variable order and value
        references are kept.

    Raises
    ------
    ModelDescriptionError
        The XML does not hold the table's variables in table order, or the table or the
        options are inconsistent.
    """
    _check_table(table)
    root = ET.fromstring(xml)
    if root.get("fmiVersion") != "2.0":
        raise ModelDescriptionError(f"fmiVersion = {root.get('fmiVersion')!r}: only 2.0 is handled")
    elems = _match_variables(root, table)

    if description is not None:
        root.set("description", description)

    cosim = root.find("CoSimulation")
    if cosim is None:
        raise ModelDescriptionError("modelDescription.xml has no CoSimulation element")
    for name, value in (capabilities or {}).items():
        if name not in COSIM_FLAGS:
            raise ModelDescriptionError(
                f"capability {name!r} is not a CoSimulation flag; allowed: {sorted(COSIM_FLAGS)}"
            )
        cosim.set(name, "true" if value else "false")
    if capabilities and capabilities.get("canSerializeFMUstate") and not capabilities.get("canGetAndSetFMUstate"):
        raise ModelDescriptionError("canSerializeFMUstate=true requires canGetAndSetFMUstate=true")

    for el, var in zip(elems, table):
        el.set("description", var.description)
        child = el.find(var.type)
        if var.unit:
            child.set("unit", var.unit)
        if var.type != "Boolean":
            if var.min is not None:
                child.set("min", _fmt(var.min, var.type))
            if var.max is not None:
                child.set("max", _fmt(var.max, var.type))
        if var.causality in ("parameter", "input"):
            child.set("start", _fmt(var.start, var.type))

    # Rebuild the top-level element order the schema demands.
    by_tag: dict[str, list[ET.Element]] = {}
    for el in list(root):
        by_tag.setdefault(el.tag, []).append(el)
        root.remove(el)
    for tag in ("UnitDefinitions", "TypeDefinitions", "DefaultExperiment", "ModelStructure"):
        by_tag.pop(tag, None)
    by_tag["UnitDefinitions"] = [_unit_definitions(v.unit for v in table if v.unit)]
    de = ET.Element("DefaultExperiment", startTime="0")
    if stop_time is not None:
        de.set("stopTime", f"{stop_time:.16g}")
    if step_size is not None:
        if not step_size > 0.0:
            raise ModelDescriptionError(f"step_size = {step_size!r} s: must be > 0")
        de.set("stepSize", f"{step_size:.16g}")
    by_tag["DefaultExperiment"] = [de]
    by_tag["ModelStructure"] = [_model_structure(table, initial_dependencies)]
    order = (
        "ModelExchange",
        "CoSimulation",
        "UnitDefinitions",
        "TypeDefinitions",
        "LogCategories",
        "DefaultExperiment",
        "VendorAnnotations",
        "ModelVariables",
        "ModelStructure",
    )
    unknown = set(by_tag) - set(order)
    if unknown:
        raise ModelDescriptionError(f"unexpected elements in modelDescription.xml: {sorted(unknown)}")
    for tag in order:
        for el in by_tag.get(tag, []):
            root.append(el)
    for el in root.iter():
        if el.text is not None and not el.text.strip():
            el.text = None
        el.tail = None
    ET.indent(root, space="  ")
    return ET.tostring(root, encoding="UTF-8", xml_declaration=True) + b"\n"


def rewrite_fmu(fmu_path: Path, replace: Mapping[str, bytes]) -> None:
    """Replace or add members of an FMU (zip) atomically.

    Parameters
    ----------
    fmu_path : pathlib.Path
        The FMU; rewritten in place through a temporary file in the same folder.
    replace : mapping of str to bytes
        Archive name -> new content (forward slashes).
    """
    fmu_path = Path(fmu_path)
    fd, tmp = tempfile.mkstemp(prefix=fmu_path.stem, suffix=".fmu.tmp", dir=fmu_path.parent)
    os.close(fd)
    try:
        with zipfile.ZipFile(fmu_path) as src, zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as dst:
            for info in src.infolist():
                if info.filename not in replace:
                    dst.writestr(info.filename, src.read(info), compress_type=zipfile.ZIP_DEFLATED)
            for name, data in replace.items():
                dst.writestr(name, data, compress_type=zipfile.ZIP_DEFLATED)
        os.replace(tmp, fmu_path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def complete_model_description(
    fmu_path: Path,
    table: Sequence[FmuVar],
    *,
    description: str | None = None,
    step_size: float | None = None,
    stop_time: float | None = None,
    capabilities: Mapping[str, bool] | None = None,
    initial_dependencies: Mapping[str, Sequence[str]] | None = None,
    extra_files: Mapping[str, bytes] | None = None,
) -> None:
    """Rewrite ``modelDescription.xml`` inside a built FMU; see :func:`completed_model_description`.

    Parameters
    ----------
    fmu_path : pathlib.Path
        FMU built by pythonfmu from a slave that registered ``table``.
    table : sequence of FmuVar
    description, step_size, stop_time, capabilities, initial_dependencies
        As in :func:`completed_model_description`.
    extra_files : mapping of str to bytes, optional
        Further archive members to add or replace (e.g. ``resources/build_info.json``).
    """
    with zipfile.ZipFile(fmu_path) as z:
        xml = z.read("modelDescription.xml")
    new = completed_model_description(
        xml,
        table,
        description=description,
        step_size=step_size,
        stop_time=stop_time,
        capabilities=capabilities,
        initial_dependencies=initial_dependencies,
    )
    rewrite_fmu(fmu_path, {"modelDescription.xml": new, **(extra_files or {})})
