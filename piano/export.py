"""Export the torch PIANO layer to ONNX, for torch-free serving on onnxruntime.

The file holds the model's template and bases (derived 1:1 from the official file), so it is built at set-up
time (``piano export-layer``) and never committed.

Graph: inputs ``pose [B, 20, 3]`` and ``beta [B, n_shape]`` (float32, dynamic ``B``), optionally ``trans
[B, 3]`` (the root joint's position); outputs ``vertices [B, 3345, 3]`` and ``joints [B, 25, 3]`` in mm.
It is the traced :func:`piano.lbs.piano_forward` (torch's dynamo exporter), constant-folded: about a
hundred nodes, most of the work in one matrix product per bone (see :mod:`piano.lbs`).

Imports torch, onnx and onnxscript (the ``train`` extra); the service only loads the file.
"""

from __future__ import annotations

import contextlib
import logging
import os
import warnings
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import onnx
import onnxscript.optimizer
import torch

from piano.layer import PianoLayer
from piano.model import N_BONES, PianoModel

# Opset 20: what torch's exporter emits natively; onnxruntime 1.32 runs it with all CPU kernels.
OPSET = 20
INPUT_NAMES = ("pose", "beta")
OUTPUT_NAMES = ("vertices", "joints")


def export_layer(
    model: PianoModel,
    out: str | os.PathLike[str],
    *,
    n_shape: int = 10,
    with_trans: bool = False,
    verify: bool = True,
) -> Path:
    """Write the ONNX layer to ``out`` (atomically) and return its path.

    Args:
        model: the PIANO model whose constants go into the graph.
        out: destination ``.onnx`` file; parent folders are created.
        n_shape: number of shape components (length of ``beta``).
        with_trans: add the ``trans [B, 3]`` input (root joint position); without it the root sits where the
            rest pose puts it, as in the official layer without ``root_trans``.
        verify: run the file on onnxruntime and compare with the torch layer (raises if off by > 1e-3 mm).
    """
    out = Path(out)
    layer = PianoLayer(model, n_shape=n_shape).eval()
    wrapper = _Outputs(layer).eval()
    batch = torch.export.Dim("batch", min=1, max=1 << 16)
    example: tuple[torch.Tensor, ...] = (torch.zeros(2, N_BONES, 3), torch.zeros(2, n_shape))
    names = list(INPUT_NAMES)
    dynamic: dict[str, dict[int, object]] = {"pose": {0: batch}, "beta": {0: batch}}
    if with_trans:
        example = (*example, torch.zeros(2, 3))
        names.append("trans")
        dynamic["trans"] = {0: batch}
    with torch.no_grad(), _quiet_exporter():
        program = torch.onnx.export(
            wrapper,
            example,
            dynamo=True,
            opset_version=OPSET,
            input_names=names,
            output_names=list(OUTPUT_NAMES),
            dynamic_shapes=dynamic,
            optimize=True,
            verbose=False,
        )
    if program is None:
        raise RuntimeError("torch.onnx.export returned no program")
    proto = program.model_proto
    # The exporter's folding skips large constants; fold the per-bone slices of the vertex basis too, so the
    # file holds one initializer per bone and no Slice of constants is left for the runtime.
    proto = onnxscript.optimizer.optimize(proto, input_size_limit=1 << 24, output_size_limit=1 << 24)
    proto.producer_name = "piano export-layer"
    for key, value in {
        "piano_model_sha256": model.sha256,
        "n_shape": str(n_shape),
        "inputs": ",".join(names),
        "units": "mm",
    }.items():
        proto.metadata_props.add(key=key, value=value)
    onnx.checker.check_model(proto)

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")  # same folder: os.replace is atomic
    try:
        onnx.save_model(proto, tmp)
        if verify:
            error = verify_layer(tmp, layer, with_trans=with_trans)
            if error > 1e-3:
                what = "gives non-finite outputs" if error == float("inf") else f"differs by {error:.3g} mm"
                raise RuntimeError(f"the exported layer {what} (checked against the torch layer)")
        os.replace(tmp, out)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return out


@contextlib.contextmanager
def _quiet_exporter() -> Iterator[None]:
    """Silence the exporter's progress warnings (optional torchvision ops, deprecations) for a CLI run."""
    logger = logging.getLogger("torch.onnx")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        logger.setLevel(level)


class _Outputs(torch.nn.Module):
    """The layer returning the tuple ``(vertices, joints)``, the exported graph's outputs."""

    def __init__(self, layer: PianoLayer) -> None:
        super().__init__()
        self.layer = layer

    def forward(
        self, pose: torch.Tensor, beta: torch.Tensor, trans: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.layer(pose, beta, trans)
        return out.vertices, out.joints


def verify_layer(
    path: str | os.PathLike[str],
    layer: PianoLayer,
    *,
    batches: tuple[int, ...] = (1, 7, 256),
    with_trans: bool | None = None,
    seed: int = 0,
) -> float:
    """Largest difference (mm) between the ONNX file on onnxruntime CPU and the torch layer, for each batch size.

    Inputs: random poses (0.5 rad per axis), shapes (beta up to +-300) and translations; the first hands of
    each batch have the rest pose and tiny rotations (the most common input, and where a folded epsilon
    once gave NaN). Any non-finite output counts as an infinite difference.
    """
    import onnxruntime as ort

    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    inputs = {i.name for i in session.get_inputs()}
    if with_trans is None:
        with_trans = "trans" in inputs
    rng = np.random.default_rng(seed)
    worst = 0.0
    for batch in batches:
        pose = rng.normal(scale=0.5, size=(batch, N_BONES, 3))
        pose[:1] = 0.0
        pose[1:2] *= 1e-7
        feed = {
            "pose": pose.astype(np.float32),
            "beta": rng.uniform(-300, 300, size=(batch, layer.n_shape)).astype(np.float32),
        }
        if with_trans:
            feed["trans"] = rng.uniform(-200, 200, size=(batch, 3)).astype(np.float32)
        vertices, joints = session.run(list(OUTPUT_NAMES), feed)
        if not (np.isfinite(vertices).all() and np.isfinite(joints).all()):
            return float("inf")
        with torch.no_grad():
            ref = layer(*(torch.from_numpy(feed[k]) for k in ("pose", "beta", "trans") if k in feed))
        worst = max(
            worst,
            float(np.abs(vertices - ref.vertices.numpy()).max()),
            float(np.abs(joints - ref.joints.numpy()).max()),
        )
    return worst
