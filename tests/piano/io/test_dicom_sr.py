"""piano.io.dicom_sr: the 25 joints as a TID 1500 Comprehensive 3D SR (positions, coding, references, dciodvfy)."""

from __future__ import annotations

import io
import shutil
import subprocess

import numpy as np
import pydicom
import pytest
from pydicom.uid import Comprehensive3DSRStorage

from piano.errors import InvalidInputError
from piano.io.dicom import read_dicom_zip
from piano.io.dicom_seg import build_seg
from piano.io.dicom_sr import build_joints_sr, joints_from_sr, sigmas_from_sr
from piano.io.volume import Volume
from piano.lbs import NumpyPiano
from piano.rotations import axis_angle_to_matrix
from tests.service.dicom_series import encode, series_datasets, series_zip


@pytest.fixture(scope="module")
def case(model, demo_poses, tmp_path_factory):
    output = NumpyPiano(model)(demo_poses[2:3], np.zeros((1, 10)))
    joints = output.joints[0]
    affine = np.eye(4)
    affine[:3, :3] = axis_angle_to_matrix(np.array([0.1, 0.7, -0.2])) @ np.diag([1.5, 1.5, 3.0])
    affine[:3, 3] = joints.mean(axis=0) - affine[:3, :3] @ np.array([40.0, 40.0, 12.0])
    image = Volume(np.full((80, 80, 24), 100.0), affine)
    path = series_zip(tmp_path_factory.mktemp("sr") / "s.zip", series_datasets(image))
    _, source = read_dicom_zip(path)
    seg = build_seg(source, np.zeros(source.shape, np.uint8))
    sigma = np.repeat(np.linspace(1.0, 5.0, 25)[:, None], 3, axis=1)  # mm per axis
    sr = build_joints_sr(source, joints, model.joint_names, side="right", seg=seg, sigma_mm=sigma)
    return joints, source, seg, pydicom.dcmread(io.BytesIO(encode(sr)))


def test_joint_uncertainty_round_trips(case, model):
    *_, sr = case
    back = sigmas_from_sr(sr)
    assert list(back) == list(model.joint_names)
    np.testing.assert_allclose(list(back.values()), np.linspace(1.0, 5.0, 25), atol=1e-6)


def test_joint_positions_round_trip(case, model):
    joints, _, _, sr = case
    back = joints_from_sr(sr)
    assert list(back) == list(model.joint_names)
    error = max(float(np.abs(back[name] - joints[j]).max()) for j, name in enumerate(model.joint_names))
    assert error < 1e-4  # mm (SCOORD3D GraphicData is float32)


def test_sr_coding_and_references(case, model):
    _, source, seg, sr = case
    assert sr.SOPClassUID == Comprehensive3DSRStorage
    assert sr.StudyInstanceUID == source.study_instance_uid
    assert sr.PatientID == source.datasets[0].PatientID
    assert sr.ContentTemplateSequence[0].TemplateIdentifier == "1500"
    evidence = {
        item.ReferencedSOPInstanceUID
        for study in sr.CurrentRequestedProcedureEvidenceSequence
        for series in study.ReferencedSeriesSequence
        for item in series.ReferencedSOPSequence
    }
    assert set(source.sop_instance_uids) | {seg.SOPInstanceUID} == evidence
    measurements = next(g for g in sr.ContentSequence if g.ConceptNameCodeSequence[0].CodeValue == "126010")
    assert len(measurements.ContentSequence) == 25
    for group in measurements.ContentSequence:
        children = {c.ConceptNameCodeSequence[0].CodeMeaning: c for c in group.ContentSequence}
        assert children["Finding"].ConceptCodeSequence[0].CodeValue == "711101009"
        site = children["Finding Site"]
        assert site.ConceptCodeSequence[0].CodingSchemeDesignator == "SCT"
        assert site.ContentSequence[0].ConceptCodeSequence[0].CodeValue == "24028007"  # Right
        region = children["Image Region"]
        assert region.ValueType == "SCOORD3D" and region.GraphicType == "POINT"
        assert region.ReferencedFrameOfReferenceUID == source.frame_of_reference_uid


def test_dciodvfy_accepts_the_sr(case, tmp_path):
    tool = shutil.which("dciodvfy")
    if tool is None:
        pytest.skip("dciodvfy (Debian package dicom3tools) is not installed")
    path = tmp_path / "sr.dcm"
    path.write_bytes(encode(case[3]))
    run = subprocess.run([tool, str(path)], capture_output=True, text=True, timeout=120)
    report = (run.stdout + run.stderr).strip().splitlines()
    assert report and report[0].strip() == "Comprehensive3DSR", report
    problems = [line for line in report if line.startswith(("Error", "Warning"))]
    assert not problems, "\n".join(problems)


def test_refuses_bad_joints(case, model):
    joints, source, _, _ = case
    with pytest.raises(InvalidInputError) as excinfo:
        build_joints_sr(source, joints[:24], model.joint_names)
    assert excinfo.value.code == "bad_joints"
    bad = joints.copy()
    bad[3, 1] = np.nan
    with pytest.raises(InvalidInputError):
        build_joints_sr(source, bad, model.joint_names)
    with pytest.raises(InvalidInputError):
        build_joints_sr(source, joints, ["wrist", *model.joint_names[1:]])
