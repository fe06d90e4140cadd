"""The finger pose net's view (piano.mri.fingerpose): each finger's frame, the crops of the bone map in it,
and the way its answers go back into the hand."""

from __future__ import annotations

import numpy as np
import pytest

from piano.lbs import NumpyPiano
from piano.mri import fingerpose as fp
from piano.mri.bones import SPACING_MM, BoneMap, layer_sign


@pytest.fixture(scope="module")
def hands(model, demo_poses) -> np.ndarray:
    """Joints ``[N, 25, 3]`` (layer frame, mm) of the demo poses."""
    theta = np.asarray(demo_poses[:4], dtype=np.float64)
    return NumpyPiano(model, 10)(theta, np.zeros((len(theta), 10))).joints


def test_frames_are_rotations_along_each_metacarpal(hands) -> None:
    origins, rotations = fp.finger_frames(hands[0])
    np.testing.assert_allclose(origins, hands[0][fp.BASE_JOINTS])
    np.testing.assert_allclose(np.einsum("fji,fjk->fik", rotations, rotations), np.broadcast_to(np.eye(3), (5, 3, 3)),
                               atol=1e-9)  # fmt: skip
    np.testing.assert_allclose(np.linalg.det(rotations), 1.0, atol=1e-9)
    metacarpal = hands[0][fp.METACARPAL[:, 1]] - hands[0][fp.METACARPAL[:, 0]]
    along = metacarpal / np.linalg.norm(metacarpal, axis=1, keepdims=True)
    np.testing.assert_allclose(rotations[:, :, 0], along, atol=1e-9)


def test_answers_replace_only_each_fingers_joints(hands) -> None:
    """What the net answers in the frames of one hand's estimate puts another hand's fingers there exactly."""
    estimate, truth = hands[0], hands[1]
    out = fp.to_layer(fp.to_local(truth, estimate), estimate)
    moved = fp.PREDICTED_JOINTS.ravel()
    np.testing.assert_allclose(out[moved], truth[moved], atol=1e-9)
    kept = np.setdiff1d(np.arange(25), moved)
    np.testing.assert_array_equal(out[kept], estimate[kept])


@pytest.mark.parametrize("mirrored", [False, True])
def test_crops_show_the_map_in_each_fingers_frame(hands, mirrored) -> None:
    """A bright cube at a fingertip's joint (world) appears where that joint is in the finger's frame."""
    estimate = hands[2]
    sign = layer_sign(mirrored)
    finger, k = 2, 2  # the middle finger's distal joint
    joint_world = estimate[fp.PREDICTED_JOINTS[finger, k]] * sign
    affine = np.eye(4) * SPACING_MM
    affine[3, 3] = 1.0
    affine[:3, 3] = joint_world - SPACING_MM * 40  # the joint at voxel (40, 40, 40)
    prob = np.zeros((80, 80, 80), np.float32)
    prob[38:43, 38:43, 38:43] = 1.0  # a 10 mm cube: wider than the crop's voxels
    crops = fp.finger_crops(BoneMap(prob, affine, np.ones(prob.shape, bool)), estimate, sign)
    assert crops["volume"].shape == (5, 1, *fp.CROP_SHAPE)
    np.testing.assert_array_equal(crops["finger"], np.eye(5))
    vol = crops["volume"][finger, 0]
    assert vol.max() > 0.9
    peak = np.array(np.unravel_index(np.argmax(vol), vol.shape))
    where = fp.CROP_LO_MM + fp.CROP_MM * peak
    local = fp.to_local(estimate, estimate)[finger, k]
    assert np.all(np.abs(where - local) <= fp.CROP_MM)


def test_the_fit_starts_from_the_fingers_the_net_reads(model, demo_poses) -> None:
    """An exact finger pose net (it answers the true hand's fingers) turns an estimate with the wrong finger
    pose into a start with the true one, the estimate's palm kept."""
    from piano.fitting import Fitter
    from piano.mri import pipeline as mri

    layer = NumpyPiano(model, 10)
    theta_true, theta_est = (np.asarray(demo_poses[i], np.float64) for i in (8, 3))
    theta_est = theta_est.copy()
    palm = [0, 1, 4, 8, 12, 16]  # the global rotation and the metacarpals (bone ids)
    theta_est[palm] = theta_true[palm]  # the same palm, other fingers
    beta, trans = np.zeros(10), np.array([5.0, -3.0, 40.0])
    truth = layer(theta_true[None], beta[None], trans[None]).joints[0]
    out = layer(theta_est[None], beta[None], trans[None])
    est = mri._Estimate(False, None, np.eye(4), theta_est, beta, trans, out)

    def exact(inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        assert inputs["volume"].shape == (5, 1, *fp.CROP_SHAPE)
        return {"joints": fp.to_local(truth, out.joints[0]).astype(np.float32)}

    bones = BoneMap(np.zeros((8, 8, 8), np.float32), np.eye(4), np.ones((8, 8, 8), bool))
    start = mri.finger_pose_start(est, bones, exact, Fitter(model, 10))
    fingers = fp.PREDICTED_JOINTS.ravel()
    before = np.linalg.norm(out.joints[0][fingers] - truth[fingers], axis=1).mean()
    after = np.linalg.norm(start.joints[fingers] - truth[fingers], axis=1).mean()
    assert before > 10.0 and after < 2.0, (before, after)
