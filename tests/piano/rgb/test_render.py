import numpy as np
import pytest

from piano.lbs import NumpyPiano
from piano.rgb.camera import camera_for_image
from piano.rgb.render import colour_table, composite, overlay, rasterize


def _square(z: float, half: float, x0: float = 0.0):
    v = np.array([[x0 - half, -half, z], [x0 + half, -half, z], [x0 + half, half, z], [x0 - half, half, z]])
    # counter-clockwise seen from the camera (normal towards it: -z)
    f = np.array([[0, 2, 1], [0, 3, 2]])
    return v, f


def test_square_area_and_depth():
    cam = camera_for_image(200, 200, focal_px=100.0)
    v, f = _square(100.0, 20.0)  # projects to 40x40 px around the centre
    labels, inv_depth = rasterize(v, f, np.array([3, 3], np.uint8), cam)
    assert abs(int((labels == 3).sum()) - 1600) <= 2 * 40 + 1
    assert np.allclose(inv_depth[labels > 0], 1 / 100.0)


def test_nearest_surface_wins():
    cam = camera_for_image(200, 200, focal_px=100.0)
    va, fa = _square(100.0, 20.0)
    vb, fb = _square(50.0, 5.0)  # nearer, smaller, in front of the first
    v = np.concatenate([va, vb])
    f = np.concatenate([fa, fb + 4])
    for order in (slice(None), slice(None, None, -1)):
        labels, _ = rasterize(v, f[order], np.array([1, 1, 2, 2], np.uint8)[order], cam)
        assert labels[100, 100] == 2 and labels[100, 85] == 1


def test_behind_camera_and_outside_image_ignored():
    cam = camera_for_image(100, 100, focal_px=100.0)
    v, f = _square(-50.0, 20.0)
    labels, _ = rasterize(v, f, np.array([1, 1], np.uint8), cam)
    assert labels.max() == 0
    v, f = _square(100.0, 10.0, x0=1000.0)
    assert rasterize(v, f, np.array([1, 1], np.uint8), cam)[0].max() == 0


def test_back_face_culling_matches_full_rendering(model, demo_poses):
    layer = NumpyPiano(model)
    cam = camera_for_image(640, 480)
    values = (model.vertex_bone[model.faces[:, 0]] + 1).astype(np.uint8)
    v = layer(demo_poses[3:4], None, np.array([[0.0, 0.0, 350.0]])).vertices[0]
    full = rasterize(v, model.faces, values, cam)
    culled = rasterize(v, model.faces, values, cam, cull=1)
    assert np.array_equal(full[0], culled[0]) and np.allclose(full[1], culled[1])
    mirrored = v * [-1, 1, 1]
    assert np.allclose(
        rasterize(mirrored, model.faces, values, cam)[1], rasterize(mirrored, model.faces, values, cam, cull=-1)[1]
    )
    wrong = rasterize(v, model.faces, values, cam, cull=-1)[1]  # drawing the back faces shows other depths
    assert not np.allclose(full[1], wrong)
    assert set(np.unique(full[0])) <= set(range(21)) and full[0].max() > 1


def test_composite_and_overlay():
    a = (np.array([[1, 0], [1, 1]], np.uint8), np.array([[0.5, 0], [0.1, 0.2]], np.float32))
    b = (np.array([[2, 2], [0, 2]], np.uint8), np.array([[0.2, 0.3], [0, 0.3]], np.float32))
    assert np.array_equal(composite([a, b]), [[1, 2], [1, 2]])
    image = np.full((50, 60, 3), 100, np.uint8)
    labels = np.zeros((50, 60), np.uint8)
    labels[10:20, 10:20] = 5
    colours = np.random.default_rng(0).random((20, 3))
    out = overlay(image, labels, colours, alpha=1.0)
    assert np.array_equal(out[15, 15], colour_table(colours)[5]) and np.array_equal(out[40, 40], [100, 100, 100])
    out2 = overlay(image, labels, colours, skeletons=[(np.array([[5.0, 5.0], [50.0, 40.0]]), [(0, 1)])],
                   points=[np.array([[30.0, 30.0]])])  # fmt: skip
    assert out2.shape == image.shape and not np.array_equal(out2[30, 30], [100, 100, 100])
    with pytest.raises(ValueError):
        composite([])
