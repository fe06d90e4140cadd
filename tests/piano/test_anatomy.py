import numpy as np

from piano.anatomy import (
    PosePrior,
    angles_to_theta,
    bone_frames,
    joint_limits_deg,
    limit_excess,
    sample_angles,
    theta_to_angles,
)
from piano.lbs import NumpyPiano


def test_frames_are_right_handed_rotations(model):
    frames = bone_frames(model)
    assert np.allclose(np.einsum("bji,bjk->bik", frames, frames), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(frames), 1.0)


def test_angles_round_trip(model, demo_poses):
    frames = bone_frames(model)
    angles = theta_to_angles(frames, demo_poses)
    back = angles_to_theta(frames, angles, demo_poses[:, 0])
    assert np.allclose(back, demo_poses)


def test_demo_poses_lie_within_limits(model, demo_poses):
    frames, limits = bone_frames(model), joint_limits_deg(model)
    assert limit_excess(theta_to_angles(frames, demo_poses), limits).max() == 0.0


def test_positive_flexion_bends_finger_toward_palm(model):
    frames = bone_frames(model)
    layer = NumpyPiano(model)
    rest = layer(np.zeros((1, 20, 3))).joints[0]
    bone = model.bone_names.index("int3")
    angles = np.zeros((19, 3))
    angles[bone - 1, 0] = np.radians(60)
    bent = layer(angles_to_theta(frames, angles)[None]).joints[0]
    tip = model.joint_names.index("dis3_end")
    base = model.bone_joint[bone]
    palmar = -frames[bone][:, 1]
    # the fingertip moves toward the palmar side, and the bone turned by 60 degrees
    assert np.dot(bent[tip] - rest[tip], palmar) > 10.0
    before = rest[base + 1] - rest[base]
    after = bent[base + 1] - bent[base]
    angle = np.degrees(np.arccos(np.dot(before, after) / np.linalg.norm(before) / np.linalg.norm(after)))
    assert abs(angle - 60.0) < 1e-6


def test_sampled_poses_respect_limits_and_vary(model):
    limits = joint_limits_deg(model)
    angles = sample_angles(np.random.default_rng(0), 500, limits)
    assert limit_excess(angles, limits).max() < 1e-12
    assert np.degrees(angles[:, :, 0].std(axis=0)).min() > 3.0  # every flexion varies
    wide = sample_angles(np.random.default_rng(0), 500, limits, spread=1.5)
    assert limit_excess(wide, limits).max() > 0.0


def test_pose_prior_is_whitened_on_sampled_poses_and_finds_the_curl(model):
    limits = joint_limits_deg(model)
    prior = PosePrior(limits)
    angles = sample_angles(np.random.default_rng(1), 2000, limits)
    r = prior.residual(angles)
    assert r.shape == (2000, 57)
    # standard normal per entry, up to clipping at the limits and the profiled curl
    assert 0.85 < np.mean(r**2) < 1.05 and abs(np.mean(r)) < 0.1
    fist = np.zeros((19, 3))
    fist[:, 0] = np.radians(limits[1:, 0, 1]) * 0.85
    assert np.allclose(prior.curl(np.stack([0.3 * fist, fist, -fist])), [0.3, 1.0, 0.0])
    # a pose far from every curl costs more than sampled ones
    odd = np.radians(limits[1:, :, 1])[None]
    assert np.mean(prior.residual(odd) ** 2) > 4 * np.mean(r**2)
