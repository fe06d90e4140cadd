"""The RGB pipeline on the real sample photos (needs the converted detector models from set-up)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image, ImageOps

from piano.errors import InvalidInputError, NoHandFoundError
from piano.lbs import NumpyPiano
from piano.rgb import pipeline as rgb

ROOT = Path(__file__).resolve().parents[3]
ARTIFACTS = ROOT / "artifacts" / "rgb"
PHOTOS = ROOT.parent / "shared" / "hand_photos"
OUT = ROOT / "artifacts" / "rgb" / "test_overlays"

pytestmark = pytest.mark.skipif(
    not (ARTIFACTS / rgb.PALM_FILE).is_file() or not (ARTIFACTS / rgb.LANDMARK_FILE).is_file(),
    reason="detector ONNX models not built: run `python -m model_export.rgb.convert --out artifacts/rgb/` (set-up)",
)


@pytest.fixture(scope="module")
def models():
    return rgb.load_models(ARTIFACTS)


@pytest.fixture(scope="module")
def context(model):
    return rgb.RgbContext(model)


def _photo(name: str, mirrored: bool = False) -> tuple[np.ndarray, Image.Exif]:
    path = PHOTOS / name
    if not path.is_file():
        pytest.fail(f"sample photo {path} missing (../shared/hand_photos)")
    raw = Image.open(path)
    image = ImageOps.exif_transpose(raw).convert("RGB")
    if mirrored:
        image = ImageOps.mirror(image)
    return np.asarray(image), raw.getexif()


@pytest.fixture(scope="module")
def photo1_hands(models, model, context):
    image, exif = _photo("photo1.jpg")
    hands = rgb.predict(image, models, model, exif=exif, context=context)
    OUT.mkdir(parents=True, exist_ok=True)
    Image.fromarray(rgb.draw_overlay(image, hands, model, context)).save(OUT / "photo1.png")
    return image, hands


def _check_hand(hand, image: np.ndarray, model) -> None:
    e = hand.extras
    assert hand.frame == "camera_mm"
    assert e["reprojection_error_px_at_256"] < 6.0, e["reprojection_error_px_at_256"]
    assert e["anatomy"]["joint_limit_excess_deg_max"] < 1.0
    assert e["anatomy"]["beta_over_sigma_max"] < 3.0
    assert e["keypoints_2d_px"].shape == (21, 2) and e["joints_2d_px"].shape == (25, 2)
    assert e["joint_sigma_mm"].shape == (25, 3) and np.all(e["joint_sigma_mm"] > 0)
    assert hand.joints.shape == (25, 3) and hand.vertices.shape == (3345, 3)
    assert np.all(hand.joints[:, 2] > 100.0)  # in front of the camera, at a plausible distance
    labels = hand.artifacts["label_image"]
    assert labels.shape == image.shape[:2] and labels.dtype == np.uint8
    drawn = labels > 0
    assert drawn.sum() > 200 and labels.max() <= 20
    # the bones are drawn where the detector saw the hand: inside its keypoint box, widened by a quarter
    kp = e["keypoints_2d_px"]
    lo, hi = kp.min(0), kp.max(0)
    pad = 0.25 * (hi - lo).max()
    ys, xs = np.nonzero(drawn)
    inside = (xs >= lo[0] - pad) & (xs <= hi[0] + pad) & (ys >= lo[1] - pad) & (ys <= hi[1] + pad)
    assert inside.mean() > 0.98
    overlay = hand.artifacts["overlay"]
    assert overlay.shape == image.shape and overlay.dtype == np.uint8


def test_photo1_two_hands_fitted(photo1_hands, model):
    image, hands = photo1_hands
    assert len(hands) == 2
    for hand in hands:
        assert hand.side == "right" and hand.confidence > 0.5
        _check_hand(hand, image, model)


def test_photo3_hand_fitted(models, model, context):
    image, exif = _photo("photo3.jpg")
    hands = rgb.predict(image, models, model, exif=exif, context=context)
    assert len(hands) >= 1
    for hand in hands:
        _check_hand(hand, image, model)
        assert hand.extras["contrast_stretched"] is False  # a well exposed photo goes to the detectors as it is


def test_underexposed_photo_is_stretched_for_the_detectors(models, model, context):
    image, exif = _photo("photo3.jpg")
    dark = (image.astype(np.float32) * 0.25).astype(np.uint8)  # two stops under: the palm detector misses it
    assert rgb.stretch_contrast(image) is None and rgb.stretch_contrast(dark) is not None
    hands = rgb.predict(dark, models, model, exif=exif, context=context)
    assert len(hands) >= 1 and all(h.extras["contrast_stretched"] for h in hands)
    well_exposed = rgb.predict(image, models, model, exif=exif, context=context)
    # the same hand: the fit's keypoints land within a few pixels of the well exposed photo's
    offset = np.linalg.norm(hands[0].extras["keypoints_2d_px"] - well_exposed[0].extras["keypoints_2d_px"], axis=1)
    assert np.median(offset) < 0.05 * well_exposed[0].extras["hand_box_px"], offset


def test_greyscale_copy_of_a_photo_still_gives_its_hand(models, model, context):
    """photo3 as a greyscale capture: the palm detector, without the skin colour it leans on, scores the hand
    under its threshold and the plain search finds nothing; the greyscale search finds the same hand as the
    colour photo, and nothing else."""
    from piano.rgb import detect as hd

    image, exif = _photo("photo3.jpg")
    grey = np.repeat(np.asarray(Image.fromarray(image).convert("L"))[:, :, None], 3, axis=2)
    assert hd.is_greyscale(grey) and not hd.is_greyscale(image)
    assert hd.detect_hands(grey, models.palm, models.landmarks, greyscale=False) == []
    # the palm path alone (the body proposes photo3's second, crossed hand: another test)
    (colour,) = rgb.predict(image, models, model, exif=exif, context=context, body=False)
    (found,) = rgb.predict(grey, models, model, exif=exif, context=context, body=False)
    _check_hand(found, grey, model)
    offset = np.linalg.norm(found.extras["keypoints_2d_px"] - colour.extras["keypoints_2d_px"], axis=1)
    assert np.median(offset) < 0.05 * colour.extras["hand_box_px"], offset
    # photo1's greyscale copy keeps a hand of the colour photo and reports none elsewhere
    image1, exif1 = _photo("photo1.jpg")
    grey1 = np.repeat(np.asarray(Image.fromarray(image1).convert("L"))[:, :, None], 3, axis=2)
    in_colour = rgb.predict(image1, models, model, exif=exif1, context=context, render=False)
    colour1 = [h.extras["keypoints_2d_px"].mean(axis=0) for h in in_colour]
    hands1 = rgb.predict(grey1, models, model, exif=exif1, context=context, render=False)
    assert len(hands1) >= 1
    for hand in hands1:
        centre = hand.extras["keypoints_2d_px"].mean(axis=0)
        assert min(np.linalg.norm(centre - c) for c in colour1) < 0.1 * hand.extras["hand_box_px"]


def test_the_body_proposes_the_second_of_two_crossed_hands(models, model, context):
    """photo3's two hands cross; the palm detector finds one. The person's other wrist has no hand, and the
    hand the body proposes there is a second hand: its keypoints are not the first hand's."""
    if models.body is None:
        pytest.skip("set-up did not build the body models (python -m model_export.rgb.convert --body)")
    image, exif = _photo("photo3.jpg")
    (palm_only,) = rgb.predict(image, models, model, exif=exif, context=context, body=False)
    hands = rgb.predict(image, models, model, exif=exif, context=context)
    assert len(hands) == 2
    _check_hand(hands[1], image, model)
    first, second = (h.extras["keypoints_2d_px"] for h in hands)
    assert np.allclose(first, palm_only.extras["keypoints_2d_px"])
    assert hands[1].extras["palm_score"] == 0.0  # found through the body, not by a palm
    assert np.median(np.linalg.norm(second - first, axis=1)) > 0.2 * palm_only.extras["hand_box_px"]


def test_result_reproduces_through_the_layer(photo1_hands, model):
    _, hands = photo1_hands
    layer = NumpyPiano(model, 10)
    for hand in hands:
        out = layer(hand.theta[None], hand.beta[None], hand.translation_mm[None])
        flip = hand.mirror[:3, :3]
        assert np.allclose(out.joints[0] @ flip.T, hand.joints, atol=1e-6)
        assert np.allclose(out.vertices[0] @ flip.T, hand.vertices, atol=1e-6)


def test_mirrored_photo_gives_left_hands(photo1_hands, models, model, context):
    image, hands = photo1_hands
    mirrored, exif = _photo("photo1.jpg", mirrored=True)
    left = rgb.predict(mirrored, models, model, exif=exif, context=context)
    assert len(left) == len(hands)
    assert all(h.side == "left" for h in left)
    assert all(np.allclose(h.mirror, np.diag([-1.0, 1.0, 1.0, 1.0])) for h in left)
    width = image.shape[1]
    for hand in hands:
        # the same hand in the mirrored photo: keypoints mirrored, 3D joints mirrored (x -> -x)
        want_px = hand.extras["keypoints_2d_px"] * [-1, 1] + [width - 1, 0]
        match = min(left, key=lambda h: np.abs(h.extras["keypoints_2d_px"] - want_px).mean())
        assert np.abs(match.extras["keypoints_2d_px"] - want_px).mean() < 3.0
        _check_hand(match, mirrored, model)
        # the same bones, mirrored back, after the best rigid alignment (the detector is not exactly
        # mirror-symmetric, and the hand's size is the least determined quantity of a monocular fit)
        assert _rigid_error(match.joints * [-1, 1, 1], hand.joints) < 10.0


def _rigid_error(a: np.ndarray, b: np.ndarray) -> float:
    a, b = a - a.mean(0), b - b.mean(0)
    u, _, vt = np.linalg.svd(a.T @ b)
    r = u @ np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))]) @ vt
    return float(np.linalg.norm(a @ r - b, axis=1).mean())


def test_combined_label_image(photo1_hands, model):
    image, hands = photo1_hands
    labels = rgb.label_image(hands, model)
    assert labels.shape == image.shape[:2]
    for hand in hands:  # every hand's pixels are labelled in the combined image (occlusion aside)
        mine = hand.artifacts["label_image"] > 0
        assert (labels[mine] > 0).mean() > 0.99


def test_no_hand_raises(models, model, context):
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:480, 0:640]
    image = np.stack([xx / 640 * 200, yy / 480 * 200, np.full_like(xx, 120.0)], -1) + rng.normal(0, 3, (480, 640, 3))
    with pytest.raises(NoHandFoundError) as err:
        rgb.predict(np.clip(image, 0, 255).astype(np.uint8), models, model, context=context)
    assert err.value.code == "no_hand_detected"


def test_bad_input(models, model, context):
    with pytest.raises(InvalidInputError):
        rgb.predict(np.zeros((100, 100), np.uint8), models, model, context=context)
    with pytest.raises(InvalidInputError):
        rgb.predict(np.zeros((100, 100, 3), np.float32), models, model, context=context)
    image, _ = _photo("photo3.jpg")
    with pytest.raises(InvalidInputError):
        rgb.predict(image, models, model, context=context, side="both")


def test_missing_detector_models(tmp_path):
    from piano.errors import ModelRuntimeError

    with pytest.raises(ModelRuntimeError, match=r"model_export\.rgb\.convert"):
        rgb.load_models(tmp_path)


def test_16bit_greyscale_is_scaled_not_clipped(tmp_path):
    values = np.arange(0, 65536, 257, dtype=np.uint16).reshape(16, 16)  # 0, 257, ..., 65535: 8-bit 0..255
    path = tmp_path / "grey16.png"
    Image.fromarray(values).save(path)
    with Image.open(path) as img:
        assert img.mode.startswith("I")
        pixels, _ = rgb.photo_pixels(img)
    assert pixels.shape == (16, 16, 3) and pixels.dtype == np.uint8
    np.testing.assert_array_equal(pixels[:, :, 0], np.arange(256).reshape(16, 16))
    np.testing.assert_array_equal(pixels[:, :, 0], pixels[:, :, 2])


def test_small_hand_in_a_large_scene_is_found_through_tiles(models):
    """photo3 at half size pasted into a 2048 x 1366 scene (photo2 enlarged): the whole-photo pass sees the
    hand at about 25 px and misses it; the tiled passes find it, where it was pasted, and nothing else."""
    from PIL import Image

    from piano.rgb import detect as hd

    hand = Image.open(PHOTOS / "photo3.jpg").convert("RGB")
    hand = hand.resize((hand.width // 2, hand.height // 2))
    scene = Image.open(PHOTOS / "photo2.jpg").convert("RGB").resize((2048, 1366))
    corner = np.array([2048 - hand.width - 20, 1366 - hand.height - 20])
    scene.paste(hand, tuple(int(c) for c in corner))
    image = np.asarray(scene)
    assert hd.detect_hands(image, models.palm, models.landmarks, tile_grids=()) == []
    (found,) = hd.detect_hands(image, models.palm, models.landmarks)  # tiles: the photo is large
    centre = found.keypoints_px.mean(axis=0)
    assert np.all(centre > corner) and np.all(centre < corner + np.array([hand.width, hand.height]))


def test_a_close_up_in_a_large_photo_is_not_tiled(models):
    """photo3 enlarged to 2048 px: its hand spans a sixth of the photo, and the tiles (nine more detector
    passes) are skipped; the hand is the enlarged photo3's."""
    from piano.rgb import detect as hd

    calls: list[int] = []

    def counted(inputs):
        calls.append(len(inputs[hd.PALM_INPUT]))
        return models.palm(inputs)

    small = Image.open(PHOTOS / "photo3.jpg").convert("RGB")
    large = np.asarray(small.resize((2048, round(2048 * small.height / small.width))))
    assert max(large.shape[:2]) >= hd.TILE_MIN_SIDE_PX
    (found,) = hd.detect_hands(large, counted, models.landmarks)
    assert calls == [1]  # the whole photo only
    (reference,) = hd.detect_hands(np.asarray(small), models.palm, models.landmarks)
    scale = 2048 / small.width
    assert np.median(np.linalg.norm(found.keypoints_px / scale - reference.keypoints_px, axis=1)) < 0.05 * (
        reference.box_size()
    )


def test_tiles_cover_the_photo_with_overlap():
    from piano.rgb import detect as hd

    for (height, width), n, grid_shape in (((1366, 2048), 3, (2, 3)), ((1366, 2048), 2, (2, 2)),
                                           ((1600, 1200), 3, (3, 3)), ((1280, 720), 3, (3, 2))):  # fmt: skip
        grid = hd.tiles(height, width, n)
        assert len(grid) == grid_shape[0] * grid_shape[1]
        covered = np.zeros((height, width), bool)
        for y, x, h, w in grid:
            assert y >= 0 and x >= 0 and y + h <= height and x + w <= width
            assert h <= w + 1 if width >= height else w <= h + 1  # never longer across the photo's long side
            covered[y : y + h, x : x + w] = True
        assert covered.all()
        (y0, x0, h0, w0) = grid[0]
        right, below = grid[1], grid[grid_shape[1]] if grid_shape[0] > 1 else None
        assert x0 + w0 - right[1] >= 0.25 * w0 - 1  # neighbours overlap by a quarter of a tile
        if below is not None:
            assert y0 + h0 - below[0] >= 0.25 * h0 - 1


def test_refit_holds_a_dragged_joint_and_keeps_the_rest(models, model, context):
    """A person drags the index fingertip 12 mm: the refit puts it within 2 mm of the drop and keeps the hand
    on the photo; rejecting the thumb frees it from its keypoints."""
    image, exif = _photo("photo3.jpg")
    (hand,) = rgb.predict(image, models, model, exif=exif, context=context)[:1]
    tip = model.joint_names.index("dis2_end")
    target = hand.joints[tip] + np.array([12.0, -6.0, 0.0])
    again = rgb.refit(image, hand, models, model, joints={tip: target}, context=context)
    assert np.linalg.norm(again.joints[tip] - target) < 2.0
    others = [j for j, name in enumerate(model.joint_names) if not name.endswith("2") and "2_" not in name]
    assert np.median(np.linalg.norm(again.joints[others] - hand.joints[others], axis=1)) < 3.0
    _check_hand(again, image, model)
    unchanged = rgb.refit(image, hand, models, model, context=context)  # no correction: the same hand
    assert np.abs(unchanged.joints - hand.joints).max() < 1.0
    freed = rgb.refit(image, hand, models, model, reject_fingers=("thumb",), context=context)
    assert freed.extras["reprojection_error_px"] >= 0
    with pytest.raises(InvalidInputError, match="unknown finger"):
        rgb.refit(image, hand, models, model, reject_fingers=("toe",), context=context)
