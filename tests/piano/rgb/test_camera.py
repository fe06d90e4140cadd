import math

import numpy as np
import pytest

from piano.errors import InvalidInputError
from piano.rgb.camera import (
    DEFAULT_FOCAL_35MM,
    FULL_FRAME_DIAGONAL_MM,
    camera_for_image,
    focal_from_exif,
    solve_translation,
)


def test_default_focal_is_28mm_equivalent():
    cam = camera_for_image(1200, 800)
    assert cam.fx == pytest.approx(DEFAULT_FOCAL_35MM / FULL_FRAME_DIAGONAL_MM * math.hypot(1200, 800))
    assert (cam.cx, cam.cy) == (599.5, 399.5)
    assert cam.focal_source.startswith("default")


def test_focal_35mm_tag():
    f, source = focal_from_exif({0xA405: 50}, 3000, 2000)
    assert f == pytest.approx(50 / FULL_FRAME_DIAGONAL_MM * math.hypot(3000, 2000))
    assert "FocalLengthIn35mmFilm" in source


def test_focal_plane_resolution_scaled_to_the_stored_size():
    # 36 mm wide sensor of 6000 px (pixels per cm = 6000 / 3.6), 50 mm lens, image downscaled to 1500 px wide
    exif = {0x920A: 50.0, 0xA20E: 6000 / 3.6, 0xA210: 3, 0xA002: 6000, 0xA003: 4000}
    f, _ = focal_from_exif(exif, 1500, 1000)
    assert f == pytest.approx(50.0 / 36.0 * 1500)


def test_focal_length_without_sensor_size_falls_back_to_default():
    cam = camera_for_image(848, 565, exif={0x920A: 88.0})
    assert cam.focal_source.startswith("default") and "88" in cam.focal_source


def test_implausible_exif_ignored():
    f, _ = focal_from_exif({0xA405: 100000}, 1000, 800)
    assert f is None


def test_explicit_focal_and_bad_values():
    assert camera_for_image(640, 480, focal_px=500).fx == 500
    with pytest.raises(InvalidInputError):
        camera_for_image(640, 480, focal_px=-1)
    with pytest.raises(InvalidInputError):
        camera_for_image(0, 480)


def test_project_ray_roundtrip_and_mirror():
    cam = camera_for_image(640, 480, focal_px=600)
    p = np.array([[10.0, -20.0, 400.0], [-50.0, 30.0, 700.0]])
    uv = cam.project(p)
    rays = cam.ray(uv)
    assert np.allclose(np.cross(rays, p / np.linalg.norm(p, axis=1, keepdims=True)), 0, atol=1e-12)
    assert np.allclose(cam.mirrored_pixels(uv), cam.project(p * [-1, 1, 1]))


def test_solve_translation_exact():
    cam = camera_for_image(800, 600)
    rng = np.random.default_rng(1)
    pts = rng.normal(scale=40.0, size=(21, 3))
    t = np.array([30.0, -15.0, 450.0])
    t_hat = solve_translation(pts, cam.project(pts + t), cam)
    assert np.allclose(t_hat, t, atol=1e-6)


def test_solve_translation_batched_matches_single_and_refuses_behind_camera():
    cam = camera_for_image(800, 600)
    rng = np.random.default_rng(2)
    pts = rng.normal(scale=40.0, size=(4, 21, 3))
    t = np.stack([rng.uniform(-50, 50, 4), rng.uniform(-50, 50, 4), rng.uniform(300, 600, 4)], 1)
    px = cam.project(pts + t[:, None]) + rng.normal(scale=2.0, size=(4, 21, 2))
    batched = solve_translation(pts, px, cam)
    assert batched.shape == (4, 3)
    for k in range(4):
        assert np.allclose(batched[k], solve_translation(pts[k], px[k], cam))
    with pytest.raises(InvalidInputError):
        solve_translation(pts[0] * [1, 1, 40], cam.project(pts[0] + t[0]), cam)
