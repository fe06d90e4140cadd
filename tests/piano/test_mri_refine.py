"""Refinement by segmentation: bone moments of a label volume and of the posed mesh, and the fit that
recovers a hand (and its side) from a segmentation alone."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from piano import mri
from piano.anatomy import angles_to_theta, bone_frames
from piano.labels import rasterize_bones
from piano.lbs import NumpyPiano
from piano.measurements import bone_volumes
from piano.mri_refine import PALM_BONES, SegmentationFit, SolidMoments, segmentation_moments

G, H = mri.GRID, mri.SPACING_MM


def _probabilities(labels: np.ndarray, blur: float = 0.6) -> np.ndarray:
    """One-hot classes of a label volume, softened like a network's output."""
    onehot = np.eye(21, dtype=np.float32)[labels].transpose(3, 0, 1, 2)
    return np.stack([ndimage.gaussian_filter(c, blur) for c in onehot])


def _crop_labels(model, theta, beta, trans) -> tuple[np.ndarray, np.ndarray]:
    out = NumpyPiano(model, 10)(theta[None], beta[None], trans[None])
    return rasterize_bones(model, out.vertices[0], (G, G, G), mri.crop_affine(np.zeros(3))), out.joints[0]


def test_segmentation_moments_of_a_box() -> None:
    labels = np.zeros((G, G, G), np.uint8)
    labels[10:20, 30:34, 40:41] = 6  # bone 5, 10 x 4 x 1 voxels
    m = segmentation_moments(np.eye(21, dtype=np.float32)[labels].transpose(3, 0, 1, 2), H)
    assert m.mass[5] == pytest.approx(40 * H**3 / 1000)
    assert m.mass[np.arange(20) != 5].max() == 0
    centre = (np.array([14.5, 31.5, 40.0]) - (G - 1) / 2) * H
    np.testing.assert_allclose(m.centroid[5], centre, atol=1e-9)
    # Variance of n equally spaced points: (n^2 - 1) / 12 spacings^2.
    np.testing.assert_allclose(m.cov[5], np.diag([(100 - 1) / 12, (16 - 1) / 12, 0.0]) * H**2, atol=1e-9)
    mirrored = m.mirrored()
    assert mirrored.centroid[5, 0] == pytest.approx(-centre[0])
    np.testing.assert_allclose(mirrored.cov[5], m.cov[5], atol=1e-12)  # diagonal: unchanged by x -> -x


def test_solid_moments_agree_with_the_mesh_and_its_voxels(model, demo_poses) -> None:
    theta, beta = demo_poses[2], np.linspace(-100, 100, 10)
    verts = NumpyPiano(model, 10)(theta[None], beta[None], np.zeros((1, 3))).vertices
    solid = SolidMoments(model)(verts)
    np.testing.assert_allclose(solid.mass[0] * 1000, bone_volumes(model, verts[0]), rtol=1e-9)
    # Against the bones voxelised at 0.5 mm: centroids within 0.1 mm, covariances within a few percent.
    shape, spacing = (330, 330, 330), 0.5
    lo = verts[0].min(axis=0) - 2.0
    affine = np.diag([spacing] * 3 + [1.0])
    affine[:3, 3] = lo
    labels = rasterize_bones(model, verts[0], shape, affine)
    ijk = np.argwhere(labels == 9)  # bone 8 (a phalanx)
    xyz = ijk * spacing + lo
    np.testing.assert_allclose(solid.centroid[0, 8], xyz.mean(axis=0), atol=0.1)
    cov = np.cov(xyz.T, bias=True)
    assert np.abs(solid.cov[0, 8] - cov).max() < 0.05 * np.abs(cov).max()


@pytest.mark.parametrize("pose", [3, 7])
def test_fit_to_a_segmentation_recovers_the_hand_and_its_side(model, demo_poses, pose: int) -> None:
    theta = demo_poses[pose].copy()
    theta[0] = [0.3, 2.2, -0.6]
    beta = np.linspace(200, -200, 10)
    labels, joints = _crop_labels(model, theta, beta, np.array([-15.0, 30.0, 5.0]))
    seg = segmentation_moments(_probabilities(labels), H)
    fit_ = SegmentationFit(model)
    # From the rest pose: nothing of the true hand is given but its segmentation on a 3 mm grid.
    right = fit_.fit(seg, np.zeros((20, 3)), np.zeros(10))
    error = np.linalg.norm(right.joints - joints, axis=1)
    assert error.mean() < 2.5, error.round(1)
    # Distal phalanges cover 3-10 voxels of 3 mm: their tips are the least certain.
    assert np.percentile(error, 90) < 4.0, error.round(1)
    # The mirror image (a left hand) fits a right PIANO hand clearly worse: that decides the side.
    mirrored = fit_.fit(seg.mirrored(), np.zeros((20, 3)), np.zeros(10))
    assert mirrored.data_rms > 2 * right.data_rms


def test_fit_needs_a_palm(model) -> None:
    labels = np.zeros((G, G, G), np.uint8)
    labels[30:34, 30:32, 30:32] = 4  # one distal phalanx only
    with pytest.raises(ValueError, match="palm"):
        SegmentationFit(model).fit(segmentation_moments(_probabilities(labels), H), np.zeros((20, 3)), np.zeros(10))


def test_palm_bones_are_the_carpus_and_the_metacarpals(model) -> None:
    assert [model.bone_names[b] for b in PALM_BONES] == ["carpal", "met1", "met2", "met3", "met4", "met5"]


def test_rigid_start_places_the_palm_whatever_the_fingers_do(model) -> None:
    # Fingers curled into a fist, palm turned far from the rest pose: the start must come from the palm alone.
    angles = np.zeros((19, 3))
    for b, name in enumerate(model.bone_names[1:], start=1):
        if not name.startswith("met"):
            angles[b - 1, 0] = np.radians(70.0)
    theta = angles_to_theta(bone_frames(model), angles, np.array([0.3, 2.2, -0.6]))
    trans = np.array([-15.0, 30.0, 5.0])
    labels, joints = _crop_labels(model, theta, np.zeros(10), trans)
    seg = segmentation_moments(_probabilities(labels), H)
    start, root = SegmentationFit(model).rigid_start(seg, np.zeros((20, 3)), np.zeros(10))
    placed = NumpyPiano(model, 10)(start[None], np.zeros((1, 10)), root[None]).joints[0]
    palm_joints = [model.bone_joint[b] for b in PALM_BONES]
    assert np.linalg.norm(placed[palm_joints] - joints[palm_joints], axis=1).max() < 2.0
