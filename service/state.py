"""What one running service holds: settings, the PIANO model, batchers, pipelines, store, jobs, thread pools.

Built once at start-up (:meth:`ServiceState.start`, off the event loop) and torn down at shutdown.
Jobs (MRI, photo, async layer requests) run in a bounded thread pool; their status lives in memory while
they run and their outcome (``result.json`` or ``error.json``) in the store.
"""

from __future__ import annotations

import logging
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

from piano.errors import PianoError
from piano.model import PianoModel
from service.batcher import DynamicBatcher, QueueFullError
from service.config import Settings
from service.errors import ServiceError, from_piano_error, model_unavailable
from service.layer import load_layer
from service.memory import MemoryBudget
from service.metrics import Metrics
from service.pipelines import Pipelines
from service.store import LocalDiskStore, ResultStore, StoreFullError
from service.uploads import sweep_orphan_uploads

log = logging.getLogger("piano_serve")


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


def open_store(settings: Settings) -> ResultStore:
    """The configured result store: local disk (the embedded default) or an S3-compatible bucket."""
    if settings.store_backend == "s3":
        from service.store_s3 import S3Store  # boto3 is needed only when an S3 store is configured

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
        self.job_pool = ThreadPoolExecutor(settings.max_concurrent_jobs, thread_name_prefix="piano-job")
        self.jobs: dict[str, Job] = {}
        self.memory = MemoryBudget(settings.memory_budget_bytes, settings.retry_after_s)
        self._jobs_lock = threading.Lock()
        self._batchers: list[DynamicBatcher] = []
        self.started = False

    # -- lifecycle -----------------------------------------------------------------------------------------

    def make_batcher(self, infer, name: str) -> DynamicBatcher:
        """A batcher for one model with the configured policy (batch size 1 when batching is off)."""
        s = self.settings
        batcher = DynamicBatcher(
            infer,
            name=name,
            max_batch_size=s.max_batch_size if s.batching else 1,
            max_queue_delay_s=s.max_queue_delay_ms / 1000.0 if s.batching else 0.0,
            max_queue_size=s.max_queue_size,
            retry_after_s=s.retry_after_s,
            on_batch=self.metrics.batch_observer(name),
        )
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
        self.pipelines = Pipelines(s, self.model, self.make_batcher)
        self.load_errors.update(self.pipelines.errors)
        self.store.sweep()
        self.started = True

    def close(self) -> None:
        for batcher in self._batchers:
            batcher.close()
        self.executor.shutdown(wait=False, cancel_futures=True)
        self.post_executor.shutdown(wait=False, cancel_futures=True)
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
        return info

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
        with self._jobs_lock:
            if len(self.jobs) >= 4 * self.settings.max_concurrent_jobs:
                raise ServiceError(
                    503,
                    "queue_full",
                    "too many jobs in progress; retry later",
                    headers={"Retry-After": str(self.settings.retry_after_s)},
                )
            job = Job(job_id, kind)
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


def as_service_error(exc: BaseException, retry_after_s: int) -> ServiceError | None:
    """The HTTP error for an expected failure (None: unexpected, a 500)."""
    if isinstance(exc, ServiceError):
        return exc
    if isinstance(exc, PianoError):
        return from_piano_error(exc)
    if isinstance(exc, QueueFullError):
        return ServiceError(503, "queue_full", str(exc), headers={"Retry-After": str(retry_after_s)})
    if isinstance(exc, StoreFullError):
        return ServiceError(507, "store_full", str(exc))
    return None
