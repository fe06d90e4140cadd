"""A pool of pipeline worker processes for one route, supervised from the API process.

Each worker (:mod:`service.runtime.worker`) is a spawned process with its own models; one supervising thread
per worker hands it jobs from the pool's queue and follows its replies (the thread blocks in ``recv``, which
releases the GIL, so the event loop is not held up). A worker that dies, mid-job or idle (``kill -9``, the
out-of-memory killer), is noticed at once through its pipe: its job fails with
:class:`service.errors.WorkerLostError` (503 ``worker_lost`` + Retry-After; the input may have caused the crash,
so it is not run again) and a fresh worker takes its place.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import queue
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any

from service.config import Settings
from service.errors import ServiceError, WorkerLostError
from service.runtime.worker import Failure, worker_main

log = logging.getLogger("piano_serve")

_mp = multiprocessing.get_context("spawn")  # never fork a process that runs threads
Progress = Callable[[str, float], None]


@dataclass
class _Task:
    result_id: str
    args: tuple
    progress: Progress
    future: Future = field(default_factory=Future)


class _Worker:
    """One worker process and the parent's end of its pipe."""

    def __init__(self, settings: Settings, route: str, name: str) -> None:
        self.conn, child = _mp.Pipe(duplex=True)
        self.process = _mp.Process(target=worker_main, args=(child, settings, route, name), name=name, daemon=True)
        self.process.start()
        child.close()  # only the child holds its end now: its death reads as EOF here

    def wait_ready(self, timeout_s: float) -> tuple[dict[str, Any], dict[str, str]]:
        if not self.conn.poll(timeout_s):
            raise TimeoutError(f"the worker did not load its models within {timeout_s:g} s")
        kind, info, errors = self.conn.recv()  # EOFError: it died while loading
        assert kind == "ready"
        return info, errors

    @property
    def pid(self) -> int | None:
        return self.process.pid

    def stop(self, timeout_s: float = 5.0) -> None:
        with contextlib.suppress(OSError):
            self.conn.send(None)
        self.process.join(timeout_s)
        if self.process.is_alive():
            self.process.kill()
            self.process.join(timeout_s)
        self.conn.close()


class WorkerPool:
    """``size`` workers for ``route``; :meth:`submit` queues a job and returns a future of its outcome."""

    def __init__(self, route: str, size: int, settings: Settings) -> None:
        self.route = route
        self.size = size
        self.settings = settings
        self.info: dict[str, Any] = {}
        self.errors: dict[str, str] = {}
        self.replaced = 0  # workers started again after one died
        self._tasks: queue.SimpleQueue[_Task | None] = queue.SimpleQueue()
        self._workers: list[_Worker | None] = [None] * size
        self._ready = [threading.Event() for _ in range(size)]
        self._closed = False
        self._threads = [
            threading.Thread(target=self._supervise, args=(i,), name=f"worker-{route}-{i}", daemon=True)
            for i in range(size)
        ]

    # -- API process side ------------------------------------------------------------------------------------

    def start(self) -> None:
        """Start every worker and wait until each has loaded its models (or failed to: see ``errors``)."""
        for thread in self._threads:
            thread.start()
        deadline = time.monotonic() + self.settings.worker_start_timeout_s + 5.0
        for event in self._ready:
            event.wait(max(0.0, deadline - time.monotonic()))

    @property
    def alive(self) -> int:
        """Workers running now (loaded or loading)."""
        return sum(1 for w in self._workers if w is not None and w.process.is_alive())

    def submit(self, result_id: str, args: tuple, progress: Progress) -> Future:
        """Queue a job; the future resolves to its :class:`service.runtime.jobs.Outcome` or fails with its error."""
        task = _Task(result_id, args, progress)
        if self._closed:
            task.future.set_exception(ServiceError(503, "shutting_down", "the service is shutting down"))
        else:
            self._tasks.put(task)
        return task.future

    def close(self) -> None:
        """Stop the workers after their current job; queued jobs fail with 503 ``shutting_down``."""
        self._closed = True
        for _ in self._threads:
            self._tasks.put(None)
        for thread in self._threads:
            thread.join(10.0)
        while True:
            try:
                task = self._tasks.get_nowait()
            except queue.Empty:
                break
            if task is not None and task.future.set_running_or_notify_cancel():
                task.future.set_exception(ServiceError(503, "shutting_down", "the service is shutting down"))

    # -- supervising threads ---------------------------------------------------------------------------------

    def _start_worker(self, index: int) -> _Worker | None:
        name = f"piano-{self.route}-{index}"
        worker = _Worker(self.settings, self.route, name)
        self._workers[index] = worker
        try:
            info, errors = worker.wait_ready(self.settings.worker_start_timeout_s)
        except (EOFError, OSError, TimeoutError) as exc:
            log.error("%s worker %d did not start: %s", self.route, index, exc)
            self.errors.setdefault(self.route, f"a {self.route} worker process did not start: {exc}")
            worker.stop()
            return None
        finally:
            self._ready[index].set()
        if not self.info:
            self.info.update(info)
        self.errors.update(errors)
        return worker

    def _supervise(self, index: int) -> None:
        worker = self._start_worker(index)
        while True:
            task = self._tasks.get()
            if task is None:
                break
            if not task.future.set_running_or_notify_cancel():
                continue
            if worker is None or not worker.process.is_alive():  # died while idle, or never started
                worker = self._replace(index, worker)
                if worker is None:
                    task.future.set_exception(WorkerLostError(f"no {self.route} worker could be started"))
                    continue
            if self._run(worker, task):
                continue
            log.error("%s worker %d (pid %s) died during a job; starting another", self.route, index, worker.pid)
            task.future.set_exception(WorkerLostError(f"the {self.route} worker running this job died"))
            worker = self._replace(index, worker)
        if worker is not None:
            worker.stop()

    def _replace(self, index: int, worker: _Worker | None) -> _Worker | None:
        if worker is not None:
            worker.stop(timeout_s=1.0)
        if self._closed:
            return None
        self.replaced += 1
        return self._start_worker(index)

    def _run(self, worker: _Worker, task: _Task) -> bool:
        """Send the job and follow it to its end; False if the worker died on the way."""
        try:
            worker.conn.send((task.result_id, task.args))
            while True:
                message = worker.conn.recv()
                if message[0] == "progress":
                    task.progress(message[2], message[3])
                    continue
                outcome = message[2]
                if isinstance(outcome, Failure):
                    task.future.set_exception(_failure_error(outcome))
                else:
                    task.future.set_result(outcome)
                return True
        except (EOFError, OSError):
            return False


def _failure_error(failure: Failure) -> Exception:
    if failure.error is None:
        return RuntimeError("the job failed unexpectedly (see the worker's log)")
    status, code, detail, headers = failure.error
    return ServiceError(status, code, detail, headers=headers)
