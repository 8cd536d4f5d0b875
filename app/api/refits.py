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

A registration with paired scans (:class:`ProfileJob`) runs the same way: the child decodes the
pairs, checks each scan against its sensor and fits the new profile's Q(r)
(:func:`app.service.fit_profile`); the worker publishes version 1.

With ``LIDARSEG_PIPELINE=thread`` (tests, embedding) the same function runs in the threadpool.
"""

from __future__ import annotations

import logging
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from typing import Any, TypeVar

import numpy as np
from anyio import to_thread

from app.api.pipeline import forkserver_context
from app.config import Settings
from app.errors import LidarSegError
from app.fitting.profile_fit import FittedVersion
from app.formats import decode_labels, decode_scan
from app.scan import Scan
from app.service import ProfilePlan, RefitBases, RefitKind, fit_profile, fit_refit

log = logging.getLogger("lidarseg.refit")

#: One uploaded part: (its name for messages, the scan media type or None for labels, bytes).
RawPart = tuple[str, str | None, bytes]


class RefitCrashed(RuntimeError):
    """A refit failed in a way that is ours to fix (a 500; the child logged the traceback)."""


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


async def refit(settings: Settings, job: RefitJob) -> FittedVersion:
    """Run a refit where it cannot stall the event loop (see the module docstring)."""
    fitted = await _off_loop(settings, run_refit_job, job)
    assert isinstance(fitted, FittedVersion)
    return fitted


async def register(settings: Settings, job: ProfileJob) -> tuple[dict[str, bytes], dict[str, Any]]:
    """Build a registration with paired scans where it cannot stall the event loop."""
    return await _off_loop(settings, run_profile_job, job)


async def _off_loop(settings: Settings, run: Callable[[Job], Result], job: Job) -> Result:
    """``run(job)`` in a child process (in the threadpool with LIDARSEG_PIPELINE=thread)."""
    if settings.pipeline == "thread":
        return await to_thread.run_sync(run, job)
    ctx = forkserver_context()
    receive, send = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child, args=(send, run, job, settings.log_level),
                       name="lidarseg-refit",
                       daemon=True)
    await to_thread.run_sync(proc.start)
    send.close()
    try:
        kind, value = await to_thread.run_sync(_wait, receive, abandon_on_cancel=True)
    finally:
        if proc.is_alive():
            proc.kill()
        await to_thread.run_sync(proc.join, 5.0)
        receive.close()
    if kind == "ok":
        return value
    if kind == "error" and isinstance(value, LidarSegError):
        raise value
    raise RefitCrashed(str(value))
