"""Where chunks run: one interface, a local process pool by default, a Dask cluster when given.

The coordinator (:mod:`.batch`) only submits chunk jobs, waits for the first to finish and
reads its result, through :class:`Engine`; it is the same code for both engines.

* :class:`LocalEngine` (default): a ``concurrent.futures.ProcessPoolExecutor`` of this
  machine's cores. Its worker processes live for the whole batch, so each unpacks and loads
  the FMUs once. A worker that dies breaks the pool; the engine then starts a new one and the
  coordinator resubmits the lost chunks.
* :class:`DaskEngine`: a ``distributed.Client`` connected to a running scheduler
  (``--scheduler tcp://HOST:PORT``), or to a ``LocalCluster`` it starts itself
  (``--scheduler local``, for comparison). The scheduler reruns the tasks of a worker that
  is lost; a task that still fails (Dask's ``KilledWorker`` after its allowed failures) is
  resubmitted by the coordinator under a new key. Dask is imported only here, only when
  this engine is made.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any

from orchestrator.montecarlo.worker import worker_init


class Engine:
    """Runs chunk jobs: ``submit``, ``wait_any``, ``result``; ``slots`` chunks are kept in flight."""

    #: Name shown in the progress line and stored with the batch.
    name = "engine"
    #: How many workers run chunks at once.
    workers = 1

    @property
    def slots(self) -> int:
        """Chunks to keep in flight: two per worker, so that none waits while its result travels."""
        return 2 * self.workers

    def submit(self, fn: Callable, job: Any, key: str) -> Any:
        raise NotImplementedError

    def wait_any(self, futures: Iterable[Any]) -> set:
        """The futures that are done, waiting until at least one is."""
        raise NotImplementedError

    def result(self, future: Any) -> Any:
        """The result of a done future (raises its exception)."""
        return future.result()

    def lost(self, exc: BaseException) -> bool:
        """True when ``exc`` means the chunk was lost with its worker (retry), not that it failed."""
        return False

    def close(self, abort: bool = False) -> None:
        """Release the workers; ``abort``: stop the chunks that are running too (their results are lost)."""


class LocalEngine(Engine):
    """A process pool of ``workers`` processes on this machine (default: its cores)."""

    name = "local"

    def __init__(self, workers: int | None = None) -> None:
        self.workers = max(1, workers or os.cpu_count() or 1)
        self._pool = ProcessPoolExecutor(max_workers=self.workers, initializer=worker_init)

    def submit(self, fn: Callable, job: Any, key: str) -> Any:
        try:
            return self._pool.submit(fn, job)
        except BrokenProcessPool:  # a worker died: every chunk in flight is lost; start a new pool
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = ProcessPoolExecutor(max_workers=self.workers, initializer=worker_init)
            return self._pool.submit(fn, job)

    def wait_any(self, futures: Iterable[Any]) -> set:
        return wait(list(futures), return_when=FIRST_COMPLETED).done

    def lost(self, exc: BaseException) -> bool:
        return isinstance(exc, BrokenProcessPool)

    def close(self, abort: bool = False) -> None:
        if abort:
            # SIGTERM unwinds a worker's run like the CLI's (it inherited the handler): instances are
            # freed, and the worker then exits normally, removing its unpacked FMUs.
            for proc in list(getattr(self._pool, "_processes", {}).values()):
                if proc.is_alive():
                    proc.terminate()
        self._pool.shutdown(wait=True, cancel_futures=True)


class DaskEngine(Engine):
    """A Dask distributed cluster: an existing scheduler's address, or ``"local"`` for a LocalCluster.

    Parameters
    ----------
    address : str
        ``tcp://HOST:PORT`` of a running ``dask scheduler``, or ``"local"``.
    workers : int, optional
        For ``"local"``: how many single-threaded worker processes (default: the cores).
    timeout : float
        s to wait for the scheduler.
    """

    name = "dask"

    def __init__(self, address: str, workers: int | None = None, timeout: float = 30.0) -> None:
        from distributed import Client, LocalCluster

        self._cluster = None
        if address == "local":
            # One thread per worker process: each FMU instance runs Python in its process's interpreter.
            self._cluster = LocalCluster(
                n_workers=max(1, workers or os.cpu_count() or 1), threads_per_worker=1, processes=True,
                dashboard_address=None,
            )  # fmt: skip
            address = self._cluster.scheduler_address
        self.address = address
        self.client = Client(address, timeout=timeout)
        self.workers = max(1, sum(w.get("nthreads", 1) for w in self.client.scheduler_info()["workers"].values()))

    @property
    def slots(self) -> int:
        # Workers may join later: keep a few more chunks queued at the scheduler than there are threads now.
        n = sum(w.get("nthreads", 1) for w in self.client.scheduler_info()["workers"].values())
        return 2 * max(1, n)

    def submit(self, fn: Callable, job: Any, key: str) -> Any:
        return self.client.submit(fn, job, key=key, pure=False)

    def wait_any(self, futures: Iterable[Any]) -> set:
        from distributed import wait as dask_wait

        return dask_wait(list(futures), return_when="FIRST_COMPLETED").done

    def lost(self, exc: BaseException) -> bool:
        from distributed.scheduler import KilledWorker

        return isinstance(exc, KilledWorker)

    def close(self, abort: bool = False) -> None:
        self.client.close()
        if self._cluster is not None:
            self._cluster.close()


def make_engine(scheduler: str | None, workers: int | None) -> Engine:
    """The engine of the command line: local by default, Dask for ``--scheduler``."""
    if scheduler:
        return DaskEngine(scheduler, workers)
    return LocalEngine(workers)
