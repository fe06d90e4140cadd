"""The dynamic batcher: batch formation, per-caller slices, bounded queue, errors, shutdown."""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from piano.errors import InvalidInputError
from service.runtime.batcher import BatcherClosedError, DynamicBatcher, QueueFullError


class RecordingModel:
    """A model that adds 1 to ``x`` and 10 to ``y`` and records its batch sizes."""

    def __init__(self, delay_s: float = 0.0) -> None:
        self.batches: list[int] = []
        self.delay_s = delay_s
        self.gate = threading.Event()
        self.gate.set()
        self.entered = threading.Event()  # set once a batch has reached the model

    def __call__(self, inputs):
        self.entered.set()
        self.gate.wait(5)
        self.batches.append(inputs["x"].shape[0])
        if self.delay_s:
            time.sleep(self.delay_s)
        return {"x1": inputs["x"] + 1, "y10": inputs["y"] + 10}


def test_each_caller_gets_its_own_rows_and_batches_form():
    model = RecordingModel(delay_s=0.01)
    batcher = DynamicBatcher(model, max_batch_size=16, max_queue_delay_s=0.05, max_queue_size=100)
    try:

        def call(i: int):
            rows = 1 + i % 3
            x = np.full((rows, 4), i, np.float32)
            y = np.full((rows, 2), -i, np.float32)
            out = batcher({"x": x, "y": y})
            return i, rows, out

        with ThreadPoolExecutor(24) as pool:
            outs = list(pool.map(call, range(24)))
        for i, rows, out in outs:
            assert out["x1"].shape == (rows, 4) and np.all(out["x1"] == i + 1)
            assert out["y10"].shape == (rows, 2) and np.all(out["y10"] == 10 - i)
        assert sum(model.batches) == sum(1 + i % 3 for i in range(24))
        assert max(model.batches) > 3, f"no batching happened: {model.batches}"
        assert max(model.batches) <= 16
    finally:
        batcher.close()


def test_batch_size_one_never_batches():
    model = RecordingModel(delay_s=0.002)
    batcher = DynamicBatcher(model, max_batch_size=1, max_queue_delay_s=0.0)
    try:
        with ThreadPoolExecutor(8) as pool:
            list(pool.map(lambda i: batcher({"x": np.zeros((1, 2)), "y": np.zeros((1, 1))}), range(16)))
        assert model.batches == [1] * 16
    finally:
        batcher.close()


def test_different_signatures_are_not_mixed():
    model = RecordingModel()
    model.gate.clear()
    batcher = DynamicBatcher(model, max_batch_size=8, max_queue_delay_s=0.05)
    try:
        first = batcher.submit({"x": np.zeros((1, 2)), "y": np.zeros((1, 1))})  # blocks the worker at the gate
        # Wait until it is in the model, not a fixed time: a sleep as long as the batcher's queue delay let the
        # worker still be collecting when the others arrived (seen once in CI: batches [3, 4]).
        assert model.entered.wait(5)
        futures = [batcher.submit({"x": np.zeros((1, 2 + i % 2)), "y": np.zeros((1, 1))}) for i in range(6)]
        model.gate.set()
        first.result(5)
        shapes = sorted(f.result(5)["x1"].shape for f in futures)
        assert shapes == [(1, 2)] * 3 + [(1, 3)] * 3
        assert sorted(model.batches) == [1, 3, 3]
    finally:
        batcher.close()


def test_full_queue_refuses_at_once():
    model = RecordingModel()
    model.gate.clear()
    batcher = DynamicBatcher(model, max_batch_size=1, max_queue_size=2, retry_after_s=3)
    try:
        running = batcher.submit({"x": np.zeros((1, 1)), "y": np.zeros((1, 1))})
        assert model.entered.wait(5)  # the worker holds this one at the gate; the queue is empty again
        queued = [batcher.submit({"x": np.zeros((1, 1)), "y": np.zeros((1, 1))}) for _ in range(2)]
        with pytest.raises(QueueFullError) as info:
            batcher.submit({"x": np.zeros((1, 1)), "y": np.zeros((1, 1))})
        assert info.value.retry_after_s == 3
        model.gate.set()
        for f in [running, *queued]:
            assert f.result(5)["x1"].shape == (1, 1)
    finally:
        batcher.close()


def test_model_errors_reach_every_caller_of_the_batch():
    def broken(inputs):
        raise RuntimeError("model failed")

    batcher = DynamicBatcher(broken, max_batch_size=4, max_queue_delay_s=0.02)
    try:
        futures = [batcher.submit({"x": np.zeros((1, 1))}) for _ in range(3)]
        for f in futures:
            with pytest.raises(RuntimeError, match="model failed"):
                f.result(5)
        # The worker survives a failing batch.
        batcher.infer = lambda inputs: {"x": inputs["x"]}
        assert batcher({"x": np.ones((2, 1))})["x"].shape == (2, 1)
    finally:
        batcher.close()


def test_inputs_need_a_common_batch_axis():
    batcher = DynamicBatcher(lambda i: i)
    try:
        with pytest.raises(InvalidInputError):
            batcher.submit({"x": np.zeros((2, 1)), "y": np.zeros((3, 1))})
        with pytest.raises(InvalidInputError):
            batcher.submit({"x": np.zeros((0, 1))})
    finally:
        batcher.close()


def test_close_fails_queued_requests():
    model = RecordingModel()
    model.gate.clear()
    batcher = DynamicBatcher(model, max_batch_size=1)
    running = batcher.submit({"x": np.zeros((1, 1)), "y": np.zeros((1, 1))})
    assert model.entered.wait(5)
    queued = batcher.submit({"x": np.zeros((1, 1)), "y": np.zeros((1, 1))})
    closer = threading.Thread(target=batcher.close, kwargs={"timeout": 0.2})
    closer.start()
    closer.join(2)
    model.gate.set()
    with pytest.raises(BatcherClosedError):
        queued.result(5)
    running.result(5)
    with pytest.raises(BatcherClosedError):
        batcher.submit({"x": np.zeros((1, 1))})


def test_oversized_request_runs_alone():
    model = RecordingModel()
    batcher = DynamicBatcher(model, max_batch_size=4, max_queue_delay_s=0.01)
    try:
        out = batcher({"x": np.zeros((10, 1)), "y": np.zeros((10, 1))})
        assert out["x1"].shape == (10, 1) and model.batches == [10]
    finally:
        batcher.close()
