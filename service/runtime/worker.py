"""The pipeline worker process: loads one route's models and runs that route's jobs, one at a time.

Started by :class:`service.runtime.workers.WorkerPool` (``spawn``: a fresh interpreter, no state shared with
the API process). It gets jobs as ``(result_id, (job name, *args))`` over its pipe (the job one of
:data:`service.runtime.jobs.PIPELINE_JOBS`: the route's own, or its refit), where ``args`` name the input by file path
(uploads are on disk already; a scan is never pickled), and answers ``progress``, then ``done`` with the
:class:`service.runtime.jobs.Outcome` or ``failed`` with the HTTP error, mapped here by the one mapping
(:func:`service.errors.as_service_error`). Its own onnxruntime sessions sit behind its own dynamic batchers.
It exits when the pipe closes (the API process went away) or on a ``None`` message.
"""

from __future__ import annotations

import ctypes
import logging
import os
import signal
import sys
import threading
from multiprocessing.connection import Connection
from typing import Any

from piano.errors import PianoError
from piano.model import PianoModel
from service.config import Settings
from service.errors import as_service_error, model_unavailable
from service.runtime.batcher import DynamicBatcher
from service.runtime.memory import MemoryBudget
from service.runtime.pipelines import Pipelines

log = logging.getLogger("piano_serve")

_PR_SET_PDEATHSIG, _PR_SET_NAME = 1, 15


class WorkerContext:
    """What :mod:`service.runtime.jobs` needs to run a job here: the settings, the PIANO model and the pipelines."""

    def __init__(self, settings: Settings, route: str) -> None:
        self.settings = settings
        self.model: PianoModel | None = None
        self.pipelines: Pipelines | None = None
        self.errors: dict[str, str] = {}
        self.info: dict[str, Any] = {}
        # This process runs one job at a time: its budget refuses a volume that can never fit (413); the
        # pool's size bounds how many are decoded at once.
        self.memory = MemoryBudget(settings.memory_budget_bytes, settings.retry_after_s)
        self._batchers: list[DynamicBatcher] = []
        try:
            self.model = PianoModel.load(settings.model_path)
        except PianoError as exc:
            self.errors["piano_model"] = exc.message
            return
        self.pipelines = Pipelines(settings, self.model, self._make_batcher, routes=(route,))
        self.errors.update(self.pipelines.errors)
        self.info.update(self.pipelines.info)

    def _make_batcher(self, infer, name: str) -> DynamicBatcher:
        batcher = DynamicBatcher.from_settings(infer, name, self.settings)
        self._batchers.append(batcher)
        return batcher

    def require_model(self) -> PianoModel:
        if self.model is None:
            raise model_unavailable(self.errors.get("piano_model", "the PIANO model is not loaded"))
        return self.model

    def close(self) -> None:
        for batcher in self._batchers:
            batcher.close()


def _linux_process_setup(name: str) -> None:
    """Name the process (``ps``/``top`` show ``piano-mri-0``) and have the kernel kill it with its parent, so
    that a killed API process leaves no worker behind even mid-job (Linux; elsewhere the pipe's EOF does)."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_NAME, name.encode()[:15], 0, 0, 0)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    except (OSError, AttributeError):
        pass


def worker_main(conn: Connection, settings: Settings, route: str, name: str) -> None:
    """The worker's life: load, say ``ready`` (with what loaded and what did not), then serve jobs."""
    _linux_process_setup(name)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the API process's to handle; it closes the workers
    if route == "mri" and settings.mri_worker_nice:
        os.nice(settings.mri_worker_nice)
    logging.basicConfig(
        level=settings.log_level.upper(), stream=sys.stderr, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    from service.log_privacy import keep_identifiers_out_of_logs
    from service.runtime.jobs import PIPELINE_JOBS

    keep_identifiers_out_of_logs(logging.getLogger().level)  # this process decodes and writes the DICOM

    context = WorkerContext(settings, route)
    conn.send(("ready", context.info, context.errors))
    lock = threading.Lock()  # progress may be reported from the pipeline's threads

    def send(message: tuple) -> None:
        with lock:
            conn.send(message)

    try:
        while True:
            try:
                message = conn.recv()
            except (EOFError, OSError):
                return
            if message is None:
                return
            result_id, (name, *args) = message
            send(("done", result_id, _run(PIPELINE_JOBS[name], context, result_id, tuple(args), send)))
    finally:
        context.close()


def _run(job, context: WorkerContext, result_id: str, args: tuple, send) -> Any:
    """Run one job; its outcome, or the failure as ``(status, code, detail, headers)`` (None: unexpected)."""

    def progress(stage: str, fraction: float) -> None:
        send(("progress", result_id, stage, float(fraction)))

    try:
        return job(context, result_id, *args, progress)
    except Exception as exc:
        error = as_service_error(exc, context.settings.retry_after_s)
        if error is None:
            log.error("unexpected %s in a %s job", type(exc).__name__, job.__name__, exc_info=exc)
            return Failure(None)
        return Failure((error.status, error.code, error.detail, error.headers))
    finally:
        context.memory.release(result_id)


class Failure:
    """A job's expected failure as plain data (pickled back to the API process)."""

    def __init__(self, error: tuple[int, str, str, dict[str, str]] | None) -> None:
        self.error = error
