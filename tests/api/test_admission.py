"""The admission (app.api.admission) on its own: bounded waits, FIFO hand-over, refusals."""

from __future__ import annotations

import asyncio
import random

import pytest

from app.api.admission import HARD_WAIT_FACTOR, Admission, parse_deadline_ms
from app.errors import InvalidParameter, Overloaded


def test_an_expected_wait_over_the_bound_is_refused_at_once() -> None:
    adm = Admission(slots=1, max_wait_s=0.1, max_waiting=8, prior_service_s=0.06)
    adm.admit()  # gets the free slot
    adm.admit()  # waits about 60 ms
    with pytest.raises(Overloaded) as exc:
        adm.admit()  # would wait about 120 ms
    assert exc.value.retry_after_s >= 1 and "capacity" in str(exc.value)


def test_an_admitted_scan_without_deadline_gets_its_slot_after_its_bound() -> None:
    """Estimates can be wrong: a scan already uploaded waits past its bound (up to
    HARD_WAIT_FACTOR times) instead of a late 503."""

    async def main() -> float:
        adm = Admission(slots=1, max_wait_s=0.2, max_waiting=8, prior_service_s=0.001)
        first = adm.admit()
        slot = await adm.acquire(first)
        second = adm.admit()
        loop = asyncio.get_running_loop()
        loop.call_later(0.28, adm.release, slot, 0.28)  # the first scan takes 280 ms
        assert await adm.acquire(second) == slot
        return second.waited_s

    waited = asyncio.run(main())
    assert 0.25 <= waited < 0.2 * HARD_WAIT_FACTOR


def test_an_admitted_scan_waits_no_longer_than_the_backstop() -> None:
    async def main() -> None:
        adm = Admission(slots=1, max_wait_s=0.02, max_waiting=8, prior_service_s=0.001)
        await adm.acquire(adm.admit())  # never released
        ticket = adm.admit()
        with pytest.raises(Overloaded, match="waited"):
            await adm.acquire(ticket)
        assert 0.02 * HARD_WAIT_FACTOR * 0.9 <= ticket.waited_s < 1.0
        assert adm.pending == 0

    asyncio.run(main())


def test_with_a_deadline_the_scan_is_refused_when_its_bound_runs_out() -> None:
    async def main() -> None:
        adm = Admission(slots=1, max_wait_s=1.0, max_waiting=8, prior_service_s=0.001)
        await adm.acquire(adm.admit())
        ticket = adm.admit(deadline_ms=50)
        with pytest.raises(Overloaded):
            await adm.acquire(ticket)
        assert ticket.waited_s < 0.2

    asyncio.run(main())


def test_slots_go_to_waiters_in_arrival_order() -> None:
    async def main() -> list[int]:
        adm = Admission(slots=1, max_wait_s=1.0, max_waiting=8, prior_service_s=0.001)
        slot = await adm.acquire(adm.admit())
        order: list[int] = []

        async def wait(i: int) -> None:
            got = await adm.acquire(adm.admit())
            order.append(i)
            adm.release(got, 0.001)

        tasks = [asyncio.create_task(wait(i)) for i in range(4)]
        await asyncio.sleep(0.01)
        adm.release(slot, 0.001)
        await asyncio.gather(*tasks)
        assert adm.busy == 0
        return order

    assert asyncio.run(main()) == [0, 1, 2, 3]


def test_retry_after_of_capacity_refusals_is_spread() -> None:
    adm = Admission(slots=1, max_wait_s=0.1, max_waiting=8, prior_service_s=0.06,
                    rng=random.Random(0))
    assert {adm.retry_after_s(0.2) for _ in range(200)} == {1, 2, 3}
    assert {adm.retry_after_s(2.5) for _ in range(400)} == set(range(3, 8))


@pytest.mark.parametrize(("header", "shown"), [
    ("0", "'0'"), ("3600001", "'3600001'"), ("1.5", "'1.5'"), ("²", r"'\xb2'"),
    # Header bytes arrive decoded as latin-1: UTF-8 "é" is shown as its two bytes, escaped.
    ("Ã©", r"'\xc3\xa9'"),
])
def test_a_bad_deadline_header_is_echoed_in_ascii(header: str, shown: str) -> None:
    with pytest.raises(InvalidParameter) as exc:
        parse_deadline_ms(header)
    assert str(exc.value).endswith(f"got {shown}") and str(exc.value).isascii()
