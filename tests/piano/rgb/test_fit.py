import numpy as np
import pytest

from piano.anatomy import angles_to_theta, sample_angles, theta_to_angles
from piano.errors import InvalidInputError
from piano.fitting import Fitter, Priors
from piano.rgb.camera import camera_for_image
from piano.rgb.fit import DetectorNoise, fit_keypoints, joint_sigma_mm, keypoint_residual, reprojection_error_px
from piano.rgb.keypoint_map import KeypointMap
from piano.rgb.lift import N_FEATURES, canonicalize, fuse_rays, lift_features, palm_frame
from piano.rgb.pipeline import DEFAULT_MODELS_DIR, ray_rotation
from piano.rotations import axis_angle_to_matrix


@pytest.fixture(scope="module")
def fitter(model):
    return Fitter(model)


@pytest.fixture(scope="module")
def kmap():
    return KeypointMap.load(DEFAULT_MODELS_DIR / "keypoint_map.json")


def _scene(fitter, kmap, seed):
    rng = np.random.default_rng(seed)
    angles = sample_angles(rng, 1, fitter.limits)[0]
    glob = np.array([np.pi, 0.0, 0.0]) + rng.normal(scale=0.3, size=3)
    theta = angles_to_theta(fitter.frames, angles, glob)
    beta = rng.uniform(-200, 200, size=10)
    trans = np.array([rng.uniform(-60, 60), rng.uniform(-40, 40), rng.uniform(350, 500)])
    joints = fitter.layer(theta[None], beta[None], trans[None], with_vertices=False).joints[0]
    return theta, beta, joints


def test_fit_recovers_a_hand_from_exact_keypoints(fitter, kmap):
    cam = camera_for_image(1000, 750)
    errors = []
    for seed in range(3):
        theta, _, joints = _scene(fitter, kmap, seed)
        kp3 = kmap(joints)
        px = cam.project(kp3)
        rng = np.random.default_rng(100 + seed)
        start_angles = theta_to_angles(fitter.frames, theta) + rng.normal(scale=0.1, size=(19, 3))
        start = angles_to_theta(fitter.frames, start_angles, theta[0] + rng.normal(scale=0.1, size=3))
        fit = fit_keypoints(fitter, kmap, cam, px, kp3 - kp3.mean(0), start, np.zeros(10))
        errors.append(np.linalg.norm(fit.joints - joints, axis=1).mean())
        assert reprojection_error_px(kmap, cam, fit.joints, px).mean() < 0.5
        again = fitter.layer(fit.theta[None], fit.beta[None], fit.trans[None]).joints[0]
        assert np.allclose(again, fit.joints)
    assert np.mean(errors) < 2.0, errors


def test_keypoint_residual_is_whitened_by_the_detector_noise(fitter, kmap):
    """At the true hand, keypoints drawn with the detector's noise give standard-normal residuals, and the
    detector's scale error is taken out (its own residual is the scale's deviation over its spread)."""
    cam = camera_for_image(1000, 750)
    noise = DetectorNoise()
    rng = np.random.default_rng(5)
    squares, scales = [], []
    for seed in range(40):
        _, _, joints = _scene(fitter, kmap, seed)
        kp3 = kmap(joints)
        px = cam.project(kp3)
        box = (px.max(0) - px.min(0)).max()
        px_noisy = px + rng.normal(scale=noise.sigma_2d * box, size=px.shape)
        scale = rng.normal(1.0, noise.sigma_scale)
        world = (kp3 - kp3.mean(0)) * scale + rng.normal(size=(21, 3)) * [noise.sigma_xy, noise.sigma_xy, noise.sigma_z]
        r = keypoint_residual(kmap, cam, px_noisy, world, noise)(joints[None], None)[0]
        assert r.shape == (21 * 2 + 21 * 3 + 1,)
        squares.append(r[:-1] ** 2)
        scales.append((r[-1] * noise.sigma_scale + 1.0, scale))
    assert 0.85 < np.mean(squares) < 1.15
    est, true = np.array(scales).T
    assert np.corrcoef(est, true)[0, 1] > 0.7  # the profiled scale follows the detector's scale error
    assert np.allclose(DetectorNoise().scaled(0.5).sigma_xy, 2.0)


def test_joint_sigma_is_calibrated_on_hands_drawn_with_the_detector_noise(model, kmap):
    """The fit's per-joint standard deviations match its actual errors: with keypoints drawn with the
    detector's noise, the errors over sigma have a root mean square near 1, and depth is the least certain."""
    noise = DetectorNoise()
    fitter = Fitter(model, priors=Priors(pose_weight=1.0, init_weight=0.0))
    cam = camera_for_image(1000, 750)
    rng = np.random.default_rng(11)
    z, sigmas = [], []
    for seed in range(12):
        theta, _, joints = _scene(fitter, kmap, 20 + seed)
        kp3 = kmap(joints)
        px = cam.project(kp3)
        box = (px.max(0) - px.min(0)).max()
        px_noisy = px + rng.normal(scale=noise.sigma_2d * box, size=px.shape)
        jitter = rng.normal(size=(21, 3)) * [noise.sigma_xy, noise.sigma_xy, noise.sigma_z]
        world = (kp3 - kp3.mean(0)) * rng.normal(1.0, noise.sigma_scale) + jitter
        fit = fit_keypoints(fitter, kmap, cam, px_noisy, world, theta, np.zeros(10), noise, max_iter=30)
        sigma = joint_sigma_mm(fitter, kmap, cam, px_noisy, world, fit, noise)
        assert sigma.shape == (25, 3) and np.all(sigma > 0)
        z.append((fit.joints - joints) / sigma)
        sigmas.append(sigma)
    rms = np.sqrt(np.mean(np.square(z)))
    assert 0.6 < rms < 1.5, rms
    med = np.median(np.concatenate(sigmas), axis=0)
    assert med[2] > 2 * max(med[0], med[1])  # a photo pins the hand across the image, not in depth


def test_canonical_frame_is_rotation_invariant():
    rng = np.random.default_rng(0)
    kp = rng.normal(scale=40.0, size=(21, 3))
    r = axis_angle_to_matrix(rng.normal(size=3))
    a, fa = canonicalize(kp)
    b, fb = canonicalize(kp @ r.T + [5.0, -3.0, 100.0])
    assert np.allclose(a, b)
    assert np.allclose(fb, r @ fa)
    assert np.allclose(a[0], 0.0) and np.allclose(a[9, [0, 2]], 0.0) and a[9, 1] > 0
    assert np.allclose(palm_frame(kp) @ palm_frame(kp).T, np.eye(3))


def test_ray_rotation():
    for d in ([0.0, 0.0, 1.0], [0.3, -0.2, 0.9], [1.0, 0.0, 0.0]):
        d = np.array(d) / np.linalg.norm(d)
        r = ray_rotation(d)
        assert np.allclose(r @ [0, 0, 1], d) and np.allclose(r @ r.T, np.eye(3)) and np.isclose(np.linalg.det(r), 1)


def test_ray_fusion_takes_image_position_from_pixels_and_depth_from_metric_keypoints(fitter, kmap):
    cam = camera_for_image(1000, 750)
    _, _, joints = _scene(fitter, kmap, 3)
    kp3 = kmap(joints)
    px = cam.project(kp3)
    rng = np.random.default_rng(4)
    noisy = kp3 - kp3.mean(0) + rng.normal(scale=[0.0, 0.0, 4.0], size=(21, 3))  # depth noise only
    fused, view = fuse_rays(noisy[None], px[None], cam)
    truth = kp3 - kp3.mean(0)
    # exact pixels: each fused keypoint lies on its pixel's ray, so across the image it is right up to the
    # depth error times the ray's slope (under 0.5 here), while the metric keypoints' depth error remains
    assert np.allclose(cam.project(fused[0] + (kp3.mean(0) - truth.mean(0))), px, atol=2.0)
    assert np.abs(fused[0, :, :2] - truth[:, :2]).max() < 0.5 * 4.0 * 4
    assert np.allclose(view[0], kp3.mean(0) / np.linalg.norm(kp3.mean(0)), atol=0.01)
    features, frame = lift_features(noisy[None], px[None], cam)
    assert features.shape == (1, N_FEATURES) and features.dtype == np.float32
    assert np.allclose(frame[0] @ frame[0].T, np.eye(3))
    assert np.allclose(np.linalg.norm(features[0, 126:]), 1.0, atol=1e-5)
    with pytest.raises(InvalidInputError):
        fuse_rays(noisy[None], px[None, :20], cam)
