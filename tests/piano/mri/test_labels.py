"""Labels from evidence (:mod:`piano.mri.labels`): the fine bone maps' bones named by a fit that is a little
off, on an oblique anisotropic scan grid, with exact ("oracle") fine maps."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from piano.io.labels import rasterize_bones
from piano.lbs import NumpyPiano
from piano.mri import labels as ml
from tests.piano.mri.test_pipeline import _oblique_affine


def _mean_dice(pred: np.ndarray, true: np.ndarray) -> float:
    scores = [2 * np.sum((pred == b) & (true == b)) / (np.sum(pred == b) + np.sum(true == b))
              for b in range(1, 21) if np.any(true == b)]  # fmt: skip
    return float(np.mean(scores))


@pytest.fixture(scope="module")
def hand(model, demo_poses):
    """True vertices, a fit 1.5 mm off (each finger its own way), and a 0.6 x 0.6 x 2 mm oblique scan grid."""
    verts = NumpyPiano(model, 10)(demo_poses[2][None], np.zeros((1, 10))).vertices[0]
    fit = verts.copy()
    rng = np.random.default_rng(3)
    for finger in range(6):
        bones = [b for b in range(20) if model.finger_of_bone(b) == finger]
        step = rng.normal(size=3)
        fit[np.isin(model.vertex_bone, bones)] += 1.5 * step / np.linalg.norm(step)
    shape = (260, 260, 60)
    affine = _oblique_affine((0.6, 0.6, 2.0), 0.4, np.zeros(3))
    centre = (verts.min(0) + verts.max(0)) / 2
    affine[:3, 3] = centre - affine[:3, :3] @ ((np.array(shape) - 1) / 2)
    return verts, fit, shape, affine


def _oracle_maps(model, verts: np.ndarray, fit: np.ndarray, blind: tuple[int, ...] = ()) -> list[ml.FineBoneMap]:
    """The true bones on the grids the fit asks for (0 / 1: the boundary lies at probability 0.5, so the tests
    label at ``threshold=0.5``); the parts ``blind`` (by finger) show nothing."""
    maps = []
    for bones, shape, affine in ml.fine_grids(model, fit):
        prob = (rasterize_bones(model, verts, shape, affine) > 0).astype(np.float32)
        if model.finger_of_bone(bones[0]) in blind:
            prob[:] = 0.0
        maps.append(ml.FineBoneMap(prob, affine, bones))
    return maps


def test_fine_grids_cover_each_part_on_its_principal_axes(model, hand) -> None:
    _, fit, _, _ = hand
    grids = ml.fine_grids(model, fit)
    assert sorted(b for bones, _, _ in grids for b in bones) == list(range(20))
    assert len(grids) == 6  # the carpus and five fingers with their metacarpals
    for bones, shape, affine in grids:
        assert all(n % 4 == 0 for n in shape)
        np.testing.assert_allclose(affine[:3, :3].T @ affine[:3, :3], np.eye(3) * ml.SPACING_MM**2, atol=1e-9)
        assert np.linalg.det(affine[:3, :3]) > 0
        mine = fit[np.isin(model.vertex_bone, bones)]
        idx = (mine - affine[:3, 3]) @ np.linalg.inv(affine[:3, :3]).T
        margin = ml.MARGIN_MM / ml.SPACING_MM - 1e-6
        assert idx.min() >= margin and np.all(idx.max(axis=0) <= np.array(shape) - 1 - margin + 4)
    voxels = sum(int(np.prod(s)) for _, s, _ in grids)
    box = np.prod(np.ptp(fit, axis=0) + 2 * ml.MARGIN_MM) / ml.SPACING_MM**3
    assert voxels < 0.7 * box  # the parts' boxes hold far fewer voxels than the hand's box


def test_labels_follow_the_evidence_not_the_fit(model, hand) -> None:
    verts, fit, shape, affine = hand
    true = rasterize_bones(model, verts, shape, affine)
    raster = rasterize_bones(model, fit, shape, affine)
    labels, from_fit = ml.evidence_labels(model, fit, _oracle_maps(model, verts, fit), shape, affine, threshold=0.5)
    assert labels.shape == shape and labels.dtype == np.uint8 and from_fit == []
    assert _mean_dice(raster, true) < 0.8
    assert _mean_dice(labels, true) > 0.9
    assert set(np.unique(labels)) == set(range(21))


def test_bones_without_evidence_are_rasterised_from_the_fit(model, hand) -> None:
    verts, fit, shape, affine = hand
    maps = _oracle_maps(model, verts, fit, blind=(1,))  # the thumb's map shows no bone
    labels, from_fit = ml.evidence_labels(model, fit, maps, shape, affine, threshold=0.5)
    thumb = [b for b in range(20) if model.finger_of_bone(b) == 1]
    assert from_fit == thumb
    raster = rasterize_bones(model, fit, shape, affine, bones=thumb)
    for b in thumb:  # the fit's bone, less what evidence of a neighbouring bone already holds
        mine = raster == b + 1
        assert np.all(mine[labels == b + 1]) and np.mean(labels[mine] == b + 1) > 0.95
    true = rasterize_bones(model, verts, shape, affine)
    others = [b for b in range(20) if b not in thumb]
    scores = [2 * np.sum((labels == b + 1) & (true == b + 1)) / (np.sum(labels == b + 1) + np.sum(true == b + 1))
              for b in others]  # fmt: skip
    assert np.mean(scores) > 0.9


def test_where_the_net_hesitates_the_fitted_bone_decides(model, hand) -> None:
    """A shell of 0.6 (below the threshold: a net unsure of the boundary) 3 mm around the true bones: its voxels
    are bone where they lie well inside the fitted bones and not where they lie well outside them."""
    verts, fit, shape, affine = hand
    maps = []
    for fine in _oracle_maps(model, verts, fit):
        shell = ndimage.binary_dilation(fine.prob > 0, iterations=3) & (fine.prob == 0)
        maps.append(ml.FineBoneMap(np.where(shell, 0.6, fine.prob).astype(np.float32), fine.affine, fine.bones))
    labels, _ = ml.evidence_labels(model, fit, maps, shape, affine)
    spacing = np.linalg.norm(affine[:3, :3], axis=0)
    true = rasterize_bones(model, verts, shape, affine) > 0
    raster = rasterize_bones(model, fit, shape, affine) > 0
    from_true = ndimage.distance_transform_edt(~true, sampling=spacing)
    halo = (from_true > 1.2) & (from_true < 2.2)  # in the shell, clear of the true bones' own voxels
    inside = halo & (ndimage.distance_transform_edt(raster, sampling=spacing) > 0.9)
    outside = halo & (ndimage.distance_transform_edt(~raster, sampling=spacing) > 1.5)
    assert inside.sum() > 200 and outside.sum() > 500
    assert np.mean(labels[inside] > 0) > 0.8 and np.mean(labels[outside] > 0) < 0.05
    assert np.mean(labels[true] > 0) > 0.95  # confident evidence stays bone wherever the fit is


def test_evidence_far_from_every_fitted_bone_is_left_out(model, hand) -> None:
    """Bone the fit does not come near (a forearm, a tendon, the other hand) gets no label."""
    verts, fit, shape, affine = hand
    moved = fit + np.array([0.0, 0.0, 2 * ml.REACH_MM + 20.0])
    labels, _ = ml.evidence_labels(model, moved, _oracle_maps(model, verts, moved), shape, affine, threshold=0.5)
    assert np.all(rasterize_bones(model, moved, shape, affine)[labels > 0] > 0)  # only the fit's own raster


class OracleFineNet:
    """Answers the true bones on each fine grid the pipeline asked for (recorded by a spy on
    :func:`piano.mri.labels.fine_grids`, in order), as logits."""

    def __init__(self, model, verts: np.ndarray, grids: list) -> None:
        self.model, self.verts, self.grids, self.calls = model, verts, grids, 0

    def __call__(self, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        _, shape, affine = self.grids[self.calls]
        self.calls += 1
        assert inputs["volume"].shape == (1, 1, *shape) and inputs["volume"].dtype == np.float32
        bone = rasterize_bones(self.model, self.verts, shape, affine) > 0
        return {"logits": np.where(bone, 8.0, -8.0).astype(np.float32)[None, None]}


def test_predict_labels_the_scans_bones_and_says_so(model, demo_poses, monkeypatch) -> None:
    """With a fine bone net, the label volume ``label_volume`` returns for the scan's grid is the evidence
    labelled by the fit (``labels_source``); on another grid, or after a refit, the fit rasterised."""
    from piano.mri import pipeline as mri
    from tests.piano.mri.test_pipeline import OracleBoneNet, OracleEncoder, _phantom, _spy_on_grids

    theta = demo_poses[4].copy()
    beta = np.linspace(-100, 100, 10)
    volume, _, verts, trans = _phantom(model, theta, beta, "right")
    encoder = OracleEncoder(volume, theta, beta, trans + np.array([2.0, -1.0, 1.0]), verts, "right")
    grids, centres = _spy_on_grids(monkeypatch)
    encoder.centres = centres
    fine_grids: list = []
    original = mri.fine_grids

    def spy(model_, vertices):
        fine_grids.extend(original(model_, vertices))
        return fine_grids[-6:]

    monkeypatch.setattr(mri, "fine_grids", spy)
    fine = OracleFineNet(model, verts, fine_grids)
    (hand,) = mri.predict(volume, encoder, model, bonenet=OracleBoneNet(model, verts, grids), fine_bonenet=fine)
    assert hand.extras["refinement"] == "bones" and fine.calls == 6
    assert hand.extras["labels_source"] == "evidence" and hand.extras["labels_fit_bones"] == []
    assert hand.extras["fine_refit"] and hand.extras["fine_surface_mm"] < 0.5  # refitted to the 1 mm evidence
    labels = mri.label_volume(model, hand, volume.shape, volume.affine)
    assert labels is hand.artifacts["labels"].data
    true = rasterize_bones(model, verts, volume.shape, volume.affine)
    assert _mean_dice(labels, true) > 0.8  # at the module's threshold a 0 / 1 map's bones shrink by 1/4 voxel
    other = volume.affine.copy()
    other[:3, 3] += 1.0
    assert np.array_equal(mri.label_volume(model, hand, volume.shape, other),
                          rasterize_bones(model, hand.vertices, volume.shape, other))  # fmt: skip
    again = mri.refit(hand.artifacts["bone_map"], hand, model)
    assert again.extras["labels_source"] == "piano_fit" and "labels" not in again.artifacts
    assert mri.result_to_json(hand, model)["extras"]["labels_source"] == "evidence"
