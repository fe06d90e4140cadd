"""onnxruntime sessions behind a small ``infer(inputs) -> outputs`` interface.

Pipelines (:mod:`piano.mri`, :mod:`piano.rgb`) call models only through :class:`Infer`, so the service can
put its dynamic batcher in front of the same call.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Protocol

import numpy as np

from piano.errors import ModelRuntimeError


class Infer(Protocol):
    """Runs a model on a batch: named input arrays (leading batch axis) in, named output arrays out."""

    def __call__(self, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]: ...


# Chunk size for the PIANO layer's ONNX graph: its [3, B, 3345] intermediates stay in cache up to ~64 hands
# (measured: 55,900 hands/s at 64, 42,000 at 256 as one call; benchmarks/results/layer.md).
LAYER_CHUNK = 64

_ORT_TYPES = {"tensor(float)": np.float32, "tensor(double)": np.float64, "tensor(int64)": np.int64}


def check_manifest(path: Path, manifest_path: Path) -> dict:
    """The manifest of a committed model file (``{}`` without one), after checking that ``path`` has the
    sha256 it records for that file name: a model file replaced or corrupted on disk is refused, not run.

    Raises:
        ModelRuntimeError: the file's sha256 differs from the manifest's.
    """
    if not manifest_path.is_file():
        return {}
    manifest = json.loads(manifest_path.read_text())
    if manifest.get("file") == path.name and manifest.get("sha256") != hashlib.sha256(path.read_bytes()).hexdigest():
        raise ModelRuntimeError(f"{path} does not match the sha256 in {manifest_path}")
    return manifest


class OnnxModel:
    """One onnxruntime CPU session; callable as an :class:`Infer`.

    With ``chunk``, a batch larger than ``chunk`` runs as several calls of ``chunk`` items whose outputs
    onnxruntime writes straight into slices of one preallocated array (I/O binding, no concatenation).
    For memory-bound models this is faster than one call: the PIANO layer's intermediates for 256 hands
    (~10 MB) fall out of cache, for 64 they do not (see benchmarks/results/layer.md).
    """

    def __init__(self, path: str | Path, *, intra_threads: int = 0, chunk: int | None = None) -> None:
        import onnxruntime as ort

        self.path = Path(path)
        self.chunk = chunk
        if not self.path.is_file():
            raise ModelRuntimeError(f"ONNX model not found: {self.path}")
        options = ort.SessionOptions()
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        if intra_threads:
            options.intra_op_num_threads = intra_threads
        if intra_threads != 1:
            # Idle intra-op threads spin after each run and take the cores from the numpy work between calls: on
            # 2 cores a 1 MP photo took 115 ms with 2 spinning threads, 83 ms with 2 that sleep, 100 ms on one.
            options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        try:
            self.session = ort.InferenceSession(str(self.path), options, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own untyped errors
            raise ModelRuntimeError(f"cannot load ONNX model {self.path}: {exc}") from exc
        self.input_names = [i.name for i in self.session.get_inputs()]
        self.output_names = [o.name for o in self.session.get_outputs()]
        # Chunked runs need every output's shape but the batch known in advance, and a numpy dtype.
        self._static_outputs = {
            o.name: (tuple(o.shape[1:]), _ORT_TYPES[o.type])
            for o in self.session.get_outputs()
            if o.type in _ORT_TYPES and all(isinstance(d, int) for d in o.shape[1:])
        }

    def __call__(self, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        feed = {name: inputs[name] for name in self.input_names if name in inputs}
        batch = len(next(iter(feed.values()))) if feed else 0
        if self.chunk and batch > self.chunk and len(self._static_outputs) == len(self.output_names):
            return self._run_chunked(feed, batch)
        outputs = self.session.run(self.output_names, feed)
        return dict(zip(self.output_names, outputs, strict=True))

    def _run_chunked(self, feed: dict[str, np.ndarray], batch: int) -> dict[str, np.ndarray]:
        feed = {k: np.ascontiguousarray(v) for k, v in feed.items()}
        outputs = {name: np.empty((batch, *shape), dtype) for name, (shape, dtype) in self._static_outputs.items()}
        chunk = int(self.chunk or batch)
        for start in range(0, batch, chunk):
            binding = self.session.io_binding()
            for name, array in feed.items():
                part = array[start : start + chunk]
                binding.bind_input(name, "cpu", 0, part.dtype, list(part.shape), part.ctypes.data)
            for name, array in outputs.items():
                part = array[start : start + chunk]
                binding.bind_output(name, "cpu", 0, part.dtype, list(part.shape), part.ctypes.data)
            self.session.run_with_iobinding(binding)
        return outputs
