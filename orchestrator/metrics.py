"""Metrics of a co-simulation run: speed band, waypoints, solver, real time."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from fmu_src.variables import STATUS_CODES
from orchestrator.master import AircraftRecord, RunResult

#: A sample is "in a turn" above this |bank| (rad) or |yaw rate| (rad/s).
TURN_BANK = np.radians(5.0)
TURN_RATE = np.radians(1.0)
#: A waypoint counts as reached when the trajectory passes within this 3-D distance, m.
WAYPOINT_TOLERANCE = 100.0
#: Statuses that mean the QP produced the applied command.
SOLVED = (0, 1)


def aircraft_metrics(ac: AircraftRecord, t: np.ndarray) -> dict:
    """Speed, waypoint, solver and timing statistics of one aircraft.

    Returns
    -------
    dict
        JSON-ready; speeds in m/s, distances in m, times in s.
    """
    v = np.column_stack([ac.signal(n) for n in ("v_b_x", "v_b_y", "v_b_z")])
    speed = np.linalg.norm(v, axis=1)
    turning = (np.abs(ac.signal("phi")) > TURN_BANK) | (np.abs(ac.signal("omega_b_z")) > TURN_RATE)
    p = np.column_stack([ac.signal(n) for n in ("p_n_x", "p_n_y", "p_n_z")])
    status = ac.signal("status")[1:].astype(int)  # row 0 is the initial (trim) output
    st = ac.signal("step_time")[1:]
    qt = ac.signal("qp_solve_time")[1:]
    sampled = st > 0
    miss = [float(np.min(np.linalg.norm(p - w, axis=1))) for w in ac.waypoints_ned]
    cmd = float(ac.controller_parameters.get("speed_cmd", 75.0))

    def stats(x: np.ndarray) -> dict:
        if x.size == 0:
            return {"n": 0}
        return {"n": int(x.size), "mean": float(x.mean()), "min": float(x.min()), "max": float(x.max())}

    path_len = float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1)))
    return {
        "speed_cmd": cmd,
        "speed_cruise": stats(speed[~turning]),
        "speed_turn": stats(speed[turning]),
        "speed_all": stats(speed),
        "max_dev_cruise": float(np.max(np.abs(speed[~turning] - cmd))) if np.any(~turning) else 0.0,
        "max_dev_turn": float(np.max(np.abs(speed[turning] - cmd))) if np.any(turning) else 0.0,
        "waypoint_miss": miss,
        "waypoints_reached": int(sum(m <= WAYPOINT_TOLERANCE for m in miss)),
        "waypoints_total": len(miss),
        "mission_complete": bool(ac.signal("mission_complete")[-1] > 0.5),
        "status_counts": {STATUS_CODES[int(k)]: int(n) for k, n in zip(*np.unique(status, return_counts=True))},
        "solver_failures": int(np.sum(~np.isin(status, SOLVED))),
        "step_time_median": float(np.median(st[sampled])) if np.any(sampled) else 0.0,
        "step_time_p99": float(np.percentile(st[sampled], 99)) if np.any(sampled) else 0.0,
        "qp_solve_time_median": float(np.median(qt[sampled])) if np.any(sampled) else 0.0,
        "qp_solve_time_p99": float(np.percentile(qt[sampled], 99)) if np.any(sampled) else 0.0,
        "path_length": path_len,
        "altitude_min": float(-p[:, 2].max()),
        "altitude_max": float(-p[:, 2].min()),
        "max_bank": float(np.max(np.abs(ac.signal("phi")))),
    }


def run_metrics(result: RunResult) -> dict:
    """Metrics of every aircraft plus the run's real-time factor."""
    return {
        "scenario": result.scenario.name,
        "stop_time": float(result.time[-1]),
        "wall_time": result.wall_time,
        "real_time_factor": result.real_time_factor,
        "waypoint_tolerance": WAYPOINT_TOLERANCE,
        "aircraft": {ac.name: aircraft_metrics(ac, result.time) for ac in result.aircraft},
    }


def format_summary(m: dict) -> str:
    """Human-readable summary of :func:`run_metrics`."""
    lines = [
        f"scenario {m['scenario']}: {m['stop_time']:.1f} s simulated in {m['wall_time']:.1f} s "
        f"(real-time factor {m['real_time_factor']:.1f})"
    ]
    for name, a in m["aircraft"].items():
        c, tr = a["speed_cruise"], a["speed_turn"]
        lines.append(f"  {name}:")
        if c.get("n"):
            lines.append(
                f"    speed in cruise  mean {c['mean']:.2f}  min {c['min']:.2f}  max {c['max']:.2f} m/s "
                f"(command {a['speed_cmd']:.1f})"
            )
        if tr.get("n"):
            lines.append(f"    speed in turns   mean {tr['mean']:.2f}  min {tr['min']:.2f}  max {tr['max']:.2f} m/s")
        miss = ", ".join(f"{d:.1f}" for d in a["waypoint_miss"])
        lines.append(
            f"    waypoints reached {a['waypoints_reached']}/{a['waypoints_total']} "
            f"(within {m['waypoint_tolerance']:.0f} m); miss distances [m]: {miss}"
        )
        lines.append(
            f"    controller step  median {a['step_time_median'] * 1e3:.2f} ms  p99 {a['step_time_p99'] * 1e3:.2f} ms;"
            f" OSQP solve median {a['qp_solve_time_median'] * 1e3:.2f} ms  p99 {a['qp_solve_time_p99'] * 1e3:.2f} ms"
        )
        lines.append(f"    solver statuses  {a['status_counts']}  (failures: {a['solver_failures']})")
    return "\n".join(lines)


def write_metrics(m: dict, path: Path) -> Path:
    """Write the metrics as JSON."""
    path.write_text(json.dumps(m, indent=2))
    return path
