"""Plots of a run, written as PNG files (headless Agg backend)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from orchestrator.master import RunResult  # noqa: E402
from plant.params import AirframeParams  # noqa: E402
from plant.state import INPUTS  # noqa: E402


def _pos(ac):
    return np.column_stack([ac.signal(n) for n in ("p_n_x", "p_n_y", "p_n_z")])


def plot_run(result: RunResult, out_dir: Path) -> list[Path]:
    """Trajectory (3-D and top view), altitude, speed, commands vs limits, solve time."""
    out_dir.mkdir(parents=True, exist_ok=True)
    t = result.time
    paths = []

    fig = plt.figure(figsize=(13, 6))
    ax3 = fig.add_subplot(1, 2, 1, projection="3d")
    ax2 = fig.add_subplot(1, 2, 2)
    for ac in result.aircraft:
        p = _pos(ac)
        (line,) = ax3.plot(p[:, 1], p[:, 0], -p[:, 2], label=ac.name)
        ax2.plot(p[:, 1], p[:, 0], color=line.get_color(), label=ac.name)
        w = ac.waypoints_ned
        if len(w):
            ax3.scatter(w[:, 1], w[:, 0], -w[:, 2], marker="^", color=line.get_color())
            ax2.scatter(w[:, 1], w[:, 0], marker="^", color=line.get_color())
            for i, wp in enumerate(w):
                ax2.annotate(f"WP{i}", (wp[1], wp[0]), textcoords="offset points", xytext=(5, 5))
        ax2.plot(p[0, 1], p[0, 0], "o", color=line.get_color())
    ax3.set_xlabel("east [m]")
    ax3.set_ylabel("north [m]")
    ax3.set_zlabel("altitude [m]")
    ax3.set_title("3-D trajectory")
    ax2.set_xlabel("east [m]")
    ax2.set_ylabel("north [m]")
    ax2.set_aspect("equal", adjustable="datalim")
    ax2.grid(True)
    ax2.legend()
    ax2.set_title("top view (o start, ^ waypoints)")
    fig.tight_layout()
    paths.append(out_dir / "trajectory.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    fig, axs = plt.subplots(3, 1, figsize=(11, 9), sharex=True)
    for ac in result.aircraft:
        p = _pos(ac)
        axs[0].plot(t, -p[:, 2], label=f"{ac.name} altitude")
        # Row 0 is the output before the first sample (no guidance yet).
        axs[0].plot(t[1:], ac.signal("altitude_ref")[1:], "--", label=f"{ac.name} guidance target")
        speed = np.linalg.norm(np.column_stack([ac.signal(n) for n in ("v_b_x", "v_b_y", "v_b_z")]), axis=1)
        axs[1].plot(t, speed, label=ac.name)
        cmd = float(ac.controller_parameters.get("speed_cmd", 75.0))
        axs[2].plot(t, np.degrees(ac.signal("phi")), label=f"{ac.name} bank")
        axs[2].plot(t, np.degrees(np.unwrap(ac.signal("psi"))), label=f"{ac.name} heading (unwrapped)")
    axs[1].axhline(cmd, color="k", lw=1, label="command")
    axs[1].axhspan(0.95 * cmd, 1.05 * cmd, color="g", alpha=0.1, label="±5 %")
    axs[0].set_ylabel("altitude [m]")
    axs[1].set_ylabel("speed [m/s]")
    axs[2].set_ylabel("angle [deg]")
    axs[2].set_xlabel("time [s]")
    for a in axs:
        a.grid(True)
        a.legend(loc="best", fontsize=8)
    fig.tight_layout()
    paths.append(out_dir / "altitude_speed_attitude.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    for ac in result.aircraft:
        cp = ac.controller_parameters
        air = AirframeParams().with_changes(
            **{k: float(v) for k, v in cp.items() if k in AirframeParams.__dataclass_fields__}
        )
        fig, axs = plt.subplots(3, 2, figsize=(12, 8), sharex=True)
        for i, sig in enumerate(INPUTS):
            a = axs[i % 3, i // 3]
            a.plot(t, ac.signal(sig.name), lw=1)
            a.axhline(air.u_min[i], color="r", ls="--", lw=1)
            a.axhline(air.u_max[i], color="r", ls="--", lw=1)
            a.set_ylabel(f"{sig.name} [{sig.unit}]")
            a.grid(True)
        axs[2, 0].set_xlabel("time [s]")
        axs[2, 1].set_xlabel("time [s]")
        fig.suptitle(f"{ac.name}: commands (red: airframe limits)")
        fig.tight_layout()
        paths.append(out_dir / f"commands_{ac.name}.png")
        fig.savefig(paths[-1], dpi=110)
        plt.close(fig)

    fig, ax = plt.subplots(figsize=(11, 4))
    for ac in result.aircraft:
        ax.plot(t[1:], 1e3 * ac.signal("step_time")[1:], lw=0.8, label=f"{ac.name} controller step")
        ax.plot(t[1:], 1e3 * ac.signal("qp_solve_time")[1:], lw=0.8, label=f"{ac.name} OSQP solve")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("time [ms]")
    ax.grid(True)
    ax.legend()
    ax.set_title("controller computation time per sample")
    fig.tight_layout()
    paths.append(out_dir / "solve_time.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    return paths
