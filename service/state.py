"""What one running service holds: settings, the PIANO model, the layer's batcher, per-route admission, the
pipeline worker pools (or, in thread mode, the pipelines themselves), the store, jobs and thread pools.

Built once at start-up (:meth:`ServiceState.start`, off the event loop) and torn down at shutdown. MRI and
photo jobs run in their route's worker processes (:class:`service.runtime.workers.WorkerPool`), or in thread
mode in a job thread pool; their status lives in memory while they run and their outcome (``result.json`` or
``error.json``) in the store.
"""

from __future__ import annotations

import logging
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

from piano.errors import PianoError
from piano.model import PianoModel
from service.config import Settings
from service.errors import ServiceError, as_service_error, model_unavailable
from service.metrics import Metrics
from service.results import result_url
from service.runtime.admission import RouteAdmission
from service.runtime.batcher import DynamicBatcher
from service.runtime.layer import load_layer
from service.runtime.memory import MemoryBudget
from service.runtime.pipelines import Pipelines
from service.storage.store import LocalDiskStore, ResultStore
from service.storage.uploads import sweep_orphan_uploads

log = logging.getLogger("piano_serve")

PIPELINE_ROUTES = ("mri", "rgb")  # the routes whose work runs in worker processes
ROUTES = (*PIPELINE_ROUTES, "layer")


@dataclass
class Job:
    """An accepted request being worked on."""

    id: str
    kind: str
    status: str = "queued"  # queued | running
    progress: float = 0.0
    stage: str = "queued"
    created: float = field(default_factory=time.time)

    def update(self, stage: str, progress: float) -> None:
        self.status = "running"
        self.stage = stage
        self.progress = max(self.progress, min(1.0, progress))

    def status_doc(self) -> dict[str, Any]:
        """The 202 answer while the job runs (the single process's routes and the Ray replicas alike)."""
        return {
            "id": self.id,
            "kind": self.kind,
            "status": self.status,
            "progress": round(self.progress, 3),
            "stage": self.stage,
            "status_url": result_url(self.id),
        }


def open_store(settings: Settings) -> ResultStore:
    """The configured result store: local disk (the embedded default) or an S3-compatible bucket."""
    if settings.store_backend == "s3":
        from service.storage.s3 import S3Store  # boto3 is needed only when an S3 store is configured

        return S3Store.from_settings(settings)
    return LocalDiskStore(settings.store_dir, ttl_s=settings.store_ttl_s, max_bytes=settings.store_max_bytes)


class ServiceState:
    """The live parts of the service (see the module docstring)."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.metrics = Metrics()
        self.model: PianoModel | None = None
        self.layer: DynamicBatcher | None = None
        self.layer_info: dict[str, Any] = {}
        self.pipelines: Pipelines | None = None
        self.load_errors: dict[str, str] = {}
        self.store: ResultStore = open_store(settings)
        settings.upload_dir.mkdir(parents=True, exist_ok=True)
        sweep_orphan_uploads(settings.upload_dir)  # what a crashed process left there
        self.executor = ThreadPoolExecutor(settings.worker_threads, thread_name_prefix="piano-work")
        self.post_executor = ThreadPoolExecutor(settings.post_threads, thread_name_prefix="piano-post")
        self.job_pool: ThreadPoolExecutor | None = None  # thread mode: where the pipelines run
        self.pools: dict = {}  # process mode: route -> service.runtime.workers.WorkerPool
        self.admission = {
            route: RouteAdmission(
                route,
                concurrency=settings.route_concurrency(route),
                queue_size=settings.route_queue_size(route),
                fallback_retry_after_s=settings.retry_after_s,
                **self.metrics.route_observers(route),
            )
            for route in ROUTES
        }
        for route, admission in self.admission.items():
            self.metrics.track_route(route, admission.stats)
        self.jobs: dict[str, Job] = {}
        self.memory = MemoryBudget(settings.memory_budget_bytes, settings.retry_after_s)
        self.background: set = set()  # asynchronous jobs' asyncio tasks, referenced until they end
        self._jobs_lock = threading.Lock()
        self._batchers: list[DynamicBatcher] = []
        self.started = False

    # -- lifecycle -----------------------------------------------------------------------------------------

    def make_batcher(self, infer, name: str) -> DynamicBatcher:
        """A batcher for one model with the configured policy (batch size 1 when batching is off)."""
        batcher = DynamicBatcher.from_settings(infer, name, self.settings, self.metrics.batch_observer(name))
        self.metrics.track_queue(name, lambda: batcher.queue_depth)
        self._batchers.append(batcher)
        return batcher

    def start(self) -> None:
        """Load the model, the layer and the pipelines; failures are recorded, not raised (see /readyz)."""
        s = self.settings
        try:
            self.model = PianoModel.load(s.model_path)
        except PianoError as exc:
            self.load_errors["piano_model"] = exc.message
            log.error("PIANO model not loaded: %s", exc.message)
            self.started = True
            return
        try:
            infer, self.layer_info = load_layer(self.model, s.layer_backend, s.layer_onnx, s.onnx_threads)
            self.layer = self.make_batcher(infer, "piano_layer")
        except (ServiceError, PianoError) as exc:
            self.load_errors["piano_layer"] = getattr(exc, "detail", None) or str(exc)
            log.error("PIANO layer not loaded: %s", self.load_errors["piano_layer"])
        if s.pipeline_mode == "process":
            self._start_pools()
        else:
            self.pipelines = Pipelines(s, self.model, self.make_batcher)
            self.load_errors.update(self.pipelines.errors)
            threads = sum(self.admission[route].concurrency for route in PIPELINE_ROUTES)
            self.job_pool = ThreadPoolExecutor(max(threads, s.max_concurrent_jobs), thread_name_prefix="piano-job")
        self.store.sweep()
        self.started = True

    def _start_pools(self) -> None:
        from service.runtime.workers import WorkerPool

        pools = {
            route: WorkerPool(route, self.admission[route].concurrency, self.settings) for route in PIPELINE_ROUTES
        }
        starters = [threading.Thread(target=pool.start) for pool in pools.values()]  # load side by side
        for thread in starters:
            thread.start()
        for thread in starters:
            thread.join()
        for route, pool in pools.items():
            self.pools[route] = pool
            self.metrics.track_workers(route, lambda pool=pool: pool.alive)  # type: ignore[misc]
            self.load_errors.update(pool.errors)

    def close(self) -> None:
        for pool in self.pools.values():
            pool.close()
        for batcher in self._batchers:
            batcher.close()
        self.executor.shutdown(wait=False, cancel_futures=True)
        self.post_executor.shutdown(wait=False, cancel_futures=True)
        if self.job_pool is not None:
            self.job_pool.shutdown(wait=False, cancel_futures=True)

    # -- readiness -----------------------------------------------------------------------------------------

    def models_info(self) -> dict[str, Any]:
        info: dict[str, Any] = {}
        if self.model is not None:
            info["piano"] = {"sha256": self.model.sha256, "n_shape": 10}
        if self.layer is not None:
            info["piano_layer"] = {**self.layer_info, "max_batch_size": self.layer.max_batch_size}
        if self.pipelines is not None:
            info.update(self.pipelines.info)
        for pool in self.pools.values():
            info.update(pool.info)
        return info

    def route_unavailable(self, route: str) -> str | None:
        """Why ``route`` cannot take work now (models missing, still loading, queue full); None if it can."""
        if not self.started:
            return "the service is still loading"
        if self.model is None:
            return self.load_errors.get("piano_model", "the PIANO model is not loaded")
        if route == "layer":
            reason = None if self.layer is not None else self.load_errors.get("piano_layer", "no PIANO layer")
        else:
            reason = self.load_errors.get(route)
            pool = self.pools.get(route)
            if reason is None and pool is not None and pool.alive == 0:
                reason = f"no {route} worker process is running"
        if reason is None and self.admission[route].full:
            reason = f"the {route} queue is full"
        return reason

    def require_route(self, route: str) -> None:
        """Raise 503 ``model_unavailable`` when the route's models did not load."""
        self.require_model()
        if route != "layer" and route in self.load_errors:
            raise model_unavailable(self.load_errors[route])

    def run_pipeline(self, route: str, job: Job, args: tuple, name: str | None = None) -> Future:
        """Start the job ``name`` (:data:`service.runtime.jobs.PIPELINE_JOBS`; default: the route's own) on ``args``
        (the input file's path first) where ``route``'s pipeline runs; a future of its
        :class:`service.runtime.jobs.Outcome`.
        Process mode: in one of the route's workers; thread mode: in the job thread pool."""
        name = name or route
        pool = self.pools.get(route)
        if pool is not None:
            return pool.submit(job.id, (name, *args), job.update)
        from service.runtime.jobs import PIPELINE_JOBS

        assert self.job_pool is not None, "start() first"
        return self.job_pool.submit(PIPELINE_JOBS[name], self, job.id, *args, job.update)

    def require_model(self) -> PianoModel:
        if self.model is None:
            raise model_unavailable(self.load_errors.get("piano_model", "the PIANO model is still loading"))
        return self.model

    def require_layer(self) -> DynamicBatcher:
        self.require_model()
        if self.layer is None:
            raise model_unavailable(self.load_errors.get("piano_layer", "the PIANO layer is not loaded"))
        return self.layer

    # -- jobs ----------------------------------------------------------------------------------------------

    def new_job(self, job_id: str, kind: str) -> Job:
        """Record an admitted job (admission, per route, has bounded how many there are)."""
        job = Job(job_id, kind)
        with self._jobs_lock:
            self.jobs[job_id] = job
        self.metrics.jobs_in_flight.inc()
        return job

    def end_job(self, job_id: str) -> None:
        self.memory.release(job_id)
        with self._jobs_lock:
            if self.jobs.pop(job_id, None) is not None:
                self.metrics.jobs_in_flight.dec()

    def job(self, job_id: str) -> Job | None:
        with self._jobs_lock:
            return self.jobs.get(job_id)


__all__ = ["PIPELINE_ROUTES", "ROUTES", "Job", "ServiceState", "as_service_error", "open_store"]
