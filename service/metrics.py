"""Prometheus metrics: request counts and latencies per route, batch sizes, queue depths, jobs in flight, and
per admission route (mri, rgb, layer) queue depth, in-flight jobs, wait and service times, rejections, workers.

Each app gets its own registry (several apps in one test process do not collide); ``/metrics`` serves it.
The middleware is plain ASGI (no per-request objects beyond a timer) so it costs microseconds.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client.exposition import CONTENT_TYPE_LATEST
from starlette.types import ASGIApp, Message, Receive, Scope, Send

log = logging.getLogger("piano_serve")

LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 120.0)
_METHODS = frozenset({"GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS"})
BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128, 256)


class Metrics:
    """The service's metric families, registered in a private registry."""

    content_type = CONTENT_TYPE_LATEST

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.requests = Counter(
            "piano_http_requests", "HTTP requests", ["method", "route", "status"], registry=self.registry
        )
        self.latency = Histogram(
            "piano_http_request_duration_seconds",
            "HTTP request latency (until the response is sent)",
            ["method", "route"],
            buckets=LATENCY_BUCKETS,
            registry=self.registry,
        )
        self.batch_size = Histogram(
            "piano_batch_size", "rows per model call", ["model"], buckets=BATCH_BUCKETS, registry=self.registry
        )
        self.batch_requests = Histogram(
            "piano_batch_requests", "requests per model call", ["model"], buckets=BATCH_BUCKETS, registry=self.registry
        )
        self.batch_seconds = Histogram(
            "piano_batch_duration_seconds",
            "model call time",
            ["model"],
            buckets=LATENCY_BUCKETS,
            registry=self.registry,
        )
        self.queue_depth = Gauge("piano_queue_depth", "requests waiting per model", ["model"], registry=self.registry)
        self.queue_rejected = Counter(
            "piano_queue_rejected", "requests turned away with 503 (queue full)", ["model"], registry=self.registry
        )
        self.jobs_in_flight = Gauge("piano_jobs_in_flight", "MRI/RGB/layer jobs running", registry=self.registry)
        r = self.registry
        self.route_queue = Gauge("piano_route_queue_depth", "requests waiting for a slot", ["route"], registry=r)
        self.route_in_flight = Gauge("piano_route_in_flight", "requests holding a slot", ["route"], registry=r)
        self.route_rejected = Counter(
            "piano_route_rejected", "requests turned away with 503 queue_full", ["route"], registry=r
        )
        self.route_wait = Histogram(
            "piano_route_wait_seconds", "admission to slot", ["route"], buckets=LATENCY_BUCKETS, registry=r
        )
        self.route_service = Histogram(
            "piano_route_service_seconds", "time holding a slot", ["route"], buckets=LATENCY_BUCKETS, registry=r
        )
        self.route_workers = Gauge("piano_route_workers", "worker processes alive", ["route"], registry=r)

    def batch_observer(self, model: str) -> Callable[[int, int, float], None]:
        """A callback for :class:`service.runtime.batcher.DynamicBatcher`'s ``on_batch``."""
        size, requests, seconds = (
            self.batch_size.labels(model),
            self.batch_requests.labels(model),
            self.batch_seconds.labels(model),
        )

        def observe(rows: int, n_requests: int, duration: float) -> None:
            size.observe(rows)
            requests.observe(n_requests)
            seconds.observe(duration)

        return observe

    def track_queue(self, model: str, depth: Callable[[], int]) -> None:
        self.queue_depth.labels(model).set_function(depth)

    def route_observers(self, route: str) -> dict[str, Callable]:
        """``on_wait`` / ``on_service`` / ``on_reject`` for :class:`service.runtime.admission.RouteAdmission`."""
        return {
            "on_wait": self.route_wait.labels(route).observe,
            "on_service": self.route_service.labels(route).observe,
            "on_reject": self.route_rejected.labels(route).inc,
        }

    def track_route(self, route: str, stats) -> None:
        """Read a route's :class:`service.runtime.admission.RouteStats` at scrape time."""
        self.route_queue.labels(route).set_function(lambda: stats.waiting)
        self.route_in_flight.labels(route).set_function(lambda: stats.in_flight)

    def track_workers(self, route: str, alive: Callable[[], int]) -> None:
        self.route_workers.labels(route).set_function(alive)

    def render(self) -> bytes:
        return generate_latest(self.registry)

    def serve_on_port(self, host: str, port: int) -> Callable[[], None]:
        """Serve this registry at ``http://host:port/metrics`` from a thread (METRICS_PORT); returns its stop."""
        from prometheus_client import start_http_server

        server, thread = start_http_server(port, addr=host, registry=self.registry)

        def stop() -> None:
            server.shutdown()
            server.server_close()
            thread.join(5)

        return stop


class MetricsMiddleware:
    """Counts, times and logs every HTTP request by route template.

    Never by raw path, query or body: ids, file names and DICOM headers are personal data, so nothing a client
    sent reaches the metric labels or the log line (method, route template, status, duration).
    """

    def __init__(self, app: ASGIApp, metrics: Metrics) -> None:
        self.app = app
        self.metrics = metrics
        self._children: dict[tuple, tuple] = {}

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        status = 500

        async def send_wrapper(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        finally:
            route = scope.get("route")
            template = getattr(route, "path", None) or "unmatched"
            method = scope.get("method", "?")
            # Only known methods as label values: a client must not be able to mint new series.
            key = (method if method in _METHODS else "other", template, status)
            children = self._children.get(key)
            if children is None:  # labels() takes a lock and builds the key; do it once per series
                children = self._children[key] = (
                    self.metrics.requests.labels(key[0], template, str(status)),
                    self.metrics.latency.labels(key[0], template),
                )
            elapsed = time.perf_counter() - start
            children[0].inc()
            children[1].observe(elapsed)
            if log.isEnabledFor(logging.INFO):
                log.info("%s %s %d %.1fms", method, template, status, elapsed * 1e3)
