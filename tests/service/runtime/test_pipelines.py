"""Which MRI models the pipelines load: the fine bone net for labels from evidence and the finger pose net for
the bone fit's start are optional, and an
operator can turn it off (``PIANO_SERVE_MRI_LABELS_FROM_EVIDENCE=false``), and turn on bone fit restarts
(``PIANO_SERVE_MRI_RESTART_FITS=true``)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from piano.mri import pipeline as mri
from service.config import Settings
from service.runtime.pipelines import MRI_FINE_BONENET, MRI_FINGER_POSE, Pipelines

COMMITTED = mri.default_encoder_path().parent


def _pipelines(tmp_path: Path, model, directory: Path, **settings: object) -> Pipelines:
    config = Settings(_env_file=None, store_dir=tmp_path / "results", mri_model_dir=directory, **settings)
    return Pipelines(config, model, lambda infer, name: infer, routes=("mri",))


@pytest.fixture(scope="module")
def committed(model):
    if not (COMMITTED / MRI_FINE_BONENET).is_file() or not mri.default_bonenet_path().is_file():
        pytest.skip("no committed MRI bone nets")
    return model


def test_the_fine_bone_net_is_loaded_when_committed(tmp_path, committed) -> None:
    info = _pipelines(tmp_path, committed, COMMITTED).info
    assert info["mri_bonenet_fine"]["file"] == MRI_FINE_BONENET and len(info["mri_bonenet_fine"]["sha256"]) == 64


def test_labels_from_evidence_can_be_turned_off(tmp_path, committed) -> None:
    info = _pipelines(tmp_path, committed, COMMITTED, mri_labels_from_evidence=False).info
    assert "mri_bonenet_fine" not in info and "sha256" in info["mri_bonenet"]


def test_a_missing_fine_bone_net_means_labels_from_the_fit(tmp_path, committed) -> None:
    directory = tmp_path / "mri"
    directory.mkdir()
    for name in ("encoder.onnx", "manifest.json", "bonenet.onnx", "bonenet.json"):
        shutil.copy(COMMITTED / name, directory / name)
    pipelines = _pipelines(tmp_path, committed, directory)
    assert pipelines.info["mri_bonenet_fine"] == {"file": MRI_FINE_BONENET, "status": "missing: labels from the fit"}
    assert pipelines.info["mri_finger_pose"] == {
        "file": MRI_FINGER_POSE, "status": "missing: bone fits from the encoder's fingers"
    }  # fmt: skip
    assert "mri" not in pipelines.errors


def test_the_finger_pose_net_is_loaded_when_committed(tmp_path, committed) -> None:
    if not (COMMITTED / MRI_FINGER_POSE).is_file():
        pytest.skip("no committed finger pose net")
    info = _pipelines(tmp_path, committed, COMMITTED).info
    assert info["mri_finger_pose"]["file"] == MRI_FINGER_POSE and len(info["mri_finger_pose"]["sha256"]) == 64


def test_bone_fit_restarts_are_an_operator_choice(tmp_path, committed) -> None:
    assert _pipelines(tmp_path, committed, COMMITTED).mri_trust.restart_surface_mm == float("inf")  # default: off
    eager = _pipelines(tmp_path, committed, COMMITTED, mri_restart_fits=True).mri_trust
    assert eager.restart_surface_mm == mri.RESTART_SURFACE_MM
    assert eager.bone_surface_max_mm == mri.MriTrust.from_manifests().bone_surface_max_mm  # the rest as calibrated
