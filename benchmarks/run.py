"""The benchmark entry point: controller step, overhead, scaling, real time, and the IPOPT peer.

``python benchmarks/run.py`` prints the machine, the package versions and markdown tables,
and writes ``results.json``, ``benchmarks.png`` and ``profile_controller_step.txt`` into
the output folder (``--out``, default ``results/benchmarks``). Every timing is a median over
all samples of repeated runs, with p90 / p99 (or the worst run) beside it.

Figures (problem B1, :mod:`b1`, unless stated):

1. Controller step time through the FMU (``fmi2DoStep`` of the built controller FMU, called
   by fmpy through :class:`orchestrator.master.FmuComponent`, with the Python plant in the
   loop; the pythonfmu FMU and, where a C compiler is found, the native one) and as a library
   call (:meth:`fmu_src.mpc.controller.MpcController.step`), broken down into SDC + ZOH, QP
   value updates (incl. OSQP ``update``), OSQP's own solve and the rest.
2. Overhead ratio: controller step / OSQP solve.
3. Scaling on the recorded B1 states: step time against the horizon N (look-ahead fixed at
   24 s, so the geometric grid is refined) and against the number of active slots, with a
   fitted growth exponent.
4. Closed-loop real-time factor through the fmpy master (both FMUs, of each build) of the
   shipped scenarios ``default``, ``coop_2`` and ``coop_4`` (1, 2 and 4 UAVs).
5. The peer (:mod:`peer_ipopt`): the same optimal control problem as an NLP in CasADi,
   solved by IPOPT, per solve and pair by pair on the same recorded states (against the library
   call and against the native FMU), and in closed loop on B1 (separation, speed, extra path,
   failures); acados' per-solve time on the same OCP, measured outside the project, is a
   reference figure (:data:`ACADOS_SOLVE_MS`).

Examples
--------
Full run (about 10 minutes on 2 cores, most of it the peer's C compile and solves)::

    python benchmarks/run.py

Tiny run (seconds; no compile, a few samples of everything)::

    python benchmarks/run.py --quick --out /tmp/bench

The peer's tuning sweep (what was tried, on 300 recorded states; several minutes)::

    python benchmarks/run.py --tune-peer --no-fmu --no-rtf --no-scaling
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import os
import platform
import pstats
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from importlib import metadata
from pathlib import Path
from typing import ClassVar

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import b1  # noqa: E402

from fmu_src.fmi.config import build_controller  # noqa: E402
from fmu_src.fmi.variables import CONTROLLER_VARIABLES, MAX_OBSTACLES  # noqa: E402
from fmu_src.mpc.kernels import find_c_compiler  # noqa: E402
from fmu_src.mpc.status import SOLVED_STATUSES  # noqa: E402
from plant.integrators import RigidBodyPlant  # noqa: E402
from plant.params import AirframeParams  # noqa: E402
from plant.state import INPUT_NAMES, STATE_NAMES  # noqa: E402

#: Targets the controller is measured against (reported, never asserted).
TARGETS = {
    "step_p50_ms": 2.0,
    "step_p99_ms": 6.0,
    "peer_speedup": 20.0,
    "step_over_solve": 2.0,
    "rtf_1uav": 20.0,
    "growth_exponent": 1.0,
    # The native build (issue 15): its doStep, its speed-up on the peer and its real-time factor.
    "native_step_p50_ms": 1.0,
    "native_step_p99_ms": 2.0,
    "native_rtf_1uav": 60.0,
    "native_over_acados": 3.0,
}
#: acados (SQP-RTI, HPIPM partial condensing) on the peer's OCP, per solve on this machine, ms: measured
#: outside the project (issue 15), a reference figure that this benchmark does not re-measure.
ACADOS_SOLVE_MS = 3.4
#: Status codes of the controller that mean the QP produced the command (a sorted list:
#: ``np.isin`` does not look inside a set).
SOLVED = sorted(SOLVED_STATUSES)


# --- settings -----------------------------------------------------------------------------------


@dataclass
class Settings:
    """Sizes of every part of the benchmark (the defaults are the full run)."""

    duration: float = b1.DURATION
    repeats: int = 5
    fmu_repeats: int = 3
    horizons: tuple[int, ...] = (10, 20, 30, 40, 80)
    slot_counts: tuple[int, ...] = (0, 2, 4, 8)
    scaling_samples: int = 900
    rtf_scenarios: tuple[str, ...] = ("default", "coop_2", "coop_4")
    rtf_repeats: int = 3
    rtf_stop_time: float | None = None
    profile_samples: int = 300
    peer_samples: int = 900
    peer_closed_loop: float = b1.DURATION
    numpy_repeats: int = 2
    peer_compile: str = "codegen"
    peer_cflags: tuple[str, ...] = ("-O1",)
    tune_samples: tuple[int, int] = (200, 500)
    tune_budget: float = 60.0
    dompc_samples: int = 100

    @classmethod
    def quick(cls) -> Settings:
        """A tiny run that only checks that everything still works."""
        return cls(
            duration=3.0,
            repeats=1,
            numpy_repeats=1,
            fmu_repeats=1,
            horizons=(10, 20),
            slot_counts=(0, 8),
            scaling_samples=15,
            rtf_repeats=1,
            rtf_stop_time=1.0,
            profile_samples=10,
            peer_samples=10,
            peer_closed_loop=1.0,
            peer_compile="none",
            tune_samples=(0, 8),
            tune_budget=2.0,
            dompc_samples=5,
        )


# --- statistics ---------------------------------------------------------------------------------


def stats(x, scale: float = 1.0) -> dict:
    """Median, p90, p99, mean, min and max of a sample (times ``scale``), JSON-ready."""
    a = np.asarray(x, float).ravel() * scale
    if a.size == 0:
        return {"n": 0}
    return {
        "n": int(a.size),
        "p50": float(np.median(a)),
        "p90": float(np.percentile(a, 90)),
        "p99": float(np.percentile(a, 99)),
        "mean": float(a.mean()),
        "min": float(a.min()),
        "max": float(a.max()),
    }


def fit_exponent(x, y) -> float:
    """Slope of ``log y`` against ``log x`` (least squares): the ``b`` of ``y ~ x^b``."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    keep = (x > 0) & (y > 0)
    if keep.sum() < 2:
        return float("nan")
    return float(np.polyfit(np.log(x[keep]), np.log(y[keep]), 1)[0])


# --- environment --------------------------------------------------------------------------------


def environment() -> dict:
    """Machine, OS, Python, package versions and the project's git revision."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal"):
                mem = f"{int(line.split()[1]) / 2**20:.1f} GiB"
    except OSError:
        pass
    versions = {}
    for pkg in ("numpy", "scipy", "osqp", "fmpy", "pythonfmu", "matplotlib", "casadi", "do-mpc"):
        try:
            versions[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            versions[pkg] = None
    try:
        import casadi

        libs = sorted(p.name for p in Path(casadi.__file__).parent.glob("libipopt.so.*"))
        versions["ipopt"] = libs[-1].removeprefix("libipopt.so.") if libs else "bundled"
    except ImportError:
        pass
    rev = None
    try:
        root = Path(__file__).resolve().parent.parent
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True, text=True).stdout
        dirty = subprocess.run(["git", "status", "--porcelain"], cwd=root, capture_output=True, text=True).stdout
        rev = rev.strip() + (" (+ uncommitted changes)" if dirty.strip() else "") if rev.strip() else None
    except OSError:
        pass
    cc = None
    try:
        cc = subprocess.run(["cc", "--version"], capture_output=True, text=True).stdout.splitlines()[0]
    except (OSError, IndexError):
        pass
    from fmu_src.mpc.kernels import default_status

    return {
        "kernels": default_status(),
        "cpu": cpu,
        "cores": os.cpu_count(),
        "memory": mem,
        "os": f"{platform.system()} {platform.release()}",
        "python": platform.python_version(),
        "packages": versions,
        "c_compiler": cc,
        "git_revision": rev,
        "load_average": _load(),
    }


def _load() -> list[float] | None:
    """1, 5 and 15 minute load averages (other processes on the machine bias every timing)."""
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except OSError:
        return None


# --- closed loops and replays -------------------------------------------------------------------


@dataclass
class Trace:
    """A B1 closed loop: what the controller saw and how long each sample took (s)."""

    t: np.ndarray
    x: np.ndarray  # (K+1, 12) states at the sample times, incl. the final one
    step: np.ndarray = field(default_factory=lambda: np.zeros(0))
    model: np.ndarray = field(default_factory=lambda: np.zeros(0))
    update: np.ndarray = field(default_factory=lambda: np.zeros(0))
    solve: np.ndarray = field(default_factory=lambda: np.zeros(0))
    iterations: np.ndarray = field(default_factory=lambda: np.zeros(0))
    status: np.ndarray = field(default_factory=lambda: np.zeros(0))
    extra: dict = field(default_factory=dict)
    #: The per-sample records, in the order of :func:`breakdown`'s arguments.
    TIMED: ClassVar[tuple[str, ...]] = ("step", "model", "update", "solve", "iterations", "status")

    def quality(self) -> dict:
        """B1 path quality (separation, speed, extra path) of this trajectory."""
        return b1.path_quality(self.t, self.x[:, 0:3], np.linalg.norm(self.x[:, 3:6], axis=1))


def _fly_b1(duration: float, sample) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """B1's closed loop with the Python plant (Gauss-Seidel, as the master).

    ``sample(t, x, slots)`` returns the command (6,) and a tuple of numbers to record.
    Returns the times (n + 1,), the states (n + 1, 12) and the records (n, len(tuple)).
    """
    plant = RigidBodyPlant(AirframeParams(), b1.initial_state())
    n = int(round(duration / b1.PERIOD))
    xs = np.empty((n + 1, 12))
    rec: list[tuple] = []
    for k in range(n + 1):
        t = k * b1.PERIOD
        x = plant.x
        xs[k] = x
        if k == n:
            break
        u, numbers = sample(t, x, b1.slots(t, x[0:3]))
        rec.append(numbers)
        plant.step(u, b1.PERIOD)
    return np.arange(n + 1) * b1.PERIOD, xs, np.array(rec, float).reshape(n, -1)


def library_closed_loop(duration: float, kernels="auto", **overrides) -> Trace:
    """B1 with the controller as a library call (``kernels`` as :func:`fmu_src.fmi.config.build_controller`)."""
    ctrl = build_controller(b1.controller_parameters(**overrides), kernels=kernels)

    def sample(t, x, slots):
        r = ctrl.step(t, x, slots)
        return r.u, (r.step_time, r.model_time, r.update_time, r.solve_time, r.iterations, r.status)

    t, xs, rec = _fly_b1(duration, sample)
    return Trace(t, xs, *rec.T)


def fmu_closed_loop(duration: float, controller_fmu: Path) -> Trace:
    """B1 with the controller FMU driven by fmpy (:class:`FmuComponent`), the Python plant in the loop.

    Times the ``fmi2DoStep`` call alone, and separately the input/output exchange.
    """
    from orchestrator.master import OBSTACLE_INPUTS, FmuComponent

    comp = FmuComponent(controller_fmu, "b1_controller", b1.controller_parameters(), CONTROLLER_VARIABLES)
    names = list(STATE_NAMES) + list(OBSTACLE_INPUTS)
    out = comp.outputs
    i_u = [out.index(n) for n in INPUT_NAMES]
    i_st, i_qp = out.index("step_time"), out.index("qp_solve_time")
    i_it, i_status = out.index("qp_iterations"), out.index("status")

    def sample(t, x, slots):
        t0 = time.perf_counter()
        comp.set_inputs(names, np.concatenate([x, slots.ravel()]), t)
        t1 = time.perf_counter()
        comp.do_step(t, b1.PERIOD)
        t2 = time.perf_counter()
        y = comp.get_outputs(t + b1.PERIOD)
        t3 = time.perf_counter()
        return y[i_u], (t2 - t1, (t1 - t0) + (t3 - t2), y[i_st], y[i_qp], y[i_it], y[i_status])

    try:
        t, xs, rec = _fly_b1(duration, sample)
    finally:
        comp.close()
    tr = Trace(t, xs, step=rec[:, 0], solve=rec[:, 3], iterations=rec[:, 4])
    tr.status = rec[:, 5]
    tr.extra = {"exchange": rec[:, 1], "inner_step": rec[:, 2]}
    return tr


def replay(trace: Trace, n_samples: int, n_active: int = MAX_OBSTACLES, profile: bool = False, **overrides):
    """Feed the recorded states of a closed loop to a fresh controller (same states for every variant).

    Returns
    -------
    dict
        Per-sample arrays ``step``, ``model``, ``update``, ``solve``, ``iterations``, ``status``
        (and ``profile``, a :class:`pstats.Stats`, when asked).
    """
    ctrl = build_controller(b1.controller_parameters(**overrides))
    n = min(n_samples, len(trace.t) - 1)
    rec = np.empty((n, 6))
    prof = cProfile.Profile() if profile else None
    for k in range(n):
        t, x = float(trace.t[k]), trace.x[k]
        obs = b1.slots(t, x[0:3], n_active)
        if prof is not None:
            prof.enable()
        r = ctrl.step(t, x, obs)
        if prof is not None:
            prof.disable()
        rec[k] = (r.step_time, r.model_time, r.update_time, r.solve_time, r.iterations, r.status)
    out = dict(zip(("step", "model", "update", "solve", "iterations", "status"), rec.T))
    if prof is not None:
        out["profile"] = pstats.Stats(prof)
    return out


def breakdown(step, model, update, solve, iterations, status) -> dict:
    """Step-time statistics and their parts (ms), skipping the cold-start sample 0."""
    s = slice(1, None)
    other = np.asarray(step) - np.asarray(model) - np.asarray(update) - np.asarray(solve)
    ratio = np.asarray(step)[s] / np.maximum(np.asarray(solve)[s], 1e-9)
    return {
        "step_ms": stats(step[s], 1e3),
        "model_ms": stats(model[s], 1e3),
        "update_ms": stats(update[s], 1e3),
        "solve_ms": stats(solve[s], 1e3),
        "other_ms": stats(other[s], 1e3),
        "iterations": stats(iterations[s]),
        "step_over_solve": stats(ratio),
        "step_p50_over_solve_p50": float(np.median(step[s]) / max(np.median(solve[s]), 1e-12)),
        "failures": int(np.sum(~np.isin(np.asarray(status).astype(int), SOLVED))),
        "cold_start_ms": float(step[0] * 1e3),
    }


# --- the parts ----------------------------------------------------------------------------------


def _loops_summary(traces: list[Trace]) -> dict:
    """Step breakdown over the samples of several library closed loops (each without its cold start)."""
    cat = {k: np.concatenate([[0]] + [getattr(tr, k)[1:] for tr in traces]) for k in Trace.TIMED}
    res = breakdown(**cat)  # breakdown skips the leading 0, which stands in for the cold starts
    res["failures"] = int(sum(np.sum(~np.isin(tr.status.astype(int), SOLVED)) for tr in traces))
    res["runs"] = len(traces)
    res["quality"] = traces[0].quality()
    res["cold_start_ms"] = [float(tr.step[0] * 1e3) for tr in traces]
    return res


def part_library(cfg: Settings) -> tuple[dict, list[Trace]]:
    """Figure 1/2, library call: ``cfg.repeats`` closed loops of B1."""
    traces = [library_closed_loop(cfg.duration) for _ in range(cfg.repeats)]
    res = _loops_summary(traces)
    res["run_medians_ms"] = [float(np.median(tr.step[1:]) * 1e3) for tr in traces]
    res["samples_per_run"] = len(traces[0].step)
    return res, traces


def part_numpy(cfg: Settings) -> dict:
    """Figure 1, library call without the compiled kernels: what a machine without a C compiler runs."""
    return _loops_summary([library_closed_loop(cfg.duration, kernels=None) for _ in range(cfg.numpy_repeats)])


def part_fmu(cfg: Settings, dist: Path, backend: str = "python") -> dict:
    """Figure 1/2 through the FMU: ``cfg.fmu_repeats`` closed loops with fmpy calling ``fmi2DoStep``.

    ``backend``: the pythonfmu controller (``"python"``) or the native one (``"native"``).
    """
    from fmu_src.export import read_build_info
    from orchestrator.cli import ensure_fmus

    fmus = ensure_fmus(dist, quiet=True, backend=backend)
    traces = [fmu_closed_loop(cfg.duration, fmus["controller"]) for _ in range(cfg.fmu_repeats)]
    s = slice(1, None)
    do = np.concatenate([tr.step[s] for tr in traces])
    inner = np.concatenate([tr.extra["inner_step"][s] for tr in traces])
    solve = np.concatenate([tr.solve[s] for tr in traces])
    exch = np.concatenate([tr.extra["exchange"][s] for tr in traces])
    return {
        "runs": cfg.fmu_repeats,
        "doStep_ms": stats(do, 1e3),
        "inner_step_ms": stats(inner, 1e3),
        "solve_ms": stats(solve, 1e3),
        "wrapper_ms": stats(do - inner, 1e3),
        "exchange_ms": stats(exch, 1e3),
        "iterations": stats(np.concatenate([tr.iterations[s] for tr in traces])),
        "doStep_over_solve": stats(do / np.maximum(solve, 1e-9)),
        "doStep_p50_over_solve_p50": float(np.median(do) / max(np.median(solve), 1e-12)),
        "failures": int(sum(np.sum(~np.isin(tr.status.astype(int), SOLVED)) for tr in traces)),
        "run_medians_ms": [float(np.median(tr.step[s]) * 1e3) for tr in traces],
        "quality": traces[0].quality(),
        "fmu": str(fmus["controller"]),
        "kernels": (read_build_info(fmus["controller"]) or {}).get("kernels", {}),
        "_doStep": traces[0].step,
        "_solve": traces[0].solve,
    }


def part_scaling(cfg: Settings, trace: Trace) -> dict:
    """Figure 3: step time against N (look-ahead fixed) and against active slots, on the same states."""
    out: dict = {"horizon": [], "slots": [], "samples": min(cfg.scaling_samples, len(trace.t) - 1)}
    for N in cfg.horizons:
        r = replay(trace, cfg.scaling_samples, horizon_steps=N)
        out["horizon"].append({"N": N, **breakdown(**r)})
    for k in cfg.slot_counts:
        r = replay(trace, cfg.scaling_samples, n_active=k)
        out["slots"].append({"slots": k, **breakdown(**r)})
    Ns = [h["N"] for h in out["horizon"]]
    out["horizon_exponent"] = fit_exponent(Ns, [h["step_ms"]["p50"] for h in out["horizon"]])
    out["horizon_exponent_solve"] = fit_exponent(Ns, [h["solve_ms"]["p50"] for h in out["horizon"]])
    ks = [s["slots"] for s in out["slots"]]
    p50 = [s["step_ms"]["p50"] for s in out["slots"]]
    out["slots_exponent"] = fit_exponent(ks, p50)  # over the non-zero counts
    if len(ks) >= 2:
        slope, icpt = np.polyfit(ks, p50, 1)
        out["slots_linear_fit_ms"] = {"intercept": float(icpt), "per_slot": float(slope)}
    out["lookahead"] = "fixed at the default 24 s (the geometric grid is refined as N grows)"
    return out


def part_profile(cfg: Settings, trace: Trace, out_dir: Path) -> dict:
    """cProfile of the controller step on the recorded B1 states: top functions by cumulative and own time."""
    r = replay(trace, cfg.profile_samples, profile=True)
    st = r["profile"]
    buf = io.StringIO()
    st.stream = buf
    buf.write(f"cProfile of MpcController.step on {len(r['step'])} recorded B1 samples (N = 30, 8 slots)\n\n")
    buf.write("=== top 30 by cumulative time ===\n")
    st.sort_stats("cumulative").print_stats(30)
    buf.write("\n=== top 30 by total (own) time ===\n")
    st.sort_stats("tottime").print_stats(30)
    path = out_dir / "profile_controller_step.txt"
    path.write_text(buf.getvalue())
    total = sum(v[2] for v in st.stats.values())
    rows = sorted(st.stats.items(), key=lambda kv: kv[1][2], reverse=True)[:12]
    top = [
        {"function": f"{Path(fn).name}:{line}({name})", "tottime_percent": 100.0 * v[2] / total, "calls": v[1]}
        for (fn, line, name), v in rows
    ]
    cum_rows = sorted(st.stats.items(), key=lambda kv: kv[1][3], reverse=True)[:15]
    cum = [{"function": f"{Path(fn).name}:{line}({name})", "cumtime_s": v[3]} for (fn, line, name), v in cum_rows]
    return {"file": path.name, "samples": len(r["step"]), "top_tottime": top, "top_cumtime": cum}


def part_rtf(cfg: Settings, dist: Path, backend: str = "python") -> dict:
    """Figure 4: real-time factor of the shipped scenarios through the fmpy master with both FMUs of ``backend``."""
    from orchestrator.cli import ensure_fmus
    from orchestrator.master import run
    from orchestrator.metrics import run_metrics
    from orchestrator.scenario import load_scenario

    fmus = ensure_fmus(dist, quiet=True, backend=backend)
    out = []
    for name in cfg.rtf_scenarios:
        rtf, steps, fails, min_sep = [], [], [], []
        scn = None
        for _ in range(cfg.rtf_repeats):
            scn = load_scenario(name)
            if cfg.rtf_stop_time is not None:
                scn.simulation.stop_time = cfg.rtf_stop_time
            res = run(scn, fmus["controller"], fmus["plant"], progress=False)
            m = run_metrics(res)
            rtf.append(res.real_time_factor)
            steps.append(np.concatenate([ac.signal("step_time")[2:] for ac in res.aircraft]))
            fails.append(sum(a["solver_failures"] for a in m["aircraft"].values()))
            min_sep.append(min((p["min_separation"] for p in m["pairs"]), default=float("nan")))
        out.append(
            {
                "scenario": name,
                "uavs": len(scn.aircraft),
                "simulated_s": scn.simulation.stop_time,
                "rtf": stats(rtf),
                "rtf_runs": rtf,
                "step_ms": stats(np.concatenate(steps), 1e3),
                "solver_failures": int(max(fails)),
                "min_separation": float(np.min(min_sep)) if name != "default" else None,
            }
        )
    return {"runs": cfg.rtf_repeats, "backend": backend, "scenarios": out}


# --- the peer -----------------------------------------------------------------------------------


def _peer_options(cfg: Settings, **over):
    from peer_ipopt import PeerOptions

    kw = {"compile": cfg.peer_compile, "cflags": cfg.peer_cflags}
    kw.update(over)
    return PeerOptions(**kw)


def peer_replay(trace: Trace, n: int, options, ours: dict | None = None, budget: float = np.inf) -> dict:
    """The peer on the recorded states of our closed loop (same states, same order).

    Stops early, after at least 3 samples, once ``budget`` seconds of solving are spent.
    """
    from peer_ipopt import IpoptPeer

    peer = IpoptPeer(b1.controller_parameters(), options)
    n = min(n, len(trace.t) - 1)
    rec = np.empty((n, 5))
    statuses = []
    t0 = time.perf_counter()
    for k in range(n):
        t, x = float(trace.t[k]), trace.x[k]
        r = peer.step(t, x, b1.slots(t, x[0:3]))
        rec[k] = (r.step_time, r.solve_time, r.call_time, r.iterations, r.success)
        statuses.append(r.return_status)
        if k >= 2 and time.perf_counter() - t0 > budget:
            n = k + 1
            rec = rec[:n]
            break
    s = slice(1, None)
    res = {
        "samples": n,
        "build_s": peer.build_time,
        "compile_s": peer.compile_time,
        "compiled_from_cache": peer.compiled_from_cache,
        "step_ms": stats(rec[s, 0], 1e3),
        "ipopt_ms": stats(rec[s, 1], 1e3),
        "iterations": stats(rec[s, 3]),
        "failures": int(n - rec[:, 4].sum()),
        "statuses": {st: statuses.count(st) for st in sorted(set(statuses))},
        "cold_start_ms": float(rec[0, 0] * 1e3),
        "_step": rec[:, 0],
        "_ipopt": rec[:, 1],
    }
    if ours is not None:
        m = min(n, len(ours["step"]))
        ratio = rec[1:m, 0] / ours["step"][1:m]
        ratio_solver = rec[1:m, 1] / np.maximum(ours["solve"][1:m], 1e-9)
        res["pair_ratio_step"] = stats(ratio)
        res["pair_ratio_solver"] = stats(ratio_solver)
        res["ratio_of_medians"] = float(np.median(rec[1:m, 0]) / np.median(ours["step"][1:m]))
    return res


def peer_closed_loop(duration: float, options) -> tuple[dict, Trace]:
    """The peer flying B1 in closed loop with the Python plant."""
    from peer_ipopt import IpoptPeer

    peer = IpoptPeer(b1.controller_parameters(), options)

    def sample(t, x, slots):
        r = peer.step(t, x, slots)
        return r.u, (r.step_time, r.solve_time, r.iterations, r.success)

    t, xs, rec = _fly_b1(duration, sample)
    tr = Trace(t, xs, step=rec[:, 0], solve=rec[:, 1], iterations=rec[:, 2])
    s = slice(1, None)
    return {
        "step_ms": stats(rec[s, 0], 1e3),
        "ipopt_ms": stats(rec[s, 1], 1e3),
        "iterations": stats(rec[s, 2]),
        "failures": int(len(rec) - rec[:, 3].sum()),
        "quality": tr.quality(),
    }, tr


def native_pair_ratios(peer_replay_result: dict, native: dict) -> dict:
    """The peer against the native FMU, pair by pair on B1's samples.

    The native closed loop flies the Python one's states within 1e-8 m (``tests/test_native_controller.py``),
    so sample k of both is the same state: peer step / native ``fmi2DoStep`` and IPOPT / OSQP per sample.
    """
    m = min(len(peer_replay_result["_step"]), len(native["_doStep"]))
    step = peer_replay_result["_step"][1:m] / native["_doStep"][1:m]
    solver = peer_replay_result["_ipopt"][1:m] / np.maximum(native["_solve"][1:m], 1e-9)
    return {"pairs": int(m - 1), "step": stats(step), "solver": stats(solver)}


def part_peer(cfg: Settings, trace: Trace, ours_replay: dict) -> dict:
    """Figure 5: the IPOPT peer per solve, pair by pair, and in closed loop."""
    from peer_ipopt import check_dynamics

    opts = _peer_options(cfg)
    res = {"options": asdict(opts), "model_check_max_rel_error": check_dynamics()}
    res["replay"] = peer_replay(trace, cfg.peer_samples, opts, ours_replay)
    cl, _ = peer_closed_loop(cfg.peer_closed_loop, opts)
    res["closed_loop"] = cl
    return res


#: The tuning sweep: each entry changes the baseline (the kept setting) in one respect.
TUNING = (
    ("kept: flat SX graph, C codegen -O1, MUMPS, exact Hessian, shifted primal-dual warm start, "
     "mu_init 1e-5, tol 1e-4, no NLP scaling", {}),
    ("linear solver SPRAL", {"linear_solver": "spral"}),
    ("no warm start (IPOPT's default init., adaptive mu)", {"warm_start": False, "mu_init": 0.1}),
    ("warm start, mu_init 1e-1", {"mu_init": 1e-1}),
    ("warm start, mu_init 1e-3", {"mu_init": 1e-3}),
    ("tol 1e-6", {"tol": 1e-6}),
    ("tol 1e-8 (IPOPT's default)", {"tol": 1e-8}),
    ("IPOPT's gradient-based NLP scaling", {"scaling": "gradient-based"}),
    ("MX graph mapping one stage function, C codegen -O2", {"graph": "map", "cflags": ("-O2",)}),
    ("CasADi VM, no compile (reference for the rows below)", {"compile": "none"}),
    ("VM: MX graph mapping one stage function", {"compile": "none", "graph": "map"}),
    ("VM: manual state scaling (nominal magnitudes)", {"compile": "none", "scaling": "manual"}),
    ("VM: 2 RK4 sub-steps per interval", {"compile": "none", "rk4_substeps": 2}),
    ("VM: limited-memory Hessian (L-BFGS)", {"compile": "none", "hessian_approximation": "limited-memory"}),
)  # fmt: skip


def part_tune(cfg: Settings, trace: Trace) -> list[dict]:
    """The peer's tuning sweep on recorded states ``tune_samples[0] .. tune_samples[1]``."""
    a, b = cfg.tune_samples
    sub = Trace(trace.t[a : b + 1], trace.x[a : b + 1])
    rows = []
    for label, over in TUNING:
        if cfg.peer_compile == "none" and over.get("compile", "codegen") != "none":
            over = {**over, "compile": "none"}
        print(f"  tuning: {label} ...", file=sys.stderr)
        r = peer_replay(sub, b - a, _peer_options(cfg, **over), budget=cfg.tune_budget)
        rows.append(
            {
                "setting": label,
                "samples": r["samples"],
                "changes": {k: list(v) if isinstance(v, tuple) else v for k, v in over.items()},
                "step_ms": r["step_ms"],
                "iterations": r["iterations"],
                "failures": r["failures"],
                "compile_s": r["compile_s"],
            }
        )
    return rows


def part_dompc(cfg: Settings, trace: Trace, ours: dict) -> dict:
    """do-mpc on the same recorded states, if it is installed (see :mod:`peer_dompc`)."""
    import warnings

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            import peer_dompc
    except ImportError as exc:
        return {"skipped": f"do-mpc not available: {exc}"}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = peer_dompc.replay(trace.t, trace.x, cfg.dompc_samples)
    m = min(r["samples"], len(ours["step"]))
    r["pair_ratio_step"] = stats(r["_step"][1:m] / ours["step"][1:m])
    return r


# --- report -------------------------------------------------------------------------------------


def _ok(value: float, target: float, below: bool = True) -> str:
    if value is None or not np.isfinite(value):
        return "-"
    return "yes" if (value <= target if below else value >= target) else "**no**"


def tables(R: dict) -> str:
    """The markdown tables of a result dict."""
    L: list[str] = []
    env = R["environment"]
    pk = env["packages"]
    L.append(
        f"Machine: {env['cpu']}, {env['cores']} cores, {env['memory']}, {env['os']}; Python {env['python']}; "
        + ", ".join(f"{k} {v}" for k, v in pk.items() if v)
        + (f"; project {env['git_revision']}" if env.get("git_revision") else "")
        + f"; load average at start / end {env.get('load_average')} / {env.get('load_average_end')}"
    )
    L.append("")
    lib, fmu = R.get("library"), R.get("fmu")
    if lib:
        L.append(
            f"### 1-2. Controller step on B1 ({lib['runs']} closed loops x {lib['samples_per_run']} samples, "
            "cold-start sample excluded), ms"
        )
        L.append("")
        L.append("| path | step p50 | step p99 | SDC + ZOH p50 | QP updates p50 | OSQP solve p50 (p99) | other p50 "
                 "| OSQP iter p50 (p99) | step / OSQP (p50 of ratio) | failures |")  # fmt: skip
        L.append("|---|---|---|---|---|---|---|---|---|---|")
        L.append(
            f"| library call | {lib['step_ms']['p50']:.2f} | {lib['step_ms']['p99']:.2f} "
            f"| {lib['model_ms']['p50']:.2f} | {lib['update_ms']['p50']:.2f} "
            f"| {lib['solve_ms']['p50']:.2f} ({lib['solve_ms']['p99']:.2f}) "
            f"| {lib['other_ms']['p50']:.2f} | {lib['iterations']['p50']:.0f} ({lib['iterations']['p99']:.0f}) "
            f"| {lib['step_p50_over_solve_p50']:.2f} ({lib['step_over_solve']['p50']:.2f}) | {lib['failures']} |"
        )
        npy = R.get("library_numpy")
        if npy:
            L.append(
                f"| library call, numpy only | {npy['step_ms']['p50']:.2f} | {npy['step_ms']['p99']:.2f} "
                f"| {npy['model_ms']['p50']:.2f} | {npy['update_ms']['p50']:.2f} "
                f"| {npy['solve_ms']['p50']:.2f} ({npy['solve_ms']['p99']:.2f}) "
                f"| {npy['other_ms']['p50']:.2f} | {npy['iterations']['p50']:.0f} ({npy['iterations']['p99']:.0f}) "
                f"| {npy['step_p50_over_solve_p50']:.2f} ({npy['step_over_solve']['p50']:.2f}) | {npy['failures']} |"
            )
        if fmu:
            L.append(
                f"| FMU fmi2DoStep (fmpy) | {fmu['doStep_ms']['p50']:.2f} | {fmu['doStep_ms']['p99']:.2f} | - | - "
                f"| {fmu['solve_ms']['p50']:.2f} ({fmu['solve_ms']['p99']:.2f}) "
                f"| {fmu['wrapper_ms']['p50']:.2f} (FMU wrapper) | {fmu['iterations']['p50']:.0f} "
                f"({fmu['iterations']['p99']:.0f}) | {fmu['doStep_p50_over_solve_p50']:.2f} "
                f"({fmu['doStep_over_solve']['p50']:.2f}) | {fmu['failures']} |"
            )
        nat = R.get("native")
        if nat:
            L.append(
                f"| native FMU fmi2DoStep (fmpy; C, no Python) | {nat['doStep_ms']['p50']:.2f} "
                f"| {nat['doStep_ms']['p99']:.2f} | - | - "
                f"| {nat['solve_ms']['p50']:.2f} ({nat['solve_ms']['p99']:.2f}) "
                f"| {nat['wrapper_ms']['p50']:.2f} (fmpy call) | {nat['iterations']['p50']:.0f} "
                f"({nat['iterations']['p99']:.0f}) | {nat['doStep_p50_over_solve_p50']:.2f} "
                f"({nat['doStep_over_solve']['p50']:.2f}) | {nat['failures']} |"
            )
        L.append("")
        note = (
            f"Per-run medians of the library step: {', '.join(f'{v:.2f}' for v in lib['run_medians_ms'])} ms; "
            f"cold start (sample 0): {', '.join(f'{v:.1f}' for v in lib['cold_start_ms'])} ms. "
            f"Library arithmetic: {env.get('kernels', '?')}."
        )
        if npy:
            note += (
                f" The numpy-only row ({npy['runs']} closed loops) is what a machine without a C compiler runs; "
                f"its closed loop is the same (min separation {npy['quality']['min_separation']:.1f} m against "
                f"{lib['quality']['min_separation']:.1f} m)."
            )
        if fmu:
            note += (
                f" FMU: the controller inside doStep takes {fmu['inner_step_ms']['p50']:.2f} ms "
                f"(p99 {fmu['inner_step_ms']['p99']:.2f}); setting the 84 inputs and reading the outputs "
                f"through fmpy adds {fmu['exchange_ms']['p50']:.2f} ms per sample outside doStep. "
                f"FMU arithmetic: kernels {fmu.get('kernels', {}).get('status', '?')} (build_info.json)."
            )
        if nat:
            note += (
                f" Native FMU ({nat['runs']} closed loops, `dist/native`): the sample inside doStep takes "
                f"{nat['inner_step_ms']['p50']:.2f} ms (p99 {nat['inner_step_ms']['p99']:.2f}), its own clock; "
                f"per-run medians of doStep {', '.join(f'{v:.2f}' for v in nat['run_medians_ms'])} ms; min separation "
                f"{nat['quality']['min_separation']:.1f} m."
            )
        L.append(note)
        L.append("")
    sc = R.get("scaling")
    if sc:
        L.append(f"### 3. Scaling on the same {sc['samples']} recorded B1 states (look-ahead {sc['lookahead']}), ms")
        L.append("")
        L.append("| N | step p50 | step p99 | SDC + ZOH p50 | QP updates p50 | OSQP p50 | OSQP iter p50 |")
        L.append("|---|---|---|---|---|---|---|")
        for h in sc["horizon"]:
            L.append(
                f"| {h['N']} | {h['step_ms']['p50']:.2f} | {h['step_ms']['p99']:.2f} | {h['model_ms']['p50']:.2f} "
                f"| {h['update_ms']['p50']:.2f} | {h['solve_ms']['p50']:.2f} | {h['iterations']['p50']:.0f} |"
            )
        L.append("")
        L.append(
            f"Growth in N: step ~ N^{sc['horizon_exponent']:.2f} (OSQP solve ~ N^{sc['horizon_exponent_solve']:.2f}),"
            " least-squares fit of log p50 on log N."
        )
        L.append("")
        L.append("| active slots | step p50 | step p99 | OSQP p50 | OSQP iter p50 |")
        L.append("|---|---|---|---|---|")
        for s in sc["slots"]:
            L.append(
                f"| {s['slots']} | {s['step_ms']['p50']:.2f} | {s['step_ms']['p99']:.2f} | {s['solve_ms']['p50']:.2f} "
                f"| {s['iterations']['p50']:.0f} |"
            )
        L.append("")
        lf = sc.get("slots_linear_fit_ms", {})
        L.append(
            f"Growth in slots: step ~ k^{sc['slots_exponent']:.2f} over k > 0; linear fit "
            f"{lf.get('intercept', float('nan')):.2f} ms + {lf.get('per_slot', float('nan')):.3f} ms per slot "
            "(the QP always carries the 8 keep-out rows per node; inactive slots have no lower bound)."
        )
        L.append("")
    rtf, nrtf = R.get("rtf"), R.get("native_rtf")
    if rtf or nrtf:
        runs = (rtf or nrtf)["runs"]
        L.append(f"### 4. Closed-loop real-time factor through the fmpy master, both FMUs ({runs} runs each)")
        L.append("")
        L.append("| build | scenario | UAVs | simulated [s] | RTF p50 | RTF worst run | RTF x UAVs | step p50 [ms] "
                 "| step p99 [ms] | solver failures |")  # fmt: skip
        L.append("|---|---|---|---|---|---|---|---|---|---|")
        for part_ in (rtf, nrtf):
            for s in (part_ or {}).get("scenarios", []):
                L.append(
                    f"| {part_.get('backend', 'python')} | {s['scenario']} | {s['uavs']} | {s['simulated_s']:.0f} "
                    f"| {s['rtf']['p50']:.1f} | {s['rtf']['min']:.1f} | {s['rtf']['p50'] * s['uavs']:.1f} "
                    f"| {s['step_ms']['p50']:.2f} | {s['step_ms']['p99']:.2f} | {s['solver_failures']} |"
                )
        L.append("")
    peer = R.get("peer")
    if peer and "skipped" not in peer:
        rp, cl = peer["replay"], peer["closed_loop"]
        L.append(f"### 5. Peer: CasADi + IPOPT NMPC, same OCP ({rp['samples']} recorded B1 states, then closed loop)")
        L.append("")
        L.append(
            "| solver | per solve p50 [ms] | p90 | max | solver's own p50 [ms] | iterations p50 (max) | failures |"
        )
        L.append("|---|---|---|---|---|---|---|")
        if lib:
            ours = R["scaling_ref"]
            L.append(
                f"| ours (SDC-MPC + OSQP), same states | {ours['step_ms']['p50']:.2f} | {ours['step_ms']['p90']:.2f} "
                f"| {ours['step_ms']['max']:.2f} | {ours['solve_ms']['p50']:.2f} (OSQP) "
                f"| {ours['iterations']['p50']:.0f} ({ours['iterations']['max']:.0f}) | {ours['failures']} |"
            )
        L.append(
            f"| peer (IPOPT NMPC), same states | {rp['step_ms']['p50']:.1f} | {rp['step_ms']['p90']:.1f} "
            f"| {rp['step_ms']['max']:.1f} | {rp['ipopt_ms']['p50']:.1f} (IPOPT) | {rp['iterations']['p50']:.0f} "
            f"({rp['iterations']['max']:.0f}) | {rp['failures']} |"
        )
        L.append("")
        if "pair_ratio_step" in rp:
            pr = rp["pair_ratio_step"]
            L.append(
                f"Peer / ours per solve, pair by pair on the same states: p50 {pr['p50']:.1f}x, p90 {pr['p90']:.1f}x, "
                f"min {pr['min']:.1f}x (whole sample against whole sample); solver against solver (IPOPT / OSQP) "
                f"p50 {rp['pair_ratio_solver']['p50']:.1f}x. Ratio of the medians: {rp['ratio_of_medians']:.1f}x."
            )
            L.append("")
        npr = peer.get("native_pairs")
        if npr:
            L.append(
                f"Peer / native FMU, pair by pair over {npr['pairs']} B1 samples (the same states within 1e-8 m): "
                f"peer step / native doStep p50 {npr['step']['p50']:.1f}x, p90 {npr['step']['p90']:.1f}x, "
                f"min {npr['step']['min']:.1f}x; IPOPT / OSQP p50 {npr['solver']['p50']:.1f}x."
            )
            L.append("")
        L.append("| closed loop on B1 | min separation [m] | mean speed [m/s] | extra path [m] | max lateral dev. [m] "
                 "| step p50 [ms] | failures |")  # fmt: skip
        L.append("|---|---|---|---|---|---|---|")
        if lib:
            q = lib["quality"]
            L.append(
                f"| ours | {q['min_separation']:.1f} | {q['mean_speed']:.2f} | {q['extra_path']:.1f} "
                f"| {q['max_lateral_deviation']:.0f} | {lib['step_ms']['p50']:.2f} "
                f"| {lib['failures']} in {lib['runs']} runs |"
            )
        q = cl["quality"]
        L.append(
            f"| peer | {q['min_separation']:.1f} | {q['mean_speed']:.2f} | {q['extra_path']:.1f} "
            f"| {q['max_lateral_deviation']:.0f} | {cl['step_ms']['p50']:.1f} | {cl['failures']} |"
        )
        if R.get("no_avoid"):
            q = R["no_avoid"]
            L.append(
                f"| ours, avoidance off (the conflict is real) | {q['min_separation']:.1f} | {q['mean_speed']:.2f} "
                f"| {q['extra_path']:.1f} | {q['max_lateral_deviation']:.0f} | - | - |"
            )
        L.append("")
        L.append(f"Safety distance {b1.SAFETY_DISTANCE:.0f} m; keep-out radius in both problems = object radius + "
                 "safety distance + margin. Extra path = length flown - progress along the mission leg.")  # fmt: skip
        L.append("")
    elif peer:
        L.append(f"### 5. Peer: skipped ({peer['skipped']})")
        L.append("")
    dm = R.get("dompc")
    if dm:
        if "skipped" in dm:
            L.append(f"do-mpc: {dm['skipped']}")
        else:
            L.append(
                f"do-mpc front end (same model, grid via a tvp step length, per-constraint linear slacks; "
                f"CasADi VM, do-mpc's C compile is impractical, see docs): first {dm['samples']} recorded states, "
                f"per solve p50 {dm['step_ms']['p50']:.1f} ms, p90 {dm['step_ms']['p90']:.1f}, max "
                f"{dm['step_ms']['max']:.1f} (IPOPT's own p50 {dm['ipopt_ms']['p50']:.1f}), iterations p50 "
                f"{dm['iterations_p50']:.0f}, failures {dm['failures']}; peer / ours pair by pair p50 "
                f"{dm['pair_ratio_step']['p50']:.0f}x."
            )
        L.append("")
    tune = R.get("tuning")
    if tune:
        a, b = R["settings"]["tune_samples"]
        L.append(
            f"### Peer tuning sweep (recorded B1 states {a}..{b}, t = {a * b1.PERIOD:.0f}..{b * b1.PERIOD:.0f} s; "
            "one change at a time from the kept setting; at most "
            f"{R['settings']['tune_budget']:.0f} s of solving each)"
        )
        L.append("")
        L.append(
            "| setting | samples | per solve p50 [ms] | p90 | max | iterations p50 (max) | failures | compile [s] |"
        )
        L.append("|---|---|---|---|---|---|---|---|")
        for r in tune:
            L.append(
                f"| {r['setting']} | {r['samples']} | {r['step_ms']['p50']:.1f} | {r['step_ms']['p90']:.1f} "
                f"| {r['step_ms']['max']:.1f} "
                f"| {r['iterations']['p50']:.0f} ({r['iterations']['max']:.0f}) | {r['failures']} "
                f"| {r['compile_s']:.0f} |"
            )
        L.append("")
    # Targets.
    rows = []
    if lib:
        rows.append(("controller step p50 (library) <= 2 ms", lib["step_ms"]["p50"], TARGETS["step_p50_ms"], True))
        rows.append(("controller step p99 (library) <= 6 ms", lib["step_ms"]["p99"], TARGETS["step_p99_ms"], True))
        rows.append(("step / OSQP solve (ratio of p50) <= 2", lib["step_p50_over_solve_p50"],
                     TARGETS["step_over_solve"], True))  # fmt: skip
    if fmu:
        rows.append(("FMU doStep p50 <= 2 ms", fmu["doStep_ms"]["p50"], TARGETS["step_p50_ms"], True))
        rows.append(("FMU doStep p99 <= 6 ms", fmu["doStep_ms"]["p99"], TARGETS["step_p99_ms"], True))
    if peer and "skipped" not in peer and "pair_ratio_step" in peer["replay"]:
        rows.append(("peer / ours per solve (p50 of pairs) >= 20", peer["replay"]["pair_ratio_step"]["p50"],
                     TARGETS["peer_speedup"], False))  # fmt: skip
    if rtf:
        one = [s for s in rtf["scenarios"] if s["uavs"] == 1]
        if one:
            rows.append(("RTF, 1 UAV (default) >= 20", one[0]["rtf"]["p50"], TARGETS["rtf_1uav"], False))
    nat = R.get("native")
    if nat:
        p50 = nat["doStep_ms"]["p50"]
        rows.append(("native FMU doStep p50 <= 1 ms", p50, TARGETS["native_step_p50_ms"], True))
        rows.append(("native FMU doStep p99 <= 2 ms", nat["doStep_ms"]["p99"], TARGETS["native_step_p99_ms"], True))
        rows.append((f"acados' {ACADOS_SOLVE_MS} ms (measured outside) / native doStep p50 >= 3",
                     ACADOS_SOLVE_MS / p50, TARGETS["native_over_acados"], False))  # fmt: skip
    if peer and "skipped" not in peer and peer.get("native_pairs"):
        rows.append(("peer / native per solve (p50 of pairs) >= 20", peer["native_pairs"]["step"]["p50"],
                     TARGETS["peer_speedup"], False))  # fmt: skip
    if nrtf:
        one = [s for s in nrtf["scenarios"] if s["uavs"] == 1]
        if one:
            rows.append(("RTF, 1 UAV (default), native >= 60", one[0]["rtf"]["p50"], TARGETS["native_rtf_1uav"],
                         False))  # fmt: skip
    if sc:
        rows.append(("growth exponent in N <= 1", sc["horizon_exponent"], TARGETS["growth_exponent"], True))
        rows.append(("growth exponent in slots <= 1", sc["slots_exponent"], TARGETS["growth_exponent"], True))
    if rows:
        L.append("### Targets")
        L.append("")
        L.append("| target | measured | met |")
        L.append("|---|---|---|")
        for label, v, tgt, below in rows:
            L.append(f"| {label} | {v:.2f} | {_ok(v, tgt, below)} |")
        L.append("")
    prof = R.get("profile")
    if prof:
        L.append(f"### Where the step's time goes (cProfile, {prof['samples']} samples; {prof['file']})")
        L.append("")
        L.append("| function | own time [%] | calls |")
        L.append("|---|---|---|")
        for r in prof["top_tottime"][:10]:
            L.append(f"| `{r['function']}` | {r['tottime_percent']:.1f} | {r['calls']} |")
        L.append("")
    return "\n".join(L)


def plot(R: dict, traces: list[Trace] | None, peer_step: np.ndarray | None, ours_step, path: Path) -> Path:
    """One PNG with a panel per figure."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(2, 3, figsize=(16, 9))
    ax = axs[0, 0]
    lib, fmu = R.get("library"), R.get("fmu")
    if lib:
        parts = ["model_ms", "update_ms", "solve_ms", "other_ms"]
        labels = ["SDC + ZOH", "QP updates", "OSQP solve", "other"]
        bottom = 0.0
        for p_, lab in zip(parts, labels):
            ax.bar(["library"], [lib[p_]["p50"]], bottom=bottom, label=lab)
            bottom += lib[p_]["p50"]
        if fmu:
            ax.bar(["FMU doStep"], [fmu["inner_step_ms"]["p50"]], color="tab:gray", label="controller inside doStep")
            ax.bar(["FMU doStep"], [fmu["wrapper_ms"]["p50"]], bottom=[fmu["inner_step_ms"]["p50"]],
                   color="tab:brown", label="FMU wrapper")  # fmt: skip
        ax.axhline(TARGETS["step_p50_ms"], ls="--", color="k", lw=0.8, label="target p50")
        top = max(bottom, fmu["doStep_ms"]["p50"] if fmu else 0.0)
        ax.set_ylim(0, 1.8 * top)
        ax.set_ylabel("median per sample [ms]")
        ax.set_title("1. step time breakdown (B1)")
        ax.legend(fontsize=7, ncol=2, loc="upper center")
    ax = axs[0, 1]
    if traces:
        tr = traces[0]
        ax.plot(tr.t[1:-1], tr.step[1:] * 1e3, lw=0.7, label="step")
        ax.plot(tr.t[1:-1], tr.solve[1:] * 1e3, lw=0.7, label="OSQP solve")
        ax.plot(tr.t[1:-1], tr.step[1:] / np.maximum(tr.solve[1:], 1e-9), lw=0.7, label="ratio step / solve")
        ax.set_xlabel("t [s]")
        ax.set_title("2. step, solve [ms] and their ratio over B1")
        ax.legend(fontsize=7)
        ax.set_yscale("log")
    ax = axs[0, 2]
    sc = R.get("scaling")
    if sc:
        Ns = [h["N"] for h in sc["horizon"]]
        ax.loglog(Ns, [h["step_ms"]["p50"] for h in sc["horizon"]], "o-", label="step p50")
        ax.loglog(Ns, [h["solve_ms"]["p50"] for h in sc["horizon"]], "s-", label="OSQP p50")
        ax.loglog(Ns, [sc["horizon"][0]["step_ms"]["p50"] * n / Ns[0] for n in Ns], "k:", label="linear")
        ax.set_xlabel("horizon N (look-ahead fixed 24 s)")
        ax.set_ylabel("ms")
        ax.set_title(f"3a. step ~ N^{sc['horizon_exponent']:.2f}")
        ax.legend(fontsize=7)
        ax = axs[1, 0]
        ks = [s["slots"] for s in sc["slots"]]
        ax.plot(ks, [s["step_ms"]["p50"] for s in sc["slots"]], "o-", label="step p50")
        ax.plot(ks, [s["step_ms"]["p99"] for s in sc["slots"]], "^--", label="step p99")
        ax.plot(ks, [s["solve_ms"]["p50"] for s in sc["slots"]], "s-", label="OSQP p50")
        ax.set_xlabel("active obstacle slots")
        ax.set_ylabel("ms")
        ax.set_title(f"3b. step ~ k^{sc['slots_exponent']:.2f} (k > 0)")
        ax.legend(fontsize=7)
    ax = axs[1, 1]
    rtf = R.get("rtf")
    if rtf:
        names = [f"{s['scenario']}\n({s['uavs']} UAV)" for s in rtf["scenarios"]]
        ax.bar(names, [s["rtf"]["p50"] for s in rtf["scenarios"]])
        ax.axhline(TARGETS["rtf_1uav"], ls="--", color="k", lw=0.8, label="target (1 UAV)")
        ax.set_ylabel("real-time factor (median of runs)")
        ax.set_title("4. closed loop through the fmpy master")
        ax.legend(fontsize=7)
    ax = axs[1, 2]
    if peer_step is not None and ours_step is not None:
        m = min(len(peer_step), len(ours_step))
        t = np.arange(1, m) * b1.PERIOD
        ax.semilogy(t, peer_step[1:m] * 1e3, lw=0.7, label="peer IPOPT NMPC")
        ax.semilogy(t, ours_step[1:m] * 1e3, lw=0.7, label="ours SDC-MPC")
        ax.set_xlabel("t [s] (same recorded states)")
        ax.set_ylabel("per solve [ms]")
        ax.set_title("5. peer vs ours, pair by pair")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _clean(obj):
    """JSON-ready copy: arrays to lists, private keys (``_...``) dropped, NaN to None."""
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items() if not str(k).startswith("_")}
    if isinstance(obj, list | tuple):
        return [_clean(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _clean(obj.tolist())
    if isinstance(obj, float | np.floating):
        return float(obj) if np.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


# --- main ---------------------------------------------------------------------------------------


def make_parser() -> argparse.ArgumentParser:
    """Command-line options."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("results/benchmarks"), help="output folder")
    ap.add_argument("--dist", type=Path, default=Path(tempfile.gettempdir()) / "uavmpc-bench-dist",
                    help="where the FMUs are built (rebuilt only when stale)")  # fmt: skip
    ap.add_argument("--quick", action="store_true", help="tiny run: a few samples of everything, no C compile")
    ap.add_argument("--repeats", type=int, help="library closed loops of B1 (default 5)")
    ap.add_argument("--duration", type=float, help=f"B1 closed-loop duration, s (default {b1.DURATION:g})")
    ap.add_argument("--no-fmu", action="store_true", help="skip the FMU doStep timing")
    ap.add_argument("--no-native", action="store_true", help="skip the native FMU rows (doStep, RTF, peer ratio)")
    ap.add_argument("--no-rtf", action="store_true", help="skip the real-time factors")
    ap.add_argument("--no-scaling", action="store_true", help="skip the scaling in N and slots")
    ap.add_argument("--no-peer", action="store_true", help="skip the IPOPT peer")
    ap.add_argument("--peer-compile", choices=("none", "codegen", "jit"), help="how the peer's NLP is evaluated")
    ap.add_argument("--tune-peer", action="store_true", help="also run the peer's tuning sweep")
    ap.add_argument("--no-dompc", action="store_true", help="skip the do-mpc front end (peer_dompc.py)")
    return ap


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; returns the exit code."""
    args = make_parser().parse_args(argv)
    cfg = Settings.quick() if args.quick else Settings()
    if args.repeats is not None:
        cfg.repeats = max(1, args.repeats)
    if args.duration is not None:
        cfg.duration = cfg.peer_closed_loop = args.duration
    if args.peer_compile:
        cfg.peer_compile = args.peer_compile
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    t_all = time.perf_counter()
    R: dict = {"environment": environment(), "settings": asdict(cfg), "b1": b1.scenario_dict(cfg.duration)}
    env = R["environment"]
    print(f"machine: {env['cpu']}, {env['cores']} cores, {env['memory']}, {env['os']}, Python {env['python']}")
    print(f"load average at start (1, 5, 15 min): {env['load_average']}")
    if env["load_average"] and env["load_average"][0] > 0.5:
        print("warning: the machine is busy; the timings include the contention", file=sys.stderr)
    print("packages: " + ", ".join(f"{k} {v}" for k, v in env["packages"].items()))
    timings = {}

    def part(name: str, fn, *a):
        print(f"[{time.perf_counter() - t_all:6.1f} s] {name} ...", file=sys.stderr)
        t0 = time.perf_counter()
        r = fn(*a)
        timings[name] = time.perf_counter() - t0
        return r

    R["library"], traces = part("library closed loops", part_library, cfg)
    R["library_numpy"] = part("library closed loops, numpy only", part_numpy, cfg)
    R["no_avoid"] = part("closed loop without avoidance", lambda: library_closed_loop(
        cfg.duration, avoidance_enabled=0).quality())  # fmt: skip
    if not args.no_fmu:
        R["fmu"] = part("FMU doStep closed loops", part_fmu, cfg, args.dist)
    native = not args.no_native and find_c_compiler() is not None
    if native:
        R["native"] = part("native FMU doStep closed loops", part_fmu, cfg, args.dist, "native")
    ref = part("replay of the recorded states (N = 30, 8 slots)", replay, traces[0], cfg.peer_samples)
    R["scaling_ref"] = breakdown(**ref)
    if not args.no_scaling:
        R["scaling"] = part("scaling in N and slots", part_scaling, cfg, traces[0])
    R["profile"] = part("cProfile", part_profile, cfg, traces[0], out)
    if not args.no_rtf:
        R["rtf"] = part("real-time factors", part_rtf, cfg, args.dist)
        if native:
            R["native_rtf"] = part("real-time factors, native FMUs", part_rtf, cfg, args.dist, "native")
    peer_step = None
    if not args.no_peer:
        try:
            import casadi  # noqa: F401
        except ImportError:
            R["peer"] = {"skipped": "casadi is not installed (pip install '.[bench]')"}
        else:
            R["peer"] = part("IPOPT peer", part_peer, cfg, traces[0], ref)
            peer_step = R["peer"]["replay"]["_step"]
            if R.get("native"):
                R["peer"]["native_pairs"] = native_pair_ratios(R["peer"]["replay"], R["native"])
            if args.tune_peer:
                R["tuning"] = part("peer tuning sweep", part_tune, cfg, traces[0])
            if not args.no_dompc:
                R["dompc"] = part("do-mpc", part_dompc, cfg, traces[0], ref)
    R["wall_time_s"] = {**timings, "total": time.perf_counter() - t_all}
    R["environment"]["load_average_end"] = _load()
    text = tables(R)
    print()
    print(text)
    (out / "results.json").write_text(json.dumps(_clean(R), indent=2))
    (out / "tables.md").write_text(text + "\n")
    png = plot(R, traces, peer_step, ref["step"], out / "benchmarks.png")
    print(f"\nwritten: {out / 'results.json'}, {out / 'tables.md'}, {png}, {out / 'profile_controller_step.txt'}")
    print(f"total wall time {R['wall_time_s']['total']:.0f} s")
    return 0


if __name__ == "__main__":
    code = main()
    # Once, after a full run, glibc reported heap corruption while the interpreter tore down
    # the CasADi/IPOPT and FMU objects (after every result had been written). Leave without
    # that teardown so that the exit code is the benchmark's own.
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
