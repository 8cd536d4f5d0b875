"""Where a fit's per-scan work runs: in this process, or on a Dask cluster (one code path).

A fit maps a per-scan function over its scans and merges what comes back as it arrives; the
merges are exact and order-free (sums of counts, bottom-k samples: :mod:`app.fitting.reservoir`),
so the model does not depend on where or in which order the scans were processed.

* :class:`InProcessMapper` — one scan after the other in this process (uploads, tests, and
  ``--workers`` not given).
* :class:`DaskMapper` — ``dask.distributed``: ``workers=N`` starts a ``LocalCluster`` of N
  single-threaded worker processes on this machine; ``scheduler="tcp://HOST:PORT"`` uses an
  existing cluster (its workers need this package installed and the scan files at the same
  paths). Large shared arguments (the fit plan, the fold models) are scattered once to every
  worker.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator, Sequence
from typing import Any, Protocol, TypeVar

from app.errors import BadInput, InvalidParameter

T = TypeVar("T")
R = TypeVar("R")

#: Worker processes run single-threaded numeric libraries: the cluster's parallelism is one
#: scan per worker process, and N workers x M BLAS/OpenMP threads would oversubscribe the cores.
SINGLE_THREAD_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
                     "MKL_NUM_THREADS": "1"}


class ScanMapper(Protocol):
    """Runs ``fn(item, **shared)`` for every item; yields ``(index, result)`` as each ends."""

    description: str

    def map(self, fn: Callable[..., R], items: Sequence[T],
            **shared: Any) -> Iterator[tuple[int, R]]: ...

    def close(self) -> None: ...


class InProcessMapper:
    """Every item in this process, in order."""

    description = "in-process"

    def map(self, fn: Callable[..., R], items: Sequence[T],
            **shared: Any) -> Iterator[tuple[int, R]]:
        for i, item in enumerate(items):
            yield i, fn(item, **shared)

    def close(self) -> None:
        pass

    def __enter__(self) -> InProcessMapper:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class DaskMapper:
    """Items as tasks of a ``dask.distributed`` cluster (a local one, or an existing one)."""

    def __init__(self, workers: int | None = None, scheduler: str | None = None,
                 connect_timeout_s: float = 20.0) -> None:
        try:
            from dask.distributed import Client, LocalCluster
        except ImportError as exc:  # pragma: no cover - a dependency of the package
            raise InvalidParameter(
                "--workers/--scheduler need dask.distributed: pip install 'dask[distributed]'"
            ) from exc
        self._cluster: Any = None
        if scheduler is not None:
            if workers is not None:
                raise InvalidParameter("give --workers N or --scheduler ADDRESS, not both")
            try:
                self.client = Client(scheduler, timeout=connect_timeout_s)
            except ValueError as exc:  # distributed's address parsing: no port, bad scheme
                raise InvalidParameter(
                    f"--scheduler {scheduler!r} is not a Dask scheduler address ({exc}): give "
                    "tcp://HOST:PORT, e.g. tcp://10.0.0.5:8786 (the address `dask scheduler` "
                    "prints)") from exc
            except (OSError, TimeoutError) as exc:
                raise BadInput(f"cannot reach the Dask scheduler at {scheduler}: {exc}; start "
                               "one with `dask scheduler` and `dask worker ADDRESS`") from exc
            self.description = f"dask scheduler {scheduler}"
        else:
            n = 1 if workers is None else int(workers)
            if n < 1:
                raise InvalidParameter(f"--workers must be >= 1, got {workers}")
            self._cluster = LocalCluster(
                n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None,
                silence_logs=logging.ERROR, env=SINGLE_THREAD_ENV,
            )
            self.client = Client(self._cluster)
            self.description = f"dask LocalCluster, {n} worker process(es) x 1 thread"

    def map(self, fn: Callable[..., R], items: Sequence[T],
            **shared: Any) -> Iterator[tuple[int, R]]:
        from dask.distributed import as_completed

        if not items:
            return
        # One future per argument (a list scattered as it is would become a list of futures).
        scattered = {k: self.client.scatter([v], broadcast=True, hash=False)[0]
                     for k, v in shared.items()}
        futures = self.client.map(fn, list(items), pure=False, **scattered)
        index = {f.key: i for i, f in enumerate(futures)}
        try:
            for fut, result in as_completed(futures, with_results=True):
                i = index[fut.key]
                fut.release()
                yield i, result
        finally:
            # A stopped fit (bad input, interrupted) leaves nothing running on the cluster.
            self.client.cancel(futures)
            for s in scattered.values():
                s.release()

    def close(self) -> None:
        self.client.close()
        if self._cluster is not None:
            self._cluster.close()

    def __enter__(self) -> DaskMapper:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def make_mapper(workers: int | None = None, scheduler: str | None = None) -> ScanMapper:
    """In-process without ``workers``/``scheduler``, else a :class:`DaskMapper`."""
    if workers is None and scheduler is None:
        return InProcessMapper()
    return DaskMapper(workers, scheduler)
