"""DICOM series through the service: ``POST /v1/mri`` with a zip answers like its NIfTI twin (and serves the
SEG, SR, .seg.nrrd and OBJ of the result), keeps patient identifiers out of an anonymised series' objects, and
refuses a zip of several series. The reader itself: tests/piano/io/test_dicom.py."""

from __future__ import annotations

import io
import zipfile

import httpx
import numpy as np
import pydicom
import pytest

from piano.io.volume import Volume
from tests.piano.io.test_dicom import oblique_affine
from tests.service.dicom_series import anonymised, encode, series_datasets, series_zip, write_zip


@pytest.fixture
def volume() -> Volume:
    data = np.random.default_rng(0).integers(-100, 2000, size=(20, 24, 9)).astype(np.float32)
    return Volume(data, oblique_affine())


def _right_handed_sample():
    """A synthetic hand MRI (the MRI data generator) on a right-handed grid, so that the DICOM series read
    back has exactly the NIfTI twin's grid (a left-handed one comes back with its slice axis reversed)."""
    from model_export.synth import SynthConfig, generate_sample

    sample = generate_sample(5, SynthConfig(grid="scanner", scanner_shape=(128, 128, 40)))
    volume = sample.volume
    if np.linalg.det(volume.affine[:3, :3]) < 0:
        flip = np.eye(4)
        flip[2, 2], flip[2, 3] = -1.0, volume.shape[2] - 1
        volume = Volume(np.ascontiguousarray(volume.data[:, :, ::-1]), volume.affine @ flip)
    return volume


def test_service_answers_dicom_like_its_nifti_twin(server, readiness, tmp_path):
    volume = _right_handed_sample()
    nifti = volume.to_nifti_bytes(compress=True)
    dicom = series_zip(tmp_path / "twin.zip", series_datasets(volume)).read_bytes()
    with httpx.Client(base_url=server.url, timeout=300.0) as client:
        answers = [
            client.post("/v1/mri", files={"file": (name, data, kind)})
            for name, data, kind in (("twin.nii.gz", nifti, "application/gzip"), ("twin.zip", dicom, "application/zip"))
        ]
    unavailable = readiness.get("unavailable") or (readiness.get("models") or {}).get("unavailable") or {}
    if "mri" in unavailable:
        assert [a.status_code for a in answers] == [503, 503]
        assert {a.json()["error"] for a in answers} == {"model_unavailable"}
        pytest.skip(f"the service has no MRI model: {unavailable['mri']}")
    assert [a.status_code for a in answers] == [200, 200], [a.text[:300] for a in answers]
    from_nifti, from_dicom = (a.json() for a in answers)
    assert from_dicom["input"]["shape"] == from_nifti["input"]["shape"]
    np.testing.assert_allclose(from_dicom["input"]["affine"], from_nifti["input"]["affine"], atol=1e-4)
    assert len(from_dicom["hands"]) == len(from_nifti["hands"]) >= 1
    for a, b in zip(from_dicom["hands"], from_nifti["hands"], strict=True):
        joints_a = np.array([j["position_mm"] for j in a["joints"]])
        joints_b = np.array([j["position_mm"] for j in b["joints"]])
        # Sub-millimetre, not bitwise: the affines agree to 1e-4 mm, but the bone refinement thresholds the bone
        # net's mask on a 2 mm grid, and a voxel that crosses 0.5 moves the fit by a fraction of a millimetre.
        np.testing.assert_allclose(joints_a, joints_b, atol=0.5)
        assert a.get("seg_url") and not b.get("seg_url")
        assert a.get("sr_url") and not b.get("sr_url")
    _check_dicom_objects(server, from_dicom, from_nifti, tmp_path)


def _check_dicom_objects(server, from_dicom: dict, from_nifti: dict, tmp_path) -> None:
    """A DICOM result serves each hand's SEG and joints SR (the JSON's joints, in the source's study, with the
    SEG as evidence); a NIfTI result has neither and says so."""
    from piano.io.dicom_sr import joints_from_sr, sigmas_from_sr

    hand = from_dicom["hands"][0]
    with httpx.Client(base_url=server.url, timeout=60.0) as client:
        seg = pydicom.dcmread(io.BytesIO(client.get(hand["seg_url"]).content))
        got = client.get(hand["sr_url"])
        missing = client.get(f"/v1/results/{from_nifti['id']}/sr.dcm")
    assert got.status_code == 200 and got.headers["content-type"] == "application/dicom"
    sr = pydicom.dcmread(io.BytesIO(got.content))
    back = joints_from_sr(sr)
    joints = {j["name"]: np.array(j["position_mm"]) for j in hand["joints"]}
    assert list(back) == list(joints)
    assert max(float(np.abs(back[n] - joints[n]).max()) for n in joints) < 1e-3
    # each joint's uncertainty as the result states it (the root mean square of its per-axis sigmas)
    sigma = np.sqrt(np.mean(np.asarray(hand["extras"]["joint_sigma_mm"]) ** 2, axis=1))
    np.testing.assert_allclose(list(sigmas_from_sr(sr).values()), sigma, rtol=1e-5)
    assert sr.StudyInstanceUID == seg.StudyInstanceUID and sr.SeriesInstanceUID != seg.SeriesInstanceUID
    evidence = {item.ReferencedSOPInstanceUID for study in sr.CurrentRequestedProcedureEvidenceSequence
                for series in study.ReferencedSeriesSequence for item in series.ReferencedSOPSequence}  # fmt: skip
    assert seg.SOPInstanceUID in evidence
    for ds in (seg, sr):
        assert ds.SeriesDescription and "research use" in ds.SeriesDescription
        assert ds.Manufacturer == "piano-serve" and ds.ManufacturerModelName and ds.SoftwareVersions
    assert missing.status_code == 404 and missing.json()["error"] == "artifact_not_available"
    _check_seg_nrrd(server, from_nifti, tmp_path)


def _check_seg_nrrd(server, result: dict, tmp_path) -> None:
    """Every MRI result serves its label volume as a 3D Slicer segmentation: the same voxels and grid."""
    import slicerio

    hand = result["hands"][0]
    with httpx.Client(base_url=server.url, timeout=60.0) as client:
        nrrd = client.get(hand["seg_nrrd_url"])
        labels = Volume.from_nifti(client.get(hand["labels_url"]).content)
    assert nrrd.status_code == 200, nrrd.text[:200]
    (tmp_path / "bones.seg.nrrd").write_bytes(nrrd.content)
    seg = slicerio.read_segmentation(str(tmp_path / "bones.seg.nrrd"))
    assert len(seg["segments"]) == 20
    np.testing.assert_array_equal(seg["voxels"], np.asarray(labels.data))
    np.testing.assert_allclose(np.diag([-1.0, -1.0, 1.0, 1.0]) @ seg["ijkToLPS"], labels.affine, atol=1e-3)
    _check_obj(server, hand)


def _vertices_of_obj(text: str) -> np.ndarray:
    return np.array([[float(x) for x in line.split()[1:4]] for line in text.splitlines() if line.startswith("v ")])


def _check_obj(server, hand: dict) -> None:
    """An MRI result's OBJ states its patient frame; read in the frame it states, RAS and LPS files agree."""
    with httpx.Client(base_url=server.url, timeout=60.0) as client:
        ras, lps = (client.get(hand["obj_url"], params=p) for p in ({}, {"space": "lps"}))
    assert ras.status_code == lps.status_code == 200
    assert "# SPACE=RAS" in ras.text and "# SPACE=LPS" in lps.text
    with httpx.Client(base_url=server.url, timeout=60.0) as client:
        stl = zipfile.ZipFile(io.BytesIO(client.get(hand["stl_url"], params={"space": "lps"}).content))
    assert len(stl.namelist()) == 20 and b"SPACE=LPS" in stl.read("carpal.stl")[:80]
    np.testing.assert_allclose(_vertices_of_obj(lps.text) * [-1.0, -1.0, 1.0], _vertices_of_obj(ras.text), atol=1e-4)
    # RAS mm, the frame of the JSON's joints: the carpal joint lies among the bones' vertices.
    vertices, carpal = _vertices_of_obj(ras.text), np.array(hand["joints"][0]["position_mm"])
    assert np.linalg.norm(vertices - carpal, axis=1).min() < 15.0


def test_service_answers_an_anonymised_series(server, readiness, tmp_path):
    """A series without Type 2 patient/study attributes (an anonymised export): 200 with its SEG and SR, not a
    500."""
    if "mri" in readiness["models"]["unavailable"]:
        pytest.skip("the service has no MRI model")
    path = series_zip(tmp_path / "anon.zip", anonymised(series_datasets(_right_handed_sample())))
    with httpx.Client(base_url=server.url, timeout=300.0) as client:
        answer = client.post("/v1/mri", files={"file": ("anon.zip", path.read_bytes(), "application/zip")})
        assert answer.status_code == 200, answer.text[:300]
        seg = client.get(answer.json()["hands"][0]["seg_url"])
        sr = client.get(answer.json()["hands"][0]["sr_url"])
    assert seg.status_code == 200 and sr.status_code == 200
    for got in (seg, sr):
        stored = pydicom.dcmread(io.BytesIO(got.content))
        assert stored.PatientID == "" and stored.PatientBirthDate == ""


def test_service_refuses_a_zip_of_several_series(server, volume, tmp_path):
    first = series_datasets(volume)
    second = series_datasets(volume, study_uid=first[0].StudyInstanceUID)
    path = write_zip(tmp_path / "two.zip", [(f"{i}.dcm", encode(ds)) for i, ds in enumerate(first + second)])
    with server.client() as client:
        answer = client.post("/v1/mri", files={"file": ("two.zip", path.read_bytes(), "application/zip")})
    assert answer.status_code == 422, answer.text
    assert answer.json()["error"] == "multiple_series"
