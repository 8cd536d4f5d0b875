"""The pipeline child process: one slot, one scan at a time, for as long as its parent lives.

Started by :class:`app.api.pipeline.ProcessPipeline` through multiprocessing's *forkserver*,
which imports this module (and with it numpy, onnxruntime, open3d and the pipeline) once, so a
new slot is a fork that only loads the model store (a replaced slot is serving again in well
under a second instead of the ~3 s of a fresh interpreter).

Conversation over one duplex pipe (a Unix socket pair) and the slot's shared memory. The
child creates the shared memory (a ``memfd``, :data:`SHARED_BYTES`) and, after ``("ready",
pid, size)``, passes its file descriptor over the socket; both sides map it once and reuse it
for every scan. Parent -> child: ``(SegmentJob, n)`` with the body in the first ``n`` bytes of
the shared memory, or ``n == -1`` and the body as the next raw message (a body larger than the
shared memory). Child -> parent, per job: ``("ok", SegmentOutcome, recycle, where)``,
``("error", LidarSegError, recycle, None)`` or ``("crash", kind, recycle, None)``, where
``kind`` is the failed exception's ``error_kind`` (e.g. ``"decoder_failure"``) or
``"internal"``: the parent counts the 500 under that kind in ``lidarseg_errors_total``, as if
the pipeline had run in its own process. ``where`` says where the answer's encoded content is
when it is not in the pickled outcome: ``("shared", offset, length)`` in the shared memory
(after the body), or ``("pipe", length)`` as the next raw message. ``recycle`` asks the
parent to replace the child (its memory stayed above ``slot_max_rss_mib``). ``None`` from the
parent, or the pipe closing, ends the child.

Why shared memory (issue 15): pickling the 2 MiB OS1-64 body and the 512 KiB answer through
the pipe cost the worker's event-loop process a thread hop and ~40 pipe-buffer round trips
per scan; the body now crosses as one copy into memory the child reads in place (a
read-only view: the KITTI decoder's arrays are views of it, as they are of ``bytes``).
A ``memfd`` rather than a named ``/dev/shm`` segment: nothing to clean up after a SIGKILL,
and no dependence on the 64 MB ``/dev/shm`` of a default container.

A job names the profile versions its worker serves (:attr:`SegmentJob.versions`): a child
serving another one follows the store's ACTIVE files before the scan.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import logging
import mmap
import os
import pickle
import signal
import time
from multiprocessing.connection import Connection
from multiprocessing.reduction import send_handle

# Imported here so that the forkserver pays for them once (see the module docstring). open3d
# in particular costs ~1.1 s of CPU at import: paid inside a scan's CPU budget it would fail
# the first unorganised scan of every new slot.
import open3d  # noqa: F401

from app.api.jobs import SegmentJob, SegmentOutcome, run_job
from app.config import Settings
from app.errors import HTTP_STATUS, LidarSegError, http_status
from app.pipeline import scratch
from app.service import LidarSegService

log = logging.getLogger("lidarseg.slot")

_PR_SET_PDEATHSIG = 1
#: Scheduling niceness of a slot relative to its worker (CFS: ~3x less CPU share at 5).
SLOT_NICE = 5
_PAGE = os.sysconf("SC_PAGE_SIZE")
#: Size of a slot's shared memory (bytes): a body and its answer up to this (an OS1-64 or
#: OS2-128 scan is 2 MiB, its labels 512 KiB) cross without a copy through the pipe; larger
#: ones take the pipe. Pages are only resident once a scan has touched them.
SHARED_BYTES = 8 << 20
#: An answer at most this long travels inside the pickled reply when it does not fit the
#: shared memory; a longer one follows as its own raw message.
_INLINE_BYTES = 64 << 10
#: Offsets in the shared memory are aligned to this (the answer's start after the body).
_ALIGN = 64


def create_shared(index: int, size: int | None = None) -> tuple[int, mmap.mmap] | None:
    """A ``memfd`` of ``size`` bytes (default :data:`SHARED_BYTES`) and its mapping, or None
    where memfds are unavailable."""
    if not hasattr(os, "memfd_create"):
        return None
    size = SHARED_BYTES if size is None else size
    try:
        fd = os.memfd_create(f"lidarseg-slot-{index}")
        os.ftruncate(fd, size)
        return fd, mmap.mmap(fd, size)
    except OSError:
        log.warning("pipeline slot %d: no shared memory; bodies go through the pipe", index)
        return None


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
    from app.logs import configure_logging
    from app.main import tune_allocator

    tune_allocator()
    configure_logging(settings.log_level)
    scratch.set_pool_size(1)  # one scan at a time: one scratch set
    service = LidarSegService(settings)
    try:
        service.start()
    except Exception:
        log.exception("pipeline slot %d: loading the model store failed", index)
    made = create_shared(index)
    shared = made[1] if made is not None else None
    conn.send(("ready", os.getpid(), len(shared) if shared is not None else 0))
    if made is not None:
        send_handle(conn, made[0], os.getppid())
        os.close(made[0])
    # Read-only, as a ``bytes`` body is: the decoders' zero-copy arrays cannot write into it.
    view = memoryview(shared).toreadonly() if shared is not None else None
    refreshed = time.monotonic()
    while True:
        try:
            if not conn.poll(settings.reload_interval_s):
                refreshed = _refresh(service, index)  # idle: follow newly activated versions
                continue
            msg = conn.recv()
            if msg is None:
                return
            job, n = msg
            body: bytes | memoryview = (view[:n] if n >= 0 and view is not None
                                        else conn.recv_bytes())
        except (EOFError, OSError):
            return  # the parent is gone
        if time.monotonic() - refreshed > settings.reload_interval_s or _behind(service, job):
            refreshed = _refresh(service, index)
        kind, payload = _serve(service, body, job, index)
        del body
        recycle = False
        if rss_mib() > settings.slot_max_rss_mib:
            if libc is not None:
                with contextlib.suppress(AttributeError, OSError):
                    libc.malloc_trim(0)  # give big freed scans back to the kernel first
            recycle = rss_mib() > settings.slot_max_rss_mib
        follow = b""
        where: tuple[object, ...] | None = None
        if kind == "ok" and isinstance(payload, SegmentOutcome):
            where, follow = _place(payload, shared, max(n, 0))
        try:
            conn.send((kind, payload, recycle, where))
            if follow:
                conn.send_bytes(follow)
        except (EOFError, OSError):
            return
        if recycle:
            return


def _place(out: SegmentOutcome, shared: mmap.mmap | None,
           used: int) -> tuple[tuple[object, ...] | None, bytes]:
    """Take ``out.content`` out of the pickled reply: into ``shared`` after the first ``used``
    bytes (the body) when it fits, else as a raw message after the reply when it is large.
    Returns (``where`` for the reply, the bytes to send after it)."""
    content = out.content
    start = -(-used // _ALIGN) * _ALIGN
    if shared is not None and start + len(content) <= len(shared):
        shared[start:start + len(content)] = content
        out.content = b""
        return ("shared", start, len(content)), b""
    if len(content) > _INLINE_BYTES:
        out.content = b""
        return ("pipe", len(content)), content
    return None, b""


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


def _serve(service: LidarSegService, body: bytes | memoryview, job: SegmentJob,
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
