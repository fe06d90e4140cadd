"""POST /v1/results/{id}/refit over real HTTP: a person's corrections give a new result, the source stays."""

from __future__ import annotations

import gzip

import nibabel as nib
import numpy as np
import pytest

from tests.service.conftest import ROOT

PHOTOS = ROOT.parent / "shared" / "hand_photos"


def _joints(doc: dict, hand: int = 0) -> dict[str, np.ndarray]:
    return {j["name"]: np.array(j["position_mm"]) for j in doc["hands"][hand]["joints"]}


def test_photo_refit_moves_the_dragged_joint_and_keeps_the_source(http, readiness):
    if "rgb" in readiness["models"]["unavailable"]:
        pytest.skip("the service has no photo pipeline")
    source = http.post("/v1/rgb", files={"file": ("p.jpg", (PHOTOS / "photo3.jpg").read_bytes(), "image/jpeg")})
    assert source.status_code == 200, source.text[:300]
    before = source.json()
    target = _joints(before)["dis2_end"] + [10.0, -5.0, 0.0]
    answer = http.post(f"/v1/results/{before['id']}/refit", json={"joints": {"dis2_end": target.tolist()}})
    assert answer.status_code == 200, answer.text[:300]
    after = answer.json()
    assert after["id"] != before["id"] and after["kind"] == "rgb" and len(after["hands"]) == 1
    assert after["refit_of"]["id"] == before["id"] and list(after["refit_of"]["joints"]) == ["dis2_end"]
    assert np.linalg.norm(_joints(after)["dis2_end"] - target) < 2.0
    assert http.get(after["hands"][0]["overlay_url"]).content[:4] == b"\x89PNG"
    assert http.get(f"/v1/results/{before['id']}").json()["hands"] == before["hands"]  # the source untouched
    # a refit of a refit: it kept its photo too
    again = http.post(f"/v1/results/{after['id']}/refit", json={"reject_fingers": ["thumb"]})
    assert again.status_code == 200 and again.json()["refit_of"]["reject_fingers"] == ["thumb"]


def test_refit_refusals(http):
    layer = http.post("/v1/layer", json={}).json()
    refused = http.post(f"/v1/results/{layer['id']}/refit", json={"reject_fingers": ["index"]})
    assert refused.status_code == 422 and refused.json()["error"] == "refit_not_available"
    gone = http.post("/v1/results/AAAAAAAAAAAAAAAAAAAAAA/refit", json={"reject_fingers": ["index"]})
    assert gone.status_code == 404 and gone.json()["error"] == "not_found"
    for body, code in (({"reject_fingers": ["toe"]}, "validation_error"), ({"joints": {"dis2_end": [1, 2]}},
                       "validation_error"), ({"extra": 1}, "validation_error")):  # fmt: skip
        bad = http.post(f"/v1/results/{layer['id']}/refit", json=body)
        assert bad.status_code == 422 and bad.json()["error"] == code, (body, bad.text)


def test_mri_refit_on_the_stored_bone_map(http, readiness):
    if "mri" in readiness["models"]["unavailable"] or "mri_bonenet" not in readiness["models"]:
        pytest.skip("the service has no MRI pipeline with a bone net")
    from model_export.synth import SynthConfig, generate_sample

    sample = generate_sample(5, SynthConfig(grid="scanner", scanner_shape=(128, 128, 40)))
    scan = sample.volume.to_nifti_bytes(compress=True)
    source = http.post("/v1/mri", files={"file": ("s.nii.gz", scan, "application/gzip")}, timeout=300.0)
    assert source.status_code == 200, source.text[:300]
    before = source.json()
    target = _joints(before)["pro3"] + [0.0, 4.0, 3.0]
    answer = http.post(f"/v1/results/{before['id']}/refit", json={"joints": {"pro3": target.tolist()}},
                       timeout=300.0)  # fmt: skip
    assert answer.status_code == 200, answer.text[:300]
    after = answer.json()
    assert after["kind"] == "mri" and after["hands"][0]["extras"]["refinement"] == "bones"
    assert np.linalg.norm(_joints(after)["pro3"] - target) < 2.0
    labels = nib.Nifti1Image.from_bytes(gzip.decompress(http.get(after["hands"][0]["labels_url"]).content))
    assert labels.shape == tuple(before["input"]["shape"])
    wrong = http.post(f"/v1/results/{before['id']}/refit", json={"joints": {"knuckle": [0, 0, 0]}})
    assert wrong.status_code == 422 and wrong.json()["error"] == "bad_refit"
    none = http.post(f"/v1/results/{before['id']}/refit", json={})
    assert none.status_code == 422 and none.json()["error"] == "bad_refit"
    far = http.post(f"/v1/results/{before['id']}/refit", json={"hand": 3, "reject_fingers": ["index"]})
    assert far.status_code == 404 and far.json()["error"] == "not_found"
