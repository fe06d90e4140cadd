"""DICOM Segmentation (highdicom) of the 20 PIANO bones for an MRI result that came from a DICOM series.

The SEG references the source series (Referenced Series Sequence and, per frame, the source image / frame
it was derived from), shares its Frame of Reference, patient and study, and has one BINARY segment per bone
(segment number = label value = official bone id + 1), so its masks are the label volume exactly.

Coding (documented here and in docs/dicom.md): all codes are SNOMED CT (coding scheme designator ``SCT``).

* Segmented Property Category: ``85756007`` "Tissue"; Segmented Property Type: ``272673000`` "Bone"
  (both DICOM CID 7150 / 7151, from pydicom's code dictionary).
* Anatomic Region per bone (the most specific SNOMED CT concept known here for that bone):
  carpal bones ``83936004`` "Bone structure of carpus"; each metacarpal ``36455000`` "Metacarpal bone
  structure"; the phalanges of a ray the digit itself: ``76505004`` "Thumb", ``83738005`` "Index finger",
  ``65531009`` "Middle finger", ``82002001`` "Ring finger", ``12406000`` "Little finger".
  The Anatomic Region Modifier gives the laterality (``24028007`` "Right" / ``7771000`` "Left") when known.
* Which bone of the ray a segment is (metacarpal, proximal / middle / distal phalanx) is in its Segment Label
  and Segment Description (e.g. "proximal phalanx of index finger"), and the Tracking ID is the PIANO bone name.
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from dataclasses import dataclass

import highdicom as hd
import numpy as np
import pydicom
from pydicom.dataset import Dataset
from pydicom.sr.codedict import codes
from pydicom.sr.coding import Code

import piano
from piano.errors import InvalidInputError
from piano.io.dicom import DicomSource
from piano.io.label_table import LABEL_TABLE
from piano.io.volume import Volume

N_SEGMENTS = 20
SEG_SERIES_NUMBER = 9801
SEG_SERIES_DESCRIPTION = "PIANO hand bones (research use)"
# The device block written on every object made here (SEG and SR alike).
MANUFACTURER = "piano-serve"
MODEL_NAME = "PIANO hand bones (MRI)"

CATEGORY_TISSUE = Code("85756007", "SCT", "Tissue")
TYPE_BONE = Code("272673000", "SCT", "Bone")
REGION_CARPUS = Code("83936004", "SCT", "Bone structure of carpus")
REGION_METACARPAL = Code("36455000", "SCT", "Metacarpal bone structure")
REGION_DIGIT = {
    1: Code("76505004", "SCT", "Thumb"),
    2: Code("83738005", "SCT", "Index finger"),
    3: Code("65531009", "SCT", "Middle finger"),
    4: Code("82002001", "SCT", "Ring finger"),
    5: Code("12406000", "SCT", "Little finger"),
}
LATERALITY = {"right": codes.SCT.Right, "left": codes.SCT.Left}

# Type 2 attributes (required, may be empty) of the Patient and General Study modules that highdicom copies from
# the source images. Anonymised exports often drop them; the SEG then carries them empty, as the standard asks
# for an unknown value, instead of failing.
SOURCE_TYPE2_ATTRIBUTES = (
    "PatientName",
    "PatientID",
    "PatientBirthDate",
    "PatientSex",
    "StudyDate",
    "StudyTime",
    "StudyID",
    "AccessionNumber",
    "ReferringPhysicianName",
)

_DIGIT_NAMES = {1: "thumb", 2: "index finger", 3: "middle finger", 4: "ring finger", 5: "little finger"}
_PART_NAMES = {"pro": "proximal phalanx", "int": "middle phalanx", "dis": "distal phalanx"}
_ORDINALS = {1: "first", 2: "second", 3: "third", 4: "fourth", 5: "fifth"}


@dataclass(frozen=True)
class BoneCoding:
    """How one bone is coded in the SEG."""

    segment_number: int
    tracking_id: str  # PIANO bone name, e.g. "pro2"
    description: str  # e.g. "proximal phalanx of index finger"
    anatomic_region: Code


def bone_coding(bone: int) -> BoneCoding:
    """Segment number, names and anatomic region code of PIANO bone ``bone`` (0..19)."""
    name = LABEL_TABLE[bone + 1].name
    if name == "carpal":
        return BoneCoding(bone + 1, name, "carpal bones", REGION_CARPUS)
    part, digit = name[:3], int(name[3])
    if part == "met":
        description = f"{_ORDINALS[digit]} metacarpal bone ({_DIGIT_NAMES[digit]})"
        return BoneCoding(bone + 1, name, description, REGION_METACARPAL)
    return BoneCoding(bone + 1, name, f"{_PART_NAMES[part]} of {_DIGIT_NAMES[digit]}", REGION_DIGIT[digit])


BONE_CODINGS: tuple[BoneCoding, ...] = tuple(bone_coding(b) for b in range(N_SEGMENTS))


def _algorithm() -> hd.AlgorithmIdentificationSequence:
    return hd.AlgorithmIdentificationSequence(
        name="piano-serve MRI",
        family=codes.cid7162.ArtificialIntelligence,
        version=piano.__version__,
    )


def segment_descriptions(side: str | None = None) -> list[hd.seg.SegmentDescription]:
    """The 20 segment descriptions (laterality modifier from ``side`` when it is "left" or "right")."""
    algorithm = _algorithm()
    out = []
    for coding in BONE_CODINGS:
        region = hd.sr.CodedConcept.from_code(coding.anatomic_region)
        description = hd.seg.SegmentDescription(
            segment_number=coding.segment_number,
            segment_label=coding.description[:64],
            segmented_property_category=CATEGORY_TISSUE,
            segmented_property_type=TYPE_BONE,
            algorithm_type=hd.seg.SegmentAlgorithmTypeValues.AUTOMATIC,
            algorithm_identification=algorithm,
            tracking_id=coding.tracking_id,
            tracking_uid=hd.UID(),
            anatomic_regions=[region],
            display_color=hd.color.CIELabColor.from_rgb(*LABEL_TABLE[coding.segment_number].rgb),
        )
        description.SegmentDescription = coding.description
        if side in LATERALITY:
            modifier = hd.sr.CodedConcept.from_code(LATERALITY[side])
            description.AnatomicRegionSequence[0].AnatomicRegionModifierSequence = [modifier]
        out.append(description)
    return out


def with_type2(ds: Dataset) -> Dataset:
    """``ds``, or a copy of it with the missing :data:`SOURCE_TYPE2_ATTRIBUTES` present and empty (``ds`` is left
    as it is)."""
    missing = [name for name in SOURCE_TYPE2_ATTRIBUTES if name not in ds]
    if not missing:
        return ds
    filled = Dataset()
    filled.update(ds)
    if hasattr(ds, "file_meta"):
        filled.file_meta = ds.file_meta
    for name in missing:
        setattr(filled, name, "")
    return filled


def _label_array(source: DicomSource, labels: Volume | np.ndarray) -> np.ndarray:
    """``uint8 [I, J, K]`` labels checked against the source grid."""
    if isinstance(labels, Volume):
        if labels.shape != source.shape or not np.allclose(labels.affine, source.affine, atol=1e-3):
            raise InvalidInputError("the label volume is not on the source series' grid", code="seg_grid_mismatch")
        array = np.asarray(labels.data)
    else:
        array = np.asarray(labels)
    if array.shape != source.shape:
        raise InvalidInputError(
            f"labels have shape {list(array.shape)}, the source series {list(source.shape)}", code="seg_grid_mismatch"
        )
    if array.dtype.kind not in "biu" and not np.array_equal(array, np.round(array)):
        raise InvalidInputError("labels must be integers", code="bad_labels")
    if array.size and (array.min() < 0 or array.max() > N_SEGMENTS):
        raise InvalidInputError(f"label values must lie in 0..{N_SEGMENTS}", code="bad_labels")
    return array.astype(np.uint8)


def build_seg(
    source: DicomSource,
    labels: Volume | np.ndarray,
    *,
    side: str | None = None,
    series_number: int = SEG_SERIES_NUMBER,
    series_instance_uid: str | None = None,
    sop_instance_uid: str | None = None,
    device_serial_number: str = "0",
) -> Dataset:
    """The DICOM Segmentation of ``labels`` (the label volume on the source grid) referencing ``source``.

    Args:
        source: from :func:`piano.io.dicom.read_dicom_zip` / ``read_dicom_file``.
        labels: ``[I, J, K]`` bone labels 0..20 on the source volume's grid (array or Volume).
        side: "left" / "right" adds the laterality modifier to every segment's anatomic region.

    Returns:
        A highdicom ``Segmentation`` (a pydicom Dataset): Segmentation Storage, BINARY, 20 segments, empty
        frames omitted, Explicit VR Little Endian.

    Raises:
        InvalidInputError: ``seg_grid_mismatch``, ``bad_labels``.
    """
    array = _label_array(source, labels)
    rows, cols = source.shape[1], source.shape[0]
    if source.is_multiframe:
        n_frames = int(source.datasets[0].NumberOfFrames)
        pixel = np.zeros((n_frames, rows, cols), dtype=np.uint8)
        for k, frame_number in enumerate(source.frame_numbers or ()):
            pixel[frame_number - 1] = array[:, :, k].T
    else:
        pixel = np.ascontiguousarray(np.transpose(array, (2, 1, 0)))
    seg = hd.seg.Segmentation(
        source_images=[with_type2(ds) for ds in source.datasets],
        pixel_array=pixel,
        segmentation_type=hd.seg.SegmentationTypeValues.BINARY,
        segment_descriptions=segment_descriptions(side),
        series_instance_uid=series_instance_uid or hd.UID(),
        series_number=series_number,
        sop_instance_uid=sop_instance_uid or hd.UID(),
        instance_number=1,
        manufacturer=MANUFACTURER,
        manufacturer_model_name=MODEL_NAME,
        software_versions=piano.__version__,
        device_serial_number=device_serial_number,
        series_description=SEG_SERIES_DESCRIPTION,  # what PACS lists show for the series
        content_label="HANDBONES",
        content_description="PIANO hand bone segmentation",
        omit_empty_frames=True,
    )
    return seg


def part10_bytes(ds: Dataset) -> bytes:
    """A SEG or SR as the bytes of a DICOM Part 10 file (what ``seg.dcm`` and ``sr.dcm`` serve)."""
    buffer = io.BytesIO()
    ds.save_as(buffer, enforce_file_format=True)
    return buffer.getvalue()


def labels_from_seg(seg: Dataset, shape: Sequence[int], affine: np.ndarray) -> np.ndarray:
    """The label volume a SEG encodes, on the grid ``shape`` / ``affine`` (voxel -> world RAS mm).

    Uses only the SEG's own geometry (each frame's Image Position (Patient), the shared orientation and pixel
    spacing), not its references, so it checks that the SEG puts every mask where the labels were.

    Raises:
        InvalidInputError: a SEG frame that does not fall on a slice of the grid (``seg_grid_mismatch``).
    """
    seg = seg if isinstance(seg, hd.seg.Segmentation) else hd.seg.Segmentation.from_dataset(seg)
    out = np.zeros(tuple(int(s) for s in shape), dtype=np.uint8)
    inverse = np.linalg.inv(np.asarray(affine, dtype=np.float64))
    lps_to_ras = np.diag([-1.0, -1.0, 1.0])
    frames = seg.pixel_array
    if frames.ndim == 2:
        frames = frames[None]
    shared = seg.SharedFunctionalGroupsSequence[0]
    for index, item in enumerate(seg.PerFrameFunctionalGroupsSequence):
        position = np.asarray(item.PlanePositionSequence[0].ImagePositionPatient, dtype=np.float64)
        segment = int(item.SegmentIdentificationSequence[0].ReferencedSegmentNumber)
        orientation_item = item.get("PlaneOrientationSequence") or shared.PlaneOrientationSequence
        orientation = np.asarray(orientation_item[0].ImageOrientationPatient, dtype=np.float64)
        measures = item.get("PixelMeasuresSequence") or shared.PixelMeasuresSequence
        spacing = np.asarray(measures[0].PixelSpacing, dtype=np.float64)
        ijk0 = inverse[:3, :3] @ (lps_to_ras @ position) + inverse[:3, 3]
        di = inverse[:3, :3] @ (lps_to_ras @ orientation[:3]) * spacing[1]  # one column step
        dj = inverse[:3, :3] @ (lps_to_ras @ orientation[3:]) * spacing[0]  # one row step
        k = round(float(ijk0[2]))
        if (
            not np.allclose(ijk0, [0.0, 0.0, k], atol=1e-3)
            or not np.allclose(di, [1, 0, 0], atol=1e-4)
            or not np.allclose(dj, [0, 1, 0], atol=1e-4)
            or not 0 <= k < out.shape[2]
        ):
            raise InvalidInputError("a SEG frame does not lie on a slice of the grid", code="seg_grid_mismatch")
        mask = frames[index].T.astype(bool)
        out[:, :, k][mask] = segment
    return out


def read_seg(data: bytes) -> hd.seg.Segmentation:
    """Parse SEG bytes with highdicom."""
    return hd.seg.Segmentation.from_dataset(pydicom.dcmread(io.BytesIO(data)))
