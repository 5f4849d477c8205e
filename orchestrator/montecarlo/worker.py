"""What a worker does: fly a chunk of encounters, each with and without avoidance, and return the rows.

The same function runs in a local pool process and on a Dask worker. It imports nothing of
Dask. A worker builds the FMUs into the job's folder when they are missing or stale (once per
process, under a file lock, so that two workers on one machine do not build at once), or uses
the prebuilt ones found there.
"""

from __future__ import annotations

import fcntl
import json
import os
import signal
import socket
from dataclasses import dataclass
from pathlib import Path

from orchestrator.montecarlo.construct import encounter_scenario
from orchestrator.montecarlo.model import EncounterModel, parse_model
from orchestrator.montecarlo.rows import metric_columns, sample_columns
from orchestrator.montecarlo.sampler import sample_encounter


@dataclass(frozen=True)
class ChunkJob:
    """A chunk of encounters to fly.

    Attributes
    ----------
    seed : int
    indices : tuple of int
        The encounters, each flown equipped and unequipped.
    model : str
        The encounter model as JSON (:meth:`EncounterModel.to_toml`).
    dist : str
        The FMU folder on the worker (built there if missing or stale).
    backend : str
        Which build flies: ``"native"`` (in ``dist/native``) or ``"python"``.
    """

    seed: int
    indices: tuple[int, ...]
    model: str
    dist: str
    backend: str = "python"


_MODELS: dict[str, EncounterModel] = {}
#: Set once this process was told to stop (SIGTERM or SIGINT): the chunks it still receives are refused
#: at once, so that a pool whose workers are stopped shuts down without flying the chunks already queued.
_STOPPED: list[str] = []
_FMUS: dict[tuple[str, str], dict[str, Path]] = {}


def _exit_when_idle(signum: int, frame: object) -> None:
    """SIGTERM or SIGINT between chunks: leave quietly (multiprocessing runs the finalizers on SystemExit)."""
    raise SystemExit(128 + signum)


def worker_init() -> None:
    """Initializer of a local pool process: between chunks a stop signal ends the process quietly.

    During a chunk the master's handler (:func:`orchestrator.master.terminate_on_signals`) unwinds the run.
    """
    for s in (signal.SIGTERM, signal.SIGINT):
        signal.signal(s, _exit_when_idle)


def _model(text: str) -> EncounterModel:
    if text not in _MODELS:
        _MODELS[text] = parse_model(json.loads(text), "<job model>")
    return _MODELS[text]


def worker_fmus(dist: str, backend: str = "python") -> dict[str, Path]:
    """The ``backend`` FMUs of ``dist``, built there first if missing or stale (once per process, under a lock)."""
    key = (dist, backend)
    if key not in _FMUS:
        from orchestrator.commands.shared import ensure_fmus

        folder = Path(dist)
        folder.mkdir(parents=True, exist_ok=True)
        with open(folder / ".montecarlo-build.lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            _FMUS[key] = ensure_fmus(folder, quiet=True, backend=backend)
    return _FMUS[key]


def failed_row(seed: int, index: int, equipped: bool, error: str, sample: dict | None = None) -> dict:
    """A row for a run that could not be flown: its key, ``status = 'failed'`` and the error."""
    return {
        "seed": seed,
        "idx": index,
        "equipped": equipped,
        "status": "failed",
        "error": error[:2000],
        **(sample or {}),
    }


def fly_encounter(model: EncounterModel, seed: int, index: int, fmus: dict[str, Path]) -> list[dict]:
    """Fly encounter ``index`` of ``seed`` with avoidance on and off; two rows (``status`` ok or failed)."""
    from orchestrator.master import MasterError, run
    from orchestrator.metrics import run_metrics

    enc = sample_encounter(model, seed, index)
    sample = {**sample_columns(enc), "worker": f"{socket.gethostname()}:{os.getpid()}"}
    try:
        scn = encounter_scenario(enc)
    except ValueError as exc:  # GeometryError or ScenarioError: not flyable as sampled
        return [failed_row(seed, index, eq, f"{type(exc).__name__}: {exc}", sample) for eq in (True, False)]
    rows = []
    for equipped in (True, False):
        scn.set_avoidance(equipped)
        try:
            result = run(scn, fmus["controller"], fmus["plant"], progress=False)
        except MasterError as exc:
            rows.append(failed_row(seed, index, equipped, f"MasterError: {exc}", sample))
            continue
        own = result.aircraft[0]
        p_n = result_positions(own)
        rows.append(
            {"seed": seed, "idx": index, "equipped": equipped, "status": "ok", "error": None, **sample,
             **metric_columns(run_metrics(result), p_n, own.name)}
        )  # fmt: skip
    return rows


def result_positions(ac):
    """An aircraft record's NED positions, m, shape (n, 3)."""
    import numpy as np

    return np.column_stack([ac.signal(n) for n in ("p_n_x", "p_n_y", "p_n_z")])


def fly_chunk(job: ChunkJob) -> list[dict]:
    """Fly every encounter of the chunk (both runs each); the rows, two per encounter."""
    from orchestrator.master import Terminated, terminate_on_signals

    if _STOPPED:
        raise RuntimeError(f"worker stopped: {_STOPPED[0]}")
    model = _model(job.model)
    fmus = worker_fmus(job.dist, job.backend)
    rows: list[dict] = []
    try:
        with terminate_on_signals():  # a no-op in a Dask worker's thread
            for i in job.indices:
                rows += fly_encounter(model, job.seed, i, fmus)
    except Terminated as exc:
        # A worker stopped by the coordinator (or its host): the run unwound, its instances are freed.
        # Reported as an ordinary error, which pickles, so that the pool stays usable until it shuts down.
        _STOPPED.append(str(exc))
        raise RuntimeError(f"worker stopped: {exc}") from None
    return rows
