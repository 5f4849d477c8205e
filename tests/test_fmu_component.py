"""The controller and plant FMUs as FMI components: state, instances, reset, memory, bad data."""

from __future__ import annotations

import gc
import math

import numpy as np
import pytest

from fmu_src.fmi.variables import CONTROLLER_VARIABLES, PLANT_VARIABLES
from orchestrator.master import OBSTACLE_INPUTS, FmuComponent, MasterError
from plant.state import INPUT_NAMES, STATE_NAMES

MISSION = {"wp_count": 2, "wp00_n_x": 3000.0, "wp00_n_y": 0.0, "wp00_n_z": -1000.0,
           "wp01_n_x": 3000.0, "wp01_n_y": 3000.0, "wp01_n_z": -1100.0}
PLANT0 = {"p_n_z_0": -1000.0, "v_b_x_0": 75.0}


def _pair(fmus, tag: str, mission=MISSION):
    c = FmuComponent(fmus["controller"], f"ctrl_{tag}", mission, CONTROLLER_VARIABLES)
    p = FmuComponent(fmus["plant"], f"plant_{tag}", PLANT0, PLANT_VARIABLES)
    return c, p


def _obstacles(t: float) -> np.ndarray:
    """One head-on intruder in slot 0, the other slots empty."""
    slots = np.zeros((8, 9))
    slots[0] = [1, 0, 2500.0 - 75.0 * t, 20.0, -1000.0, -75.0, 0.0, 0.0, 0.0]
    return slots.ravel()


def _loop(c, p, k0: int, k1: int, h: float = 0.1) -> np.ndarray:
    """Gauss-Seidel steps k0..k1-1; returns every output of both FMUs after each step."""
    ctrl_in = STATE_NAMES + OBSTACLE_INPUTS
    out = []
    for k in range(k0, k1):
        t = k * h
        y = p.get_outputs(t)
        c.set_inputs(list(ctrl_in), np.concatenate([y[:12], _obstacles(t)]), t)
        c.do_step(t, h)
        yc = c.get_outputs(t + h)
        p.set_inputs(p.inputs, yc[: len(INPUT_NAMES)], t)
        p.do_step(t, h)
        out.append(np.concatenate([p.get_outputs(t + h), yc]))
    return np.array(out)


def _ignore_times(c, out: np.ndarray) -> np.ndarray:
    """Drop the wall-clock outputs (they differ between any two runs)."""
    n_p = len(PLANT_VARIABLES and [v for v in PLANT_VARIABLES if v.causality == "output"])
    drop = [n_p + c.outputs.index(n) for n in ("qp_solve_time", "step_time")]
    return np.delete(out, drop, axis=1)


def test_get_set_state_reproduces_the_outputs(fmus):
    c, p = _pair(fmus, "gs")
    try:
        _loop(c, p, 0, 30)  # to t1 = 3 s
        sc, sp = c.fmu.getFMUstate(), p.fmu.getFMUstate()
        first = _loop(c, p, 30, 60)  # to t2 = 6 s: the avoidance manoeuvre is under way
        keep_out = first[:, len(p.outputs) + c.outputs.index("avoidance_active")] > 0.5
        resolving = first[:, len(p.outputs) + c.outputs.index("daa_kind")] > 0.5  # well clear (or both)
        assert np.any(keep_out | resolving)
        c.fmu.setFMUstate(sc)
        p.fmu.setFMUstate(sp)
        again = _loop(c, p, 30, 60)
        np.testing.assert_array_equal(_ignore_times(c, again), _ignore_times(c, first))
        c.fmu.freeFMUstate(sc)
        p.fmu.freeFMUstate(sp)
    finally:
        c.close()
        p.close()


def test_serialised_state_restores_into_a_fresh_instance(fmus):
    c, p = _pair(fmus, "ser")
    try:
        _loop(c, p, 0, 25)
        bc = c.fmu.serializeFMUstate(c.fmu.getFMUstate())
        bp = p.fmu.serializeFMUstate(p.fmu.getFMUstate())
        first = _loop(c, p, 25, 50)
    finally:
        c.close()
        p.close()
    c2, p2 = _pair(fmus, "ser2")
    try:
        c2.fmu.setFMUstate(c2.fmu.deSerializeFMUstate(bc))
        p2.fmu.setFMUstate(p2.fmu.deSerializeFMUstate(bp))
        again = _loop(c2, p2, 25, 50)
        np.testing.assert_array_equal(_ignore_times(c2, again), _ignore_times(c2, first))
    finally:
        c2.close()
        p2.close()


def test_instances_are_independent(fmus):
    """Three aircraft with different missions, interleaved in one process, fly as if alone."""
    missions = [
        MISSION,
        {**MISSION, "wp01_n_y": -3000.0},
        {"wp_count": 1, "wp00_n_x": 5000.0, "wp00_n_y": 2000.0, "wp00_n_z": -1200.0},
    ]
    alone = []
    for i, m in enumerate(missions):
        c, p = _pair(fmus, f"alone{i}", m)
        try:
            alone.append(_ignore_times(c, _loop(c, p, 0, 40)))
        finally:
            c.close()
            p.close()
    pairs = [_pair(fmus, f"multi{i}", m) for i, m in enumerate(missions)]
    try:
        outs = [[] for _ in pairs]
        for k in range(40):
            for i, (c, p) in enumerate(pairs):
                outs[i].append(_loop(c, p, k, k + 1)[0])
        for i, (c, _) in enumerate(pairs):
            np.testing.assert_array_equal(_ignore_times(c, np.array(outs[i])), alone[i])
        # and they really differ from one another
        assert not np.allclose(alone[1], alone[2])
    finally:
        for c, p in pairs:
            c.close()
            p.close()


def test_reset_gives_a_clean_instance(fmus):
    c, p = _pair(fmus, "reset")
    try:
        fresh = _ignore_times(c, _loop(c, p, 0, 20))
        _loop(c, p, 20, 60)
        for comp, params in ((c, MISSION), (p, PLANT0)):
            comp.fmu.reset()
            comp.fmu.setupExperiment(startTime=0.0)
            comp.fmu.enterInitializationMode()
            for name, value in params.items():
                vr, typ = comp._vr[name]
                (comp.fmu.setInteger if typ == "Integer" else comp.fmu.setReal)([vr], [value])
            comp.fmu.exitInitializationMode()
        np.testing.assert_array_equal(_ignore_times(c, _loop(c, p, 0, 20)), fresh)
    finally:
        c.close()
        p.close()


def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096


#: RSS growth allowed over 1000 instantiate/free cycles in total, not per cycle. pythonfmu 0.7
#: alone keeps about 40 KiB per fmi2Instantiate of this FMU (40 MiB per 1000); the native-host
#: proxy recycles freed instances, so the growth is bounded by the peak number of live ones.
LEAK_BOUND = 4 * 2**20


def _needs_proxy(fmus) -> None:
    from fmu_src.export import read_build_info

    if read_build_info(fmus["controller"])["native_host"]["status"] != "proxy":
        pytest.skip("instance recycling is done by the native-host proxy, which this build has not (no C compiler)")


def test_a_recycled_instance_is_a_fresh_instance(fmus):
    """Free a pair in the middle of an avoidance manoeuvre; the next pair gets the recycled
    pythonfmu instances and flies exactly like the first pair did from the start, and its
    messages carry its own instance name."""
    _needs_proxy(fmus)
    c, p = _pair(fmus, "first")
    try:
        fresh = _ignore_times(c, _loop(c, p, 0, 50))
        used = (c.fmu.component, p.fmu.component)
    finally:
        c.close()
        p.close()
    c, p = _pair(fmus, "second")
    try:
        assert (c.fmu.component, p.fmu.component) == used  # the proxy handed out the same records
        np.testing.assert_array_equal(_ignore_times(c, _loop(c, p, 0, 50)), fresh)
    finally:
        c.close()
        p.close()
    with pytest.raises(MasterError) as exc:  # recycled again; its error names this instance
        FmuComponent(fmus["controller"], "third", {**MISSION, "horizon_steps": 1}, CONTROLLER_VARIABLES)
    assert "[third]" in str(exc.value) or "third" in str(exc.value), str(exc.value)
    assert "first" not in str(exc.value) and "second" not in str(exc.value), str(exc.value)


@pytest.mark.skipif(not __import__("os").path.exists("/proc/self/statm"), reason="needs /proc (Linux)")
def test_instantiate_and_free_1000_times_leaks_no_memory(fmus):
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave

    import fmu_src.mpc.qp

    _needs_proxy(fmus)
    path = str(fmus["controller"])
    md = read_model_description(path)
    unzip = extract(path)

    def cycle(n: int) -> None:
        for i in range(n):
            f = FMU2Slave(guid=md.guid, unzipDirectory=unzip, modelIdentifier=md.coSimulation.modelIdentifier,
                          instanceName=f"leak{i}")
            f.instantiate()
            if i % 50 == 0:  # a full initialisation (builds the controller and its OSQP solver)
                f.setupExperiment(startTime=0.0)
                f.enterInitializationMode()
                f.exitInitializationMode()
                f.terminate()
            f.freeInstance()
            del f

    def slaves() -> list[str]:
        return [type(o).__name__ for o in gc.get_objects()
                if type(o).__name__ in ("UavMpcController", "MpcController", "LtvMpcQp") and not isinstance(o, type)]

    cycle(100)  # warm-up: imports, caches, allocator pools
    gc.collect()
    slaves_before = slaves()
    before = _rss_bytes()
    cycle(1000)
    gc.collect()
    growth = _rss_bytes() - before
    print(f"RSS growth over 1000 cycles: {growth / 2**10:.0f} KiB")
    assert growth < LEAK_BOUND, f"RSS grew by {growth / 2**20:.1f} MiB over 1000 cycles"
    # No controller or QP outlives its instance, and the 1000 cycles left no slave object
    # behind: the one that waits in the proxy's pool (a fresh one, made by the reset that
    # recycles a freed instance) was there after the warm-up already.
    alive = slaves()
    assert alive.count("MpcController") == 0 and alive.count("LtvMpcQp") == 0, alive
    assert alive == slaves_before, (slaves_before, alive)
    assert fmu_src.mpc.qp  # imported in this process, so the class names above are the real ones


def test_non_finite_inputs_give_a_safe_command_a_status_and_a_warning(fmus):
    c, p = _pair(fmus, "nan")
    try:
        _loop(c, p, 0, 10)
        y = p.get_outputs(1.0)
        x = y[:12].copy()
        x[STATE_NAMES.index("v_b_x")] = math.nan
        x[STATE_NAMES.index("theta")] = math.inf
        c.set_inputs(list(STATE_NAMES + OBSTACLE_INPUTS), np.concatenate([x, _obstacles(1.0)]), 1.0)
        c.do_step(1.0, 0.1)  # must not raise (a raise would be fmi2Fatal)
        out = c.get_outputs(1.1)
        u = out[: len(INPUT_NAMES)]
        assert np.all(np.isfinite(u))
        from plant.params import AirframeParams

        a = AirframeParams()
        assert np.all(u >= a.u_min) and np.all(u <= a.u_max)
        assert out[c.outputs.index("status")] == 4  # shifted previous plan
        warnings = [r for r in c.log if r.status == "warning"]
        assert any("v_b_x" in r.message and "theta" in r.message for r in warnings)
        # a NaN in an obstacle slot is ignored with a warning, the step still solves
        slots = _obstacles(1.1).reshape(8, 9)
        slots[0, 2] = math.nan
        c.set_inputs(list(STATE_NAMES + OBSTACLE_INPUTS), np.concatenate([y[:12], slots.ravel()]), 1.1)
        c.do_step(1.1, 0.1)
        out = c.get_outputs(1.2)
        assert out[c.outputs.index("status")] in (0, 1)
        assert any("slot 0" in r.message for r in c.log if r.status == "warning")
    finally:
        c.close()
        p.close()


def test_out_of_range_parameter_fails_initialisation_with_a_message(fmus):
    from fmu_src.export import read_build_info

    if read_build_info(fmus["controller"])["native_host"]["status"] != "proxy":
        pytest.skip("fmi2Error (not pythonfmu's fmi2Fatal) comes from the native-host proxy, skipped in this build")
    with pytest.raises(MasterError) as exc:
        FmuComponent(fmus["controller"], "bad", {**MISSION, "horizon_steps": 1}, CONTROLLER_VARIABLES)
    msg = str(exc.value)
    assert "ExitInitializationMode" in msg and "returned status 3 (error)" in msg, msg
    assert "horizon_steps = 1" in msg and "[2, 200]" in msg, msg
    # The constructor's close() freed the instance (status 3: fmi2FreeInstance is called) without
    # crashing and released its name: a new instance under the same name initialises and steps.
    again = FmuComponent(fmus["controller"], "bad", MISSION, CONTROLLER_VARIABLES)
    try:
        again.do_step(0.0, 0.1)
        assert np.all(np.isfinite(again.get_outputs(0.1)))
    finally:
        again.close()


def test_inconsistent_mission_fails_initialisation(fmus):
    from fmu_src.export import read_build_info

    if read_build_info(fmus["controller"])["native_host"]["status"] != "proxy":
        pytest.skip("fmi2Error (not pythonfmu's fmi2Fatal) comes from the native-host proxy, skipped in this build")
    bad = {**MISSION, "wp01_n_x": 3000.0, "wp01_n_y": 0.0}  # waypoint 1 on top of waypoint 0
    with pytest.raises(MasterError) as exc:
        FmuComponent(fmus["controller"], "bad_mission", bad, CONTROLLER_VARIABLES)
    msg = str(exc.value)
    assert "ExitInitializationMode" in msg and "returned status 3 (error)" in msg, msg
    assert "wp01" in msg, msg
    # freed by the constructor's close(); the name is free again and the FMU still works
    again = FmuComponent(fmus["controller"], "bad_mission", MISSION, CONTROLLER_VARIABLES)
    try:
        again.do_step(0.0, 0.1)
        assert np.all(np.isfinite(again.get_outputs(0.1)))
    finally:
        again.close()


@pytest.mark.parametrize("key", ["controller", "plant"])
def test_fmutool_check_is_clean(fmus, key):
    """fmu-manipulation-toolbox's conformity and semantic checks (laxer than fmpy's, also gated)."""
    import shutil
    import subprocess
    import sys
    from pathlib import Path

    beside = Path(sys.executable).with_name("fmutool")  # the test extra installs it beside python
    exe = str(beside) if beside.exists() else shutil.which("fmutool")
    if exe is None:
        pytest.skip("fmutool (fmu-manipulation-toolbox, a test extra) is not installed")
    out = subprocess.run([exe, "-input", str(fmus[key]), "-check"], capture_output=True, text=True, timeout=120)
    text = out.stdout + out.stderr
    assert out.returncode == 0, text
    assert "compliant with FMI-2.0" in text and "No semantic error" in text, text
    assert "ERROR" not in text.replace("No semantic error", ""), text


def test_the_controller_fmu_ships_its_kernels_and_flies_the_same_without_them(fmus, monkeypatch):
    """The compiled kernels are in the FMU and used; UAVMPC_KERNELS=off gives the same outputs. The well-clear
    layer is off: its choice between candidates that regain well clear within a rounding of each other (the
    intruder is 2.5 km ahead, inside the volume) is discrete, so the kernels' last-bit differences from numpy
    could pick another one; the MPC's arithmetic is what is compared."""
    import zipfile

    from fmu_src import export as build
    from fmu_src.mpc import kernels

    info = build.read_build_info(fmus["controller"])["kernels"]
    if kernels.find_c_compiler() is None:
        assert info["status"] == "skipped" and "no C compiler" in info["reason"]
        pytest.skip("no C compiler: the FMU was built without kernels (numpy; checked above)")
    assert info["status"] == "compiled", info
    member = f"binaries/{kernels.fmi_platform()}/{kernels.FMU_BASENAME}{kernels.shared_library_suffix()}"
    with zipfile.ZipFile(fmus["controller"]) as z:
        assert member in z.namelist()
    runs = []
    for env in ("", "off"):
        monkeypatch.setenv(kernels.ENV_VAR, env)
        c, p = _pair(fmus, f"kern{env}", {**MISSION, "daa_enabled": 0})
        try:
            runs.append(_ignore_times(c, _loop(c, p, 0, 150)))
            said = [r.message for r in c.log if "controller arithmetic" in r.message]
            assert len(said) == 1, said
            if env == "off":
                assert "UAVMPC_KERNELS=off: numpy only" in said[0]
            else:
                assert "compiled kernels" in said[0] and member.split("/")[-1] in said[0]
        finally:
            c.close()
            p.close()
    np.testing.assert_allclose(runs[0], runs[1], rtol=1e-6, atol=1e-6)
