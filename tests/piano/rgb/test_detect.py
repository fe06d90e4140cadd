"""Pre/post-processing of the MediaPipe hand models (no model needed)."""

import math

import numpy as np
import pytest

from piano.errors import InvalidInputError
from piano.rgb import detect as hd


def test_anchor_layout():
    anchors = hd.ssd_anchors()
    assert anchors.shape == (2016, 2)
    # stride-8 grid first (24x24 cells, 2 anchors each), then stride 16 (12x12 cells, 6 anchors each)
    assert np.allclose(anchors[0], [0.5 / 24, 0.5 / 24]) and np.allclose(anchors[1], anchors[0])
    assert np.allclose(anchors[2], [1.5 / 24, 0.5 / 24])
    assert np.allclose(anchors[1152], [0.5 / 12, 0.5 / 12]) and np.allclose(anchors[1157], anchors[1152])
    assert np.allclose(anchors[-1], [11.5 / 12, 11.5 / 12])


def _raw_palm(anchor_index: int, logit: float, size: float = 40.0):
    boxes = np.zeros((2016, 18), np.float32)
    scores = np.full((2016, 1), -10.0, np.float32)
    boxes[anchor_index, 2:4] = size
    boxes[anchor_index, 4:] = np.tile([0.0, 10.0], 7)  # keypoints 10 px below the anchor centre
    scores[anchor_index] = logit
    return boxes, scores


def test_decode_one_palm():
    boxes, scores = _raw_palm(300, 3.0)
    (palm,) = hd.decode_palms(boxes, scores)
    centre = hd.ssd_anchors()[300] * hd.PALM_SIZE
    assert palm.score == pytest.approx(1 / (1 + math.exp(-3.0)))
    assert np.allclose(palm.box, [*centre, 40.0, 40.0])
    assert np.allclose(palm.keypoints, centre + np.array([0.0, 10.0]))
    assert hd.decode_palms(*_raw_palm(300, -1.0)) == []  # below the 0.5 score threshold


def test_weighted_nms_merges_overlapping_boxes():
    boxes, scores = _raw_palm(300, 3.0)
    boxes[301] = boxes[300]
    boxes[301, 0] = 4.0  # same anchor cell, shifted 4 px: IoU > 0.3
    scores[301] = 1.0
    far = 1500
    boxes[far, 2:4] = 30.0
    scores[far] = 2.0
    palms = hd.decode_palms(boxes, scores)
    assert len(palms) == 2
    w_top, w_other = 1 / (1 + math.exp(-3.0)), 1 / (1 + math.exp(-1.0))
    expected_x = hd.ssd_anchors()[300, 0] * hd.PALM_SIZE + 4.0 * w_other / (w_top + w_other)
    assert palms[0].box[0] == pytest.approx(expected_x)


def test_roi_from_palm_points_fingers_up():
    # wrist at the bottom, middle-finger base straight above: no rotation, crop shifted up by half the box
    palm = hd.PalmDetection(
        score=0.9,
        box=np.array([100.0, 200.0, 50.0, 50.0]),
        keypoints=np.array([[100, 220], [0, 0], [100, 180]] + [[0, 0]] * 4, float),
    )
    roi = hd.roi_from_palm(palm)
    assert roi.rotation == pytest.approx(0.0)
    assert np.allclose(roi.center, [100.0, 175.0]) and roi.size == pytest.approx(130.0)
    # fingers pointing right: rotation of +90 degrees (clockwise on screen), shift towards the fingers
    palm2 = hd.PalmDetection(
        score=0.9,
        box=np.array([100.0, 200.0, 50.0, 50.0]),
        keypoints=np.array([[80, 200], [0, 0], [120, 200]] + [[0, 0]] * 4, float),
    )
    roi2 = hd.roi_from_palm(palm2)
    assert roi2.rotation == pytest.approx(math.pi / 2)
    assert np.allclose(roi2.center, [125.0, 200.0])


def test_crop_mapping_and_landmark_projection_agree():
    roi = hd.HandRoi(center=np.array([320.0, 240.0]), size=200.0, rotation=0.4)
    m = roi.crop_to_image(hd.LANDMARK_SIZE)
    # the crop centre maps to the ROI centre and the crop's up axis is rotated by the ROI rotation
    assert np.allclose(m[:, :2] @ [112, 112] + m[:, 2], roi.center)
    up = m[:, :2] @ [0, -1]
    assert np.allclose(up / np.linalg.norm(up), [math.sin(0.4), -math.cos(0.4)])
    screen = np.zeros((21, 3))
    screen[:, :2] = [112.0, 112.0]
    screen[1, :2] = [112.0 + 50, 112.0]
    px, _, world = hd.decode_landmarks(screen.ravel(), np.tile([0.01, 0.0, 0.02], 21), roi)
    assert np.allclose(px[0], roi.center)
    assert np.linalg.norm(px[1] - px[0]) == pytest.approx(50 * 200 / 224)
    assert np.allclose(world[0], [0.01 * math.cos(0.4), 0.01 * math.sin(0.4), 0.02])


def test_warp_samples_like_opencv():
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, size=(60, 80, 3), dtype=np.uint8)
    # pure translation by half a pixel: the mean of two neighbours (pixel centres at integers)
    m = np.array([[1.0, 0.0, 10.5], [0.0, 1.0, 20.0]])
    out = hd.warp_bilinear(image, m, (5, 5), replicate=True)
    expected = (image[20:25, 10:15].astype(np.float32) + image[20:25, 11:16]) / 2 / 255
    assert np.allclose(out, expected, atol=1.5 / 255)
    # outside the image: black without replicate, edge pixels with replicate
    far = np.array([[1.0, 0.0, -50.0], [0.0, 1.0, -50.0]])
    assert np.all(hd.warp_bilinear(image, far, (4, 4), replicate=False) == 0)
    edge = hd.warp_bilinear(image, far, (4, 4), replicate=True)
    assert np.allclose(edge, image[0, 0] / 255, atol=1 / 255)


def test_palm_input_letterbox():
    image = np.full((100, 200, 3), 255, np.uint8)
    tensor, scale, offset = hd.palm_input(image)
    assert tensor.shape == (192, 192, 3) and scale == pytest.approx(0.96)
    assert np.allclose(offset, [0.0, 48.0])
    assert np.all(tensor[:40] == 0) and np.all(tensor[-40:] == 0) and np.allclose(tensor[96], 1.0)


def test_rejects_bad_images():
    with pytest.raises(InvalidInputError):
        hd.detect_palms(np.zeros((10, 10, 3), np.uint8), lambda x: {})
    with pytest.raises(InvalidInputError):
        hd.detect_palms(np.zeros((100, 100, 4), np.uint8), lambda x: {})


def _palm_at(x: float, y: float, score: float, size: float = 60.0) -> hd.PalmDetection:
    keypoints = np.tile([x, y], (7, 1)).astype(float)
    keypoints[2] = [x, y - 30.0]  # middle-finger base above the wrist: fingers up
    return hd.PalmDetection(score=score, box=np.array([x, y, size, size]), keypoints=keypoints)


def test_a_palm_found_twice_gets_one_landmark_pass(monkeypatch):
    # the strongest palm, the same palm again (weaker, a little smaller), and another hand further right
    palms = [_palm_at(300, 300, 0.8), _palm_at(304, 302, 0.55, size=50.0), _palm_at(600, 300, 0.7)]
    keys = [tuple(np.round(hd.roi_from_palm(p).center, 1)) for p in palms]
    monkeypatch.setattr(hd, "detect_palms", lambda *a, **k: palms)
    presence = dict.fromkeys(keys, 0.95)  # what the fake landmark model says for each crop
    calls: list[list[int]] = []

    scattered = _fake_landmarks(presence)

    def fake_landmarks(image, rois, model, pil_image=None):
        calls.append([keys.index(tuple(np.round(r.center, 1))) for r in rois])
        return scattered(image, rois, model, pil_image)

    monkeypatch.setattr(hd, "run_landmarks", fake_landmarks)
    image = np.zeros((600, 900, 3), np.uint8)
    hands = hd.detect_hands(image, None, None, refine_roi=False)
    assert calls == [[0, 2]] and len(hands) == 2  # the duplicate's crop is not run
    # when the stronger palm's crop shows no hand, the duplicate's crop is tried
    calls.clear()
    presence[keys[0]] = 0.1
    hands = hd.detect_hands(image, None, None, refine_roi=False)
    assert calls == [[0, 2], [1]] and len(hands) == 2


def test_greyscale_is_told_from_colour():
    rng = np.random.default_rng(1)
    grey = np.repeat(rng.integers(0, 256, size=(300, 400, 1), dtype=np.uint8), 3, axis=2)
    assert hd.is_greyscale(grey)
    # JPEG chroma noise of a few levels keeps a greyscale capture greyscale
    noisy = np.clip(grey.astype(int) + rng.integers(-2, 3, size=grey.shape), 0, 255).astype(np.uint8)
    assert hd.is_greyscale(noisy)
    colour = grey.copy()
    colour[100:200, 100:300, 0] = np.minimum(colour[100:200, 100:300, 0].astype(int) + 60, 255)  # a reddish patch
    assert not hd.is_greyscale(colour)


def test_skin_tint_keeps_brightness_order_in_skin_colour():
    grey = np.repeat(np.arange(0, 256, dtype=np.uint8).reshape(16, 16, 1), 3, axis=2)
    tinted = hd.skin_tinted(grey)
    assert tinted.shape == grey.shape and tinted.dtype == np.uint8
    r, g, b = (tinted[..., k].astype(int) for k in range(3))
    assert np.all(r >= g) and np.all(g >= b)  # red over green over blue, as skin
    assert np.all(np.diff(r.ravel()) >= 0)  # brighter stays brighter
    assert not hd.is_greyscale(tinted)


def _fake_landmarks(presence: dict):
    """A landmark model stand-in: keypoints scattered around each crop's centre, presence from ``presence``
    (keyed by the rounded crop centre)."""

    def run(image, rois, model, pil_image=None):
        rng = np.random.default_rng(0)
        return [
            (r.center + rng.normal(size=(21, 2)) * 20.0, np.zeros(21), np.zeros((21, 3)),
             presence[tuple(np.round(r.center, 1))], 0.9)
            for r in rois
        ]  # fmt: skip

    return run


def test_greyscale_photo_tries_weaker_palms_when_the_landmark_model_is_sure(monkeypatch):
    # a strong palm, a weak palm whose crop the landmark model is sure of, a weak palm it is unsure of
    palms = [_palm_at(200, 300, 0.8), _palm_at(500, 300, 0.3), _palm_at(800, 300, 0.3)]
    keys = [tuple(np.round(hd.roi_from_palm(p).center, 1)) for p in palms]
    presence = dict(zip(keys, (0.95, 0.97, 0.7), strict=True))
    asked: list[tuple] = []

    def fake_palms(image, model, min_score, pil_image=None, tile_grids=(), views=()):
        asked.append((min_score, len(views)))
        return [p for p in palms if p.score >= min_score]

    monkeypatch.setattr(hd, "detect_palms", fake_palms)
    monkeypatch.setattr(hd, "run_landmarks", _fake_landmarks(presence))
    image = np.full((600, 1000, 3), 128, np.uint8)
    grey = hd.detect_hands(image, None, None, refine_roi=False)
    assert asked[-1] == (hd.GREY_MIN_PALM_SCORE, 1)  # the skin-tinted photo is searched as well
    assert [round(h.palm_score, 1) for h in grey] == [0.8, 0.3]  # the unsure weak palm is not a hand
    assert all(h.extras["greyscale"] for h in grey)
    colour = hd.detect_hands(image, None, None, refine_roi=False, greyscale=False)
    assert asked[-1] == (0.5, 0) and [round(h.palm_score, 1) for h in colour] == [0.8]


def test_a_small_hand_inside_a_large_one_is_dropped():
    def hand(centre, size, presence):
        pts = np.array(centre) + np.random.default_rng(0).uniform(-size / 2, size / 2, size=(21, 2))
        roi = hd.HandRoi(center=np.array(centre, float), size=2.0 * size, rotation=0.0)
        return hd.HandKeypoints(pts, np.zeros(21), np.zeros((21, 3)), presence, 0.9, 0.8, roi)

    big, small_inside, small_apart = hand((300, 300), 200, 0.95), hand((330, 280), 40, 0.99), hand((700, 300), 40, 0.9)
    kept = [id(h) for h in hd._dedupe([big, small_inside, small_apart])]
    assert sorted(kept) == sorted([id(big), id(small_apart)])
    # two hands of similar size that overlap (touching hands) both stay
    neighbour = hand((420, 300), 180, 0.9)
    assert len(hd._dedupe([big, neighbour])) == 2


def test_skin_tint_is_the_brightness_times_the_tint_for_every_pixel():
    """The table lookup gives what the tint means pixel by pixel: the channels' mean times SKIN_TINT (float32)."""
    image = np.random.default_rng(3).integers(0, 256, (300, 400, 3), dtype=np.uint8)
    grey = image.astype(np.float32).mean(axis=2, keepdims=True)
    want = np.clip(grey * np.asarray(hd.SKIN_TINT, dtype=np.float32), 0, 255).astype(np.uint8)
    assert np.array_equal(hd.skin_tinted(image), want)
