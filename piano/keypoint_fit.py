"""Refine a PIANO hand in the camera against 21 detected keypoints (2D pixels + metric 3D), with priors.

Unknowns and priors are those of :class:`piano.fitting.Fitter` (global rotation, anatomical angles with joint
limits, beta with its prior, root translation in ``camera_mm``). The data residual, in millimetres, is

* 2D: the reprojection error of each mapped keypoint (:mod:`piano.keypoint_map`) converted to millimetres
  on the plane through the keypoint parallel to the image (pixels times depth over focal length), weight
  ``w2d``; this pins the hand in the image and, through its projected size, its depth;
* 3D: the difference between the mapped keypoints and the detector's metric keypoints, both centred on
  their centroids (the detector's are translation-free), weight ``w3d``; this resolves what the image
  cannot (which way a bone points in depth, the hand's size).

The 3D term has the lower weight: the detector's metric keypoints carry errors of about a centimetre, its
2D keypoints a few pixels. The initial translation comes from :func:`piano.camera.solve_translation`; the
problem is solved by :meth:`piano.fitting.Fitter.fit`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from piano.camera import Camera, solve_translation
from piano.fitting import FitResult, Fitter
from piano.keypoint_map import KeypointMap


@dataclass(frozen=True)
class KeypointFitWeights:
    """Data-term weights (per mm) and the fitter's iteration budget."""

    w2d: float = 0.7
    w3d: float = 0.2  # x and y (image-plane directions) of the metric keypoints
    w3d_depth: float = 0.3  # their depth component
    max_iter: int = 12


def initial_translation(fitter: Fitter, kmap: KeypointMap, theta: np.ndarray, beta: np.ndarray,
                        keypoints_px: np.ndarray, camera: Camera) -> np.ndarray:  # fmt: skip
    """Root position (mm) placing the posed hand so that its keypoints project onto ``keypoints_px``."""
    out = fitter.layer(theta[None], beta[None], np.zeros((1, 3)), with_vertices=False)
    local = kmap(out.joints[0])
    return solve_translation(local, keypoints_px, camera)


def fit_keypoints(
    fitter: Fitter,
    kmap: KeypointMap,
    camera: Camera,
    keypoints_px: np.ndarray,
    world_mm: np.ndarray,
    theta: np.ndarray,
    beta: np.ndarray,
    weights: KeypointFitWeights | None = None,
    keypoint_weights: np.ndarray | None = None,
) -> FitResult:
    """Fit a right hand to ``keypoints_px [21, 2]`` and camera-aligned ``world_mm [21, 3]`` from ``theta``/``beta``."""
    w = weights or KeypointFitWeights()
    kp = np.asarray(keypoints_px, dtype=np.float64)
    world = np.asarray(world_mm, dtype=np.float64)
    world_c = world - world.mean(axis=0)
    kw = np.ones(len(kp)) if keypoint_weights is None else np.asarray(keypoint_weights, dtype=np.float64)
    f = np.array([camera.fx, camera.fy])
    c = np.array([camera.cx, camera.cy])
    matrix = kmap.matrix
    w3 = np.array([w.w3d, w.w3d, w.w3d_depth])

    def residual(joints: np.ndarray, _vertices: np.ndarray | None) -> np.ndarray:
        pts = np.einsum("kj,bjc->bkc", matrix, joints)  # [B, 21, 3]
        z = np.maximum(pts[..., 2:3], 1.0)
        proj = f * pts[..., :2] / z + c
        r2d = (proj - kp) * (z / f) * (w.w2d * kw[:, None])
        r3d = (pts - pts.mean(axis=1, keepdims=True) - world_c) * (w3 * kw[:, None])
        return np.concatenate([r2d.reshape(len(joints), -1), r3d.reshape(len(joints), -1)], axis=1)

    trans = initial_translation(fitter, kmap, theta, beta, kp, camera)
    return fitter.fit(residual, theta=theta, beta=beta, trans=trans, max_iter=w.max_iter)


def reprojection_error_px(
    kmap: KeypointMap, camera: Camera, joints: np.ndarray, keypoints_px: np.ndarray
) -> np.ndarray:
    """Per-keypoint distance (px) between the projected mapped joints ``[25, 3]`` and ``keypoints_px [21, 2]``."""
    proj = camera.project(kmap(np.asarray(joints, dtype=np.float64)))
    return np.linalg.norm(proj - np.asarray(keypoints_px, dtype=np.float64), axis=-1)
