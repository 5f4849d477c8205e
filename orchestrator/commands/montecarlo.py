"""``uavmpc montecarlo run|report|export``: Monte Carlo safety evaluation over a seeded encounter model.

* ``run --n N --seed S --out DIR``: fly encounters ``0 .. N-1`` of seed ``S``, each with and
  without avoidance, through the FMUs, on this machine's cores or (``--scheduler
  tcp://HOST:PORT``) a Dask cluster, into ``DIR/montecarlo.sqlite``; ``--resume`` continues a
  killed or shorter batch.
* ``report DIR``: risk ratios with 95 % confidence intervals, per class, distributions, plots
  and the K worst encounters as scenario files.
* ``export SEED I``: encounter ``I`` of seed ``S`` as a scenario file for ``uavmpc run``.

See ``docs/montecarlo.md``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

#: Sub-commands this module handles.
COMMANDS = ("montecarlo",)
#: Place in ``uavmpc --help``.
ORDER = 35


def _positive(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"{v} must be >= 1")
    return v


def _nonnegative(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"{v} must be >= 0")
    return v


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``montecarlo`` parser and its ``run``, ``report`` and ``export`` sub-parsers."""
    from orchestrator.commands.shared import add_backend_argument

    mc = subparsers.add_parser(
        "montecarlo", help="Monte Carlo safety evaluation: risk ratios over a seeded encounter model"
    )
    sub = mc.add_subparsers(dest="mc_command", required=True)
    r = sub.add_parser("run", help="fly N encounters with and without avoidance into a store")
    r.add_argument("--n", type=_positive, required=True, help="number of encounters (0 .. N-1)")
    r.add_argument("--seed", type=_nonnegative, default=1, help="seed of the encounter model (default: %(default)s)")
    r.add_argument("--out", type=Path, required=True, help="batch folder (holds montecarlo.sqlite)")
    r.add_argument("--model", type=Path, help="TOML file overriding the encounter model's distributions")
    r.add_argument("--resume", action="store_true", help="continue the store in --out, skipping what it has")
    r.add_argument("--workers", type=_positive, help="local worker processes (default: this machine's cores)")
    r.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="run on a Dask cluster: tcp://HOST:PORT of a running 'dask scheduler' (or 'local' for a LocalCluster)",
    )
    r.add_argument("--chunk", type=_positive, default=4, help="encounters per job (default: %(default)s)")
    r.add_argument("--dist", type=Path, default=Path("dist"), help="FMU folder, built if missing or stale")
    add_backend_argument(r)
    r.add_argument(
        "--worker-dist",
        help="FMU folder on the workers (default: --dist resolved; built there if missing or stale)",
    )
    r.add_argument("--quiet", action="store_true", help="no progress lines")
    p = sub.add_parser("report", help="risk ratios, per class, distributions, plots, the K worst encounters")
    p.add_argument("folder", type=Path, help="batch folder of 'montecarlo run'")
    p.add_argument("--worst", type=_nonnegative, default=5, help="worst encounters to export (default: %(default)s)")
    p.add_argument("--out", type=Path, help="report folder (default: FOLDER/report)")
    e = sub.add_parser("export", help="encounter I of seed SEED as a scenario file for 'uavmpc run'")
    e.add_argument("seed", type=_nonnegative)
    e.add_argument("index", type=_nonnegative)
    e.add_argument("--model", type=Path, help="encounter model file (default: the built-in model)")
    e.add_argument("--from", dest="from_store", type=Path, help="use the encounter model of this batch folder")
    e.add_argument("--out", type=Path, help="file or folder (default: ./mc_s<SEED>_i<I>.toml)")


def main(args: argparse.Namespace) -> int:
    """Dispatch to ``run``, ``report`` or ``export``."""
    return {"run": _run, "report": _report, "export": _export}[args.mc_command](args)


def _batch_model(args: argparse.Namespace):
    import json

    from orchestrator.montecarlo.model import load_model, parse_model
    from orchestrator.montecarlo.store import ResultStore

    if getattr(args, "from_store", None) is not None:
        with ResultStore(args.from_store) as store:
            return parse_model(json.loads(store.meta()["model"]), str(store.path))
    return load_model(args.model)


def _run(args: argparse.Namespace) -> int:
    from orchestrator.commands.shared import ensure_fmus_or_none, error, resolve_backend
    from orchestrator.montecarlo.batch import Progress, open_batch, run_batch
    from orchestrator.montecarlo.distributions import ModelError
    from orchestrator.montecarlo.engine import make_engine
    from orchestrator.montecarlo.store import STORE_NAME, StoreError

    new = not (args.out / STORE_NAME).exists()
    backend = resolve_backend(args.backend, args.quiet)  # on the coordinator: the workers get its answer
    try:
        model = _batch_model(args)
        store = open_batch(args.out, args.seed, model, args.resume, backend)
    except (ModelError, StoreError) as exc:
        error("montecarlo", exc)
        return 2
    with store:
        fmus = ensure_fmus_or_none(args.dist, "montecarlo", backend)
        if fmus is None:
            return 2
        dist = args.worker_dist or str(args.dist.resolve())
        try:
            engine = make_engine(args.scheduler, args.workers)
        except (ImportError, OSError, TimeoutError) as exc:
            if isinstance(exc, ImportError):
                error("montecarlo", f"--scheduler needs Dask ({exc}): pip install '.[cluster]'")
            else:
                error("montecarlo", f"--scheduler {args.scheduler}: cannot connect: {exc}")
            if new:  # leave no empty store behind, so that the same command works once the cluster is up
                store.close()
                for suffix in ("", "-wal", "-shm"):
                    (args.out / (STORE_NAME + suffix)).unlink(missing_ok=True)
            return 2
        print(
            f"montecarlo: {args.n} encounters of seed {args.seed}, each with and without avoidance, by the "
            f"{backend} FMUs on {engine.name} ({engine.workers} workers), chunks of {args.chunk}, into {store.path}",
            file=sys.stderr,
        )
        from orchestrator.master import Terminated

        try:
            prog = run_batch(
                store, engine, args.seed, args.n, model, dist, args.chunk,
                Progress(total=args.n, stream=None if args.quiet else sys.stderr), backend=backend,
            )  # fmt: skip
        except Terminated as exc:
            engine.close(abort=True)
            done = len(store.complete_indices(args.seed, 0, args.n))
            print(
                f"uavmpc montecarlo: {exc}: {done}/{args.n} encounters are in {store.path}; "
                "continue with the same command and --resume",
                file=sys.stderr,
            )
            return 128 + exc.signum
        except BaseException:
            engine.close(abort=True)
            raise
        engine.close()
    print(f"{prog.done}/{args.n} encounters in {store.path} ({prog.failed} with a failed run)")
    return 0 if prog.done == args.n else 1


def _report(args: argparse.Namespace) -> int:
    from orchestrator.commands.shared import error
    from orchestrator.montecarlo.report import write_report
    from orchestrator.montecarlo.store import StoreError

    try:
        text, files = write_report(args.folder, args.out or args.folder / "report", args.worst)
    except StoreError as exc:
        error("montecarlo", exc)
        return 2
    print(text)
    print(f"report written to {files[0].parent}/: " + ", ".join(p.name for p in files))
    return 0


def _export(args: argparse.Namespace) -> int:
    from orchestrator.commands.shared import error
    from orchestrator.montecarlo.construct import GeometryError, scenario_name, scenario_toml
    from orchestrator.montecarlo.distributions import ModelError
    from orchestrator.montecarlo.sampler import sample_encounter
    from orchestrator.montecarlo.store import StoreError

    try:
        model = _batch_model(args)
        text = scenario_toml(sample_encounter(model, args.seed, args.index))
    except (ModelError, StoreError, GeometryError, ValueError) as exc:
        error("montecarlo", exc)
        return 2
    name = f"{scenario_name(args.seed, args.index)}.toml"
    path = Path(name) if args.out is None else (args.out / name if args.out.is_dir() else args.out)
    path.write_text(text, encoding="utf-8")
    print(f"written to {path}")
    return 0
