"""Bounded work per worker: a fixed number of pipeline slots and a bounded wait for one.

A scan is *admitted* only when its expected wait for a slot is within the bound
(``LIDARSEG_MAX_QUEUE_MS``, or less with the client's ``X-Deadline-Ms``); otherwise it gets
503 with ``Retry-After`` at once, before its body is read. So the scans a worker holds are at
most ``slots`` running plus ``max_waiting`` waiting, whatever the number of clients.

An admitted scan has been uploaded by the time it asks for a slot; estimates can be wrong, so
it may wait somewhat longer than the bound. Without ``X-Deadline-Ms`` it then still gets its
slot, up to :data:`HARD_WAIT_FACTOR` times the bound (a backstop for slots that do not come
back, e.g. a replaced child failing to start). Measured (issue 15, 64 clients on one worker):
refusing it as soon as the bound ran out gave 6-8 % of the 503s, each only after 100-400 ms
(its 2 MiB received and then thrown away), the slowest answers of the run. With
``X-Deadline-Ms`` the client has said when an answer stops being useful, so the scan gets its
503 when the bound runs out.

Everything here runs on the event loop thread (no locks): slots are handed over in FIFO order.
"""

from __future__ import annotations

import asyncio
import collections
import math
import random
import time
from dataclasses import dataclass

from app.errors import InvalidParameter, Overloaded

#: Largest ``X-Deadline-Ms`` accepted (one hour).
MAX_DEADLINE_MS = 3_600_000
#: An admitted scan without ``X-Deadline-Ms`` waits at most this many times its bound.
HARD_WAIT_FACTOR = 2.0  # with the default 100 ms bound: 200 ms


def parse_deadline_ms(value: str | None) -> float | None:
    """``X-Deadline-Ms`` as milliseconds (None when absent); InvalidParameter when not a whole
    number of milliseconds in 1..3,600,000."""
    if value is None:
        return None
    text = value.strip()
    # ASCII digits only: str.isdigit() also accepts "²", which int() refuses.
    if not (text.isascii() and text.isdigit()) or not 1 <= int(text) <= MAX_DEADLINE_MS:
        shown = text if len(text) <= 20 else text[:17] + "..."
        raise InvalidParameter(
            f"header X-Deadline-Ms must be a whole number of milliseconds from 1 to "
            f"{MAX_DEADLINE_MS}, got {shown!a}"  # header bytes arrive as latin-1: escaped
        )
    return float(int(text))


@dataclass
class Ticket:
    """One admitted scan: when it arrived, its wait bound and how long it may wait for a slot at
    the most (seconds; see the module docstring)."""

    arrived: float
    max_wait_s: float
    hard_wait_s: float = math.inf
    #: Set by ``acquire``: the slot (-1 before) and how long it waited for it (seconds).
    slot: int = -1
    waited_s: float = 0.0


class Admission:
    """``slots`` pipeline slots shared by the scans of one worker, with a bounded wait.

    Args:
        slots: pipeline slots (>= 1).
        max_wait_s: the default bound on the wait for a slot (seconds).
        max_waiting: scans admitted but not yet holding a slot, at most.
        prior_service_s: service time assumed before any scan was measured (seconds).
        rng: draws the ``Retry-After`` of capacity refusals (:meth:`retry_after_s`).
    """

    #: Weight of the newest scan in the running service-time estimate.
    EWMA_WEIGHT = 0.2

    def __init__(self, slots: int, max_wait_s: float, max_waiting: int,
                 prior_service_s: float = 0.03, rng: random.Random | None = None) -> None:
        if slots < 1 or max_waiting < 0 or max_wait_s <= 0:
            raise ValueError("slots >= 1, max_waiting >= 0 and max_wait_s > 0 are required")
        self.slots = slots
        self.max_wait_s = max_wait_s
        self.max_waiting = max_waiting
        self.service_s = prior_service_s
        self._rng = rng or random.Random()
        self._free: list[int] = list(range(slots - 1, -1, -1))
        self._waiters: collections.deque[asyncio.Future[int]] = collections.deque()
        #: Admitted scans not yet holding a slot (their bodies may still be arriving).
        self.pending = 0

    # ------------------------------------------------------------------ state
    @property
    def busy(self) -> int:
        """Slots in use (running a scan, or being replaced)."""
        return self.slots - len(self._free)

    @property
    def waiting(self) -> int:
        return sum(1 for w in self._waiters if not w.done())

    def expected_wait_s(self) -> float:
        """Expected wait for a slot of a scan that arrives now (seconds): every admitted scan
        ahead of it, at the current service-time estimate, shared by the slots."""
        ahead = self.pending + self.busy
        if ahead < self.slots:
            return 0.0
        return (ahead - self.slots + 1) * self.service_s / self.slots

    def retry_after_s(self, expected_s: float) -> int:
        """``Retry-After`` of a capacity refusal: whole seconds, drawn uniformly from
        ``[n, 2n + 1]`` with ``n = ceil(max(1, expected_s))``, so that the clients refused
        together do not all come back together.

        Measured (issue 15, 64 clients honouring ``Retry-After: 1``): the clients refused in
        one burst came back in one burst every ~1.1 s, ~60 at a time, and that burst's 503s
        took 140 ms (p50) to reach them (60 bodies of 2 MiB to receive and discard at once),
        the 200s answered during it 250-290 ms, against 6-20 ms and 60-110 ms between bursts.
        """
        n = math.ceil(max(1.0, expected_s))
        return self._rng.randint(n, 2 * n + 1)

    def _refuse(self, expected_s: float, bound_s: float) -> Overloaded:
        return Overloaded(
            f"the server is at capacity: this scan would wait about {expected_s * 1e3:.0f} ms "
            f"for the pipeline, more than the {bound_s * 1e3:.0f} ms allowed; retry later",
            retry_after_s=self.retry_after_s(expected_s),
        )

    # ------------------------------------------------------------------ protocol
    def _check(self, deadline_ms: float | None) -> tuple[float, Overloaded | None]:
        """(the wait bound of a scan arriving now, the refusal it gets or None)."""
        bound = self.max_wait_s
        if deadline_ms is not None:
            bound = min(bound, deadline_ms / 1e3 - self.service_s)
        expected = self.expected_wait_s()
        if deadline_ms is not None and expected > bound and bound < self.max_wait_s:
            return bound, Overloaded(
                f"the answer would take about {(expected + self.service_s) * 1e3:.0f} ms, more "
                f"than the {deadline_ms:.0f} ms of X-Deadline-Ms; retry later or allow more time",
                retry_after_s=math.ceil(max(1.0, expected)),
            )
        if self.pending >= self.max_waiting + max(0, self.slots - self.busy) or expected > bound:
            return bound, self._refuse(expected, max(bound, 0.0))
        return bound, None

    def refusal(self, deadline_ms: float | None = None) -> Overloaded | None:
        """The :class:`Overloaded` that :meth:`admit` would raise now, or None (admits nothing):
        for refusing a scan from its request head alone (:class:`AdmissionGate`)."""
        return self._check(deadline_ms)[1]

    def admit(self, deadline_ms: float | None = None) -> Ticket:
        """Admit a scan arriving now, or raise :class:`Overloaded` at once.

        ``deadline_ms``: the client's whole budget for the answer (``X-Deadline-Ms``); the
        wait may then use only what the expected service time leaves of it.
        """
        now = time.monotonic()
        bound, refused = self._check(deadline_ms)
        if refused is not None:
            raise refused
        self.pending += 1
        hard = bound if deadline_ms is not None else bound * HARD_WAIT_FACTOR
        return Ticket(arrived=now, max_wait_s=bound, hard_wait_s=hard)

    def cancel(self, ticket: Ticket) -> None:
        """Give up an admitted ticket that never asked for a slot (e.g. its body failed)."""
        if ticket.slot < 0:
            self.pending -= 1
            ticket.slot = -2

    async def acquire(self, ticket: Ticket) -> int:
        """A slot for ``ticket``, within what is left of its longest wait, else Overloaded.

        The wait counts from the ticket's arrival, so a slow upload uses it up too;
        ``ticket.waited_s`` is the time spent here (the queue time).
        """
        asked = time.monotonic()
        try:
            if self._free and not self.waiting:
                ticket.slot = self._free.pop()
                return ticket.slot
            left = min(ticket.hard_wait_s, MAX_DEADLINE_MS / 1e3) - (
                time.monotonic() - ticket.arrived)
            if left <= 0:
                raise self._refuse(self.expected_wait_s(), ticket.max_wait_s)
            fut: asyncio.Future[int] = asyncio.get_running_loop().create_future()
            self._waiters.append(fut)
            got = False
            try:
                await asyncio.wait({fut}, timeout=left)
                got = fut.done() and not fut.cancelled()
            finally:
                if not got:
                    # Timed out, or cancelled (the client went away): a slot handed over in
                    # the meantime goes on to the next waiter.
                    if fut.done() and not fut.cancelled():
                        self.release(fut.result(), None)
                    else:
                        fut.cancel()  # release() skips cancelled waiters
            if not got:
                waited = time.monotonic() - ticket.arrived
                raise Overloaded(
                    f"the server is at capacity: this scan waited {waited * 1e3:.0f} ms for the "
                    "pipeline without getting it; retry later",
                    retry_after_s=self.retry_after_s(self.expected_wait_s()),
                )
            ticket.slot = fut.result()
            return ticket.slot
        finally:
            self.pending -= 1
            ticket.waited_s = time.monotonic() - asked

    def release(self, slot: int, service_s: float | None) -> None:
        """Give ``slot`` back (to the first waiter, else the free list); ``service_s`` is the
        scan's service time for the estimate (None: not representative, e.g. a failure)."""
        if service_s is not None and service_s > 0:
            self.service_s += self.EWMA_WEIGHT * (service_s - self.service_s)
        while self._waiters:
            fut = self._waiters.popleft()
            if not fut.done():
                fut.set_result(slot)
                return
        self._free.append(slot)
