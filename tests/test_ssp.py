"""SSP export (``uavmpc export-ssp``): the package, and libcosim running it like our master in Jacobi mode.

Tolerance (also stated in docs/ssp.md): over the first 20 s of the ``default`` scenario
(as shipped, and started at a 90 deg heading so that it turns at once) the libcosim
trajectory matches ``orchestrator.master.run`` with ``ordering = "jacobi"`` within
1e-6 m (positions), 1e-6 m/s (velocities), 1e-6 rad (attitude), 1e-6 rad/s (rates) and
1e-3 N / N m (commands); status and waypoint index are equal. The two are the same
closed loop, so the only difference is libcosim's clock: it counts time in integer
nanoseconds and passes ``t_k = k h_ns / 1e9`` and ``h_k = t_(k+1) - t_k`` to
``fmi2DoStep``, which differ from our ``k h`` and ``h`` by an ulp. With the master on
that clock the runs are bit-identical, which a test checks too.
"""

from __future__ import annotations

import copy
import math
import shutil
import xml.etree.ElementTree as ET
import zipfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from fmu_src.fmi.variables import MAX_OBSTACLES
from orchestrator.master import AircraftRecord
from orchestrator.scenario import Scenario, load_scenario, parse_scenario
from orchestrator.ssp import (
    NAMESPACES,
    SSD_NAME,
    FmuInterface,
    SspError,
    SspRun,
    closed_loop_components,
    export_ssp,
    unsupported_features,
)
from plant.state import INPUT_NAMES, STATE_NAMES

STOP = 20.0  # s of the default scenario that are compared
#: Stated tolerances, SI, by signal (see the module docstring and docs/ssp.md).
TOLERANCE = {
    **{n: 1e-6 for n in ("p_n_x", "p_n_y", "p_n_z")},  # m
    **{n: 1e-6 for n in ("v_b_x", "v_b_y", "v_b_z")},  # m/s
    **{n: 1e-6 for n in ("phi", "theta", "psi")},  # rad
    **{n: 1e-6 for n in ("omega_b_x", "omega_b_y", "omega_b_z")},  # rad/s
    **{n: 1e-3 for n in INPUT_NAMES},  # N, N m
    "status": 0.0,
    "wp_index": 0.0,
}
PLANT_SIGNALS = list(STATE_NAMES)
CONTROLLER_SIGNALS = list(INPUT_NAMES) + ["status", "wp_index"]


def _ns(tag: str) -> str:
    prefix, name = tag.split(":")
    return f"{{{NAMESPACES[prefix]}}}{name}"


def _default(stop: float = STOP) -> Scenario:
    scn = load_scenario("default")
    scn.simulation.stop_time = stop
    return scn


def _read(ssp: Path) -> tuple[ET.Element, dict[str, bytes]]:
    with zipfile.ZipFile(ssp) as z:
        files = {n: z.read(n) for n in z.namelist()}
    return ET.fromstring(files[SSD_NAME]), files


def _parameter_values(ssv: bytes) -> tuple[str, dict[str, tuple[str, str]]]:
    root = ET.fromstring(ssv)
    assert root.tag == _ns("ssv:ParameterSet") and root.get("version") == "1.0"
    values = {}
    for p in root.find(_ns("ssv:Parameters")):
        (typed,) = list(p)
        values[p.get("name")] = (typed.tag.split("}")[1], typed.get("value"))
    return root.get("name"), values


def _diff(name: str, a: np.ndarray, b: np.ndarray) -> float:
    d = a - b
    if name == "psi":  # wrapped heading
        d = np.angle(np.exp(1j * d))
    return float(np.max(np.abs(d)))


def _assert_within_tolerance(cosim, ref) -> None:
    """Every compared plant and controller signal of the libcosim run within TOLERANCE of the master's."""
    worst = {}
    for comp, names in (("uav1_plant", PLANT_SIGNALS), ("uav1_controller", CONTROLLER_SIGNALS)):
        for v in names:
            worst[v] = _diff(v, cosim.signal(comp, v), ref.signal(v))
    over = {v: d for v, d in worst.items() if not d <= TOLERANCE[v]}
    assert not over, f"beyond tolerance: {over}; all: {worst}"


# --- the package --------------------------------------------------------------------------


def test_package_holds_system_fmus_connections_parameters_and_experiment(fmus, tmp_path):
    scn = _default()
    ac = scn.aircraft[0]
    path = export_ssp(scn, fmus["controller"], fmus["plant"], tmp_path / "sub" / "default.ssp")
    assert path == tmp_path / "sub" / "default.ssp"
    ssd, files = _read(path)
    # Both FMUs under resources/, byte for byte; one parameter set per component.
    assert set(files) == {
        SSD_NAME,
        "resources/UavMpcController.fmu",
        "resources/UavPlant.fmu",
        "resources/uav1_controller.ssv",
        "resources/uav1_plant.ssv",
    }
    assert files["resources/UavMpcController.fmu"] == fmus["controller"].read_bytes()
    assert files["resources/UavPlant.fmu"] == fmus["plant"].read_bytes()

    assert ssd.tag == _ns("ssd:SystemStructureDescription") and ssd.get("version") == "1.0"
    system = ssd.find(_ns("ssd:System"))
    comps = {c.get("name"): c for c in system.find(_ns("ssd:Elements"))}
    assert {n: c.get("source") for n, c in comps.items()} == {
        "uav1_controller": "resources/UavMpcController.fmu",
        "uav1_plant": "resources/UavPlant.fmu",
    }
    # Connectors: every input, output and parameter of the FMU, with its type; units all defined.
    defined_units = {u.get("name") for u in ssd.find(_ns("ssd:Units"))}
    for name, fmu in (("uav1_controller", fmus["controller"]), ("uav1_plant", fmus["plant"])):
        iface = FmuInterface.read(fmu)
        connectors = {}
        for c in comps[name].find(_ns("ssd:Connectors")):
            (typed,) = list(c)
            connectors[c.get("name")] = (c.get("kind"), typed.tag.split("}")[1])
            assert typed.get("unit") is None or typed.get("unit") in defined_units
        expected = {n: (k, t) for n, (k, t, _) in iface.variables.items() if k in ("input", "output", "parameter")}
        assert connectors == expected
    # Connections: the closed loop, by name, both ways.
    wires = {
        (c.get("startElement"), c.get("startConnector"), c.get("endElement"), c.get("endConnector"))
        for c in system.find(_ns("ssd:Connections"))
    }
    assert wires == {("uav1_plant", n, "uav1_controller", n) for n in STATE_NAMES} | {
        ("uav1_controller", n, "uav1_plant", n) for n in INPUT_NAMES
    }
    # Parameter sets: referenced .ssv files named after the scenario, carrying every scenario value.
    for name, expected in (("uav1_controller", ac.controller_parameters()), ("uav1_plant", ac.plant_parameters())):
        (binding,) = list(comps[name].find(_ns("ssd:ParameterBindings")))
        assert binding.get("source") == f"resources/{name}.ssv"
        set_name, values = _parameter_values(files[binding.get("source")])
        assert set_name == "default"
        assert set(values) == set(expected)
        for n, v in expected.items():
            typ, text = values[n]
            if typ == "Real":
                assert float(text) == float(v), n
            else:
                assert typ == "Integer" and int(text) == int(v), n
    # Default experiment: start 0, the scenario's stop time, its step as libcosim's base step.
    exp = ssd.find(_ns("ssd:DefaultExperiment"))
    assert float(exp.get("startTime")) == 0.0 and float(exp.get("stopTime")) == STOP
    algo = exp.find("ssd:Annotations/ssc:Annotation/osp:Algorithm/osp:FixedStepAlgorithm", NAMESPACES)
    assert float(algo.get("baseStepSize")) == scn.simulation.step
    # Same inputs, same bytes.
    again = export_ssp(scn, fmus["controller"], fmus["plant"], tmp_path / "again.ssp")
    assert again.read_bytes() == path.read_bytes()


def test_static_obstacles_become_fixed_slot_inputs_nearest_first(fmus, tmp_path):
    scn = load_scenario("static_field")
    assert unsupported_features(scn) == []
    _, files = _read(export_ssp(scn, fmus["controller"], fmus["plant"], tmp_path / "s.ssp"))
    _, values = _parameter_values(files["resources/uav1_controller.ssv"])
    slots = [(values[f"obs{i}_p_n_x"][1], values[f"obs{i}_kind"][1]) for i in range(4)]
    assert [(float(x), int(k)) for x, k in slots] == [(2500.0, 1), (4500.0, 1), (6500.0, 0), (8200.0, 1)]
    assert values["obs2_radius"] == ("Real", "100.0") and values["obs0_active"] == ("Boolean", "true")
    assert not any(n.startswith("obs4_") for n in values)


def _one_aircraft(**extra: object) -> dict:
    ac = {"name": "uav1", "position_ned": [0.0, 0.0, -1000.0], "waypoints_ned": [[5000.0, 0.0, -1000.0]]}
    return {"name": "t", "simulation": {"stop_time": 10.0}, "aircraft": [ac], **extra}


@pytest.mark.parametrize(
    ("data", "expected"),
    [
        (
            _one_aircraft(intruder=[{"position_ned": [6000.0, 0.0, -1000.0], "velocity_ned": [-75.0, 0.0, 0.0]}]),
            "aircraft 'uav1' sees intruder 'intruder1' (moving at 75 m/s)",
        ),
        (
            _one_aircraft(obstacle=[{"position_ned": [3000.0, 0.0, 0.0], "radius": 50.0, "velocity_ned": [1, 0, 0]}]),
            "aircraft 'uav1' sees obstacle 'obstacle1' (moving at 1 m/s)",
        ),
        (
            _one_aircraft(obstacle=[{"position_ned": [2000.0 + 400 * i, 0.0, 0.0], "radius": 10.0} for i in range(9)]),
            f"aircraft 'uav1' sees 9 obstacles, more than its {MAX_OBSTACLES} obstacle slots",
        ),
    ],
)
def test_rejects_what_a_plain_ssp_cannot_feed(fmus, tmp_path, data, expected):
    scn = parse_scenario(data, "t.toml")
    out = tmp_path / "x.ssp"
    with pytest.raises(SspError, match="cannot be exported to SSP") as exc:
        export_ssp(scn, fmus["controller"], fmus["plant"], out)
    assert expected in str(exc.value) and "obstacle-slot inputs" in str(exc.value)
    assert not out.exists()


def test_rejects_aircraft_that_see_each_other_but_exports_blind_pairs(fmus, tmp_path):
    scn = load_scenario("coop_2")
    with pytest.raises(SspError, match="aircraft 'uav1' sees aircraft 'uav2'"):
        export_ssp(scn, fmus["controller"], fmus["plant"], tmp_path / "c.ssp")
    for ac in scn.aircraft:
        ac.sees = []
    ssd, files = _read(export_ssp(scn, fmus["controller"], fmus["plant"], tmp_path / "c.ssp"))
    comps = [c.get("name") for c in ssd.find(_ns("ssd:System")).find(_ns("ssd:Elements"))]
    assert comps == ["uav1_controller", "uav1_plant", "uav2_controller", "uav2_plant"]
    assert sum(n.endswith(".fmu") for n in files) == 2  # each FMU stored once, shared


def test_values_are_checked_against_the_fmu(fmus):
    ctrl = FmuInterface.read(fmus["controller"])
    with pytest.raises(SspError, match="UavMpcController.fmu: has no variable 'p_n_x_0'"):
        closed_loop_components(_default(), ctrl, ctrl)  # the controller FMU passed as the plant


# --- libcosim runs it -----------------------------------------------------------------------


def _need_libcosim() -> None:
    """Skip unless libcosimpy imports."""
    pytest.importorskip(
        "libcosimpy",
        reason="libcosimpy cannot be imported (pip install libcosimpy, a test extra)",
        exc_type=ImportError,
    )


def _libcosim_clock(do_step: Callable) -> Callable:
    """``do_step`` on libcosim's clock: integer nanoseconds, ``t_k = k h_ns / 1e9``, ``h_k = t_(k+1) - t_k``."""

    def wrapped(self, t: float, h: float) -> None:
        h_ns = round(h * 1e9)
        k = round(t / h)
        t_k = (k * h_ns) / 1e9
        return do_step(self, t_k, ((k + 1) * h_ns) / 1e9 - t_k)

    return wrapped


def _master(scn: Scenario, fmus: dict[str, Path]) -> AircraftRecord:
    from orchestrator.master import run

    return run(scn, fmus["controller"], fmus["plant"], progress=False).aircraft[0]


def _jacobi(scn: Scenario) -> Scenario:
    scn = copy.deepcopy(scn)
    scn.simulation.ordering = "jacobi"
    scn.simulation.plant = "fmu"
    return scn


def _run_ssp(scn: Scenario, fmus: dict[str, Path], path: Path, extra: tuple[str, ...] = ()) -> SspRun:
    from orchestrator.ssp import run_ssp

    export_ssp(scn, fmus["controller"], fmus["plant"], path)
    ac = scn.aircraft[0].name
    names = [f"{ac}_plant.{v}" for v in PLANT_SIGNALS] + [
        f"{ac}_controller.{v}" for v in CONTROLLER_SIGNALS + list(extra)
    ]
    return run_ssp(path, names)


@pytest.fixture(scope="module")
def runs(fmus, tmp_path_factory):
    """``runs(heading_deg)``: the default scenario (20 s) from that initial heading, run by libcosim
    on the exported SSP and by our master in Jacobi mode; cached per heading.

    Heading 0 is the shipped scenario (straight, steady flight along the first leg); heading 90 deg
    starts across the leg, so the aircraft turns onto it at once.
    """
    _need_libcosim()
    cache = {}

    def get(heading_deg: float):
        if heading_deg not in cache:
            scn = _default()
            scn.aircraft[0].heading = math.radians(heading_deg)
            cosim = _run_ssp(scn, fmus, tmp_path_factory.mktemp("ssp") / "default.ssp")
            cache[heading_deg] = scn, cosim, _master(_jacobi(scn), fmus)
        return cache[heading_deg]

    return get


@pytest.mark.parametrize("heading_deg", [0.0, 90.0])
def test_libcosim_matches_master_jacobi_within_tolerance(runs, heading_deg):
    scn, cosim, ref = runs(heading_deg)
    n = int(round(STOP / scn.simulation.step)) + 1
    assert len(cosim.time) == len(ref.plant) == n
    # The parameter set reached the FMUs: the initial state is the scenario's.
    ac = scn.aircraft[0]
    assert cosim.signal("uav1_plant", "p_n_z")[0] == ac.position_ned[2]
    assert cosim.signal("uav1_plant", "v_b_x")[0] == ac.speed
    assert cosim.signal("uav1_plant", "psi")[0] == pytest.approx(ac.heading, abs=1e-12)
    p_end = np.hypot(cosim.signal("uav1_plant", "p_n_x")[-1], cosim.signal("uav1_plant", "p_n_y")[-1])
    assert p_end > 0.8 * ac.speed * STOP  # and it flew
    _assert_within_tolerance(cosim, ref)


def test_libcosim_runs_the_native_build_through_the_ssp(native_fmus, fmus, tmp_path):
    """The SSP exported with the native FMUs (C, no Python), run by libcosim from heading 90 deg (a turn onto
    the leg at once): the same numbers as our master in Jacobi mode with the pythonfmu FMUs, within the
    stated tolerances (the native controller equals the Python one within 1e-8, tests/test_native_controller.py)."""
    _need_libcosim()
    scn = _default()
    scn.aircraft[0].heading = math.radians(90.0)
    cosim = _run_ssp(scn, native_fmus, tmp_path / "native.ssp")
    ref = _master(_jacobi(scn), fmus)
    assert len(cosim.time) == len(ref.plant) == int(round(STOP / scn.simulation.step)) + 1
    _assert_within_tolerance(cosim, ref)


def test_libcosim_is_jacobi_not_gauss_seidel(runs, fmus):
    # The tolerance tells the orderings apart in a turn: Gauss-Seidel has no step delay.
    scn, cosim, _ = runs(90.0)
    gs = copy.deepcopy(scn)
    gs.simulation.ordering = "gauss-seidel"
    ref = _master(gs, fmus)
    assert _diff("p_n_z", cosim.signal("uav1_plant", "p_n_z"), ref.signal("p_n_z")) > 1e4 * TOLERANCE["p_n_z"]


@pytest.mark.parametrize("heading_deg", [0.0, 90.0])
def test_libcosim_is_bit_identical_to_master_on_its_clock(runs, fmus, monkeypatch, heading_deg):
    from orchestrator import master

    scn, cosim, _ = runs(heading_deg)
    monkeypatch.setattr(master.FmuComponent, "do_step", _libcosim_clock(master.FmuComponent.do_step))
    ref = _master(_jacobi(scn), fmus)
    for comp, names in (("uav1_plant", PLANT_SIGNALS), ("uav1_controller", CONTROLLER_SIGNALS)):
        for v in names:
            assert np.array_equal(cosim.signal(comp, v), ref.signal(v)), v


def test_static_obstacle_slots_reach_the_controller_in_libcosim(fmus, tmp_path, monkeypatch):
    # static_field for 40 s: tower1 is approached and avoided; the master's nearest-first slot
    # order is still the t = 0 order (it first changes at 47.5 s), so the fixed slots are exact.
    # This closed loop amplifies libcosim's one-ulp clock difference (the keep-out QP), so it is
    # compared on libcosim's clock, where it is bit-identical.
    _need_libcosim()
    from orchestrator import master

    scn = load_scenario("static_field")
    scn.simulation.stop_time = 40.0
    cosim = _run_ssp(scn, fmus, tmp_path / "static.ssp", extra=("critical_slot", "min_predicted_separation"))
    sep = cosim.signal("uav1_controller", "min_predicted_separation")
    assert np.min(sep) < 1e3 and 0 in cosim.signal("uav1_controller", "critical_slot")  # tower1, in slot 0
    monkeypatch.setattr(master.FmuComponent, "do_step", _libcosim_clock(master.FmuComponent.do_step))
    ref = _master(_jacobi(scn), fmus)
    for v in PLANT_SIGNALS:
        assert np.array_equal(cosim.signal("uav1_plant", v), ref.signal(v)), v
    assert np.array_equal(sep, ref.signal("min_predicted_separation"))


# --- the CLI plug-in --------------------------------------------------------------------------


def test_cli_export_ssp_check_and_rejection(fmus, tmp_path, capsys):
    from orchestrator.cli import main

    dist = tmp_path / "dist"  # a copy: should the sources have changed, ensure_fmus rebuilds here
    dist.mkdir()
    for f in fmus.values():
        shutil.copy2(f, dist / f.name)
    out = tmp_path / "cli.ssp"
    argv = ["export-ssp", "default", "--stop-time", "1", "--dist", str(dist), "--out", str(out)]
    try:
        import libcosimpy  # noqa: F401
    except ImportError:
        pass  # export only; the libcosim tests above skip
    else:
        argv.append("--check")
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert f"written {out}" in text and out.is_file()
    if "--check" in argv:
        assert "PASS" in text
    assert math.isclose(float(_read(out)[0].find(_ns("ssd:DefaultExperiment")).get("stopTime")), 1.0)
    assert main(["export-ssp", "head_on", "--dist", str(dist), "--out", str(tmp_path / "h.ssp")]) == 2
    err = capsys.readouterr().err
    assert "uavmpc export-ssp: error: scenario 'head_on' cannot be exported" in err and "intruder1" in err
