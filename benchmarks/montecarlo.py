"""Monte Carlo throughput: encounter pairs per hour, 1 -> 2 worker scaling, and where one encounter's time goes.

``python benchmarks/montecarlo.py`` flies the same encounters (``0 .. n-1`` of the default
model, both runs each, through both FMUs of ``--backend``: by default the native build where a C
compiler is found, else the pythonfmu one with the compiled controller kernels) with the local
process-pool engine at 1 and 2 workers, and with a Dask ``LocalCluster`` of 2 workers,
``--repeats`` times each after a warm-up batch (which starts the worker processes and loads the
FMUs), and prints the medians as a markdown table:

* pairs per hour: encounters (each flown with and without avoidance) per hour of wall time;
* scaling efficiency from 1 to 2 workers: ``T1 / (2 T2)`` of the median wall times;
* the profile of one encounter pair in this process (``--profile``, default on): the share
  of instantiation, controller steps, plant steps, master and metrics.

Run it on a quiet machine: other jobs on the cores lower both figures. Writes
``results.json`` into ``--out`` (default ``results/benchmarks_montecarlo``).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from orchestrator.commands.shared import add_backend_argument, ensure_fmus, resolve_backend  # noqa: E402
from orchestrator.montecarlo.batch import Progress, open_batch, run_batch  # noqa: E402
from orchestrator.montecarlo.engine import DaskEngine, Engine, LocalEngine  # noqa: E402
from orchestrator.montecarlo.model import DEFAULT_MODEL  # noqa: E402


def _cpu_seconds(engine: Engine) -> float | None:
    """User + system CPU time of the local pool's worker processes so far, s (None for other engines)."""
    procs = getattr(getattr(engine, "_pool", None), "_processes", None)
    if not procs:
        return None
    tick = os.sysconf("SC_CLK_TCK")
    total = 0.0
    for pid in procs:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        total += (int(fields[11]) + int(fields[12])) / tick  # utime, stime
    return total


def _batch(
    engine: Engine, n: int, seed: int, dist: str, chunk: int, backend: str, first: int = 0
) -> tuple[float, float | None]:
    """Wall time (s) of one batch of encounters ``first .. first+n-1`` into a new store, and the workers' CPU time."""
    with tempfile.TemporaryDirectory(prefix="mc_bench_") as tmp:
        store = open_batch(Path(tmp), seed, DEFAULT_MODEL, resume=False, backend=backend)
        with store:
            if first:  # the warm-up uses other encounters than the timed batches
                store.write(
                    [{"seed": seed, "idx": i, "equipped": e, "status": "skip"} for i in range(first) for e in (0, 1)]
                )
            t0, c0 = time.perf_counter(), _cpu_seconds(engine)
            prog = run_batch(
                store, engine, seed, first + n, DEFAULT_MODEL, dist, chunk, Progress(0, stream=None), backend=backend
            )
            wall = time.perf_counter() - t0
            c1 = _cpu_seconds(engine)
            cpu = None if c0 is None or c1 is None else c1 - c0
            assert prog.new == n, (prog.new, n)
            failed = store.count("status = 'failed'")
    if failed:
        print(f"  note: {failed} runs failed in this batch", file=sys.stderr)
    return wall, cpu


def measure(name: str, make, n: int, repeats: int, seed: int, dist: str, chunk: int, backend: str) -> dict:
    """Warm up, then time ``repeats`` batches of the same ``n`` encounters; the walls and the median rate."""
    engine = make()
    try:
        _batch(engine, engine.workers, seed, dist, 1, backend, first=10_000)  # start the workers, load the FMUs
        walls, cpus, loads = [], [], []
        for r in range(repeats):
            wall, cpu = _batch(engine, n, seed, dist, chunk, backend)
            walls.append(wall)
            cpus.append(cpu)
            loads.append(os.getloadavg()[0])
            shown = "-" if cpu is None else f"{cpu:.1f}"
            print(f"  {name} x{engine.workers}: repeat {r + 1}/{repeats}: {wall:.1f} s, {3600 * n / wall:.0f} "
                  f"pairs/h, worker CPU {shown} s, load {loads[-1]:.2f}", file=sys.stderr)  # fmt: skip
    except BaseException:
        engine.close(abort=True)  # stop the workers too (SIGTERM, Ctrl-C, a failure)
        raise
    engine.close()
    med = statistics.median(walls)
    cpu_med = statistics.median(cpus) if all(c is not None for c in cpus) else None
    return {
        "engine": name, "workers": engine.workers, "walls": walls, "median_wall": med,
        "pairs_per_hour": 3600 * n / med, "cpu_per_pair": None if cpu_med is None else cpu_med / n,
        "loads": loads,
    }  # fmt: skip


def profile_pair(seed: int, index: int, dist: str, backend: str) -> list[tuple[str, float]]:
    """Where the time of one encounter pair goes, in this process: (part, seconds, both runs summed).

    The controller's share is its own measurement (the ``step_time`` and ``qp_solve_time``
    outputs, summed over the samples); the co-simulation loop's wall time is the master's.
    """
    from orchestrator.master import run
    from orchestrator.metrics import run_metrics
    from orchestrator.montecarlo.construct import encounter_scenario
    from orchestrator.montecarlo.sampler import sample_encounter
    from orchestrator.montecarlo.worker import worker_fmus

    fmus = worker_fmus(dist, backend)
    enc = sample_encounter(DEFAULT_MODEL, seed, index)
    scn = encounter_scenario(enc)
    run(scn, fmus["controller"], fmus["plant"], progress=False)  # warm: unpack and load the FMUs
    total = loop = ctrl = qp = metrics = 0.0
    cpu0 = time.process_time()
    steps = 0
    for equipped in (True, False):
        scn.set_avoidance(equipped)
        t0 = time.perf_counter()
        res = run(scn, fmus["controller"], fmus["plant"], progress=False)
        t1 = time.perf_counter()
        run_metrics(res)
        t2 = time.perf_counter()
        total += t2 - t0
        metrics += t2 - t1
        loop += res.wall_time
        for ac in res.aircraft:
            ctrl += float(ac.signal("step_time").sum())
            qp += float(ac.signal("qp_solve_time").sum())
        steps += len(res.time) - 1
    cpu = time.process_time() - cpu0
    return [
        ("CPU time of the pair in this process", cpu),
        (f"one encounter pair ({enc.geometry_class}, {len(scn.aircraft)} aircraft, {steps} steps in all)", total),
        ("instantiate and initialise the FMUs", total - loop - metrics),
        ("co-simulation loop", loop),
        ("  controller step inside the FMU (its step_time output)", ctrl),
        ("    of which OSQP solve (qp_solve_time)", qp),
        ("  plant FMU, fmpy calls and the master (the rest of the loop)", loop - ctrl),
        ("metrics (run_metrics)", metrics),
    ]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=16, help="encounters per timed batch (default: %(default)s)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--chunk", type=int, default=2)
    ap.add_argument("--no-dask", action="store_true", help="skip the Dask LocalCluster row")
    ap.add_argument("--dask-repeats", type=int, default=None, help="repeats of the Dask row (default: --repeats)")
    ap.add_argument("--no-profile", action="store_true")
    ap.add_argument("--dist", type=Path, default=Path("dist"))
    add_backend_argument(ap)
    ap.add_argument("--out", type=Path, default=Path("results/benchmarks_montecarlo"))
    args = ap.parse_args(argv)
    backend = resolve_backend(args.backend)
    ensure_fmus(args.dist, backend=backend)
    dist = str(args.dist.resolve())
    rows = [
        measure("local pool", lambda: LocalEngine(1), args.n, args.repeats, args.seed, dist, args.chunk, backend),
        measure("local pool", lambda: LocalEngine(2), args.n, args.repeats, args.seed, dist, args.chunk, backend),
    ]
    if not args.no_dask:
        reps = args.dask_repeats or args.repeats
        rows.append(measure("dask LocalCluster", lambda: DaskEngine("local", 2), args.n, reps, args.seed, dist,
                            args.chunk, backend))  # fmt: skip
    eff = rows[0]["median_wall"] / (2 * rows[1]["median_wall"])
    print(f"\nMonte Carlo throughput, {backend} FMUs, {args.n} encounters (x2 runs) per batch, "
          f"median of {args.repeats}, "
          f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}\n")  # fmt: skip
    print("| engine | workers | wall per batch, median [s] | pairs per hour | worker CPU per pair [s] | walls [s] "
          "| load |")  # fmt: skip
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        walls = ", ".join(f"{w:.1f}" for w in r["walls"])
        cpu = "-" if r["cpu_per_pair"] is None else f"{r['cpu_per_pair']:.2f}"
        load = ", ".join(f"{x:.1f}" for x in r["loads"])
        print(f"| {r['engine']} | {r['workers']} | {r['median_wall']:.1f} | {r['pairs_per_hour']:.0f} | {cpu} "
              f"| {walls} | {load} |")  # fmt: skip
    print(f"\nscaling efficiency 1 -> 2 workers (local pool, wall): {100 * eff:.1f} %")
    if rows[0]["cpu_per_pair"] and rows[1]["cpu_per_pair"]:
        # With the cores to themselves, 2 workers would deliver 2 / (CPU per pair) pairs per second.
        ideal = 2 * 3600 / rows[1]["cpu_per_pair"]
        print(f"CPU per pair 1 -> 2 workers: {rows[0]['cpu_per_pair']:.2f} -> {rows[1]['cpu_per_pair']:.2f} s "
              f"(ratio {rows[0]['cpu_per_pair'] / rows[1]['cpu_per_pair']:.3f}); on 2 idle cores that is "
              f"{ideal:.0f} pairs/h")  # fmt: skip
    prof = [] if args.no_profile else profile_pair(args.seed, 0, dist, backend)
    if prof:
        print("\nprofile of one encounter pair (encounter 0, both runs), in this process:\n")
        print("| part | s |")
        print("|---|---|")
        for k, v in prof:
            print(f"| {k} | {v:.2f} |")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(
        json.dumps(
            {"backend": backend, "rows": rows, "scaling_efficiency": eff, "profile": prof, "n": args.n}, indent=2
        )
    )
    return 0


if __name__ == "__main__":
    from orchestrator.master import terminate_on_signals

    with terminate_on_signals():
        sys.exit(main())
