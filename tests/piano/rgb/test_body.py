"""Hand proposals from the body (pre/post-processing around the pose and re-crop models; no model needed)."""

import math

import numpy as np
import pytest

from piano.rgb import body
from piano.rgb import detect as hd


def test_pose_anchor_layout():
    anchors = body.pose_anchors()
    assert anchors.shape == (2254, 2)  # 28x28x2 + 14x14x2 + 7x7x6, the detector's output rows
    assert np.allclose(anchors[0], [0.5 / 28, 0.5 / 28]) and np.allclose(anchors[1], anchors[0])
    assert np.allclose(anchors[1568], [0.5 / 14, 0.5 / 14])
    assert np.allclose(anchors[1960], [0.5 / 7, 0.5 / 7]) and np.allclose(anchors[1965], anchors[1960])
    assert np.allclose(anchors[-1], [6.5 / 7, 6.5 / 7])


def test_body_crop_is_upright_around_the_hips():
    # mid-hip at (300, 400), the scale point 100 px straight above: an upright person, crop 250 px
    roi = body.body_roi(np.array([[300.0, 400.0], [300.0, 300.0], [0, 0], [0, 0]]))
    assert roi.rotation == pytest.approx(0.0) and np.allclose(roi.center, [300.0, 400.0])
    assert roi.size == pytest.approx(250.0)


def test_hand_region_from_the_arm():
    # wrist below, index and pinky knuckles 60 px above it: fingers up, the crop centred past the knuckles
    wrist, index, pinky = np.array([200.0, 300.0]), np.array([190.0, 240.0]), np.array([220.0, 240.0])
    roi = body.hand_roi_from_arm(wrist, pinky, index)
    middle = (2 * index + pinky) / 3
    side = 2 * np.linalg.norm(middle - wrist)
    assert roi.size == pytest.approx(2.7 * side)
    up = middle - wrist
    assert roi.rotation == pytest.approx(math.pi / 2 - math.atan2(-up[1], up[0]))
    assert np.linalg.norm(roi.center - middle) == pytest.approx(0.1 * side)  # shifted a tenth towards the fingers
    assert roi.center[1] < middle[1]


def test_recrop_points_give_the_hand_crop():
    roi = hd.HandRoi(center=np.array([400.0, 300.0]), size=256.0, rotation=0.0)
    # the model's two points in crop pixels: the new centre, and a point 50 px below it (the crop's half side)
    fake = lambda inputs: {body.RECROP_OUTPUT: np.array([[[[128.0, 100.0, 128.0, 150.0]]]], np.float32)}  # noqa: E731
    (crop,) = body.recrop(np.zeros((600, 800, 3), np.uint8), [roi], fake)
    assert crop.size == pytest.approx(100.0)
    assert crop.rotation == pytest.approx(0.0, abs=1e-9)  # centre -> point pointing down: upright
    assert np.allclose(crop.center, [400.0, 262.0])  # the new centre (400, 272) shifted a tenth (10 px) up


def test_one_hand_per_wrist(monkeypatch):
    # a hand the palm detector found, with its wrist where the body's left wrist is, and a free right wrist
    kp = np.array([400.0, 300.0]) + np.random.default_rng(0).uniform(-50, 50, size=(21, 2))
    kp[0] = [400.0, 360.0]
    found = hd.HandKeypoints(kp, np.zeros(21), np.zeros((21, 3)), 0.99, 0.9, 0.8, hd.HandRoi(np.zeros(2), 1.0, 0.0))
    person = body.Person(np.zeros((39, 2)), np.ones(39), 1.0, 0.9)
    near = body.ArmProposal("left", np.array([405.0, 355.0]), hd.HandRoi(np.array([400.0, 300.0]), 200.0, 0.0), person)
    free = body.ArmProposal("right", np.array([700.0, 360.0]), hd.HandRoi(np.array([700.0, 300.0]), 200.0, 0.0), person)
    asked: list[int] = []

    def fake_landmarks(image, rois, model, pil_image=None):
        asked.append(len(rois))
        return [(r.center + kp - kp.mean(axis=0), np.zeros(21), np.zeros((21, 3)), 0.95, 0.2) for r in rois]

    monkeypatch.setattr(body, "run_landmarks", fake_landmarks)
    new = body.hands_from_body(np.zeros((600, 900, 3), np.uint8), [found], [near, free], None, 0.5)
    assert asked == [1]  # the wrist with a hand is not searched again
    assert len(new) == 1 and new[0].extras["source"] == "body" and new[0].extras["arm"] == "right"
    assert np.allclose(new[0].keypoints_px.mean(axis=0), [700.0, 300.0])
    # below the presence threshold nothing is added
    assert body.hands_from_body(np.zeros((600, 900, 3), np.uint8), [found], [free], None, 0.99) == []
