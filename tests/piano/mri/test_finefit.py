"""PIANO refitted to fine (1 mm) bone maps (:mod:`piano.mri.finefit`): exact ("oracle") maps of a true hand
on the grids a fit a couple of millimetres off asks for."""

from __future__ import annotations

import numpy as np
import pytest

from piano.fitting import Fitter
from piano.io.labels import rasterize_bones
from piano.lbs import NumpyPiano
from piano.mri import labels as ml
from piano.mri.bones import BoneFit
from piano.mri.finefit import FineFit


@pytest.fixture(scope="module")
def scene(model, demo_poses):
    """The true hand (theta, joints, vertices) and a start 2 mm and a few degrees per finger off it."""
    layer = NumpyPiano(model, 10)
    theta = demo_poses[2].copy()
    beta = np.zeros(10)
    trans = np.array([10.0, -5.0, 3.0])
    true = layer(theta[None], beta[None], trans[None])
    start = theta.copy()
    rng = np.random.default_rng(5)
    for bone in (5, 9, 13, 17, 6, 10, 14, 18):  # the proximal and middle phalanges (theta row = bone id)
        start[bone] += np.radians(4.0) * rng.normal(size=3)
    start_trans = trans + np.array([1.5, -1.0, 1.0])
    begin = layer(start[None], beta[None], start_trans[None])
    return theta, beta, trans, true, start, start_trans, begin


def _oracle_maps(model, verts: np.ndarray, around: np.ndarray) -> list[ml.FineBoneMap]:
    """The true bones (``verts``) as 0 / 1 maps on the fine grids a fit ``around`` asks for."""
    return [ml.FineBoneMap((rasterize_bones(model, verts, shape, affine) > 0).astype(np.float32), affine, bones)
            for bones, shape, affine in ml.fine_grids(model, around)]  # fmt: skip


def test_refit_brings_the_bones_onto_the_fine_evidence(model, scene) -> None:
    _, beta, _, true, start, start_trans, begin = scene
    maps = _oracle_maps(model, true.vertices[0], begin.vertices[0])
    fovs = [np.ones(m.prob.shape, bool) for m in maps]
    fine = FineFit(BoneFit(model, Fitter(model, 10)))
    result = fine.fit(maps, fovs, start, beta, start_trans, mirrored=False)
    before = np.linalg.norm(begin.joints[0] - true.joints[0], axis=1).mean()
    after = np.linalg.norm(result.fit.joints - true.joints[0], axis=1).mean()
    assert before > 3.0
    assert after < 0.6  # 3.2 -> 0.3 mm when written
    assert result.surface_mm < min(result.surface_before_mm, 0.5)


def test_a_left_hand_is_refitted_in_its_mirrored_layer_frame(model, scene) -> None:
    """For a left hand the fit runs in the world with x negated, as the bone fit's does."""
    _, beta, _, true, start, start_trans, begin = scene
    flip = np.array([-1.0, 1.0, 1.0])
    maps = _oracle_maps(model, true.vertices[0] * flip, begin.vertices[0] * flip)
    fovs = [np.ones(m.prob.shape, bool) for m in maps]
    result = FineFit(BoneFit(model, Fitter(model, 10))).fit(maps, fovs, start, beta, start_trans, mirrored=True)
    assert np.linalg.norm(result.fit.joints - true.joints[0], axis=1).mean() < 1.5


def test_nothing_seen_keeps_the_start(model, scene) -> None:
    """Outside the scan's field of view there is no evidence either way: the bones stay where they were (the
    true pose, inside the joint limits, shifted)."""
    theta, beta, _, true, _, start_trans, _ = scene
    begin = NumpyPiano(model, 10)(theta[None], beta[None], start_trans[None])
    maps = _oracle_maps(model, true.vertices[0], begin.vertices[0])
    fovs = [np.zeros(m.prob.shape, bool) for m in maps]
    result = FineFit(BoneFit(model, Fitter(model, 10))).fit(maps, fovs, theta, beta, start_trans, mirrored=False)
    assert np.abs(result.fit.joints - begin.joints[0]).max() < 0.05
    assert result.surface_mm == pytest.approx(0.0) and result.surface_before_mm == pytest.approx(0.0)
