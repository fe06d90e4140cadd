"""A dynamic batcher in the style of Triton's, in front of any :class:`piano.runtime.Infer`.

Callers submit named arrays with a leading batch axis (one or more rows each). One worker thread takes the
oldest request, waits at most ``max_queue_delay`` for more requests with the same input signature (names,
trailing shapes, dtypes) until ``max_batch_size`` rows are gathered, runs one model call on the concatenated
batch and hands every caller its own slice of each output. The queue is bounded: when it is full,
:meth:`DynamicBatcher.submit` raises :class:`QueueFullError` at once (the service answers 503 with
Retry-After) instead of letting latency grow without limit.

The batcher is itself an ``Infer`` (``batcher(inputs) -> outputs``, blocking), so pipelines call it exactly
as they would call the model; async code awaits :meth:`DynamicBatcher.submit`'s future instead.
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field

import numpy as np

from piano.errors import InvalidInputError
from piano.runtime import Infer

Arrays = dict[str, np.ndarray]


class QueueFullError(Exception):
    """The batcher's queue is full; retry later."""

    def __init__(self, name: str, retry_after_s: float) -> None:
        super().__init__(f"the {name} model queue is full; retry in {retry_after_s:g} s")
        self.name = name
        self.retry_after_s = retry_after_s


class BatcherClosedError(Exception):
    """The batcher was shut down before the request ran."""


@dataclass
class _Request:
    inputs: Arrays
    rows: int
    signature: tuple
    future: Future = field(default_factory=Future)
    enqueued: float = field(default_factory=time.perf_counter)


def signature(inputs: Arrays) -> tuple:
    """What requests must share to be batched together: input names, trailing shapes and dtypes."""
    return tuple(sorted((name, a.shape[1:], a.dtype.str) for name, a in inputs.items()))


def rows_of(inputs: Arrays, name: str = "the model") -> int:
    """The common leading batch size of ``inputs``.

    Raises:
        InvalidInputError: inputs without one common batch size >= 1.
    """
    rows = {a.shape[0] if a.ndim else -1 for a in inputs.values()}
    if len(rows) != 1 or min(rows) < 1:
        raise InvalidInputError(f"inputs to {name} need one common batch size >= 1, got {sorted(rows)}")
    return rows.pop()


def run_concatenated(infer: Infer, requests: list[Arrays], rows: list[int]) -> list[Arrays]:
    """One model call on the requests (same signature) stacked along the batch axis; each request gets its own
    ``rows`` of every output."""
    inputs = requests[0] if len(requests) == 1 else {k: np.concatenate([r[k] for r in requests]) for k in requests[0]}
    outputs = infer(inputs)
    answers, offset = [], 0
    for n in rows:
        answers.append({name: out[offset : offset + n] for name, out in outputs.items()})
        offset += n
    return answers


def run_grouped(infer: Infer, requests: list[Arrays]) -> list[Arrays]:
    """:func:`run_concatenated` once per group of requests with the same :func:`signature`, answers in the
    requests' order (contiguous copies: they leave the process)."""
    answers: list[Arrays | None] = [None] * len(requests)
    groups: dict[tuple, list[int]] = {}
    for i, request in enumerate(requests):
        groups.setdefault(signature(request), []).append(i)
    for members in groups.values():
        outs = run_concatenated(infer, [requests[i] for i in members], [rows_of(requests[i]) for i in members])
        for i, out in zip(members, outs, strict=True):
            answers[i] = {name: np.ascontiguousarray(a) for name, a in out.items()}
    return answers  # type: ignore[return-value]


def batch_policy(settings) -> tuple[int, float]:
    """``(max_batch_size, max_queue_delay_s)`` of the service's settings (``service.config.Settings``): 1 and
    0 when batching is off. The in-process batcher and the Ray replicas both take it from here."""
    if not settings.batching:
        return 1, 0.0
    return settings.max_batch_size, settings.max_queue_delay_ms / 1000.0


class DynamicBatcher:
    """Bounded queue + one worker thread forming batches for ``infer``.

    Args:
        infer: the model call (an :class:`piano.runtime.OnnxModel` or any ``Infer``).
        name: used in errors and metrics.
        max_batch_size: most rows per model call; 1 turns batching off (every request its own call).
        max_queue_delay_s: how long the oldest request may wait for more to join its batch.
        max_queue_size: most requests waiting; beyond it :meth:`submit` raises :class:`QueueFullError`.
        retry_after_s: the wait suggested to callers turned away.
        on_batch: called after each model call with ``(rows, requests, seconds)`` (metrics).
    """

    def __init__(
        self,
        infer: Infer,
        *,
        name: str = "model",
        max_batch_size: int = 32,
        max_queue_delay_s: float = 0.002,
        max_queue_size: int = 256,
        retry_after_s: float = 1.0,
        on_batch: Callable[[int, int, float], None] | None = None,
    ) -> None:
        if max_batch_size < 1 or max_queue_size < 1 or max_queue_delay_s < 0:
            raise ValueError("max_batch_size and max_queue_size must be >= 1, max_queue_delay_s >= 0")
        self.infer = infer
        self.name = name
        self.max_batch_size = max_batch_size
        self.max_queue_delay_s = max_queue_delay_s
        self.max_queue_size = max_queue_size
        self.retry_after_s = retry_after_s
        self.on_batch = on_batch
        self._queue: collections.deque[_Request] = collections.deque()
        self._cond = threading.Condition()
        self._closed = False
        self._worker = threading.Thread(target=self._run, name=f"batcher-{name}", daemon=True)
        self._worker.start()

    @classmethod
    def from_settings(
        cls, infer: Infer, name: str, settings, on_batch: Callable[[int, int, float], None] | None = None
    ) -> DynamicBatcher:
        """A batcher with the service's configured policy (``service.config.Settings``; batch size 1 when
        batching is off)."""
        max_batch_size, max_queue_delay_s = batch_policy(settings)
        return cls(
            infer,
            name=name,
            max_batch_size=max_batch_size,
            max_queue_delay_s=max_queue_delay_s,
            max_queue_size=settings.max_queue_size,
            retry_after_s=settings.retry_after_s,
            on_batch=on_batch,
        )

    # -- callers ---------------------------------------------------------------------------------------------

    @property
    def input_names(self) -> list[str] | None:
        """The wrapped model's inputs, where it says (:attr:`piano.runtime.OnnxModel.input_names`)."""
        return getattr(self.infer, "input_names", None)

    @property
    def queue_depth(self) -> int:
        """Requests waiting (not counting the batch being run)."""
        return len(self._queue)

    def submit(self, inputs: Arrays) -> Future:
        """Queue one request; the future resolves to its outputs (its own rows only).

        Raises:
            QueueFullError: the queue holds ``max_queue_size`` requests already.
            InvalidInputError: inputs without a common leading batch axis.
        """
        inputs = {name: np.ascontiguousarray(a) for name, a in inputs.items()}
        request = _Request(inputs=inputs, rows=rows_of(inputs, self.name), signature=signature(inputs))
        with self._cond:
            if self._closed:
                raise BatcherClosedError(f"the {self.name} batcher is shut down")
            if len(self._queue) >= self.max_queue_size:
                raise QueueFullError(self.name, self.retry_after_s)
            self._queue.append(request)
            self._cond.notify()
        return request.future

    def __call__(self, inputs: Arrays) -> Arrays:
        """Blocking ``Infer``: submit and wait for this caller's outputs."""
        return self.submit(inputs).result()

    def close(self, timeout: float = 5.0) -> None:
        """Stop the worker; requests still queued fail with :class:`BatcherClosedError`."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        self._worker.join(timeout)
        with self._cond:
            pending, self._queue = list(self._queue), collections.deque()
        for request in pending:
            if not request.future.done():
                request.future.set_exception(BatcherClosedError(f"the {self.name} batcher is shut down"))

    # -- worker ----------------------------------------------------------------------------------------------

    def _take_batch(self) -> list[_Request] | None:
        """Block until a batch is formed (or the batcher closes, then None)."""
        with self._cond:
            while not self._queue and not self._closed:
                self._cond.wait()
            if self._closed:
                return None
            first = self._queue.popleft()
            batch, rows = [first], first.rows
            deadline = first.enqueued + self.max_queue_delay_s
            while rows < self.max_batch_size:
                joined = self._join_waiting(batch, first.signature, rows)
                rows += joined
                if rows >= self.max_batch_size:
                    break
                remaining = deadline - time.perf_counter()
                if remaining <= 0 or self._closed:
                    break
                self._cond.wait(remaining)
            return batch

    def _join_waiting(self, batch: list[_Request], signature: tuple, rows: int) -> int:
        """Move queued requests that fit (same signature, rows within the limit) into ``batch``; rows added."""
        added = 0
        keep: collections.deque[_Request] = collections.deque()
        while self._queue:
            request = self._queue.popleft()
            if request.signature == signature and rows + added + request.rows <= self.max_batch_size:
                batch.append(request)
                added += request.rows
            else:
                keep.append(request)
                if rows + added >= self.max_batch_size:
                    break
        keep.extend(self._queue)
        self._queue = keep
        return added

    def _run(self) -> None:
        while True:
            batch = self._take_batch()
            if batch is None:
                return
            self._run_batch(batch)

    def _run_batch(self, batch: list[_Request]) -> None:
        batch = [r for r in batch if r.future.set_running_or_notify_cancel()]
        if not batch:
            return
        start = time.perf_counter()
        try:
            answers = run_concatenated(self.infer, [r.inputs for r in batch], [r.rows for r in batch])
        except BaseException as exc:  # every caller of the batch learns of the failure
            for request in batch:
                request.future.set_exception(exc)
            return
        seconds = time.perf_counter() - start
        for request, answer in zip(batch, answers, strict=True):
            request.future.set_result(answer)
        if self.on_batch is not None:
            self.on_batch(sum(r.rows for r in batch), len(batch), seconds)
