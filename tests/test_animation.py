"""The run animation on a synthetic run (no FMU): frames, separations, breach highlighting."""

from __future__ import annotations

import copy
import math
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from fmu_src.fmi.variables import CONTROLLER_VARIABLES, PLAN_POINTS, PLANT_VARIABLES, by_causality
from orchestrator.animation import animate_run, frame_indices, pair_separations, render_frame
from orchestrator.master import AircraftRecord, ObjectRecord, RunResult
from orchestrator.scenario import parse_scenario

D_SAFE = 150.0
STEP = 0.5
STOP = 100.0
SPEED = 20.0
CYL = (300.0, 600.0)  # north, east of the cylinder axis
CYL_R = 100.0
INTR_R = 30.0

# uav1 flies north along east = 0 at 1000 m; uav2 flies east along north = 0 and climbs
# 2 m/s through 1000 m: they cross at the origin at t = 50 s, |p1 - p2| = |t - 50| sqrt(804).
# A cylinder stands at (300, 600); a sphere intruder flies west along north = 500 at 1100 m.
#: The synthetic speed lies below the default speed band, so the scenario widens it, for an aircraft
#: that stalls at 6 m/s (the minimum airspeed keeps the stall margin at the bank limit: 9.3 m/s).
SLOW = {"speed_min": 0.5 * SPEED, "speed_cmd": SPEED, "stall_speed": 6.0}
SCENARIO = {
    "name": "synthetic",
    "description": "two crossing aircraft, a tower and an intruder",
    "simulation": {"stop_time": STOP, "step": STEP, "plant": "python", "safety_distance": D_SAFE},
    "aircraft": [
        {
            "name": "uav1",
            "position_ned": [-1000.0, 0.0, -1000.0],
            "speed": SPEED,
            "heading_deg": 0.0,
            "controller": SLOW,
            "waypoints_ned": [[1000.0, 0.0, -1000.0]],
        },
        {
            "name": "uav2",
            "position_ned": [0.0, -1000.0, -900.0],
            "speed": SPEED,
            "heading_deg": 90.0,
            "controller": SLOW,
            "waypoints_ned": [[0.0, 1000.0, -1100.0]],
        },
    ],
    "obstacle": [{"name": "tower", "kind": "cylinder", "position_ned": [CYL[0], CYL[1], 0.0], "radius": CYL_R}],
    "intruder": [
        {
            "name": "intruder1",
            "position_ned": [500.0, 1000.0, -1100.0],
            "velocity_ned": [0.0, -SPEED, 0.0],
            "radius": INTR_R,
        }
    ],
}


def _p1(t: np.ndarray) -> np.ndarray:
    return np.column_stack([-1000.0 + SPEED * t, 0.0 * t, -1000.0 + 0.0 * t])


def _p2(t: np.ndarray) -> np.ndarray:
    return np.column_stack([0.0 * t, -1000.0 + SPEED * t, -1000.0 - 2.0 * (t - 50.0)])


def _record(name: str, p: np.ndarray, psi: float, v: np.ndarray, t: np.ndarray, scenario, others) -> AircraftRecord:
    plant_names = [v_.name for v_ in by_causality(PLANT_VARIABLES, "output")]
    ctrl_names = [v_.name for v_ in by_causality(CONTROLLER_VARIABLES, "output")]
    n = len(t)
    plant = np.zeros((n, len(plant_names)))
    ctrl = np.zeros((n, len(ctrl_names)))
    for j, axis in enumerate("xyz"):
        plant[:, plant_names.index(f"p_n_{axis}")] = p[:, j]
        plant[:, plant_names.index(f"v_n_{axis}")] = v[j]
    plant[:, plant_names.index("v_b_x")] = np.linalg.norm(v)
    plant[:, plant_names.index("psi")] = psi
    # Straight-line prediction 2 s apart; row 0 stays zero like the real initial output.
    for j in range(PLAN_POINTS):
        for a, axis in enumerate("xyz"):
            ctrl[1:, ctrl_names.index(f"plan{j:02d}_n_{axis}")] = p[1:, a] + 2.0 * (j + 1) * v[a]
    near = np.min(np.column_stack([np.linalg.norm(p - q, axis=1) for q in others]), axis=1)
    ctrl[:, ctrl_names.index("min_predicted_separation")] = near
    ctrl[:, ctrl_names.index("avoidance_active")] = near < 3 * D_SAFE
    ctrl[:, ctrl_names.index("status")] = 0
    wp = np.array(next(a for a in scenario.aircraft if a.name == name).waypoints_ned, float)
    return AircraftRecord(name, plant_names, ctrl_names, plant, ctrl, {}, wp)


@pytest.fixture(scope="module")
def synthetic() -> RunResult:
    scenario = parse_scenario(SCENARIO, "synthetic.toml")
    t = np.arange(int(round(STOP / STEP)) + 1) * STEP
    p1, p2 = _p1(t), _p2(t)
    objects = [
        ObjectRecord(o.name, o.kind, o.role, o.radius, np.array([o.position(tk) for tk in t])) for o in scenario.objects
    ]
    aircraft = [
        _record("uav1", p1, 0.0, np.array([SPEED, 0.0, 0.0]), t, scenario, [p2]),
        _record("uav2", p2, math.pi / 2, np.array([0.0, SPEED, -2.0]), t, scenario, [p1]),
    ]
    return RunResult(scenario=scenario, time=t, aircraft=aircraft, wall_time=1.0, objects=objects)


def _expected(t: float) -> dict[tuple[str, str], float]:
    """Separations of the synthetic geometry at time t, worked out by hand."""
    n1, e2, d2 = -1000.0 + SPEED * t, -1000.0 + SPEED * t, -1000.0 - 2.0 * (t - 50.0)
    e_i = 1000.0 - SPEED * t
    return {
        ("uav1", "uav2"): abs(t - 50.0) * math.sqrt(804.0),
        ("uav1", "tower"): math.hypot(n1 - CYL[0], CYL[1]) - CYL_R,
        ("uav1", "intruder1"): math.sqrt((n1 - 500.0) ** 2 + e_i**2 + 100.0**2) - INTR_R,
        ("uav2", "tower"): math.hypot(CYL[0], e2 - CYL[1]) - CYL_R,
        ("uav2", "intruder1"): math.sqrt(500.0**2 + (e2 - e_i) ** 2 + (d2 + 1100.0) ** 2) - INTR_R,
    }


@pytest.mark.parametrize("k", [0, 60, 100, 112, 160, 200])
def test_pair_separations_match_geometry(synthetic, k):
    got = pair_separations(synthetic, k)
    want = _expected(float(synthetic.time[k]))
    assert set(got) == set(want)
    for key, value in want.items():
        assert got[key] == pytest.approx(value, abs=1e-9), key


def test_breach_window():
    # uav1-uav2 is below the safety distance only for |t - 50| < 150 / sqrt(804) = 5.29 s.
    assert _expected(50.0)[("uav1", "uav2")] == 0.0
    assert _expected(45.0)[("uav1", "uav2")] < D_SAFE < _expected(44.5)[("uav1", "uav2")]
    assert _expected(80.0)[("uav2", "tower")] == pytest.approx(CYL[0] - CYL_R)  # closest pass, outside


def test_frame_indices():
    assert list(frame_indices(5, 300)) == [0, 1, 2, 3, 4]
    for n, m in [(201, 40), (2601, 300), (301, 300), (10, 1)]:
        idx = frame_indices(n, m)
        assert len(idx) == min(n, m)
        assert idx[0] == 0 and (m == 1 or idx[-1] == n - 1)
        assert np.all(np.diff(idx) >= 1)
        if m > 1:
            steps = np.diff(idx)
            assert steps.max() - steps.min() <= 1  # evenly spread
    with pytest.raises(ValueError):
        frame_indices(10, 0)


def _gif_frames(path: Path) -> int:
    with Image.open(path) as im:
        assert im.format == "GIF"
        assert im.size == (960, 600)
        return im.n_frames


def test_gif_subsampled(synthetic, tmp_path):
    out = animate_run(synthetic, tmp_path / "sub" / "run.gif", fps=10, max_frames=40)
    assert out == tmp_path / "sub" / "run.gif" and out.is_file()
    assert _gif_frames(out) == 40 <= len(synthetic.time)


def test_gif_every_point_when_short(synthetic, tmp_path):
    n = 21
    short = RunResult(
        scenario=synthetic.scenario,
        time=synthetic.time[:n],
        aircraft=[
            AircraftRecord(
                a.name, a.plant_names, a.controller_names, a.plant[:n], a.controller[:n], {}, a.waypoints_ned
            )
            for a in synthetic.aircraft
        ],
        wall_time=1.0,
        objects=[ObjectRecord(o.name, o.kind, o.role, o.radius, o.position[:n]) for o in synthetic.objects],
    )
    out = animate_run(short, tmp_path / "short.gif", max_frames=300)
    assert _gif_frames(out) == n


def _breach_pixels(path: Path) -> int:
    """Strongly red pixels (the highlighted values, not the pale bar behind them) in the text box (top right)."""
    rgb = np.asarray(Image.open(path).convert("RGB")).astype(int)
    h, w, _ = rgb.shape
    r, g, b = np.moveaxis(rgb[: h // 2, int(0.62 * w) :], -1, 0)
    return int(np.sum((r > 150) & (g < 80) & (b < 80)))  # not the orange of uav2 (g = 127)


def test_breach_highlighted_in_red(synthetic, tmp_path):
    k_near, k_far = 100, 20  # t = 50 s (aircraft 0 m apart), t = 10 s (1137 m)
    sep_near, sep_far = pair_separations(synthetic, k_near), pair_separations(synthetic, k_far)
    assert sep_near[("uav1", "uav2")] < D_SAFE
    assert min(sep_far.values()) > D_SAFE
    near = render_frame(synthetic, k_near, tmp_path / "near.png")
    far = render_frame(synthetic, k_far, tmp_path / "far.png")
    assert _breach_pixels(far) == 0
    assert _breach_pixels(near) > 20


def test_close_up_follows_encounters_on_large_maps(synthetic):
    from orchestrator.animation import _Animator

    # At 150 m the safety circles are large enough on this map: no close-up.
    assert _Animator(synthetic, 60.0).zoom is None
    # At 50 m they are not: a close-up, shown while the closest pair is within 5 safety distances.
    small = copy.deepcopy(synthetic)
    small.scenario.simulation.safety_distance = 50.0
    anim = _Animator(small, 60.0)
    assert anim.zoom is not None
    anim.draw(100)  # t = 50 s: uav1 and uav2 0 m apart
    assert anim.zoom_shown
    anim.draw(0)  # every pair more than 1 km apart
    assert not anim.zoom_shown


def test_single_aircraft_without_pairs(synthetic, tmp_path):
    one = RunResult(synthetic.scenario, synthetic.time, synthetic.aircraft[:1], 1.0, [])
    assert pair_separations(one, 10) == {}
    out = render_frame(one, -1, tmp_path / "one.png")
    assert Image.open(out).size == (960, 600)
    with pytest.raises(ValueError):
        animate_run(one, tmp_path / "bad.gif", max_frames=0)
