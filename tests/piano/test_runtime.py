"""onnxruntime sessions: chunked runs give the same outputs as one call, written into one array."""

from __future__ import annotations

import numpy as np
import pytest

from piano.export import export_layer
from piano.runtime import OnnxModel


@pytest.fixture(scope="module")
def layer_onnx(model, tmp_path_factory):
    return export_layer(model, tmp_path_factory.mktemp("layer") / "piano_layer.onnx")


@pytest.mark.parametrize("batch", [1, 7, 64, 150])
def test_chunked_runs_equal_one_call(layer_onnx, batch: int) -> None:
    rng = np.random.default_rng(batch)
    feed = {
        "pose": rng.normal(scale=0.5, size=(batch, 20, 3)).astype(np.float32),
        "beta": rng.uniform(-300, 300, size=(batch, 10)).astype(np.float32),
    }
    whole = OnnxModel(layer_onnx, intra_threads=1)(feed)
    chunked = OnnxModel(layer_onnx, intra_threads=1, chunk=32)(feed)
    for name in ("vertices", "joints"):
        assert chunked[name].shape == whole[name].shape and chunked[name].dtype == np.float32
        np.testing.assert_array_equal(chunked[name], whole[name])
    # Non-contiguous inputs (a strided view) are copied, not misread.
    strided = {k: v[::-1] for k, v in feed.items()}
    np.testing.assert_array_equal(
        OnnxModel(layer_onnx, intra_threads=1, chunk=32)(strided)["joints"], whole["joints"][::-1]
    )


@pytest.mark.parametrize("threads", [0, 2])
def test_worker_threads_sleep_between_runs(layer_onnx, threads: int) -> None:
    # several intra-op threads must not spin after a run: they would take the cores from the numpy work between
    # model calls (the RGB path got slower with 2 threads than with 1 until they slept)
    options = OnnxModel(layer_onnx, intra_threads=threads).session.get_session_options()
    assert options.get_session_config_entry("session.intra_op.allow_spinning") == "0"
