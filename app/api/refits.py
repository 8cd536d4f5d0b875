"""Where /calibrate's (and ``POST /profiles``' paired-scan) CPU work runs: one child process
per fit, so that a fit cannot stall the event loop.

Measured (session 7's audit, one worker): with the uploads' decoding and the fit in the
worker's threadpool, both held the GIL for long stretches. A 41 MiB ascii PLY sent to
``/calibrate/modes`` kept ``/healthz`` waiting 1.25-1.62 s; the README's ``/calibrate/fused``
example (92 s of fitting) kept it waiting up to 895 ms, long enough for a liveness probe to
restart a healthy worker.

So a refit runs in a child process forked from the pipeline's forkserver
(:func:`app.api.pipeline.forkserver_context`). The child gets the raw uploads and the files of
the version the refit starts from (:class:`RefitJob`, plain bytes). It decodes them, checks
each label file against its scan, and fits (:func:`app.service.fit_refit`). It then sends the
fitted version back over a pipe; the worker publishes it.

* A domain error in the child (a bad upload) comes back as itself: the same 4xx as before.
* Anything else is a 500; the child logs its traceback.
* The child ends with its job, so the fit's memory goes with it.
* A request that is cancelled (the server shutting down) kills its child.
* A client that disconnects before its child has answered gets nothing published: the child
  is killed at once (the route watches the connection while it waits), one info line is
  logged and ``lidarseg_errors_total{kind="client_disconnect"}`` counted; the access log shows
  status 499. Measured (an audit): an abandoned fused refit ran on for 305 s, then
  published and activated its version, which the client (it saw a failure) would refit again.
* At most ``LIDARSEG_MAX_REFITS`` (default 2) refits run at once per worker (:data:`LIMIT`);
  one more gets 503 with ``Retry-After`` before its upload is read. Measured: three abandoned
  fused refits held 268 MiB each, and nothing bounded their number.

A registration with paired scans (:class:`ProfileJob`) runs the same way: the child decodes the
pairs, checks each scan against its sensor and fits the new profile's Q(r)
(:func:`app.service.fit_profile`); the worker publishes version 1.

With ``LIDARSEG_PIPELINE=thread`` (tests, embedding) the same function runs in the threadpool.
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import math
import time
import traceback
from collections.abc import Awaitable, Callable, Iterator, Sequence
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from typing import Any, TypeVar

import anyio
import numpy as np
from anyio import to_thread
from starlette.types import Receive

from app.api import SafeJSONResponse
from app.api.metrics import count_error
from app.api.pipeline import forkserver_context
from app.config import Settings
from app.errors import LidarSegError, Overloaded
from app.fitting.profile_fit import FittedVersion
from app.formats import decode_labels, decode_scan
from app.scan import Scan
from app.service import ProfilePlan, RefitBases, RefitKind, fit_profile, fit_refit

log = logging.getLogger("lidarseg.refit")

#: One uploaded part: (its name for messages, the scan media type or None for labels, bytes).
RawPart = tuple[str, str | None, bytes]


class RefitCrashed(RuntimeError):
    """A refit failed in a way that is ours to fix (a 500; the child logged the traceback)."""


class RefitAbandoned(Exception):
    """The client disconnected before its refit's child answered: the child was killed and
    nothing is to be published (the route answers :func:`abandoned_response`)."""

    def __init__(self, after_s: float) -> None:
        super().__init__(f"the client left {after_s:.1f} s into the refit")
        #: Seconds from the child's start to the disconnect.
        self.after_s = after_s


#: The status an abandoned refit is logged with (nginx's "client closed request"); nobody
#: reads the answer.
CLIENT_CLOSED = 499
#: Expected length of a refit (seconds) before one has finished in this worker; for
#: ``Retry-After``. The README's fused refit of ``000001`` took 63-101 s, a modes refit 1 s.
DEFAULT_REFIT_S = 10.0
#: Longest ``Retry-After`` a refit refusal gives (seconds).
MAX_RETRY_AFTER_S = 120


class RefitLimit:
    """The refits running in this worker process (event loop thread only: no lock)."""

    #: Weight of the newest finished refit in the running estimate of their length.
    EWMA_WEIGHT = 0.3

    def __init__(self) -> None:
        self._running: dict[int, float] = {}  # token -> start (monotonic)
        self._tokens = itertools.count()
        self.typical_s = DEFAULT_REFIT_S

    @property
    def running(self) -> int:
        return len(self._running)

    def retry_after_s(self) -> int:
        """Whole seconds until the first running refit is expected to end (at least 1)."""
        now = time.monotonic()
        left = min((self.typical_s - (now - t0) for t0 in self._running.values()),
                   default=1.0)
        return int(min(MAX_RETRY_AFTER_S, math.ceil(max(1.0, left))))

    @contextlib.contextmanager
    def hold(self, limit: int) -> Iterator[None]:
        """One of ``limit`` places for the ``with`` block, or :class:`Overloaded` at once."""
        if self.running >= limit:
            retry = self.retry_after_s()
            were = "refit is" if self.running == 1 else "refits are"
            raise Overloaded(
                f"{self.running} {were} already running in this worker (LIDARSEG_MAX_REFITS is "
                f"{limit}); retry in {retry} s", retry_after_s=retry)
        token = next(self._tokens)
        self._running[token] = t0 = time.monotonic()
        finished = False
        try:
            yield
            finished = True
        finally:
            del self._running[token]
            if finished:
                took = time.monotonic() - t0
                self.typical_s += self.EWMA_WEIGHT * (took - self.typical_s)


#: This worker's refits (one per process: module state, like the process-wide metrics).
LIMIT = RefitLimit()


def slot(settings: Settings) -> contextlib.AbstractContextManager[None]:
    """A place among this worker's ``LIDARSEG_MAX_REFITS`` refits for the ``with`` block (its
    upload, fit and publish), or 503 :class:`Overloaded` at once. Taken before the upload is
    read: a refused client has not had it received (each running refit holds its upload)."""
    return LIMIT.hold(settings.max_refits)


def abandoned_response(request_id: str, exc: RefitAbandoned, what: str = "refit"
                       ) -> SafeJSONResponse:
    """Count and log a refit whose client left (see the module docstring); the answer nobody
    reads."""
    count_error("client_disconnect")
    log.info("request %s: the client disconnected %.1f s into its %s; the %s was stopped and "
             "nothing was published", request_id or "unknown", exc.after_s, what, what)
    message = f"the client disconnected before the {what} finished; nothing was published"
    return SafeJSONResponse({"error": message}, status_code=CLIENT_CLOSED)


async def until_disconnected(receive: Receive) -> None:
    """Return once the client has closed its connection. For a request whose body has been
    read: uvicorn's ``receive`` then blocks until the connection is lost (and answers
    ``http.disconnect`` at once from then on), so this notices a disconnect as it happens,
    without polling. Anything else it answers (a pipelined request's data) is ignored."""
    while True:
        message = await receive()
        if message.get("type") == "http.disconnect":
            return
        await anyio.sleep(0.5)  # not expected: do not spin on it


async def disconnected_now(receive: Receive) -> bool:
    """Whether the client has disconnected already, without waiting (as Starlette's
    ``Request.is_disconnected``)."""
    message: dict[str, Any] = {}
    with anyio.CancelScope() as scope:
        scope.cancel()
        message = dict(await receive())
    return message.get("type") == "http.disconnect"


@dataclass(frozen=True)
class RefitJob:
    """Everything a refit needs, as plain data (it is sent to the child process).

    kind: what is refitted. bases: the files it starts from. raw: per set, one
    :data:`RawPart` per name of ``names`` (e.g. scan, labels). max_points: the server's limit
    per scan. ontology: the label files' ids.
    """

    kind: RefitKind
    bases: RefitBases
    raw: list[list[RawPart]]
    names: tuple[str, ...]
    max_points: int
    ontology: str = "rellis"
    request_id: str = field(default="", compare=False)


@dataclass(frozen=True)
class ProfileJob:
    """A registration with paired scans, as plain data: the checked plan, and per set one
    :data:`RawPart` per name of ``names`` (reference scan, labels, new scan, labels)."""

    plan: ProfilePlan
    raw: list[list[RawPart]]
    names: tuple[str, ...]
    max_points: int
    request_id: str = field(default="", compare=False)


Job = TypeVar("Job", RefitJob, ProfileJob)
Result = TypeVar("Result")


def _with_context(exc: LidarSegError, where: str) -> LidarSegError:
    """The same kind of error, its message prefixed with which upload part caused it."""
    return type(exc)(f"{where}: {exc}")


def decode_sets(
    raw: Sequence[Sequence[RawPart]], names: Sequence[str], max_points: int
) -> list[tuple[Any, ...]]:
    """Decode each set's (scan, labels, ...) parts; labels are checked against their scan.

    ``raw`` holds, per set, one :data:`RawPart` per name. Returns per set alternating Scan and
    (N,) uint32 label arrays, in ``names`` order. A bad part raises its domain error, prefixed
    with the set and part it came from.
    """
    sets: list[tuple[Any, ...]] = []
    for i, parts in enumerate(raw, start=1):
        decoded: list[Scan | np.ndarray] = []
        scan: Scan | None = None
        for name, (display, media, data) in zip(names, parts, strict=True):
            where = f"set {i}, part {name!r} ({display})"
            try:
                if media is not None:
                    scan = decode_scan(data, media, max_points=max_points)
                    decoded.append(scan)
                else:
                    n = len(scan) if scan is not None else None
                    decoded.append(decode_labels(data, n_points=n))
            except LidarSegError as exc:
                raise _with_context(exc, where) from exc
        sets.append(tuple(decoded))
    return sets


def run_refit_job(job: RefitJob) -> FittedVersion:
    """Decode the uploads and fit (in whichever process calls it)."""
    sets = decode_sets(job.raw, job.names, job.max_points)
    return fit_refit(job.kind, job.bases, sets, ontology=job.ontology)


def run_profile_job(job: ProfileJob) -> tuple[dict[str, bytes], dict[str, Any]]:
    """Decode the pairs and build the new profile's files and report."""
    sets = decode_sets(job.raw, job.names, job.max_points)
    return fit_profile(job.plan, [(s[0], s[1], s[2], s[3]) for s in sets])


def _child(conn: Connection, run: Callable[[Job], Any], job: Job, log_level: str) -> None:
    """The fit's process: ``run(job)``, send ("ok", result) / ("error", domain error) /
    ("crash", one line) back."""
    from app.logs import configure_logging

    # The server's JSON log lines, here too (a crash's traceback, numpy's warnings).
    configure_logging(log_level)
    result: tuple[str, Any]
    try:
        result = ("ok", run(job))
    except LidarSegError as exc:
        result = ("error", exc)
    except BaseException as exc:
        log.error("request %s: the refit failed:\n%s", job.request_id, traceback.format_exc())
        result = ("crash", f"{type(exc).__name__}: {exc}")
    try:
        conn.send(result)
    except Exception as exc:
        conn.send(("crash", f"the refit's result could not be sent back: {exc}"))
    finally:
        conn.close()


def _wait(conn: Connection) -> tuple[str, Any]:
    try:
        kind, value = conn.recv()
    except (EOFError, OSError):
        # The child died without an answer (killed, e.g. out of memory).
        return "crash", "the refit process ended without an answer"
    return str(kind), value


async def refit(settings: Settings, job: RefitJob,
                client: Receive | None = None) -> FittedVersion:
    """Run a refit where it cannot stall the event loop (see the module docstring).

    ``client``: the request's ASGI ``receive`` (its body read); :class:`RefitAbandoned` when
    the client disconnects before the fit is done."""
    fitted = await _off_loop(settings, run_refit_job, job, client)
    assert isinstance(fitted, FittedVersion)
    return fitted


async def register(settings: Settings, job: ProfileJob, client: Receive | None = None
                   ) -> tuple[dict[str, bytes], dict[str, Any]]:
    """Build a registration with paired scans where it cannot stall the event loop
    (``client`` as for :func:`refit`)."""
    return await _off_loop(settings, run_profile_job, job, client)


T = TypeVar("T")


async def _unless_client_left(wait: Callable[[], Awaitable[T]], client: Receive | None,
                              started: float) -> T:
    """``await wait()``; :class:`RefitAbandoned` as soon as the client disconnects first
    (``wait`` is then cancelled). Its exceptions propagate as they are."""
    if client is None:
        return await wait()
    outcome: list[tuple[bool, Any]] = []
    async with anyio.create_task_group() as tg:

        async def work() -> None:
            try:
                outcome.append((True, await wait()))
            except Exception as exc:  # re-raised below, not as an ExceptionGroup
                outcome.append((False, exc))
            tg.cancel_scope.cancel()

        async def watch() -> None:
            await until_disconnected(client)
            tg.cancel_scope.cancel()

        tg.start_soon(work)
        tg.start_soon(watch)
    if not outcome:
        raise RefitAbandoned(time.monotonic() - started)
    ok, value = outcome[0]
    if not ok:
        raise value
    if await disconnected_now(client):
        # Gone just as the answer came: still nothing to publish.
        raise RefitAbandoned(time.monotonic() - started)
    return value


async def _off_loop(settings: Settings, run: Callable[[Job], Result], job: Job,
                    client: Receive | None = None) -> Result:
    """``run(job)`` in a child process (in the threadpool with LIDARSEG_PIPELINE=thread: there
    a client that leaves stops the wait, not the thread, and its result is dropped)."""
    started = time.monotonic()
    if settings.pipeline == "thread":
        return await _unless_client_left(
            lambda: to_thread.run_sync(run, job, abandon_on_cancel=client is not None),
            client, started)
    ctx = forkserver_context()
    receive, send = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child, args=(send, run, job, settings.log_level),
                       name="lidarseg-refit",
                       daemon=True)
    await to_thread.run_sync(proc.start)
    send.close()
    try:
        kind, value = await _unless_client_left(
            lambda: to_thread.run_sync(_wait, receive, abandon_on_cancel=True), client, started)
    finally:
        # Cancelled (shutdown) or abandoned by its client: the child goes with the request.
        if proc.is_alive():
            proc.kill()
        await to_thread.run_sync(proc.join, 5.0)
        receive.close()
    if kind == "ok":
        return value
    if kind == "error" and isinstance(value, LidarSegError):
        raise value
    raise RefitCrashed(str(value))
