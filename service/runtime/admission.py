"""Per-route admission (bulkheads): each route has its own bounded queue and its own concurrency.

A request is admitted on arrival (before its upload is read) or turned away at once with 503 ``queue_full``;
an admitted request waits for one of its route's slots, runs, and gives the slot back. Routes never share
slots, so a burst of scans cannot hold up photos. ``Retry-After`` for every retryable refusal of a route
(``queue_full``, ``worker_lost``) comes from :meth:`RouteAdmission.retry_after_s`: the time the work already
admitted needs, from that route's recent service times.
"""

from __future__ import annotations

import asyncio
import collections
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

from service.errors import ServiceError

RECENT = 32  # service times kept per route for Retry-After
MAX_RETRY_AFTER_S = 600


@dataclass
class RouteStats:
    """Counters the metrics and ``/readyz`` read (plain numbers: only the event loop writes them)."""

    waiting: int = 0
    in_flight: int = 0
    rejected: int = 0
    served: int = 0


class RouteAdmission:
    """One route's bounded queue (``queue_size`` waiting) in front of ``concurrency`` slots.

    Used from the event loop only; jobs that run elsewhere hold their slot through an awaited future.
    """

    def __init__(
        self,
        route: str,
        *,
        concurrency: int,
        queue_size: int,
        fallback_retry_after_s: float,
        on_wait: Callable[[float], None] | None = None,
        on_service: Callable[[float], None] | None = None,
        on_reject: Callable[[], None] | None = None,
    ) -> None:
        if concurrency < 1 or queue_size < 0:
            raise ValueError("concurrency must be >= 1 and queue_size >= 0")
        self.route = route
        self.concurrency = concurrency
        self.queue_size = queue_size
        self.fallback_retry_after_s = fallback_retry_after_s
        self.stats = RouteStats()
        self._recent: collections.deque[float] = collections.deque(maxlen=RECENT)
        self._slots: asyncio.Semaphore | None = None
        self._on_wait = on_wait
        self._on_service = on_service
        self._on_reject = on_reject

    @property
    def full(self) -> bool:
        """Whether the next request would be turned away."""
        return self.stats.waiting + self.stats.in_flight >= self.concurrency + self.queue_size

    def service_time_s(self) -> float | None:
        """Mean of the route's recent service times (None before the first request finished)."""
        return sum(self._recent) / len(self._recent) if self._recent else None

    def retry_after_s(self) -> int:
        """Seconds until the work admitted now should be done: the waiting and running requests at the recent
        mean service time, over the route's slots (the fallback setting before anything finished)."""
        mean = self.service_time_s()
        if mean is None:
            return max(1, math.ceil(self.fallback_retry_after_s))
        ahead = self.stats.waiting + self.stats.in_flight
        return int(min(MAX_RETRY_AFTER_S, max(1, math.ceil(mean * max(1, ahead) / self.concurrency))))

    def queue_full_error(self, detail: str | None = None) -> ServiceError:
        return ServiceError(
            503,
            "queue_full",
            detail or f"the {self.route} queue is full ({self.queue_size} waiting); retry later",
            headers={"Retry-After": str(self.retry_after_s())},
        )

    def admit(self) -> Ticket:
        """Take a place in the queue, or raise 503 ``queue_full`` (with Retry-After) at once."""
        if self.full:
            self.stats.rejected += 1
            if self._on_reject is not None:
                self._on_reject()
            raise self.queue_full_error()
        self.stats.waiting += 1
        return Ticket(self)

    def _semaphore(self) -> asyncio.Semaphore:
        if self._slots is None:  # made on first use, inside the running loop
            self._slots = asyncio.Semaphore(self.concurrency)
        return self._slots


class Ticket:
    """A place in a route's queue; ``async with ticket:`` waits for a slot and holds it for the body.

    :meth:`release` gives the place back without running (the request failed before it was queued for work,
    e.g. a bad upload); it is idempotent and implied by leaving the ``async with`` block.
    """

    def __init__(self, admission: RouteAdmission) -> None:
        self.admission = admission
        self.admitted = time.perf_counter()
        self._state = "waiting"  # waiting -> running -> done
        self._started = 0.0

    async def __aenter__(self) -> Ticket:
        a = self.admission
        if self._state != "waiting":
            raise RuntimeError("ticket already used")
        try:
            await a._semaphore().acquire()
        except BaseException:
            self.release()
            raise
        a.stats.waiting -= 1
        a.stats.in_flight += 1
        self._state = "running"
        self._started = time.perf_counter()
        if a._on_wait is not None:
            a._on_wait(self._started - self.admitted)
        return self

    async def __aexit__(self, exc_type, exc, tb) -> None:
        a = self.admission
        if self._state != "running":
            return
        self._state = "done"
        seconds = time.perf_counter() - self._started
        a.stats.in_flight -= 1
        a._semaphore().release()
        if not (isinstance(exc, ServiceError) and exc.status == 503):  # refusals are no measure of service
            a.stats.served += 1
            a._recent.append(seconds)  # other failures (bad input) held the slot too: they count
        if a._on_service is not None:
            a._on_service(seconds)

    def release(self) -> None:
        if self._state == "waiting":
            self._state = "done"
            self.admission.stats.waiting -= 1
