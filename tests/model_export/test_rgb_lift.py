"""Synthetic keypoints, the regressor's training/export, and the committed regressor."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

from model_export.rgb.synth_keypoints import HandSampler, facing_rotations, random_rotations
from piano.anatomy import bone_frames
from piano.rgb.fit import DetectorNoise
from piano.rgb.keypoint_map import KeypointMap
from piano.rgb.lift import N_FEATURES, lift
from piano.rgb.pipeline import DEFAULT_MODELS_DIR
from piano.runtime import OnnxModel


@pytest.fixture(scope="module")
def kmap():
    return KeypointMap.load(DEFAULT_MODELS_DIR / "keypoint_map.json")


def test_random_rotations_are_rotations():
    r = random_rotations(np.random.default_rng(0), 50)
    assert np.allclose(r @ r.transpose(0, 2, 1), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(r), 1.0)


def test_facing_rotations_show_palm_or_back_within_the_tilt(model):
    normal = bone_frames(model)[5][:, 1]  # the rest palm normal (model axes)
    for tilt in (0.0, 60.0):
        r = facing_rotations(np.random.default_rng(3), 400, model, max_tilt_deg=tilt)
        assert np.allclose(r @ r.transpose(0, 2, 1), np.eye(3), atol=1e-9) and np.allclose(np.linalg.det(r), 1.0)
        angle = np.degrees(np.arccos(np.clip(np.abs(r @ normal)[:, 2], 0.0, 1.0)))  # palm normal vs optical axis
        assert angle.max() <= tilt + 1e-6 and (tilt == 0.0 or angle.max() > 0.8 * tilt)
        assert 0.35 < np.mean((r @ normal)[:, 2] > 0) < 0.65  # palm towards and away, about equally


def test_sampler_scene_and_noise(model, kmap):
    noise = DetectorNoise()
    hands = HandSampler(model, kmap, noise).sample(np.random.default_rng(1), 200, scene=True)
    assert hands.keypoints_px.shape == (200, 21, 2) and hands.world_noisy.shape == (200, 21, 3)
    cam = hands.camera
    clean = cam.project(hands.keypoints)
    box = (clean.max(1) - clean.min(1)).max(1)
    rel = (hands.keypoints_px - clean) / box[:, None, None]
    assert rel.std() == pytest.approx(noise.sigma_2d, rel=0.15)
    assert np.all(hands.keypoints[..., 2] > 100)
    assert np.allclose(hands.world_noisy.mean(axis=1), 0.0, atol=1e-9)
    err = hands.world_noisy - (hands.keypoints - hands.keypoints.mean(1, keepdims=True))
    assert np.abs(err).mean() < 3 * noise.sigma_z


def test_tiny_training_exports_matching_onnx(model, kmap, tmp_path):
    torch = pytest.importorskip("torch")
    from model_export.rgb import train_lift

    torch.set_num_threads(1)
    net, metrics, _ = train_lift.train(model, kmap, steps=20, batch=32, seed=0, log_every=1000, eval_n=64)
    assert all(np.isfinite(v) for v in metrics.values())
    path = tmp_path / "lift.onnx"
    train_lift.export(net, path)
    x = torch.randn(5, N_FEATURES) * 50
    with torch.no_grad():
        want = [t.numpy() for t in net(x)]
    got = OnnxModel(path, intra_threads=1)({"keypoints": x.numpy()})
    for name, w in zip(("rot6d", "angles", "beta"), want, strict=True):
        assert np.allclose(got[name], w, atol=1e-3), name
    # Training can start from an exported regressor: its weights come back exactly, and a size mismatch is refused.
    again = train_lift.LiftNet(net.head.in_features, 3)
    train_lift.load_onnx_weights(again, path)
    with torch.no_grad():
        for a, b in zip(again(x), net(x), strict=True):
            assert torch.equal(a, b)
    with pytest.raises(SystemExit, match="does not match"):
        train_lift.load_onnx_weights(train_lift.LiftNet(64, 3), path)


def test_committed_regressor(model, kmap):
    path = DEFAULT_MODELS_DIR / "keypoint_lift.onnx"
    manifest = json.loads(path.with_name("manifest.json").read_text())
    data = path.read_bytes()
    assert hashlib.sha256(data).hexdigest() == manifest["sha256"]
    assert len(data) < 12_000_000
    assert (
        manifest["keypoint_map_sha256"]
        == hashlib.sha256((DEFAULT_MODELS_DIR / "keypoint_map.json").read_bytes()).hexdigest()
    )
    sampler = HandSampler(model, kmap)
    hands = sampler.sample(np.random.default_rng(2024), 200, scene=True)
    init = lift(hands.world_noisy, hands.keypoints_px, hands.camera, OnnxModel(path, intra_threads=1), sampler.frames)
    joints = sampler.layer(init.theta, init.beta, np.zeros((200, 3)), with_vertices=False).joints
    err = np.linalg.norm((joints - joints[:, :1]) - (hands.joints - hands.joints[:, :1]), axis=-1).mean()
    assert err < 8.0  # mm, the regressor alone on noisy keypoints (the fit refines it)
