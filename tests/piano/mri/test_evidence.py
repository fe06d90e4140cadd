"""The evidence-first MRI pipeline: frames, sides and mirroring with exact "oracle" networks (they answer the
true bones on whatever grid the pipeline chose), no-hand inputs, the limits from a manifest, the files it
writes, and the committed networks where there are any."""

from __future__ import annotations

import json
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest
from nibabel.testing import data_path
from scipy import ndimage

from piano.errors import InvalidInputError, NoHandFoundError
from piano.io.labels import rasterize_bones
from piano.io.volume import Volume
from piano.lbs import NumpyPiano
from piano.mri import evidence
from piano.mri.bones import BoneMap
from piano.mri.geometry import (
    FOREARM_CLASS,
    N_CLASSES,
    N_FEATURES,
    POINT_GROUP,
    POINT_SCALE_MM,
    SPACING_MM,
    canonical_view,
    principal_frame,
)
from piano.result import joints_by_name

from .test_pipeline import _phantom as _scan

MX = np.array([-1.0, 1.0, 1.0])


def _phantom(model, theta, beta, side: str) -> tuple[Volume, np.ndarray, np.ndarray]:
    """:func:`tests.piano.mri.test_pipeline._phantom` (a crude oblique, anisotropic hand scan): (volume, world joints,
    world vertices)."""
    volume, joints, verts, _ = _scan(model, theta, beta, side)
    return volume, joints, verts


def _block_mode(labels: np.ndarray) -> np.ndarray:
    """Per 2x2x2 block the most frequent nonzero label (0 if none): a perfect identity net's answer."""
    x, y, z = (n // 2 for n in labels.shape)
    blocks = labels[: 2 * x, : 2 * y, : 2 * z].reshape(x, 2, y, 2, z, 2).transpose(0, 2, 4, 1, 3, 5).reshape(-1, 8)
    counts = np.stack([(blocks == c).sum(axis=1) for c in range(N_CLASSES)], axis=1)
    counts[:, 0] = 0
    return np.where(counts.max(axis=1) > 0, counts.argmax(axis=1), 0).reshape(x, y, z)


class OracleNets:
    """A bone net and a bone identity net that answer the truth: the true bone mask on the grid the pipeline
    resampled the scan to (recorded by a spy on :func:`piano.evidence.region_grid`), and, in the identity net's
    view of that map (:func:`piano.mri.geometry.canonical_view`, as points), each 4 mm voxel's nearest true bone (not
    bone farther than one 4 mm voxel from any)."""

    def __init__(self, model, volume: Volume, verts: np.ndarray, monkeypatch, identity: bool = True) -> None:
        self.model, self.volume, self.verts, self.identity = model, volume, verts, identity
        self.grids: list[tuple[tuple[int, int, int], np.ndarray]] = []
        original = evidence.region_grid

        def spy(*args: object) -> tuple[tuple[int, int, int], np.ndarray]:
            self.grids.append(original(*args))
            return self.grids[-1]

        monkeypatch.setattr(evidence, "region_grid", spy)
        self.models = evidence.MriModels(self.bonenet, self.boneid)

    def _truth(self) -> tuple[np.ndarray, np.ndarray]:
        shape, affine = self.grids[-1]
        labels = rasterize_bones(self.model, self.verts, shape, affine)
        return labels, affine

    def bonenet(self, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        shape, _ = self.grids[-1]
        assert inputs["volume"].shape == (1, 1, *shape) and inputs["volume"].dtype == np.float32
        labels, _ = self._truth()
        return {"logits": np.where(labels > 0, 8.0, -8.0).astype(np.float32)[None, None]}

    def boneid(self, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        labels, affine = self._truth()
        fov = BoneMap.fov_of(self.volume, labels.shape, affine)
        prob = np.where(fov & (labels > 0), 1.0 / (1.0 + np.exp(-8.0)), 1.0 / (1.0 + np.exp(8.0))).astype(np.float32)
        q, centre = principal_frame(prob, affine)
        view = _block_mode(canonical_view(labels, affine, q, centre, order=0))
        dist, index = ndimage.distance_transform_edt(view == 0, return_indices=True)
        classes = np.where((dist <= 1.0) & self.identity, view[tuple(index)], 0)
        points = inputs["points"]
        assert points.shape[1:] == (POINT_GROUP, N_FEATURES)
        # Each point's voxel in the view, from its position (piano.mri.geometry.id_points).
        voxel = np.rint(points[..., :3] * POINT_SCALE_MM / SPACING_MM + (view.shape[0] - 1) / 2).astype(int)
        logits = np.full((*points.shape[:2], N_CLASSES), -8.0, np.float32)
        np.put_along_axis(logits, classes[tuple(np.moveaxis(voxel, -1, 0))][..., None], 8.0, axis=-1)
        return {"logits": logits}


@pytest.mark.parametrize("side", ["right", "left"])
def test_oracle_networks_recover_the_hand_and_its_side(model, demo_poses, side: str, monkeypatch) -> None:
    """From the true bones and their identities the pipeline finds the side itself and puts every joint within
    a few millimetres, in the input's world (oblique, anisotropic grid)."""
    theta = demo_poses[4].copy()
    theta[0] = [1.2, -0.4, 0.9]
    beta = np.linspace(-150, 150, 10)
    volume, joints, verts = _phantom(model, theta, beta, side)
    oracle = OracleNets(model, volume, verts, monkeypatch)
    (result,) = evidence.predict(volume, oracle.models, model)
    assert result.side == side and result.frame == "world_ras_mm"
    assert result.extras["side_source"] in ("centroids", "bone_fit")
    err = np.linalg.norm(result.joints - joints, axis=1)
    # The oracle names bones on 4 mm voxels: a small distal phalanx can share most of its voxels with its
    # neighbour, so its tip is the least sure joint.
    assert err.mean() < 2.5 and err.max() < 12.0
    assert result.extras["bone_surface_mm"] < 1.5 and result.extras["fingers_uncertain"] == []
    assert result.extras["labels_source"] == "piano_fit"
    sigma = np.asarray(result.extras["joint_sigma_mm"])
    assert sigma.shape == (25, 3) and np.all(sigma > 0)
    # theta, beta and translation reproduce the joints through the layer and the mirror.
    again = NumpyPiano(model, 10)(result.theta[None], result.beta[None], result.translation_mm[None]).joints[0]
    np.testing.assert_allclose(again @ result.mirror[:3, :3].T, result.joints, atol=1e-6)
    np.testing.assert_allclose(result.mirror[0, 0], -1.0 if side == "left" else 1.0)
    record = evidence.result_to_json(result, model)["extras"]
    assert list(record["finger_surface_mm"]) == ["thumb", "index", "middle", "ring", "little"]
    assert np.asarray(record["joint_sigma_mm"]).shape == (25, 3)


def test_a_side_given_by_the_caller_is_kept(model, demo_poses, monkeypatch) -> None:
    volume, _, verts = _phantom(model, demo_poses[2], np.zeros(10), "right")
    oracle = OracleNets(model, volume, verts, monkeypatch)
    (forced,) = evidence.predict(volume, oracle.models, model, side="left")
    assert forced.side == "left" and forced.extras["side_source"] == "request"
    (auto,) = evidence.predict(volume, oracle.models, model)
    assert auto.side == "right"
    # The wrong side explains the bones worse: its fit lies farther from them.
    assert forced.extras["bone_surface_mm"] > auto.extras["bone_surface_mm"]


def test_bone_that_is_no_hands_bone_is_no_hand(model, demo_poses, monkeypatch) -> None:
    """Bright bone-like tissue that the identity net does not take for any hand bone is reported as no hand."""
    volume, _, verts = _phantom(model, demo_poses[0], np.zeros(10), "right")
    oracle = OracleNets(model, volume, verts, monkeypatch, identity=False)
    with pytest.raises(NoHandFoundError) as info:
        evidence.predict(volume, oracle.models, model)
    assert "look like a hand's" in info.value.message


def test_forearm_voxels_are_not_fitted() -> None:
    """What the identity net calls forearm stays out of the map the hand is fitted to."""
    from piano.mri.geometry import hand_map

    prob = np.zeros((16, 16, 16), np.float32)
    prob[2:6, 2:6, 2:6] = 1.0
    prob[8:12, 8:12, 8:12] = 1.0
    classes = np.zeros(prob.shape, np.int8)
    classes[2:6, 2:6, 2:6] = 1  # carpal
    classes[8:12, 8:12, 8:12] = FOREARM_CLASS
    hand = hand_map(BoneMap(prob, np.diag([2.0, 2, 2, 1]), np.ones(prob.shape, bool)), classes)
    assert hand.mask[3, 3, 3] and not hand.mask[9, 9, 9]


def _committed_models_or_skip() -> evidence.MriModels:
    directory = evidence.default_model_dir()
    if not all((directory / name).is_file() for name in (evidence.BONENET, evidence.BONEID)):
        pytest.skip(f"no committed MRI networks in {directory}")
    return evidence.load_models(directory)


@pytest.mark.parametrize("name", ["example4d.nii.gz", "anatomical.nii", "standard.nii.gz", "functional.nii"])
def test_nibabel_test_images_have_no_hand(model, name: str) -> None:
    img = nib.load(Path(data_path) / name)
    data = np.asanyarray(img.dataobj)
    if data.ndim == 4:
        data = data[..., 0]
    volume = Volume(np.asarray(data), img.affine)
    with pytest.raises(NoHandFoundError) as info:
        evidence.predict(volume, _committed_models_or_skip(), model)
    assert info.value.confidence is not None and 0.0 <= info.value.confidence < 0.5


def test_side_argument_is_checked(model) -> None:
    models = evidence.MriModels(lambda x: x, lambda x: x)
    with pytest.raises(InvalidInputError):
        evidence.predict(Volume(np.zeros((8, 8, 8)), np.eye(4)), models, model, side="both")


def test_limits_come_from_the_manifest(tmp_path) -> None:
    path = tmp_path / "boneid.json"
    path.write_text(json.dumps({"file": "boneid.onnx", "limits": {"finger_surface_trust_mm": 1.25,
                                                                    "sigma_mm": [1, 2], "unknown": 3}}))  # fmt: skip
    limits = evidence.MriLimits.from_manifest(path)
    assert limits.finger_surface_trust_mm == 1.25 and limits.sigma_mm == (1, 2)
    assert limits.side_margin == evidence.MriLimits().side_margin
    assert evidence.MriLimits.from_manifest(tmp_path / "missing.json") == evidence.MriLimits()


def test_process_file_writes_json_glb_and_labels(model, demo_poses, tmp_path, monkeypatch) -> None:
    theta = demo_poses[5].copy()
    volume, joints, verts = _phantom(model, theta, np.zeros(10), "left")
    path = tmp_path / "scan.nii.gz"
    volume.to_nifti(path)
    oracle = OracleNets(model, volume, verts, monkeypatch)
    record = evidence.process_file(path, tmp_path / "out", oracle.models, model)
    assert record["files"] == ["scan.json", "scan.glb", "scan_labels.nii.gz"]
    written = json.loads((tmp_path / "out" / "scan.json").read_text())
    (hand,) = written["hands"]
    assert hand["side"] == "left" and hand["frame"] == "world_ras_mm"
    assert hand["extras"]["refinement"] == "bones" and hand["extras"]["labels_source"] == "piano_fit"
    assert np.linalg.norm(np.array(joints_by_name(hand)["dis2_end"]) - joints[9]) < 6.0
    assert (tmp_path / "out" / "scan.glb").read_bytes()[:4] == b"glTF"
    labels = Volume.from_nifti(tmp_path / "out" / "scan_labels.nii.gz")
    np.testing.assert_allclose(labels.affine, volume.affine, atol=1e-4)
    truth = rasterize_bones(model, verts, volume.shape, volume.affine)
    assert np.mean(labels.data[truth > 0] == truth[truth > 0]) > 0.5


def test_committed_networks_on_a_synthetic_scan(model) -> None:
    """The committed networks find a hand of the generator's training ranges, on its side, to within a centimetre."""
    models = _committed_models_or_skip()
    from model_export.synth import SynthConfig, generate_sample

    s = generate_sample(5_100_001, SynthConfig())
    (hand,) = evidence.predict(s.volume, models, model)
    assert hand.side == s.side
    assert np.linalg.norm(hand.joints - s.joints_world, axis=1).mean() < 10.0
