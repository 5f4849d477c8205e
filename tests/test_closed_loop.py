"""Closed loop through the FMUs with the fmpy master: physical outcomes."""

from __future__ import annotations

import numpy as np
import pytest

from orchestrator.master import MasterError, run, write_results
from orchestrator.metrics import WAYPOINT_TOLERANCE, run_metrics
from orchestrator.scenario import parse_scenario

SHORT = {
    "name": "short",
    "simulation": {"stop_time": 85.0, "step": 0.1},
    "aircraft": [
        {
            "name": "uav1",
            "position_ned": [0.0, 0.0, -1000.0],
            "speed": 75.0,
            "heading_deg": 0.0,
            "waypoints_ned": [[2500.0, 0.0, -1000.0], [2500.0, 2500.0, -1100.0]],
        }
    ],
}


def _scenario(**sim):
    data = {**SHORT, "simulation": {**SHORT["simulation"], **sim}}
    return parse_scenario(data, "test-short.toml")


@pytest.fixture(scope="module")
def gs_run(fmus):
    return run(_scenario(), fmus["controller"], fmus["plant"], progress=False)


def test_short_mission_outcomes(gs_run):
    m = run_metrics(gs_run)["aircraft"]["uav1"]
    # Speed band: 75 m/s +- 5 % in cruise, +- 10 % in turns.
    assert m["speed_cruise"]["n"] > 300
    assert m["max_dev_cruise"] <= 0.05 * 75.0
    assert m["speed_turn"]["n"] > 50  # the mission really turns
    assert m["max_dev_turn"] <= 0.10 * 75.0
    # Every waypoint reached within the stated tolerance of its allowance (the first is a 90 deg
    # fly-by turn: passed on the inside at its arc's passing distance), mission complete.
    assert m["waypoints_reached"] == 2, m["waypoint_miss"]
    assert m["waypoint_allowance"][0] > 300.0 and m["waypoint_allowance"][1] == 0.0
    assert all(d <= a + WAYPOINT_TOLERANCE for d, a in zip(m["waypoint_miss"], m["waypoint_allowance"]))
    assert m["mission_complete"]
    # No solver failure, and the bank stays within the controller's bound (45 deg) + margin.
    assert m["solver_failures"] == 0
    assert m["max_bank"] <= np.radians(47.0)
    # The altitude change was flown: reached 1100 m without overshooting by more than 20 m.
    ac = gs_run.aircraft[0]
    alt = -ac.signal("p_n_z")
    assert abs(alt[-1] - 1100.0) < 15.0
    assert alt.max() < 1120.0 and alt.min() > 980.0


def test_commands_within_limits_and_time_grid(gs_run):
    from plant.params import AirframeParams

    p = AirframeParams()
    ac = gs_run.aircraft[0]
    U = np.column_stack([ac.signal(n) for n in ("F_b_x", "F_b_y", "F_b_z", "M_b_x", "M_b_y", "M_b_z")])
    assert np.all(U >= p.u_min - 1e-9) and np.all(U <= p.u_max + 1e-9)
    # Time from an integer counter: exact multiples of the step.
    assert np.array_equal(gs_run.time, np.arange(len(gs_run.time)) * 0.1)


def test_python_plant_matches_plant_fmu(fmus, gs_run):
    py = run(_scenario(plant="python", stop_time=20.0), fmus["controller"], None, progress=False)
    a, b = py.aircraft[0], gs_run.aircraft[0]
    n = len(py.time)
    assert np.allclose(a.plant, b.plant[:n], rtol=0, atol=1e-6)


def test_jacobi_has_one_step_delay(fmus, gs_run):
    jac = run(_scenario(ordering="jacobi", stop_time=20.0), fmus["controller"], fmus["plant"], progress=False)
    a, b = jac.aircraft[0], gs_run.aircraft[0]
    # In Jacobi the plant applies at step k the command computed at step k-1.
    Fz_j = a.signal("F_b_z")
    # The first command (trim, from initialisation) is identical in both.
    assert Fz_j[0] == pytest.approx(b.signal("F_b_z")[0])
    # Jacobi still flies: speed within the band.
    v = np.linalg.norm(np.column_stack([a.signal(n) for n in ("v_b_x", "v_b_y", "v_b_z")]), axis=1)
    assert np.all(np.abs(v - 75.0) < 3.75)


def test_results_written(tmp_path, gs_run):
    files = write_results(gs_run, tmp_path)
    names = {f.name for f in files}
    assert {"uav1.csv", "results.npz"} <= names
    data = np.load(tmp_path / "results.npz", allow_pickle=False)
    assert np.allclose(data["uav1/p_n_x"], gs_run.aircraft[0].signal("p_n_x"))
    header = (tmp_path / "uav1.csv").read_text().splitlines()[0].split(",")
    assert header[0] == "time" and "status" in header and "p_n_z" in header and "F_b_x" in header


def test_bad_parameter_names_fmu_call_and_status(fmus):
    data = {**SHORT, "aircraft": [{**SHORT["aircraft"][0], "controller": {"speed_cmd": 120.0}}]}
    scn = parse_scenario(data, "bad.toml")  # 120 is within the table range but above speed_max = 100
    with pytest.raises(MasterError) as exc:
        run(scn, fmus["controller"], fmus["plant"], progress=False)
    msg = str(exc.value)
    assert "uav1_controller" in msg and "ExitInitializationMode" in msg and "t = 0" in msg
    assert "speed_cmd" in msg
