"""Reading a hand's geometry from a bone map: the identity net's input, its region grid, its classes, bone
centroids and the centroid fit (which also tells a right hand from a left one)."""

from __future__ import annotations

import numpy as np
import pytest

from piano.fitting import Fitter
from piano.io.labels import rasterize_bones
from piano.lbs import NumpyPiano
from piano.mri.bones import BoneMap
from piano.mri.geometry import (
    FOREARM_CLASS,
    N_CLASSES,
    N_FEATURES,
    PARENT_BONE,
    POINT_GROUP,
    POINT_SCALE_MM,
    SPACING_MM,
    VIEW_VOXELS,
    CentroidFit,
    bone_centroids,
    canonical_view,
    hand_map,
    id_input,
    id_points,
    identify,
    point_logits,
    principal_frame,
    region_grid,
)


@pytest.fixture(scope="module")
def centroid_fit(model) -> CentroidFit:
    return CentroidFit(model, Fitter(model, 10))


def test_id_input_is_the_mean_and_maximum_of_each_block() -> None:
    prob = np.zeros((4, 4, 2), np.float32)
    prob[0, 0, 0] = 1.0
    prob[2:, 2:, :] = 0.5
    x = id_input(prob)
    assert x.shape == (2, 2, 2, 1) and x.dtype == np.float32
    assert x[0, 0, 0, 0] == pytest.approx(1 / 8) and x[1, 0, 0, 0] == 1.0
    assert x[0, 1, 1, 0] == pytest.approx(0.5) and x[1, 1, 1, 0] == 0.5


def test_region_grid_covers_the_box_in_multiples_of_16() -> None:
    centre, extent = np.array([10.0, -20.0, 5.0]), np.array([150.0, 90.0, 40.0])
    shape, affine = region_grid(centre, extent)
    assert all(n % 16 == 0 for n in shape)
    np.testing.assert_allclose(affine[:3, :3], np.eye(3) * 2.0)
    lo, hi = affine[:3, 3], affine[:3, 3] + 2.0 * (np.array(shape) - 1)
    assert np.all(lo <= centre - extent / 2) and np.all(hi >= centre + extent / 2)
    np.testing.assert_allclose((lo + hi) / 2, centre)
    huge, _ = region_grid(centre, np.array([900.0, 10.0, 10.0]))
    assert huge[0] == 176  # a capped region


def test_identify_keeps_the_classes_of_mask_voxels_the_net_calls_bone() -> None:
    prob = np.zeros((32, 32, 32), np.float32)
    prob[4:20, 10:14, 10:14] = 0.9  # a rod of bone
    bones = BoneMap(prob, np.diag([2.0, 2, 2, 1]), np.ones(prob.shape, bool))

    def net(answer: int):
        def call(inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
            points = inputs["points"]
            assert points.shape[1:] == (POINT_GROUP, N_FEATURES) and points.dtype == np.float32
            assert points[..., 4].min() > 0.8  # only the rod's voxels are points
            logits = np.zeros((*points.shape[:2], N_CLASSES), np.float32)
            logits[..., answer] = 9.0
            return {"logits": logits}

        return call

    classes = identify(net(FOREARM_CLASS), bones)
    assert classes.dtype == np.int8 and classes.shape == prob.shape
    assert np.all(classes[bones.mask] == FOREARM_CLASS) and np.all(classes[~bones.mask] == 0)
    assert not identify(net(0), bones).any()  # "not bone" everywhere: no class anywhere


def test_principal_frame_is_a_proper_rotation_along_the_spread() -> None:
    prob = np.zeros((40, 40, 40), np.float32)
    prob[5:35, 18:22, 19:21] = 1.0  # long in x, a little wider in y than in z
    prob[30:35, 14:26, 19:21] = 1.0  # a heavier end at high x
    affine = np.diag([2.0, 2, 2, 1])
    q, centre = principal_frame(prob, affine)
    assert np.allclose(q @ q.T, np.eye(3), atol=1e-9) and np.linalg.det(q) == pytest.approx(1.0)
    assert abs(q[0, 0]) > 0.99 and abs(q[1, 1]) > 0.99
    view = canonical_view(prob, affine, q, centre)
    assert view.shape == (VIEW_VOXELS,) * 3 and view.sum() == pytest.approx(prob.sum(), rel=0.05)


def test_centroids_of_labelled_voxels() -> None:
    classes = np.zeros((10, 10, 10), np.int8)
    classes[1:3, 1:3, 1:3] = 3
    classes[5, 5, 5] = FOREARM_CLASS
    affine = np.diag([2.0, 2.0, 2.0, 1.0])
    affine[:3, 3] = [100.0, 0.0, -50.0]
    c = bone_centroids(classes, affine)
    assert c.count[2] == 8 and c.count.sum() == 8
    np.testing.assert_allclose(c.world[2], [100.0 + 3.0, 3.0, -50.0 + 3.0])


def _labelled(model, verts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    lo = verts.min(0) - 10
    shape = tuple(np.ceil((verts.max(0) + 10 - lo) / 2.0).astype(int))
    affine = np.diag([2.0, 2.0, 2.0, 1.0])
    affine[:3, 3] = lo
    return rasterize_bones(model, verts, shape, affine).astype(np.int8), affine


@pytest.mark.parametrize("side", ["right", "left"])
def test_centroid_fit_finds_the_pose_and_the_side(model, demo_poses, centroid_fit, side: str) -> None:
    theta = demo_poses[3].copy()
    theta[0] = [0.4, -1.1, 2.0]
    out = NumpyPiano(model, 10)(theta[None], np.zeros((1, 10)), np.array([[30.0, 10.0, -20.0]]))
    sign = np.array([-1.0, 1.0, 1.0]) if side == "left" else np.ones(3)
    classes, affine = _labelled(model, out.vertices[0] * sign)
    centroids = bone_centroids(classes, affine)
    fits = {mirrored: centroid_fit.fit(centroids, mirrored) for mirrored in (False, True)}
    right_side = side == "left"
    fit, cost = fits[right_side]
    assert cost < 2.5 and fits[not right_side][1] > 1.5 * cost
    err = np.linalg.norm(fit.joints * sign - out.joints[0] * sign, axis=1)
    assert np.median(err) < 4.0


def test_a_hand_without_its_palm_gives_no_centroid_fit(centroid_fit) -> None:
    classes = np.zeros((10, 10, 10), np.int8)
    classes[2:5, 2:5, 2:5] = 7  # one phalanx
    _, cost = centroid_fit.fit(bone_centroids(classes, np.diag([2.0, 2, 2, 1])), False)
    assert cost == float("inf")


def test_a_bone_with_too_few_voxels_shares_its_parents_part() -> None:
    prob = np.ones((6, 6, 6), np.float32)
    classes = np.zeros(prob.shape, np.int8)
    classes[:, :, :3] = 7  # int2 (bone 6)
    classes[0, 0, 5] = 8  # dis2 (bone 7): one voxel
    bones = BoneMap(prob, np.diag([2.0, 2, 2, 1]), np.ones(prob.shape, bool))
    need = np.full(20, 5.0)
    hand = hand_map(bones, classes, need)
    assert PARENT_BONE[7] == 6 and hand.part_of_bone[7] == hand.part_of_bone[6] == 6
    assert hand.parts[0, 0, 5] == 6 and hand.parts[0, 0, 0] == 6
    assert not hand.mask[:, :, 3:5].any()  # voxels of no bone are not the hand's


def test_points_are_the_voxels_that_may_be_bone_and_each_gets_its_own_answer() -> None:
    bones = np.zeros((2, 56, 56, 56), np.float32)
    bones[:, 3:40, 20:30, 50:55] = 0.9  # 1850 voxels: four groups of points
    bones[:, 10, 10, 10] = 0.2  # below the threshold: not a point
    points, voxels = id_points(bones)
    assert points.shape == (37 * 10 * 5, N_FEATURES) and np.all(bones[1][tuple(voxels.T)] == np.float32(0.9))
    centre = (56 - 1) / 2
    np.testing.assert_allclose(points[:, :3] * POINT_SCALE_MM / SPACING_MM + centre, voxels, atol=1e-4)

    def net(inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        groups = inputs["points"]
        assert groups.shape == (4, POINT_GROUP, N_FEATURES)
        logits = np.zeros((*groups.shape[:2], N_CLASSES), np.float32)
        logits[..., 0] = groups[..., 0]  # each point's answer is its own x position
        return {"logits": logits}

    np.testing.assert_array_equal(point_logits(net, points)[:, 0], points[:, 0])
