"""Per-route admission: a bounded queue in front of a fixed number of slots, Retry-After from service times."""

from __future__ import annotations

import asyncio

import pytest

from service.errors import ServiceError
from service.runtime import admission as admission_module
from service.runtime.admission import RouteAdmission


class FakeClock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_queue_bound_slots_and_retry_after(monkeypatch):
    clock = FakeClock()
    monkeypatch.setattr(admission_module.time, "perf_counter", clock)
    route = RouteAdmission("mri", concurrency=2, queue_size=3, fallback_retry_after_s=4)

    async def scenario() -> None:
        tickets = [route.admit() for _ in range(5)]  # 2 slots + 3 waiting
        with pytest.raises(ServiceError) as refused:
            route.admit()
        assert refused.value.status == 503 and refused.value.code == "queue_full"
        assert refused.value.headers["Retry-After"] == "4"  # nothing finished yet: the configured fallback
        assert route.stats.rejected == 1 and route.stats.waiting == 5

        entered: list[int] = []

        async def run(i: int, seconds: float) -> None:
            async with tickets[i]:
                entered.append(i)
                await gate[i].wait()
                clock.now += seconds

        gate = [asyncio.Event() for _ in tickets]
        tasks = [asyncio.create_task(run(i, 10.0)) for i in range(5)]
        await asyncio.sleep(0)
        assert sorted(entered) == [0, 1] and route.stats.in_flight == 2 and route.stats.waiting == 3
        gate[0].set()
        await asyncio.sleep(0.01)
        assert entered == [0, 1, 2]  # first come, first served
        # One request served in 10 s; 4 admitted ahead over 2 slots: 20 s until they are done.
        assert route.service_time_s() == pytest.approx(10.0)
        assert route.retry_after_s() == 20
        for event in gate:
            event.set()
        await asyncio.gather(*tasks)
        assert route.stats.in_flight == 0 and route.stats.waiting == 0 and route.stats.served == 5
        route.admit().release()  # a place given back without running
        assert route.stats.waiting == 0

    asyncio.run(scenario())


def test_failed_job_frees_its_slot():
    route = RouteAdmission("rgb", concurrency=1, queue_size=0, fallback_retry_after_s=1)

    async def scenario() -> None:
        with pytest.raises(ValueError):
            async with route.admit():
                raise ValueError("bad photo")
        async with route.admit():
            assert route.stats.in_flight == 1

    asyncio.run(scenario())
