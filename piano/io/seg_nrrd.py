"""A bone label volume as a 3D Slicer segmentation (``.seg.nrrd``, written with slicerio).

One layer (the bones do not overlap): the voxels are the label volume itself, segment ``b + 1`` is PIANO bone
``b`` with the label table's name and colour (:mod:`piano.io.label_table`) and the same codes as the DICOM SEG
(:mod:`piano.io.dicom_seg`) as its Slicer terminology entry (category Tissue, type Bone, anatomic region and
laterality), so that Slicer shows each bone named, coloured and coded. Geometry: NRRD's
``left-posterior-superior`` space (what Slicer and slicerio write), converted from the label volume's RAS
affine.
"""

from __future__ import annotations

import io

import numpy as np

from piano.io.dicom_seg import CATEGORY_TISSUE, LATERALITY, N_SEGMENTS, TYPE_BONE, bone_coding
from piano.io.label_table import LABEL_TABLE
from piano.io.volume import Volume

RAS_TO_LPS = np.diag([-1.0, -1.0, 1.0, 1.0])
# The terminology contexts of 3D Slicer's own segmentation category/type and anatomic lists.
TYPE_CONTEXT = "Segmentation category and type - 3D Slicer General Anatomy list"
REGION_CONTEXT = "Anatomic codes - DICOM master list"


def _code(code) -> list[str]:
    return [code.scheme_designator, code.value, code.meaning]


def segments(side: str | None = None) -> list[dict]:
    """The 20 segments (slicerio's dictionaries): id, name, colour (0..1), label value, layer, terminology."""
    out = []
    for bone in range(N_SEGMENTS):
        entry, coding = LABEL_TABLE[bone + 1], bone_coding(bone)
        terminology = {
            "contextName": TYPE_CONTEXT, "category": _code(CATEGORY_TISSUE), "type": _code(TYPE_BONE),
            "anatomicContextName": REGION_CONTEXT, "anatomicRegion": _code(coding.anatomic_region),
        }  # fmt: skip
        if side in LATERALITY:
            terminology["anatomicRegionModifier"] = _code(LATERALITY[side])
        out.append({
            "id": entry.name, "name": coding.description, "color": [c / 255.0 for c in entry.rgb],
            "labelValue": entry.value, "layer": 0, "terminology": terminology,
        })  # fmt: skip
    return out


def seg_nrrd_from_nifti(nifti: bytes, side: str | None = None) -> bytes:
    """:func:`seg_nrrd_bytes` of a label volume stored as NIfTI (a result's ``labels.nii.gz``)."""
    labels = Volume.from_nifti(nifti)
    return seg_nrrd_bytes(np.asarray(labels.data), labels.affine, side)


def seg_nrrd_bytes(labels: np.ndarray, affine: np.ndarray, side: str | None = None) -> bytes:
    """``labels [I, J, K]`` (0..20, voxel -> world RAS mm ``affine``) as a gzip-encoded ``.seg.nrrd`` file."""
    import slicerio

    segmentation = {
        "voxels": np.asarray(labels, dtype=np.uint8),
        "ijkToLPS": RAS_TO_LPS @ np.asarray(affine, dtype=np.float64),
        "segments": segments(side),
        "containedRepresentationNames": ["Binary labelmap"],
        "masterRepresentation": "Binary labelmap",
    }
    buffer = io.BytesIO()
    slicerio.write_segmentation(buffer, segmentation, compression_level=6)
    return buffer.getvalue()
