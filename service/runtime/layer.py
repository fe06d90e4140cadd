"""The PIANO layer as the service runs it: an ONNX session (or the torch-free numpy layer) behind the batcher.

The ONNX layer (``piano export-layer``) maps ``pose [B, 20, 3]`` and ``beta [B, 10]`` to ``vertices
[B, 3345, 3]`` and ``joints [B, 25, 3]`` in mm with the root joint where the mean-shape rest pose puts it.
Translation and mirroring are applied here, after the layer, as the official layer and
:class:`piano.result.HandResult` define them: ``trans`` is the position of the root (carpal) joint, and a
left hand is the right-hand output mirrored by the 4x4 ``mirror`` (``diag(-1, 1, 1, 1)``: x negated).
"""

from __future__ import annotations

import hashlib
import logging
from pathlib import Path
from typing import Any

import numpy as np

from piano.lbs import NumpyPiano
from piano.model import N_BONES, ROOT_JOINT, PianoModel
from piano.runtime import LAYER_CHUNK, Infer, OnnxModel
from service.errors import model_unavailable
from service.schemas import MAX_ANGLE_RAD, MAX_BETA, MAX_TRANSLATION_MM

log = logging.getLogger("piano_serve")

LEFT_MIRROR = np.diag([-1.0, 1.0, 1.0, 1.0])
N_SHAPE = 10


class NumpyLayerInfer:
    """:class:`piano.lbs.NumpyPiano` as an ``Infer`` with the ONNX layer's names (float32 in and out)."""

    def __init__(self, model: PianoModel) -> None:
        self.layer = NumpyPiano(model, N_SHAPE, dtype=np.float32)

    def __call__(self, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        out = self.layer(inputs["pose"], inputs["beta"])
        return {"vertices": np.asarray(out.vertices, np.float32), "joints": np.asarray(out.joints, np.float32)}


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def load_layer(model: PianoModel, backend: str, onnx_path: Path, threads: int) -> tuple[Infer, dict[str, Any]]:
    """The layer ``Infer`` and its description for ``"models"`` in responses.

    ``backend``: ``"onnx"`` (the exported file must exist), ``"numpy"``, or ``"auto"`` (ONNX when the file
    exists, else numpy with a warning).
    """
    if backend == "numpy" or (backend == "auto" and not onnx_path.is_file()):
        if backend == "auto":
            log.warning("layer ONNX %s not found; serving the numpy layer (run `piano export-layer`)", onnx_path)
        return NumpyLayerInfer(model), {"backend": "numpy", "model_sha256": model.sha256}
    if not onnx_path.is_file():
        raise model_unavailable(
            f"PIANO layer ONNX not found at {onnx_path}; run `piano export-layer --out {onnx_path}`"
        )
    session = OnnxModel(onnx_path, intra_threads=threads, chunk=LAYER_CHUNK)
    missing = {"pose", "beta"} - set(session.input_names) or {"vertices", "joints"} - set(session.output_names)
    if missing:
        raise model_unavailable(f"{onnx_path} is not the PIANO layer (lacks {sorted(missing)})")
    if not _reproduces(session, model, zero_pose=True):
        raise model_unavailable(
            f"{onnx_path} does not reproduce the PIANO layer of this model file (or returns NaN at the rest pose, "
            f"as exports before the fix did); rebuild it with `piano export-layer --out {onnx_path}`"
        )
    return session, {"backend": "onnxruntime", "file": onnx_path.name, "sha256": _sha256(onnx_path)}


def _reproduces(infer: Infer, model: PianoModel, *, zero_pose: bool) -> bool:
    """Start-up check: the layer ``infer`` gives the numpy layer's joints and vertices (within 1e-2 mm)."""
    rng = np.random.default_rng(0)
    pose = (rng.normal(size=(3, N_BONES, 3)) * 0.3).astype(np.float32)
    if zero_pose:
        pose[0] = 0.0
    beta = (rng.normal(size=(3, N_SHAPE)) * 100.0).astype(np.float32)
    feed = {"pose": pose, "beta": beta, "trans": np.zeros((3, 3), np.float32)}
    try:
        out = infer(feed)
    except Exception:  # onnxruntime's own errors: a file of another shape or model
        return False
    reference = NumpyPiano(model, N_SHAPE)(pose.astype(np.float64), beta.astype(np.float64))
    for name, expected in (("joints", reference.joints), ("vertices", reference.vertices)):
        got = np.asarray(out[name], dtype=np.float64)
        if got.shape != expected.shape or not np.all(np.isfinite(got)):
            return False
        # Compare root-relative: a layer exported with a trans input puts the root at trans (zero here).
        got = got - got[:, :1] if name == "joints" else got - np.asarray(out["joints"])[:, :1]
        want = expected - (reference.joints[:, :1])
        if np.abs(got - want).max() > 1e-2:
            return False
    return True


def check_params(theta: np.ndarray, beta: np.ndarray, trans: np.ndarray) -> None:
    """Shapes and finiteness of layer parameters (raises 422 via InvalidInputError)."""
    from piano.errors import InvalidInputError

    n = theta.shape[0]
    if theta.shape != (n, N_BONES, 3) or beta.shape != (n, N_SHAPE) or trans.shape != (n, 3):
        raise InvalidInputError(f"need theta [N, {N_BONES}, 3], beta [N, {N_SHAPE}], translation_mm [N, 3]")
    for name, value in (("theta", theta), ("beta", beta), ("translation_mm", trans)):
        if not np.all(np.isfinite(value)):
            raise InvalidInputError(f"{name} contains NaN or infinite values", code="non_finite")
    if np.any(np.abs(theta) > MAX_ANGLE_RAD):
        raise InvalidInputError("theta rows must be axis-angle vectors of at most 4 pi radians", code="bad_theta")
    if np.any(np.abs(beta) > MAX_BETA) or np.any(np.abs(trans) > MAX_TRANSLATION_MM):
        raise InvalidInputError("beta or translation_mm out of any plausible range", code="out_of_range")


def place(
    vertices: np.ndarray, joints: np.ndarray, trans: np.ndarray, mirrors: list[np.ndarray]
) -> tuple[np.ndarray, np.ndarray]:
    """Layer outputs ``[N, V, 3]``, ``[N, 25, 3]`` moved so the root joint is at ``trans``, then mirrored.

    Raises:
        ModelRuntimeError: the layer returned NaN or infinite values (a broken model file).
    """
    if not (np.all(np.isfinite(vertices)) and np.all(np.isfinite(joints))):
        from piano.errors import ModelRuntimeError

        raise ModelRuntimeError("the PIANO layer returned non-finite values", code="model_runtime_error")
    offset = trans[:, None, :] - joints[:, ROOT_JOINT : ROOT_JOINT + 1, :]
    vertices = vertices.astype(np.float64) + offset
    joints = joints.astype(np.float64) + offset
    for i, mirror in enumerate(mirrors):
        if not np.array_equal(mirror, np.eye(4)):
            vertices[i] = vertices[i] @ mirror[:3, :3].T + mirror[:3, 3]
            joints[i] = joints[i] @ mirror[:3, :3].T + mirror[:3, 3]
    return vertices, joints


def layer_inputs(theta: np.ndarray, beta: np.ndarray, trans: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """The layer's feed; ``trans`` is used by a layer exported with a ``trans`` input (``place`` then moves by 0)."""
    feed = {"pose": theta.astype(np.float32), "beta": beta.astype(np.float32)}
    if trans is not None:
        feed["trans"] = trans.astype(np.float32)
    return feed
