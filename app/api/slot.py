"""The pipeline child process: one slot, one scan at a time, for as long as its parent lives.

Started by :class:`app.api.pipeline.ProcessPipeline` through multiprocessing's *forkserver*,
which imports this module (and with it numpy, onnxruntime, open3d and the pipeline) once, so a
new slot is a fork that only loads the model store (a replaced slot is serving again in well
under a second instead of the ~3 s of a fresh interpreter).

Conversation over one duplex pipe, parent -> child: ``(SegmentJob)`` then the body as raw
bytes; child -> parent: ``("ready", pid)`` once, then per job ``("ok", SegmentOutcome,
recycle)``, ``("error", LidarSegError, recycle)`` or ``("crash", kind, recycle)``, where
``kind`` is the failed exception's ``error_kind`` (e.g. ``"decoder_failure"``) or
``"internal"``: the parent counts the 500 under that kind in ``lidarseg_errors_total``, as if
the pipeline had run in its own process. ``recycle`` asks the parent to replace the child (its
memory stayed above ``slot_max_rss_mib``). ``None`` from the parent, or the pipe closing, ends
the child.

A job names the profile versions its worker serves (:attr:`SegmentJob.versions`): a child
serving another one follows the store's ACTIVE files before the scan.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import logging
import os
import pickle
import signal
import time
from multiprocessing.connection import Connection

# Imported here so that the forkserver pays for them once (see the module docstring). open3d
# in particular costs ~1.1 s of CPU at import: paid inside a scan's CPU budget it would fail
# the first unorganised scan of every new slot.
import open3d  # noqa: F401

from app.api.jobs import SegmentJob, run_job
from app.config import Settings
from app.errors import HTTP_STATUS, LidarSegError, http_status
from app.pipeline import scratch
from app.service import LidarSegService

log = logging.getLogger("lidarseg.slot")

_PR_SET_PDEATHSIG = 1
#: Scheduling niceness of a slot relative to its worker (CFS: ~3x less CPU share at 5).
SLOT_NICE = 5
_PAGE = os.sysconf("SC_PAGE_SIZE")


def _libc() -> ctypes.CDLL | None:
    name = ctypes.util.find_library("c")
    return ctypes.CDLL(name) if name else None


def _die_with_parent(libc: ctypes.CDLL | None) -> None:
    """SIGKILL this process when its parent (the forkserver) dies: the forkserver exits as
    soon as the server worker that started it is gone, even after a SIGKILL."""
    if libc is not None:
        with contextlib.suppress(AttributeError, OSError):
            libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)


def rss_mib() -> float:
    """Resident memory of this process (MiB)."""
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * _PAGE / (1 << 20)


def portable_error(exc: LidarSegError) -> LidarSegError:
    """``exc`` if it survives pickling, else a plain error of the same HTTP status, text and
    ``details`` (an error whose ``__init__`` takes more than the message does not unpickle)."""
    try:
        pickle.loads(pickle.dumps(exc))
        return exc
    except Exception:
        status = http_status(exc)
        base = next((cls for cls, s in HTTP_STATUS.items() if s == status), LidarSegError)
        plain = base(str(exc))
        details = getattr(exc, "details", None)
        if isinstance(details, dict):
            plain.details = details  # type: ignore[attr-defined]
        return plain


def slot_main(conn: Connection, settings: Settings, index: int) -> None:
    """Serve scans from ``conn`` until the parent says stop or goes away."""
    libc = _libc()
    _die_with_parent(libc)
    # Ctrl-C reaches the whole process group: the parent decides when slots end.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # A little below the event loop's priority: when the cores are all busy, /healthz and the
    # admission decisions (answers in microseconds) still get their share first.
    with contextlib.suppress(OSError):
        os.nice(SLOT_NICE)
    from app.main import configure_logging, tune_allocator

    tune_allocator()
    configure_logging(settings.log_level)
    scratch.set_pool_size(1)  # one scan at a time: one scratch set
    service = LidarSegService(settings)
    try:
        service.start()
    except Exception:
        log.exception("pipeline slot %d: loading the model store failed", index)
    conn.send(("ready", os.getpid()))
    refreshed = time.monotonic()
    while True:
        try:
            if not conn.poll(settings.reload_interval_s):
                refreshed = _refresh(service, index)  # idle: follow newly activated versions
                continue
            job = conn.recv()
            if job is None:
                return
            body = conn.recv_bytes()
        except (EOFError, OSError):
            return  # the parent is gone
        if time.monotonic() - refreshed > settings.reload_interval_s or _behind(service, job):
            refreshed = _refresh(service, index)
        reply = _serve(service, body, job, index)
        del body
        recycle = False
        if rss_mib() > settings.slot_max_rss_mib:
            if libc is not None:
                with contextlib.suppress(AttributeError, OSError):
                    libc.malloc_trim(0)  # give big freed scans back to the kernel first
            recycle = rss_mib() > settings.slot_max_rss_mib
        try:
            conn.send((*reply, recycle))
        except (EOFError, OSError):
            return
        if recycle:
            return


def _refresh(service: LidarSegService, index: int) -> float:
    """Follow the store's ACTIVE files; returns when (monotonic seconds)."""
    try:
        service.refresh()
    except Exception:
        log.exception("pipeline slot %d: refreshing the profiles failed", index)
    return time.monotonic()


def _behind(service: LidarSegService, job: SegmentJob) -> bool:
    """True when the worker serves a profile version this slot does not (e.g. one activated
    through the worker a moment ago)."""
    serving = service.registry.serving()
    for name, version in job.versions:
        seg = serving.get(name)
        if seg is None or seg.version != version:
            return True
    return False


def crash_kind(exc: BaseException) -> str:
    """The ``kind`` label a pipeline failure is counted under: the exception's own
    ``error_kind`` (``app.formats.DecoderFailure``: ``"decoder_failure"``), else ``"internal"``."""
    kind = getattr(exc, "error_kind", None)
    return kind if isinstance(kind, str) and kind else "internal"


def _serve(service: LidarSegService, body: bytes, job: SegmentJob,
           index: int) -> tuple[str, object]:
    try:
        return "ok", run_job(service, body, job)
    except LidarSegError as exc:
        return "error", portable_error(exc)
    except Exception as exc:
        # The traceback stays in this log, under the request id the client gets; the parent
        # gets the kind to count it under.
        log.exception("request %s: unhandled error in pipeline slot %d", job.request_id, index)
        return "crash", crash_kind(exc)
