"""piano.io.dicom_seg: the DICOM Segmentation of the 20 bones, its coding, references and masks.

Label volumes come from the PIANO layer (a demo pose) rasterised with piano.io.labels.rasterize_bones on an
oblique, anisotropic grid; the source series is written as MR Image Storage (tests/service/dicom_series.py)
and read back with piano.io.dicom, as the service does. The SEG is validated with dciodvfy (Debian's
dicom3tools) when it is installed.
"""

from __future__ import annotations

import io
import shutil
import subprocess

import highdicom as hd
import numpy as np
import pydicom
import pytest
from pydicom.uid import SegmentationStorage

from piano.errors import InvalidInputError
from piano.io.dicom import read_dicom_file, read_dicom_zip
from piano.io.dicom_seg import (
    BONE_CODINGS,
    SOURCE_TYPE2_ATTRIBUTES,
    build_seg,
    labels_from_seg,
    part10_bytes,
    read_seg,
)
from piano.io.labels import rasterize_bones
from piano.io.volume import Volume
from piano.lbs import NumpyPiano
from piano.rotations import axis_angle_to_matrix
from tests.service.dicom_series import ANONYMISED_AWAY, anonymised, encode, series_datasets, series_zip


@pytest.fixture(scope="module")
def hand_grid(model, demo_poses):
    """Posed bones rasterised on an oblique 1.2 x 1.3 x 2.0 mm grid around the hand."""
    vertices = NumpyPiano(model)(demo_poses[3:4], np.zeros((1, 10))).vertices[0]
    shape = (100, 110, 56)
    affine = np.eye(4)
    affine[:3, :3] = axis_angle_to_matrix(np.array([0.4, -0.3, 0.6])) @ np.diag([1.2, 1.3, 2.0])
    affine[:3, 3] = vertices.mean(axis=0) - affine[:3, :3] @ (np.array(shape) / 2.0)
    labels = rasterize_bones(model, vertices, shape, affine)
    assert set(np.unique(labels)) == set(range(21))  # every bone inside the grid
    image = Volume((labels > 0) * 800.0 + 100.0, affine)
    return labels, image


@pytest.fixture(scope="module")
def source(hand_grid, tmp_path_factory):
    _, image = hand_grid
    path = series_zip(tmp_path_factory.mktemp("seg") / "series.zip", series_datasets(image))
    volume, source = read_dicom_zip(path)
    np.testing.assert_allclose(volume.affine, image.affine, atol=1e-4)
    return source


@pytest.fixture(scope="module")
def seg_file(source, hand_grid):
    labels, _ = hand_grid
    return part10_bytes(build_seg(source, labels, side="left"))


def test_masks_equal_the_label_volume(seg_file, source, hand_grid):
    labels, _ = hand_grid
    seg = read_seg(seg_file)
    # From the SEG's own frame geometry (positions, orientation, spacing) ...
    np.testing.assert_array_equal(labels_from_seg(seg, source.shape, source.affine), labels)
    # ... and from its references to the source instances (highdicom's reader).
    by_instance = seg.get_pixels_by_source_instance(
        source_sop_instance_uids=list(source.sop_instance_uids), combine_segments=True
    )
    np.testing.assert_array_equal(np.transpose(by_instance, (2, 1, 0)), labels)


def test_references_and_patient(seg_file, source):
    seg = pydicom.dcmread(io.BytesIO(seg_file))
    first = source.datasets[0]
    assert seg.SOPClassUID == SegmentationStorage
    assert seg.SegmentationType == "BINARY"
    assert seg.StudyInstanceUID == first.StudyInstanceUID
    assert seg.FrameOfReferenceUID == first.FrameOfReferenceUID
    assert seg.PatientID == first.PatientID and seg.PatientName == first.PatientName
    assert seg.SeriesInstanceUID != first.SeriesInstanceUID
    referenced = seg.ReferencedSeriesSequence[0]
    assert referenced.SeriesInstanceUID == source.series_instance_uid
    assert {item.ReferencedSOPInstanceUID for item in referenced.ReferencedInstanceSequence} <= set(
        source.sop_instance_uids
    )
    # Each frame is derived from the source slice at its own position.
    by_position = {
        tuple(np.round(np.asarray(ds.ImagePositionPatient, float), 3)): ds.SOPInstanceUID for ds in source.datasets
    }
    for item in seg.PerFrameFunctionalGroupsSequence:
        position = tuple(np.round(np.asarray(item.PlanePositionSequence[0].ImagePositionPatient, float), 3))
        derived = item.DerivationImageSequence[0].SourceImageSequence[0].ReferencedSOPInstanceUID
        assert by_position[position] == derived


def test_segments_are_coded(seg_file):
    seg = pydicom.dcmread(io.BytesIO(seg_file))
    segments = seg.SegmentSequence
    assert len(segments) == 20
    for item, coding in zip(segments, BONE_CODINGS, strict=True):
        assert item.SegmentNumber == coding.segment_number
        assert item.SegmentedPropertyCategoryCodeSequence[0].CodeValue == "85756007"
        assert item.SegmentedPropertyCategoryCodeSequence[0].CodingSchemeDesignator == "SCT"
        assert item.SegmentedPropertyTypeCodeSequence[0].CodeValue == "272673000"
        region = item.AnatomicRegionSequence[0]
        assert region.CodingSchemeDesignator == "SCT"
        assert region.CodeValue == coding.anatomic_region.value
        assert region.AnatomicRegionModifierSequence[0].CodeValue == "7771000"  # Left
        assert item.TrackingID == coding.tracking_id
        assert item.SegmentAlgorithmType == "AUTOMATIC"
        assert "RecommendedDisplayCIELabValue" in item
    assert segments[0].AnatomicRegionSequence[0].CodeValue == "83936004"  # carpal bones
    by_name = {c.tracking_id: c for c in BONE_CODINGS}
    assert by_name["met2"].anatomic_region.value == "36455000"
    assert by_name["pro2"].description == "proximal phalanx of index finger"
    assert by_name["pro2"].anatomic_region.value == "83738005"
    assert by_name["int4"].description == "middle phalanx of ring finger"
    assert by_name["dis1"].anatomic_region.value == "76505004"
    assert by_name["dis5"].anatomic_region.value == "12406000"
    assert len({c.description for c in BONE_CODINGS}) == 20


def test_dciodvfy_accepts_the_seg(seg_file, tmp_path):
    tool = shutil.which("dciodvfy")
    if tool is None:
        pytest.skip("dciodvfy (Debian package dicom3tools) is not installed")
    path = tmp_path / "seg.dcm"
    path.write_bytes(seg_file)
    run = subprocess.run([tool, str(path)], capture_output=True, text=True, timeout=120)
    report = (run.stdout + run.stderr).strip().splitlines()
    assert report and report[0].strip() == "Segmentation", report
    problems = [line for line in report if line.startswith(("Error", "Warning"))]
    assert not problems, "\n".join(problems)


def test_source_without_type2_attributes(hand_grid, tmp_path):
    labels, image = hand_grid
    _, source = read_dicom_zip(series_zip(tmp_path / "anon.zip", anonymised(series_datasets(image))))
    seg = read_seg(part10_bytes(build_seg(source, labels, side="right")))
    assert set(ANONYMISED_AWAY) <= set(SOURCE_TYPE2_ATTRIBUTES)
    for name in ANONYMISED_AWAY:
        assert name in seg and seg.get(name) in ("", None), name  # present and empty (Type 2)
        assert name not in source.datasets[0]  # the source headers are left as they came
    assert seg.StudyInstanceUID == source.datasets[0].StudyInstanceUID
    np.testing.assert_array_equal(labels_from_seg(seg, source.shape, source.affine), labels)


def test_multiframe_source(model, hand_grid, tmp_path):
    """An Enhanced (legacy converted) MR source: frames referenced by number, masks on the right slices."""
    labels, image = hand_grid
    datasets = series_datasets(image)
    multi = hd.legacy.LegacyConvertedEnhancedMRImage(
        datasets[::-1], series_instance_uid=hd.UID(), series_number=4, sop_instance_uid=hd.UID(), instance_number=1
    )
    path = tmp_path / "mf.dcm"
    path.write_bytes(encode(multi))
    volume, source = read_dicom_file(path)
    np.testing.assert_array_equal(volume.data, image.data)
    seg = read_seg(part10_bytes(build_seg(source, labels)))
    np.testing.assert_array_equal(labels_from_seg(seg, source.shape, source.affine), labels)
    assert "AnatomicRegionModifierSequence" not in seg.SegmentSequence[0].AnatomicRegionSequence[0]
    frames = set()
    for item in seg.PerFrameFunctionalGroupsSequence:
        number = item.DerivationImageSequence[0].SourceImageSequence[0].ReferencedFrameNumber
        frames.update(int(n) for n in (number if isinstance(number, pydicom.multival.MultiValue) else [number]))
    k_nonempty = {k for k in range(labels.shape[2]) if labels[:, :, k].any()}
    assert frames == {source.frame_numbers[k] for k in k_nonempty}


def test_refuses_labels_off_the_grid(source, hand_grid):
    labels, _ = hand_grid
    with pytest.raises(InvalidInputError) as excinfo:
        build_seg(source, labels[:, :, :-1])
    assert excinfo.value.code == "seg_grid_mismatch"
    shifted = source.affine.copy()
    shifted[:3, 3] += 1.0
    with pytest.raises(InvalidInputError) as excinfo:
        build_seg(source, Volume(labels, shifted))
    assert excinfo.value.code == "seg_grid_mismatch"
    bad = labels.astype(np.int16)
    bad[0, 0, 0] = 21
    with pytest.raises(InvalidInputError) as excinfo:
        build_seg(source, bad)
    assert excinfo.value.code == "bad_labels"
