"""Where /segment's CPU work runs: pipeline slots that cannot stall the event loop.

Measured (issue 15), why the default is child processes and not threads: with the pipeline in
the event loop's process, the loop waits whenever a library call holds the GIL — open3d's
normals hold it for their whole call (1.05 s on 200k points), ``np.loadtxt`` in the ascii
PLY decoder for up to 1.4 s at a time, numpy's hash-based ``np.unique`` 0.44 s on 4M values —
so /healthz answered after up to 887 ms, and no thread can be stopped in the middle of such a
call (a CPU budget cannot be enforced; SIGTERM waited for it).

* :class:`ProcessPipeline` (``LIDARSEG_PIPELINE=process``, the default): one child process
  per slot (:mod:`app.api.slot`), started by a forkserver that has the pipeline imported. The
  event loop only moves bytes: the body into the slot's shared memory, a small message over
  the slot's socket, and, when the child's answer is readable (``loop.add_reader``: no thread
  per scan), the encoded labels back out of the shared memory. A scan that uses more than
  ``LIDARSEG_SCAN_CPU_BUDGET_S`` of CPU is ended by killing its child (422 to the client);
  the slot is replaced in the background and rejoins the pool when it is ready.
* :class:`ThreadPipeline` (``LIDARSEG_PIPELINE=thread``): the same jobs in the threadpool,
  for tests and embedding (a service object handed to ``create_app``); no isolation, no budget.

Both hand each slot back to :class:`app.api.admission.Admission` (``on_free``) when it can
take the next scan.
"""

from __future__ import annotations

import asyncio
import contextlib
import ctypes
import logging
import mmap
import multiprocessing
import os
import threading
import time
from collections.abc import Callable
from multiprocessing.connection import Connection
from multiprocessing.context import ForkServerContext
from multiprocessing.process import BaseProcess
from multiprocessing.reduction import recv_handle
from typing import Protocol

from anyio import to_thread

from app.api.jobs import RequestBody, SegmentJob, SegmentOutcome, run_job
from app.config import Settings
from app.errors import LidarSegError, ScanTooExpensive
from app.service import LidarSegService

log = logging.getLogger("lidarseg.pipeline")

#: ``on_free(slot, service_s)``: the slot can take the next scan; service_s for the estimate.
OnFree = Callable[[int, float | None], None]
#: Seconds a new slot may take to load the store before it counts as failed.
SLOT_START_TIMEOUT_S = 120.0
#: How often a waiting request looks at its slot's CPU time (seconds).
_WATCH_S = 0.02
_TICKS = os.sysconf("SC_CLK_TCK")


class PipelineCrashed(RuntimeError):
    """The pipeline failed in a way that is ours to fix (a 500 with the request id).

    ``error_kind`` is the ``kind`` label of ``lidarseg_errors_total`` it is counted under: what
    failed in the pipeline process (``"decoder_failure"``) or ``"internal"``.
    """

    def __init__(self, message: str, error_kind: str = "internal") -> None:
        super().__init__(message)
        self.error_kind = error_kind


class Pipeline(Protocol):
    slots: int

    async def start(self) -> None: ...

    async def run(self, slot: int, body: RequestBody, job: SegmentJob) -> SegmentOutcome: ...

    async def close(self) -> None: ...

    def status(self) -> dict[str, object]: ...


def default_slots(settings: Settings) -> int:
    """``settings.pipeline_slots``, else the usable cores shared by the server's workers, but
    at least 2 per worker (never more than the cores).

    Why at least 2: the kernel hands each new connection to whichever worker accepts first,
    so keep-alive clients are not spread evenly, and a worker cannot lend its slots to another.
    Measured (issue 15, 2 workers x 4 keep-alive clients, OS1-64, 2 cores): with one slot per
    worker 27-39 scans/s and 0.75 core idle (the busier worker's slot had a queue while the
    other core waited); with two, 50-53 scans/s and 0.04 core idle. The slots are below the
    event loops' priority (:data:`app.api.slot.SLOT_NICE`), so the extra ones only share cores
    that would otherwise idle.
    """
    if settings.pipeline_slots is not None:
        return settings.pipeline_slots
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    cores = max(1, cores or 1)
    return min(cores, max(2, cores // settings.server_workers))


def _find_clock_getcpuclockid() -> Callable[..., int] | None:
    try:
        return ctypes.CDLL(None, use_errno=True).clock_getcpuclockid
    except (OSError, AttributeError):
        return None


_clock_getcpuclockid = _find_clock_getcpuclockid()


def process_cpu_s(pid: int) -> float:
    """CPU seconds (user + system, every thread) used so far by process ``pid``.

    Read through the process's CPU-time clock (``clock_getcpuclockid``) where libc has it:
    ~2 us, where opening and parsing ``/proc/<pid>/stat`` took 40-150 us of the event loop
    (measured; it is read two or three times per scan). Both count the same time, the clock
    to the nanosecond rather than to the 10 ms tick. A process that is gone: OSError.
    """
    if _clock_getcpuclockid is not None:
        clock = ctypes.c_int()  # clockid_t
        err = _clock_getcpuclockid(pid, ctypes.byref(clock))
        if err:
            raise OSError(err, os.strerror(err))
        return time.clock_gettime(clock.value)
    with open(f"/proc/{pid}/stat", "rb") as fh:
        stat = fh.read()
    fields = stat[stat.rindex(b")") + 2:].split()  # after "pid (comm) "
    return (int(fields[11]) + int(fields[12])) / _TICKS  # utime, stime


def budget_message(budget_s: float) -> str:
    return (
        f"the scan needed more than the {budget_s:g} s of CPU time one scan may use and was "
        "abandoned; send fewer points, a binary format or an organised scan (the server's "
        "limit is LIDARSEG_SCAN_CPU_BUDGET_S)"
    )


# ---------------------------------------------------------------------------- threads
class ThreadPipeline:
    """Jobs in the threadpool, ``slots`` at a time (the admission keeps to that)."""

    def __init__(self, service: LidarSegService, slots: int, on_free: OnFree) -> None:
        self.service = service
        self.slots = slots
        self.on_free = on_free

    async def start(self) -> None:
        from app.pipeline import scratch

        scratch.set_pool_size(self.slots)

    async def run(self, slot: int, body: RequestBody, job: SegmentJob) -> SegmentOutcome:
        t0 = time.monotonic()
        ok = False
        try:
            out = await to_thread.run_sync(run_job, self.service, body.join(), job)
            ok = True
            return out
        finally:
            self.on_free(slot, time.monotonic() - t0 if ok else None)

    async def close(self) -> None:
        return None

    def status(self) -> dict[str, object]:
        return {"mode": "thread", "slots": self.slots, "ready": self.slots}


# ---------------------------------------------------------------------------- processes
class _Slot:
    def __init__(self, index: int) -> None:
        self.index = index
        self.proc: BaseProcess | None = None
        self.conn: Connection | None = None
        #: The child's shared memory (:mod:`app.api.slot`), None when it has none.
        self.shared: mmap.mmap | None = None
        self.pid = 0
        self.started = 0.0

    def stop(self, timeout_s: float = 2.0) -> None:
        """Ask the child to end, then kill it (blocking)."""
        conn, proc, shared = self.conn, self.proc, self.shared
        self.conn, self.proc, self.pid, self.shared = None, None, 0, None
        if shared is not None:
            with contextlib.suppress(BufferError, ValueError):
                shared.close()
        if conn is not None:
            with contextlib.suppress(OSError, ValueError):
                conn.send(None)
            with contextlib.suppress(OSError):
                conn.close()
        if proc is not None:
            proc.join(timeout_s)
            if proc.is_alive():
                proc.kill()
                proc.join(timeout_s)

    def kill(self) -> None:
        if self.proc is not None and self.proc.is_alive():
            self.proc.kill()
        self.stop(timeout_s=1.0)


class ProcessPipeline:
    """One child process per slot; see the module docstring.

    Args:
        settings: the server's settings (the children build their own service from them).
        slots: number of child processes.
        on_free: called on the event loop when a slot can take the next scan.
    """

    def __init__(self, settings: Settings, slots: int, on_free: OnFree) -> None:
        self.settings = settings
        self.slots = slots
        self.on_free = on_free
        self._ctx: ForkServerContext = forkserver_context()
        self._slots = [_Slot(i) for i in range(slots)]
        self._loop: asyncio.AbstractEventLoop | None = None
        self._closing = False
        self._replacing: set[asyncio.Task[None]] = set()
        self.replaced = 0

    # ------------------------------------------------------------------ lifecycle
    def _spawn(self, slot: _Slot) -> None:
        """Start ``slot``'s child and wait until it has loaded the store (blocking)."""
        from app.api.slot import slot_main

        parent, child = self._ctx.Pipe(duplex=True)
        proc = self._ctx.Process(target=slot_main, args=(child, self.settings, slot.index),
                                 name=f"lidarseg-slot-{slot.index}", daemon=True)
        proc.start()
        child.close()
        shared: mmap.mmap | None = None
        try:
            if not parent.poll(SLOT_START_TIMEOUT_S):
                raise PipelineCrashed(f"pipeline slot {slot.index} did not start in time")
            kind, pid, size = parent.recv()
            if size:
                fd = recv_handle(parent)
                try:
                    shared = mmap.mmap(fd, size)
                finally:
                    os.close(fd)
        except (EOFError, OSError, PipelineCrashed) as exc:
            proc.kill()
            proc.join(5)
            parent.close()
            raise PipelineCrashed(f"pipeline slot {slot.index} failed to start: {exc}") from exc
        assert kind == "ready"
        slot.proc, slot.conn, slot.pid, slot.started = proc, parent, int(pid), time.monotonic()
        slot.shared = shared

    async def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        await asyncio.gather(*(to_thread.run_sync(self._spawn, s) for s in self._slots))
        log.info("pipeline: %d slot process(es) ready, pids %s", self.slots,
                 [s.pid for s in self._slots])

    async def close(self) -> None:
        self._closing = True
        for task in list(self._replacing):
            task.cancel()
        await asyncio.gather(*(to_thread.run_sync(s.stop) for s in self._slots))

    def status(self) -> dict[str, object]:
        ready = sum(1 for s in self._slots if s.proc is not None)
        return {"mode": "process", "slots": self.slots, "ready": ready,
                "pids": [s.pid for s in self._slots if s.pid], "replaced": self.replaced,
                "shared_memory": all(s.shared is not None for s in self._slots if s.pid)}

    def pids(self) -> list[int]:
        return [s.pid for s in self._slots if s.pid]

    def _replace(self, slot: _Slot, reason: str) -> None:
        """Kill ``slot``'s child and start another in the background; the slot goes back to
        the admission only once the new child is ready (called on the event loop)."""
        self.replaced += 1
        log.warning("pipeline slot %d: replacing its process (%s)", slot.index, reason)

        async def replace() -> None:
            delay = 0.5
            while not self._closing:
                try:
                    await to_thread.run_sync(slot.kill)
                    await to_thread.run_sync(self._spawn, slot)
                    self.on_free(slot.index, None)
                    return
                except PipelineCrashed:
                    log.exception("pipeline slot %d: restart failed; retrying", slot.index)
                    await asyncio.sleep(delay)
                    delay = min(delay * 2, 30.0)

        task = asyncio.create_task(replace())
        self._replacing.add(task)
        task.add_done_callback(self._replacing.discard)

    # ------------------------------------------------------------------ one scan
    async def _answered(self, slot: _Slot, conn: Connection, cpu0: float, t0: float) -> bool:
        """Wait until the child's answer is readable (True) or the scan is over its CPU budget
        (False), on the event loop: a reader on the slot's socket, a timer for the budget."""
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[bool] = loop.create_future()
        budget = self.settings.scan_cpu_budget_s
        # A backstop for a child that is starved rather than busy (CPU time stands still).
        wall_limit = max(30.0, 10.0 * budget)
        timer: asyncio.TimerHandle | None = None

        def readable() -> None:
            if not fut.done():
                fut.set_result(True)

        def watch() -> None:
            nonlocal timer
            if fut.done():
                return
            try:
                over = process_cpu_s(slot.pid) - cpu0 > budget
            except (OSError, ValueError):
                over = False  # gone: its socket is readable (EOF) at once
            if over or time.monotonic() - t0 > wall_limit:
                fut.set_result(False)
                return
            timer = loop.call_later(_WATCH_S, watch)

        fd = conn.fileno()
        loop.add_reader(fd, readable)
        timer = loop.call_later(_WATCH_S, watch)
        try:
            return await fut
        finally:
            loop.remove_reader(fd)
            # uvloop leaves the descriptor non-blocking; the Connection's reads and writes
            # (an answer larger than the socket buffer, a body through the pipe) need it
            # blocking.
            os.set_blocking(fd, True)
            if timer is not None:
                timer.cancel()

    async def _converse(self, slot: _Slot, body: RequestBody,
                        job: SegmentJob) -> tuple[str, object, bool]:
        """Send one job to ``slot``'s child and wait for the answer within the CPU budget.
        Returns (kind, payload, recycle) as the child sent it (an ``"ok"`` outcome with its
        content filled in), or ("budget"|"died", None, True)."""
        conn, pid, shared = slot.conn, slot.pid, slot.shared
        if conn is None:
            return "died", None, True
        try:
            cpu0 = process_cpu_s(pid)
            t0 = time.monotonic()
            if shared is not None and body.nbytes <= len(shared):
                body.copy_into(memoryview(shared))
                conn.send((job, body.nbytes))
            else:  # too large for the shared memory: through the pipe, off the event loop
                conn.send((job, -1))
                await to_thread.run_sync(conn.send_bytes, body.join())
            if not await self._answered(slot, conn, cpu0, t0):
                return "budget", None, True
            kind, payload, recycle, where = conn.recv()
            if kind == "ok" and where is not None:
                assert isinstance(payload, SegmentOutcome)
                if where[0] == "shared" and shared is not None:
                    start, length = int(where[1]), int(where[2])
                    payload.content = shared[start:start + length]  # a copy: the slot is reused
                else:
                    payload.content = await to_thread.run_sync(conn.recv_bytes)
            return str(kind), payload, bool(recycle)
        except (EOFError, OSError, ValueError) as exc:
            log.warning("pipeline slot %d: the conversation with its process failed: %r",
                        slot.index, exc)
            return "died", None, True

    async def _conversation(self, slot: _Slot, body: RequestBody,
                            job: SegmentJob) -> tuple[str, object]:
        """:meth:`_converse`, then the slot back to the admission (or replaced)."""
        t0 = time.monotonic()
        kind, payload, recycle = "died", None, True
        try:
            kind, payload, recycle = await self._converse(slot, body, job)
        finally:
            if recycle or kind in ("budget", "died"):
                self._replace(slot, {"budget": "CPU budget exceeded", "died": "it died"}.get(
                    kind, "memory above LIDARSEG_SLOT_MAX_RSS_MIB"))
            else:
                self.on_free(slot.index, time.monotonic() - t0 if kind == "ok" else None)
        return kind, payload

    async def run(self, slot: int, body: RequestBody, job: SegmentJob) -> SegmentOutcome:
        """Segment one scan on ``slot`` (which the caller got from the admission).

        The conversation is shielded: a request cancelled meanwhile (e.g. at shutdown) leaves
        it to finish and hand the slot back, never a slot with an answer still on its way.
        """
        conversation = asyncio.ensure_future(self._conversation(self._slots[slot], body, job))
        kind, payload = await asyncio.shield(conversation)
        if kind == "ok":
            assert isinstance(payload, SegmentOutcome)
            return payload
        if kind == "error":
            assert isinstance(payload, LidarSegError)
            raise payload
        if kind == "budget":
            raise ScanTooExpensive(budget_message(self.settings.scan_cpu_budget_s))
        if kind == "died":
            raise PipelineCrashed(f"the pipeline process of slot {slot} ended during a scan")
        kind_of_crash = payload if isinstance(payload, str) and payload else "internal"
        raise PipelineCrashed(f"the pipeline failed on this scan (slot {slot}): {kind_of_crash}",
                              kind_of_crash)


_CONTEXT_LOCK = threading.Lock()
_CONTEXT: ForkServerContext | None = None


def forkserver_context() -> ForkServerContext:
    """One forkserver per server process, with the pipeline imported before any fork."""
    global _CONTEXT
    with _CONTEXT_LOCK:
        if _CONTEXT is None:
            ctx = multiprocessing.get_context("forkserver")
            assert isinstance(ctx, ForkServerContext)
            ctx.set_forkserver_preload(["app.api.slot"])
            _CONTEXT = ctx
        return _CONTEXT
