"""What a pipeline returns for one hand, before the service encodes it."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from piano.model import PianoModel


@dataclass(eq=False)
class HandResult:
    """One hand found in an input.

    All positions are in the ``frame`` named (``"world_ras_mm"`` for MRI: the input's NIfTI world;
    ``"camera_mm"`` for photos: x right, y down, z forward from the camera centre, OpenCV style).

    ``theta``, ``beta`` and ``translation_mm`` reproduce ``vertices`` and ``joints`` through the PIANO layer
    (``layer(theta, beta, trans=translation_mm)``); for a left hand the layer's right-hand output is
    mirrored by negating x in the frame given by ``mirror`` (a 4x4 applied after the layer; identity for
    right hands), as documented in the README's conventions.
    """

    side: str  # "right" | "left"
    confidence: float
    beta: np.ndarray  # [n_shape]
    theta: np.ndarray  # [20, 3] axis-angle
    translation_mm: np.ndarray  # [3] root (carpal) joint position in the layer's output frame
    joints: np.ndarray  # [25, 3] mm in frame
    vertices: np.ndarray  # [3345, 3] mm in frame
    frame: str = "world_ras_mm"
    mirror: np.ndarray = field(default_factory=lambda: np.eye(4))
    extras: dict = field(default_factory=dict)  # pipeline-specific outputs (keypoints_2d_px, label volume, ...)


def result_record(result: HandResult, model: PianoModel, extras: Iterable[str] = ()) -> dict[str, Any]:
    """A JSON-ready dict of one result (the ``piano mri`` / ``piano rgb`` files): side, confidence, frame,
    beta, theta, translation, mirror, named joints (mm, rounded to 1 um) and the listed ``extras`` present."""
    return {
        "side": result.side,
        "confidence": round(float(result.confidence), 4),
        "frame": result.frame,
        "beta": np.asarray(result.beta).tolist(),
        "theta": np.asarray(result.theta).tolist(),
        "translation_mm": np.asarray(result.translation_mm).tolist(),
        "mirror": np.asarray(result.mirror).tolist(),
        "joints": {name: xyz for name, xyz in zip(model.joint_names, result.joints.round(3).tolist(), strict=True)},
        **{k: _plain(result.extras[k]) for k in extras if k in result.extras},
    }


def _plain(value: object) -> object:
    if isinstance(value, float | np.floating):
        return round(float(value), 4)
    if isinstance(value, np.ndarray):
        return value.round(3).tolist() if value.dtype.kind == "f" else value.tolist()
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    return value
