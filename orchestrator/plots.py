"""Plots of a run, written as PNG files (headless Agg backend)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from fmu_src.fmi.variables import PLANT_VARIABLES  # noqa: E402
from fmu_src.mpc.well_clear import DO365_WELL_CLEAR  # noqa: E402
from orchestrator import flight_path as fp  # noqa: E402
from orchestrator.master import AircraftRecord, ObjectRecord, RunResult  # noqa: E402
from orchestrator.metrics import controller_parameter_values, encounter_metrics  # noqa: E402
from orchestrator.scenario import Scenario  # noqa: E402
from plant.params import AirframeParams  # noqa: E402
from plant.state import INPUTS  # noqa: E402

WIND = ("wind_n_x", "wind_n_y", "wind_n_z")
_PLANT_DEFAULTS = {v.name: float(v.start) for v in PLANT_VARIABLES if v.causality == "parameter"}


def _pos(ac):
    return np.column_stack([ac.signal(n) for n in ("p_n_x", "p_n_y", "p_n_z")])


def wind_series(ac: AircraftRecord, scenario: Scenario, n: int) -> tuple[np.ndarray, bool]:
    """The wind an aircraft flew in: recorded, when the plant outputs it, else its constant plant parameters.

    Parameters
    ----------
    ac : AircraftRecord
    scenario : Scenario
        The scenario of the run (its plant parameters of the aircraft).
    n : int
        Rows of the record.

    Returns
    -------
    (wind, recorded) : tuple of (numpy.ndarray, shape (n, 3), bool)
        Wind NED, m/s; whether it is a recorded time series.
    """
    if all(w in ac.plant_names for w in WIND):
        return np.column_stack([ac.signal(w) for w in WIND]), True
    params = dict(_PLANT_DEFAULTS)
    params.update(next((a.plant_parameters() for a in scenario.aircraft if a.name == ac.name), {}))
    return np.tile([float(params[w]) for w in WIND], (n, 1)), False


def _mark_switches(ax, t: np.ndarray, switches: np.ndarray) -> None:
    for k in switches:
        ax.axvline(t[k], color="0.4", ls=":", lw=1)


def plot_flight_path(result: RunResult, ac: AircraftRecord, path: Path) -> Path:
    """One aircraft's flight-path quality: speeds against the command, wind, cross-track error and track per leg.

    Panels: airspeed and ground speed (horizontal) against ``speed_cmd``; the wind (recorded,
    or the constant plant parameters); the cross-track error, one colour per leg, in full and
    within a few settling bands (the band of :data:`orchestrator.flight_path.SETTLE_DISTANCE`
    shaded, each leg's steady and largest |error| written on it); the track minus the active
    leg's course with the bank angle, each turn's overshoot written at its peak. Dotted lines:
    leg switches.

    Parameters
    ----------
    result : RunResult
    ac : AircraftRecord
        One aircraft of ``result``.
    path : pathlib.Path
        PNG to write.

    Returns
    -------
    pathlib.Path
    """
    t = result.time
    v_n = np.column_stack([ac.signal(n) for n in ("v_n_x", "v_n_y", "v_n_z")])
    params = controller_parameter_values(ac)
    wp, e, phi = ac.signal("wp_index"), ac.signal("cross_track_error"), ac.signal("phi")
    start = np.array([ac.signal(n)[0] for n in ("p_n_x", "p_n_y", "p_n_z")])
    courses = fp.leg_courses(start, ac.waypoints_ned)
    spans = fp.leg_spans(wp, len(courses))
    legs = fp.leg_cross_track(t, wp, e, len(courses))
    turns = fp.turns(t, wp, fp.track_angle(v_n), phi, e, courses)
    switches = np.nonzero(np.diff(wp[fp.FIRST_SAMPLE_ROW :]))[0] + fp.FIRST_SAMPLE_ROW + 1
    colours = plt.get_cmap("tab10")

    fig, axs = plt.subplots(5, 1, figsize=(12, 14), sharex=True, gridspec_kw={"height_ratios": [3, 1.4, 3, 2.2, 3]})
    ax = axs[0]
    ax.plot(t, ac.signal("airspeed"), lw=1.2, label="airspeed")
    ax.plot(t, fp.ground_speed(v_n), lw=1.2, label="ground speed (horizontal)")
    ax.axhline(params["speed_cmd"], color="k", lw=1, ls="--", label=f"command {params['speed_cmd']:g} m/s")
    ax.set_ylabel("speed [m/s]")
    ax.set_title(f"{ac.name}: flight path (dotted: leg switches)")

    wind, recorded = wind_series(ac, result.scenario, len(t))
    ax = axs[1]
    for j, lab in enumerate(("north", "east", "down")):
        ax.plot(t, wind[:, j], lw=1.2, label=lab)
    ax.set_ylabel("wind [m/s]")
    span = max(1.0, float(np.max(np.abs(wind))) * 1.3)
    ax.set_ylim(-span, span)
    what = (
        "recorded"
        if recorded
        else "constant (plant parameters): "
        + ", ".join(f"{lab} {w:g}" for lab, w in zip(("north", "east", "down"), wind[0]))
    )
    ax.set_title("wind: " + what + " m/s" * (not recorded), fontsize=8, loc="left")

    band = fp.SETTLE_DISTANCE
    zoom = 3.0 * band
    for s, leg in zip(spans, legs):
        rows = slice(s.start, s.stop)
        c = colours(s.leg % 10)
        axs[2].plot(t[rows], e[rows], color=c, lw=1.2, label=f"leg {s.leg}")
        axs[3].plot(t[rows], np.clip(e[rows], -zoom, zoom), color=c, lw=1.2)
        steady = "-" if leg.steady is None else f"{leg.steady:.1f}"
        axs[3].text(t[s.start], 0.8 * zoom, f" leg {s.leg}: steady {steady} / max {leg.max:.0f} m", color=c, fontsize=8)
        d = np.degrees(fp.wrap(fp.track_angle(v_n)[rows] - courses[s.leg]))
        axs[4].plot(t[rows], d, color=c, lw=1.2)
    axs[2].axhspan(-band, band, color="g", alpha=0.15, label=f"±{band:g} m")
    axs[2].set_ylabel("cross-track error [m]\n(right of the leg or arc +)")
    axs[3].axhspan(-band, band, color="g", alpha=0.15)
    axs[3].set_ylim(-zoom * 1.05, zoom * 1.05)
    axs[3].set_ylabel(f"cross-track error [m]\n(clipped to ±{zoom:g})")

    ax = axs[4]
    ax.plot(t, np.degrees(phi), color="0.5", lw=0.8, label="bank")
    for tr in turns:
        peak = (tr.time, 0.0) if tr.overshoot_time is None else (tr.overshoot_time, np.degrees(tr.overshoot))
        sign = -1.0 if tr.angle < 0 else 1.0
        ax.plot(peak[0], sign * peak[1], "kv" if sign > 0 else "k^", ms=5)
        ax.annotate(
            f"overshoot {np.degrees(tr.overshoot):.1f}°\ncounter-bank {np.degrees(tr.counter_bank):.1f}°",
            (peak[0], sign * peak[1]),
            textcoords="offset points",
            xytext=(6, 6 if sign > 0 else -28),
            fontsize=8,
        )
    ax.margins(y=0.2)  # room for the labels at the peaks
    ax.set_ylabel("track − leg course,\nbank [deg]")
    ax.set_xlabel("time [s]")
    for a in axs:
        _mark_switches(a, t, switches)
        a.grid(True)
    for a in (axs[0], axs[1], axs[2], axs[4]):
        a.legend(loc="best", fontsize=8, ncol=3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


#: Colours of the objects: intruders, obstacles, the closest-approach lines, the well-clear circles.
_INTRUDER, _OBSTACLE, _CPA, _WELL_CLEAR = "tab:red", "0.45", "k", "tab:purple"
#: The 3-D view spans at least this much altitude, m.
MIN_ALTITUDE_SPAN = 200.0


def _row(t: np.ndarray, time: float) -> int:
    return int(np.argmin(np.abs(t - time)))


def _surface_point(o: ObjectRecord, k: int, p_n: np.ndarray) -> np.ndarray:
    """The point of an obstacle's surface nearest to ``p_n`` (NED, m) at row ``k`` (horizontally for a cylinder)."""
    c = o.position[k].copy()
    d = p_n - c
    if o.kind == "cylinder":
        c[2], d[2] = p_n[2], 0.0
    n = float(np.linalg.norm(d))
    return c + (o.radius * d / n if n > 0.0 else 0.0)


def _cpa_points(result: RunResult, pr: dict) -> tuple[np.ndarray, np.ndarray]:
    """The two points of a pair at its closest approach (an obstacle's: on its surface), NED, m."""
    k = _row(result.time, pr["time_of_closest_approach"])
    pa = _pos(next(a for a in result.aircraft if a.name == pr["a"]))[k]
    other = next((a for a in result.aircraft if a.name == pr["b"]), None)
    if other is not None:
        return pa, _pos(other)[k]
    o = next(o for o in result.objects if o.name == pr["b"])
    return pa, (o.position[k] if o.role == "intruder" else _surface_point(o, k, pa))


def _well_clear_centre(result: RunResult, pr: dict) -> np.ndarray:
    """Where ``b`` of a moving pair is at the pair's horizontal CPA, NED, m."""
    k = _row(result.time, pr["time_of_horizontal_cpa"])
    other = next((a for a in result.aircraft if a.name == pr["b"]), None)
    return _pos(other)[k] if other is not None else next(o for o in result.objects if o.name == pr["b"]).position[k]


def _top_view(ax, result: RunResult, pairs: list[dict], colours: dict[str, str], labels: bool) -> None:
    """Aircraft, waypoints, intruders, obstacles, closest approaches and well-clear circles, east right, north up."""
    for ac in result.aircraft:
        p, c = _pos(ac), colours[ac.name]
        ax.plot(p[:, 1], p[:, 0], color=c, label=ac.name if labels else None)
        ax.plot(p[0, 1], p[0, 0], "o", color=c)
        w = ac.waypoints_ned
        if len(w):
            ax.scatter(w[:, 1], w[:, 0], marker="^", color=c)
            legs = np.vstack([p[:1], w])  # the mission's straight legs, which fly-by turns cut
            ax.plot(legs[:, 1], legs[:, 0], ":", lw=0.8, color=c)
            if labels:
                for i, wp in enumerate(w):
                    ax.annotate(f"WP{i}", (wp[1], wp[0]), textcoords="offset points", xytext=(5, 5))
    for o in result.objects:
        q = o.position
        moving = bool(np.any(q != q[0]))
        if o.role == "intruder":
            ax.plot(q[:, 1], q[:, 0], "--", color=_INTRUDER, lw=1.2, label=f"{o.name} (intruder)" if labels else None)
            ax.plot(q[0, 1], q[0, 0], "o", color=_INTRUDER)
            k = max(0, len(q) - 1 - max(1, len(q) // 20))  # an arrow over the last 5 % of the track
            ax.annotate(
                "", (q[-1, 1], q[-1, 0]), (q[k, 1], q[k, 0]), arrowprops={"arrowstyle": "->", "color": _INTRUDER}
            )
            if labels:
                ax.annotate(o.name, (q[0, 1], q[0, 0]), textcoords="offset points", xytext=(5, -12), color=_INTRUDER)
            continue
        if moving:
            ax.plot(q[:, 1], q[:, 0], "--", color=_OBSTACLE, lw=1.0)
        ax.add_patch(
            plt.Circle((q[0, 1], q[0, 0]), o.radius, facecolor=_OBSTACLE, edgecolor="k", alpha=0.35, lw=0.8, zorder=1)
        )
        if labels:
            ax.annotate(f"{o.name} ({o.kind})", (q[0, 1], q[0, 0]), textcoords="offset points", xytext=(6, 6))
    first_cpa = first_wc = labels
    for pr in pairs:
        pa, pb = _cpa_points(result, pr)
        ax.plot(
            [pa[1], pb[1]], [pa[0], pb[0]], "-", color=_CPA, lw=1.0, label="closest approach" if first_cpa else None
        )
        ax.plot([pa[1], pb[1]], [pa[0], pb[0]], "x", color=_CPA, ms=7)
        first_cpa = False
        if "class_a" in pr:
            c = _well_clear_centre(result, pr)
            ax.add_patch(
                plt.Circle(
                    (c[1], c[0]),
                    DO365_WELL_CLEAR.dmod,
                    fill=False,
                    ls="--",
                    color=_WELL_CLEAR,
                    lw=1.2,
                    label=f"DO-365 DMOD {DO365_WELL_CLEAR.dmod:.0f} m around {pr['b']} at the CPA"
                    if first_wc
                    else None,
                )
            )
            first_wc = False
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True)


def plot_trajectory(result: RunResult, path: Path, pairs: list[dict] | None = None) -> Path:
    """The trajectory figure: 3-D, top view, and the top view zoomed on the closest approach.

    Every aircraft with its waypoints and legs; every intruder's track (dashed); every obstacle
    (cylinders and spheres as circles of their radius in the top views); per pair the two
    points of its closest approach (an obstacle's on its surface) joined by a line; per pair of
    aircraft, or aircraft and intruder, the DO-365 well-clear distance DMOD as a circle around
    the second one where it was at the pair's horizontal CPA. The zoomed view is centred on the
    closest approach of the pair with the smallest separation.

    Parameters
    ----------
    result : RunResult
    path : pathlib.Path
        PNG to write.
    pairs : list of dict, optional
        :func:`orchestrator.metrics.encounter_metrics` of ``result`` (computed when not given).

    Returns
    -------
    pathlib.Path
    """
    pairs = encounter_metrics(result) if pairs is None else pairs
    panels = 3 if pairs else 2
    fig = plt.figure(figsize=(6.8 * panels, 7.5))
    ax3 = fig.add_subplot(1, panels, 1, projection="3d")
    ax2 = fig.add_subplot(1, panels, 2)
    colours = {}
    for ac in result.aircraft:
        p = _pos(ac)
        (line,) = ax3.plot(p[:, 1], p[:, 0], -p[:, 2], label=ac.name)
        colours[ac.name] = line.get_color()
        w = ac.waypoints_ned
        if len(w):
            ax3.scatter(w[:, 1], w[:, 0], -w[:, 2], marker="^", color=line.get_color())
    ring = np.linspace(0.0, 2.0 * np.pi, 73)
    alt = float(np.mean([-_pos(ac)[:, 2].mean() for ac in result.aircraft])) if result.aircraft else 0.0
    for o in result.objects:
        q = o.position
        if o.role == "intruder":
            ax3.plot(q[:, 1], q[:, 0], -q[:, 2], "--", color=_INTRUDER, label=o.name)
            continue
        # A circle of the radius: at the aircraft's mean altitude for a cylinder, at its centre for a sphere.
        z = alt if o.kind == "cylinder" else -q[0, 2]
        ax3.plot(q[0, 1] + o.radius * np.sin(ring), q[0, 0] + o.radius * np.cos(ring), z + 0 * ring, color=_OBSTACLE)
    for pr in pairs:
        pa, pb = _cpa_points(result, pr)
        ax3.plot([pa[1], pb[1]], [pa[0], pb[0]], [-pa[2], -pb[2]], "x-", color=_CPA, lw=1.0)
    # The same scale east and north (the altitude keeps its own, labelled).
    lo, hi = np.array(ax3.get_xlim()), np.array(ax3.get_ylim())
    half = 0.5 * max(np.ptp(lo), np.ptp(hi))
    ax3.set_xlim(lo.mean() - half, lo.mean() + half)
    ax3.set_ylim(hi.mean() - half, hi.mean() + half)
    z = np.array(ax3.get_zlim())
    if np.ptp(z) < MIN_ALTITUDE_SPAN:  # level flight: no metre-scale wiggles blown up to the full height
        ax3.set_zlim(z.mean() - MIN_ALTITUDE_SPAN / 2, z.mean() + MIN_ALTITUDE_SPAN / 2)
    ax3.set_xlabel("east [m]")
    ax3.set_ylabel("north [m]")
    ax3.set_zlabel("altitude [m]")
    ax3.set_title("3-D trajectory (altitude exaggerated)")
    ax3.legend(fontsize=8)

    _top_view(ax2, result, pairs, colours, labels=True)
    ax2.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.08), ncol=2)
    ax2.set_title("top view (o start, ^ waypoints, dotted: legs,\ndashed: intruders, x-x: closest approaches)")
    if pairs:
        _zoom_on_closest_approach(fig.add_subplot(1, panels, 3), result, pairs, colours)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _zoom_on_closest_approach(ax, result: RunResult, pairs: list[dict], colours: dict[str, str]) -> None:
    """The top view within 1.25 DMOD of the closest approach of the pair with the smallest separation."""
    _top_view(ax, result, pairs, colours, labels=False)
    worst = min(pairs, key=lambda pr: pr["min_separation"])
    pa, pb = _cpa_points(result, worst)
    mid = 0.5 * (pa + pb)
    half = 1.25 * DO365_WELL_CLEAR.dmod
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlim(mid[1] - half, mid[1] + half)
    ax.set_ylim(mid[0] - half, mid[0] + half)
    ax.annotate(
        f"{worst['min_separation']:.0f} m at t = {worst['time_of_closest_approach']:.1f} s",
        (pa[1], pa[0]),
        textcoords="offset points",
        xytext=(10, 10),
        fontsize=9,
    )
    if "class_a" in worst:
        ax.text(
            0.02,
            0.98,
            f"dashed circle: DMOD {DO365_WELL_CLEAR.dmod:.0f} m (DO-365) around {worst['b']}\n"
            f"where it was at the horizontal CPA, t = {worst['time_of_horizontal_cpa']:.1f} s",
            transform=ax.transAxes,
            va="top",
            fontsize=8,
            color=_WELL_CLEAR,
            bbox={"facecolor": "white", "alpha": 0.8, "edgecolor": "none"},
        )
    ax.set_title(f"closest approach: {worst['a']} - {worst['b']} (±{half:.0f} m)")


def plot_run(result: RunResult, out_dir: Path) -> list[Path]:
    """Trajectory (3-D and top view), altitude, speed, commands vs limits, solve time, flight path per aircraft."""
    out_dir.mkdir(parents=True, exist_ok=True)
    t = result.time
    paths = []

    paths.append(plot_trajectory(result, out_dir / "trajectory.png"))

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
    for ac in result.aircraft:
        paths.append(plot_flight_path(result, ac, out_dir / f"flight_path_{ac.name}.png"))
    return paths
