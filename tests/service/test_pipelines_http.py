"""The MRI and photo routes end to end: a real result when the trained models are installed, else a clear 503.

Either way the answer is checked: with models, the JSON's parameters reproduce its joints through the layer,
the label volume / label image is on the input's grid / the photo's size, and every URL serves its file.
"""

from __future__ import annotations

import gzip
import io
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest
from PIL import Image

from piano.lbs import NumpyPiano

PHOTOS = Path(__file__).resolve().parents[3] / "shared" / "hand_photos"


def layer_joints(model, hand) -> np.ndarray:
    out = NumpyPiano(model, 10)(
        np.array(hand["theta"])[None], np.array(hand["beta"])[None], np.array(hand["translation_mm"])[None]
    )
    mirror = np.array(hand["mirror"])
    return out.joints[0] @ mirror[:3, :3].T + mirror[:3, 3]


@pytest.fixture(scope="module")
def hand_volume(tmp_path_factory):
    from model_export.synth.generator import generate_sample

    sample = generate_sample(20240)
    path = tmp_path_factory.mktemp("mri") / "hand.nii.gz"
    path.write_bytes(sample.volume.to_nifti_bytes())
    return sample, path


def test_mri_upload(http, readiness, model, hand_volume):
    sample, path = hand_volume
    response = http.post("/v1/mri", files={"file": ("hand.nii.gz", path.read_bytes())})
    if "mri" in readiness["models"]["unavailable"]:
        assert response.status_code == 503 and response.json()["error"] == "model_unavailable"
        return
    assert response.status_code == 200, response.text
    doc = response.json()
    assert doc["kind"] == "mri" and doc["input"]["shape"] == list(sample.volume.shape)
    assert np.allclose(doc["input"]["spacing_mm"], sample.volume.spacing, atol=1e-4)
    hand = doc["hands"][0]
    assert hand["frame"] == "world_ras_mm" and hand["side"] in ("left", "right")
    joints = np.array([j["position_mm"] for j in hand["joints"]])
    assert np.abs(joints - layer_joints(model, hand)).max() < 1e-3
    # Joints in the input's world, where the hand is (the encoder's accuracy is the MRI pipeline's own test).
    assert np.linalg.norm(joints.mean(axis=0) - sample.joints_world.mean(axis=0)) < 50.0
    # Which fingers not to rely on, with each finger's distance from the bone net's boundaries.
    fingers = ["thumb", "index", "middle", "ring", "little"]
    if readiness.get("models", {}).get("mri_bonenet", {}).get("sha256") or "bone_surface_mm" in hand["extras"]:
        assert list(hand["extras"]["finger_surface_mm"]) == fingers
        assert set(hand["extras"]["fingers_uncertain"]) <= set(fingers)
    # What the label volume is made from: the image's bones named by the fit, or the fit rasterised.
    assert hand["extras"]["labels_source"] in ("evidence", "piano_fit")
    fine = readiness.get("models", {}).get("mri_bonenet_fine", {}).get("sha256")
    if fine and hand["extras"]["refinement"] == "bones":
        assert hand["extras"]["labels_source"] == "evidence"
        assert set(hand["extras"]["labels_fit_bones"]) <= set(range(20))
    labels = http.get(hand["labels_url"])
    assert labels.status_code == 200
    img = nib.Nifti1Image.from_bytes(gzip.decompress(labels.content))
    assert img.shape == sample.volume.shape
    assert np.allclose(img.affine, sample.volume.affine, atol=1e-3)
    values = np.unique(np.asarray(img.dataobj))
    assert values.min() == 0 and values.max() <= 20 and len(values) > 10
    assert http.get(hand["mesh_url"]).content[:4] == b"glTF"
    preview = Image.open(io.BytesIO(http.get(hand["preview_url"]).content))
    assert preview.width == 2 * preview.height  # bones beside a labelled slice


def test_rgb_upload(http, readiness, model):
    photo = PHOTOS / "photo1.jpg"
    if not photo.is_file():
        pytest.skip("sample photos not found next to the checkout")
    response = http.post("/v1/rgb", files={"file": (photo.name, photo.read_bytes(), "image/jpeg")})
    if "rgb" in readiness["models"]["unavailable"]:
        assert response.status_code == 503 and response.json()["error"] == "model_unavailable"
        return
    if response.status_code == 422:
        assert response.json()["error"] == "no_hand_detected"
        return
    assert response.status_code == 200, response.text
    doc = response.json()
    width, height = Image.open(photo).size
    assert doc["kind"] == "rgb" and sorted(doc["input"]["size_px"]) == sorted([width, height])
    for hand in doc["hands"]:
        assert hand["frame"] == "camera_mm"
        joints = np.array([j["position_mm"] for j in hand["joints"]])
        assert np.abs(joints - layer_joints(model, hand)).max() < 1e-3
        labels = Image.open(io.BytesIO(http.get(hand["labels_url"]).content))
        assert list(labels.size) == doc["input"]["size_px"] and labels.mode == "L"
        assert np.asarray(labels).max() <= 20 and np.count_nonzero(np.asarray(labels)) > 100
        overlay = Image.open(io.BytesIO(http.get(hand["overlay_url"]).content))
        assert list(overlay.size) == doc["input"]["size_px"]
        assert "keypoints_2d_px" in hand["extras"]
        sigma = np.array(hand["extras"]["joint_sigma_mm"])  # per joint, camera x / y / depth
        assert sigma.shape == (25, 3) and np.all(sigma > 0)
        assert np.median(sigma[:, 2]) > np.median(sigma[:, :2])  # one photo: depth is the least certain


def test_rgb_16bit_greyscale_png(http, readiness):
    """A 16-bit greyscale PNG is the same photo as its 8-bit copy (not clipped to white): the same hands."""
    photo = PHOTOS / "photo1.jpg"
    if not photo.is_file():
        pytest.skip("sample photos not found next to the checkout")
    if "rgb" in readiness["models"]["unavailable"]:
        pytest.skip("the service has no photo models")
    grey = np.asarray(Image.open(photo).convert("L"))
    answers = []
    for pixels in (grey, grey.astype(np.uint16) * 257):
        buffer = io.BytesIO()
        Image.fromarray(pixels).save(buffer, format="PNG")
        answers.append(http.post("/v1/rgb", files={"file": ("grey.png", buffer.getvalue(), "image/png")}))
    assert [a.status_code for a in answers] == [200, 200], [a.text[:200] for a in answers]
    eight, sixteen = (a.json()["hands"] for a in answers)
    assert len(sixteen) == len(eight) >= 1
    for a, b in zip(eight, sixteen, strict=True):
        joints_a = np.array([j["position_mm"] for j in a["joints"]])
        np.testing.assert_allclose(np.array([j["position_mm"] for j in b["joints"]]), joints_a, atol=1e-3)
