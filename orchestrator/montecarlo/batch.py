"""The coordinator: stream chunk jobs to an engine and their rows into the store, with progress.

Memory stays bounded whatever ``n`` is: chunks are made lazily, range by range, from the
store's record of what is complete (so ``--resume`` skips it), at most ``engine.slots`` are in
flight, and each chunk's rows are written to the store as soon as it comes back.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

from orchestrator.montecarlo.engine import Engine
from orchestrator.montecarlo.model import EncounterModel
from orchestrator.montecarlo.store import ResultStore, StoreError
from orchestrator.montecarlo.worker import ChunkJob, failed_row, fly_chunk

#: How often a chunk lost with its worker is submitted again before its encounters are stored as failed.
RETRIES = 3


def model_json(model: EncounterModel) -> str:
    """The model as canonical JSON (what the store keeps and the jobs carry)."""
    return json.dumps(model.to_toml(), sort_keys=True)


def open_batch(out: Path, seed: int, model: EncounterModel, resume: bool, backend: str = "python") -> ResultStore:
    """The batch's store: new, or (``resume``) the existing one, which must have the same seed, model and backend.

    ``backend``: the build of the FMUs that flies the batch (``"native"`` or ``"python"``), kept in
    the store's metadata, so that one store never mixes the two builds.

    Raises
    ------
    StoreError
        A store exists and ``resume`` is false, none exists and ``resume`` is true, or the
        stored seed, model or backend differs from the one asked for.
    """
    exists = (Path(out) / "montecarlo.sqlite").is_file()
    if exists and not resume:
        raise StoreError(
            f"{out}: a Monte Carlo store exists already; add --resume to continue it, or choose another --out"
        )
    if resume and not exists:
        raise StoreError(f"{out}: --resume, but there is no Monte Carlo store to resume")
    store = ResultStore(out, create=True)
    meta = store.meta()
    if exists:
        if meta.get("seed") != seed:
            store.close()
            raise StoreError(f"{out}: the store holds seed {meta.get('seed')}, not --seed {seed}")
        if meta.get("model") != model_json(model):
            store.close()
            raise StoreError(f"{out}: the store was made with another encounter model; resume with the same --model")
        if meta.get("backend", "python") != backend:
            store.close()
            raise StoreError(
                f"{out}: the store was flown by the {meta.get('backend', 'python')} FMUs, not --backend {backend}; "
                f"resume with --backend {meta.get('backend', 'python')}"
            )
    else:
        store.set_meta(seed=seed, model=model_json(model), backend=backend, created=time.strftime("%Y-%m-%dT%H:%M:%S"))
    return store


def pending_chunks(store: ResultStore, seed: int, n: int, chunk: int, scan: int = 1000) -> Iterator[tuple[int, ...]]:
    """Chunks of at most ``chunk`` encounters of ``0 .. n-1`` not yet complete in the store, made lazily."""
    buf: list[int] = []
    for lo in range(0, n, scan):
        hi = min(n, lo + scan)
        done = store.complete_indices(seed, lo, hi)
        for i in range(lo, hi):
            if i not in done:
                buf.append(i)
                if len(buf) == chunk:
                    yield tuple(buf)
                    buf = []
    if buf:
        yield tuple(buf)


@dataclass
class Progress:
    """Counters of a batch and its one-line report on stderr (at most every ``every`` s, and at the end).

    ``montecarlo: 120/2000 encounters (6.0 %), 4 chunks (16 encounters) running, 1 failed, 812 pairs/h,
    time to go 2h19m``; *failed* counts encounters with a failed run, *pairs/h* the encounters (two runs
    each) finished per hour in this session.
    """

    total: int
    done: int = 0
    failed: int = 0
    retried: int = 0
    new: int = 0
    running_chunks: int = 0
    running: int = 0
    every: float = 2.0
    stream: TextIO | None = field(default_factory=lambda: sys.stderr)
    t0: float = field(default_factory=time.perf_counter)
    _last: float = 0.0

    @property
    def rate(self) -> float:
        """Encounter pairs per hour, this session."""
        return 3600.0 * self.new / max(time.perf_counter() - self.t0, 1e-9)

    def line(self) -> str:
        left = self.total - self.done
        eta = "-" if self.new == 0 else _duration(left / (self.rate / 3600.0))
        return (
            f"montecarlo: {self.done}/{self.total} encounters ({100.0 * self.done / max(self.total, 1):.1f} %), "
            f"{self.running_chunks} chunks ({self.running} encounters) running, {self.failed} failed, "
            f"{self.retried} chunks retried, {self.rate:.0f} pairs/h, time to go {eta}"
        )

    def report(self, force: bool = False) -> None:
        now = time.perf_counter()
        if self.stream is not None and (force or now - self._last >= self.every):
            print(self.line(), file=self.stream, flush=True)
            self._last = now


def _duration(s: float) -> str:
    s = int(round(s))
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


def run_batch(
    store: ResultStore,
    engine: Engine,
    seed: int,
    n: int,
    model: EncounterModel,
    dist: str,
    chunk: int = 4,
    progress: Progress | None = None,
    job_fn: Callable = fly_chunk,
    backend: str = "python",
) -> Progress:
    """Fly encounters ``0 .. n-1`` of ``seed`` (both runs each) on ``engine`` into ``store``.

    Encounters complete in the store are skipped. A chunk whose worker is lost is resubmitted
    up to :data:`RETRIES` times; a chunk that raises, or is lost more often, has its encounters
    stored as failed runs, with the error.

    Parameters
    ----------
    store : ResultStore
    engine : Engine
    seed, n : int
    model : EncounterModel
    dist : str
        The FMU folder the workers use (built there if missing or stale).
    chunk : int
        Encounters per job.
    progress : Progress, optional
        Counters and the stderr report (default: a new one).
    job_fn : callable
        What a worker runs on a :class:`~.worker.ChunkJob` (default :func:`~.worker.fly_chunk`; a test
        passes one whose worker dies).
    backend : str
        Which build of the FMUs the workers fly: ``"native"`` or ``"python"``.

    Returns
    -------
    Progress
        The final counters.
    """
    prog = progress or Progress(total=n)
    prog.total = n
    prog.done = len(store.complete_indices(seed, 0, n))
    prog.failed = store.count("seed = ? AND idx < ? AND status = 'failed' AND equipped = 1", (seed, n))
    mj = model_json(model)
    chunks = pending_chunks(store, seed, n, chunk)
    inflight: dict = {}
    more = True

    def submit(indices: tuple[int, ...], attempt: int) -> None:
        key = f"uavmpc-mc-s{seed}-i{indices[0]}-n{len(indices)}-a{attempt}-{time.time_ns()}"
        inflight[engine.submit(job_fn, ChunkJob(seed, indices, mj, dist, backend), key)] = (indices, attempt)

    prog.report(force=True)
    try:
        while True:
            while more and len(inflight) < engine.slots:
                nxt = next(chunks, None)
                if nxt is None:
                    more = False
                    break
                submit(nxt, 0)
            if not inflight:
                break
            prog.running_chunks = len(inflight)
            prog.running = sum(len(v[0]) for v in inflight.values())
            for fut in engine.wait_any(inflight):
                indices, attempt = inflight.pop(fut)
                try:
                    rows = engine.result(fut)
                except Exception as exc:  # noqa: BLE001 - a worker's failure is data, stored with the runs
                    if engine.lost(exc) and attempt < RETRIES:
                        prog.retried += 1
                        submit(indices, attempt + 1)
                        continue
                    why = f"chunk failed after {attempt + 1} attempt(s): {type(exc).__name__}: {exc}"
                    rows = [failed_row(seed, i, eq, why) for i in indices for eq in (True, False)]
                store.write(rows)
                prog.new += len(indices)
                prog.done += len(indices)
                prog.failed += len({r["idx"] for r in rows if r["status"] == "failed"})
            prog.running_chunks = len(inflight)
            prog.running = sum(len(v[0]) for v in inflight.values())
            prog.report()
    finally:
        for fut in inflight:
            fut.cancel()
    prog.report(force=True)
    return prog
