"""Fit quality flags: real hands pass, collapsed fingers, inconsistent keypoints and duplicates are flagged."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from piano.rgb import pipeline as rgb
from piano.rgb.quality import FINGER_CHAINS, QualityLimits, box_overlap, fit_quality, mark_overlaps, mark_side

ROOT = Path(__file__).resolve().parents[3]
ARTIFACTS = ROOT / "artifacts" / "rgb"
PHOTO = ROOT.parent / "shared" / "hand_photos" / "photo1.jpg"

pytestmark = pytest.mark.skipif(
    not (ARTIFACTS / rgb.PALM_FILE).is_file(), reason="detector ONNX models not built (set-up)"
)


@pytest.fixture(scope="module")
def photo1(model):
    image = np.asarray(Image.open(PHOTO).convert("RGB"))
    return rgb.predict(image, rgb.load_models(ARTIFACTS), model)


def test_the_two_hands_of_photo1_keep_their_shape_and_one_meets_the_wrong_arm(photo1):
    """No shape flag on photo1's two right hands. The woman's OK sign is on her right arm; the girl's thumbs-up,
    in front of the woman, is given by the pose model to the woman's left wrist: flagged, the side kept."""
    assert len(photo1) == 2
    for hand in photo1:
        quality = hand.extras["quality"]
        assert not set(quality["flags"]) & {"fingers_collapsed", "keypoints_inconsistent", "overlaps_hand"}, quality
        assert quality["finger_ratio_min"] > 0.6 and quality["keypoint_fit_mm"] < 10.0 and quality["overlap"] == 0.0
        assert hand.side == "right" and hand.extras["side_source"] == "landmarks"
    ok_sign, thumbs_up = sorted(photo1, key=lambda h: float(h.extras["keypoints_2d_px"][:, 0].mean()))
    assert ok_sign.extras["arm_side"] == "right" and ok_sign.extras["quality"]["flags"] == []
    assert thumbs_up.extras["arm_side"] == "left"
    assert thumbs_up.extras["quality"]["flags"] == ["side_disagrees_with_arm"] and not thumbs_up.extras["quality"]["ok"]


def test_side_is_checked_against_the_arm_only_where_a_body_is_seen():
    def quality():
        return {"ok": True, "flags": [], "presence": 1.0, "finger_ratio_min": 1.0, "keypoint_fit_mm": 1.0,
                "overlap": 0.0}  # fmt: skip

    for side, arm, flagged in (("right", None, False), ("right", "right", False), ("left", "right", True)):
        q = quality()
        mark_side(q, side, arm)
        assert (q["flags"] == ["side_disagrees_with_arm"]) == flagged and q["ok"] == (not flagged)


def test_fingers_pulled_into_the_palm_are_flagged(photo1):
    world = np.asarray(photo1[0].extras["world_keypoints_mm"], dtype=np.float64)
    fitted = world.copy()
    assert fit_quality(world, fitted, 0.9)["ok"]
    collapsed = world.copy()
    for chain in FINGER_CHAINS:
        base = collapsed[chain[0]].copy()
        collapsed[list(chain[1:])] = base + 0.3 * (collapsed[list(chain[1:])] - base)
    quality = fit_quality(collapsed, fitted, 0.9)
    assert not quality["ok"] and "fingers_collapsed" in quality["flags"]


def test_keypoints_no_hand_reproduces_are_flagged(photo1):
    world = np.asarray(photo1[0].extras["world_keypoints_mm"], dtype=np.float64)
    moved = world.copy()
    moved[[14, 15, 16, 18, 19, 20]] += [60.0, 10.0, 0.0]  # two fingers' chains on a hand beside it
    quality = fit_quality(moved, world, 0.9)
    assert quality["flags"] == ["keypoints_inconsistent"] and quality["keypoint_fit_mm"] > 15.0
    assert fit_quality(moved, world, 0.9, QualityLimits(keypoint_fit_max_mm=100.0))["ok"]


def test_a_hand_reported_twice_is_flagged_on_both(photo1):
    kp = [np.asarray(h.extras["keypoints_2d_px"]) for h in photo1]
    qualities = [dict(h.extras["quality"], flags=list(h.extras["quality"]["flags"])) for h in photo1]
    qualities.append(dict(qualities[0], flags=[]))
    mark_overlaps(qualities, [kp[0], kp[1], kp[0] + 3.0])
    assert qualities[1]["ok"] and qualities[1]["overlap"] < 0.5
    assert "overlaps_hand" in qualities[0]["flags"] and "overlaps_hand" in qualities[2]["flags"]
    assert qualities[0]["overlap"] > 0.9


def test_box_overlap():
    a = np.array([[0.0, 0.0], [10.0, 10.0]])
    assert box_overlap(a, a + 20.0) == 0.0
    assert box_overlap(a, a * 2.0) == pytest.approx(1.0)  # a lies inside the other
    assert box_overlap(a, a + np.array([5.0, 0.0])) == pytest.approx(0.5)
