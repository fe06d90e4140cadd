"""Encoding results: HandResults to the response JSON, and the blobs kept in the store for later GETs.

Per hand ``i`` the store keeps ``hand{i}.npz`` (posed vertices and joints, float32) from which the GLB and
the preview are made on first request and then cached (``hand{i}_mesh.glb``, ``hand{i}_preview.png``), and
the label file the pipeline produced (``hand{i}_labels.nii.gz`` for MRI, ``hand{i}_labels.png`` for photos).
"""

from __future__ import annotations

import io
import json
import logging
from typing import Any

import numpy as np

from piano.model import PianoModel
from piano.result import HandResult, hand_record

log = logging.getLogger("piano_serve")

RESULT_JSON = "result.json"
ERROR_JSON = "error.json"
# DICOM input decoded to NIfTI, so that web viewers can show the slices they cannot decode themselves.
INPUT_VOLUME = "input.nii.gz"
INPUT_PHOTO = "input_photo"  # the photo as uploaded: what a refit draws its overlay on


def hand_npz_name(index: int) -> str:
    return f"hand{index}.npz"


def mesh_name(index: int) -> str:
    return f"hand{index}_mesh.glb"


def mesh_file_name(index: int, artifact: str, space: str | None) -> str:
    """The stored name of a mesh file made on request (``mesh.obj``, ``bones.stl.zip``) in ``space``."""
    stem, _, suffix = artifact.partition(".")
    return f"hand{index}_{stem}{'_' + space if space else ''}.{suffix}"


def preview_name(index: int) -> str:
    return f"hand{index}_preview.png"


def slice_name(index: int) -> str:
    return f"hand{index}_slice.npz"


def seg_name(index: int) -> str:
    return f"hand{index}_seg.dcm"


def bones_name(index: int) -> str:
    """The bone map a hand of an MRI result was fitted to (what a refit fits to again; bit-packed, tens of kB)."""
    return f"hand{index}_bones.npz"


def seg_nrrd_name(index: int) -> str:
    return f"hand{index}_labels.seg.nrrd"


def sr_name(index: int) -> str:
    return f"hand{index}_sr.dcm"


def labels_name(index: int, kind: str) -> str:
    return f"hand{index}_labels.nii.gz" if kind == "mri" else f"hand{index}_labels.png"


def result_url(result_id: str) -> str:
    return f"/v1/results/{result_id}"


def _hand_query(index: int) -> str:
    return "" if index == 0 else f"?hand={index}"


def hand_urls(result_id: str, index: int, kind: str, has_labels: bool) -> dict[str, str | None]:
    base = result_url(result_id)
    q = _hand_query(index)
    labels = seg_nrrd = None
    if has_labels:
        labels = f"{base}/labels.nii.gz{q}" if kind == "mri" else f"{base}/labels.png{q}"
        seg_nrrd = f"{base}/labels.seg.nrrd{q}" if kind == "mri" else None
    return {"mesh_url": f"{base}/mesh.glb{q}", "obj_url": f"{base}/mesh.obj{q}", "stl_url": f"{base}/bones.stl.zip{q}",
            "labels_url": labels,
            "seg_nrrd_url": seg_nrrd, "preview_url": f"{base}/preview.png{q}"}  # fmt: skip


def overlay_name(index: int) -> str:
    return f"hand{index}_overlay.png"


def overlay_raw_name(index: int) -> str:
    return f"hand{index}_overlay.npy"


def overlay_url(result_id: str, index: int) -> str:
    return f"{result_url(result_id)}/overlay.png{_hand_query(index)}"


def volume_url(result_id: str) -> str:
    return f"{result_url(result_id)}/volume.nii.gz"


def seg_url(result_id: str, index: int) -> str:
    return f"{result_url(result_id)}/seg.dcm{_hand_query(index)}"


def sr_url(result_id: str, index: int) -> str:
    return f"{result_url(result_id)}/sr.dcm{_hand_query(index)}"


def measurements_of(model: PianoModel, hand: HandResult) -> dict[str, Any] | None:
    """Bone lengths, joint angles and volumes (piano.measurements); None if that module is unavailable."""
    try:
        from piano.measurements import measure
    except ImportError:
        return None
    return measure(model, hand.theta, hand.beta)


def hand_json(
    model: PianoModel,
    hand: HandResult,
    *,
    result_id: str,
    index: int,
    kind: str,
    has_labels: bool,
    measurements: dict[str, Any] | None,
) -> dict[str, Any]:
    """One entry of ``hands`` in the response (schema :class:`service.schemas.Hand`): the hand's document
    (:func:`piano.result.hand_record`, as ``piano mri`` / ``piano rgb`` write it) and its files' URLs."""
    return hand_record(hand, model, measurements) | hand_urls(result_id, index, kind, has_labels)


def hand_npz(hand: HandResult) -> bytes:
    return npz_bytes(
        vertices=np.asarray(hand.vertices, dtype=np.float32), joints=np.asarray(hand.joints, dtype=np.float32)
    )


def npz_bytes(**arrays: np.ndarray) -> bytes:
    """Arrays as an uncompressed ``.npz`` (for :func:`load_npz`): these are small, and deflate costs more time
    than it saves space (a 384x384 int16 preview slice: ~85 ms for 444 -> 204 KB)."""
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)  # type: ignore[arg-type]  # numpy's stub mistakes the names for allow_pickle
    return buffer.getvalue()


def npy_bytes(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, array, allow_pickle=False)
    return buffer.getvalue()


def load_npy(data: bytes) -> np.ndarray:
    return np.load(io.BytesIO(data), allow_pickle=False)


def load_npz(data: bytes) -> dict[str, np.ndarray]:
    with np.load(io.BytesIO(data), allow_pickle=False) as npz:
        return {key: npz[key] for key in npz.files}


def dumps(doc: dict[str, Any]) -> bytes:
    return json.dumps(doc, separators=(",", ":"), allow_nan=False).encode()
