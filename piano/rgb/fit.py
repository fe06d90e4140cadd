"""Refine a PIANO hand in the camera against 21 detected keypoints (2D pixels + metric 3D), with priors.

Unknowns and priors are those of :class:`piano.fitting.Fitter` (global rotation, anatomical angles with joint
limits, beta with its prior, root translation in ``camera_mm``). The data residual is whitened by the
detector's noise (:class:`DetectorNoise`), so each entry is a standard normal at the true hand:

* 2D: the reprojection error of each mapped keypoint (:mod:`piano.rgb.keypoint_map`) over the detector's 2D
  noise (a fraction of the keypoints' bounding box); this pins the hand in the image and, through its
  projected size, its depth;
* 3D: the mapped keypoints against the detector's metric keypoints, both centred on their centroids (the
  detector's are translation-free), over the metric noise per axis. The detector guesses the hand's size
  from appearance, so its metric keypoints carry a scale error: the residual takes, for each candidate hand,
  the scale that best explains them under its prior (profiled out in closed form) and adds that scale's
  deviation from 1 over its spread. This resolves what the image cannot (which way a bone points in depth,
  the hand's size) without trusting the detector's size more than it deserves.

With the fitter's pose prior (:class:`piano.anatomy.PosePrior`) and beta prior set to the distribution of
hands (as :class:`piano.rgb.RgbContext` does) the fit is the maximum a posteriori hand. The initial
translation comes from :func:`piano.rgb.camera.solve_translation`; the problem is solved by
:meth:`piano.fitting.Fitter.fit`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from piano.fitting import FitResult, Fitter, Residual
from piano.rgb.camera import Camera, solve_translation
from piano.rgb.keypoint_map import KeypointMap

MAX_ITER = 12  # from the regressor's estimate the fit settles within this (on 200 synthetic hands 12 = 30)
# A joint a person placed by hand (a refit's constraint) counts as a measurement this precise (mm per axis).
JOINT_TARGET_SIGMA_MM = 0.2
# ... and joints it did not move are held near where they were this loosely (the photo barely fixes depth:
# without it, a correction could slide the whole hand along the viewing ray).
JOINT_ANCHOR_SIGMA_MM = 2.0


@dataclass(frozen=True)
class DetectorNoise:
    """Noise of the hand detector's keypoints, modelled on MediaPipe's (see :mod:`model_export.rgb.synth_keypoints`).

    2D keypoints ``N(0, sigma_2d * box)`` (box: the keypoints' bounding-box size); metric keypoints, in camera
    axes, ``N(0, sigma_xy)`` across and ``N(0, sigma_z)`` in depth per keypoint (mm), after a per-hand scale
    error ``N(1, sigma_scale)``.
    """

    sigma_2d: float = 0.012
    sigma_xy: float = 4.0
    sigma_z: float = 4.0
    sigma_scale: float = 0.04

    def scaled(self, factor: float) -> DetectorNoise:
        """Every term times ``factor``."""
        return DetectorNoise(*(factor * v for v in (self.sigma_2d, self.sigma_xy, self.sigma_z, self.sigma_scale)))


def initial_translation(fitter: Fitter, kmap: KeypointMap, theta: np.ndarray, beta: np.ndarray,
                        keypoints_px: np.ndarray, camera: Camera) -> np.ndarray:  # fmt: skip
    """Root position (mm) placing the posed hand so that its keypoints project onto ``keypoints_px``."""
    out = fitter.layer(theta[None], beta[None], np.zeros((1, 3)), with_vertices=False)
    local = kmap(out.joints[0])
    return solve_translation(local, keypoints_px, camera)


def keypoint_residual(kmap: KeypointMap, camera: Camera, keypoints_px: np.ndarray, world_mm: np.ndarray,
                      noise: DetectorNoise, keypoint_weights: np.ndarray | None = None) -> Residual:  # fmt: skip
    """The whitened data term (see the module docstring) as a :data:`piano.fitting.Residual` of the joints."""
    kp = np.asarray(keypoints_px, dtype=np.float64)
    world = np.asarray(world_mm, dtype=np.float64)
    world_c = world - world.mean(axis=0)
    kw = np.ones(len(kp)) if keypoint_weights is None else np.asarray(keypoint_weights, dtype=np.float64)
    sigma_px = noise.sigma_2d * float((kp.max(axis=0) - kp.min(axis=0)).max())
    f = np.array([camera.fx, camera.fy])
    c = np.array([camera.cx, camera.cy])
    inv_var = 1.0 / np.array([noise.sigma_xy, noise.sigma_xy, noise.sigma_z]) ** 2
    scale_prec = 1.0 / noise.sigma_scale**2
    matrix = kmap.matrix

    def residual(joints: np.ndarray, _vertices: np.ndarray | None) -> np.ndarray:
        pts = np.einsum("kj,bjc->bkc", matrix, joints)  # [B, 21, 3]
        z = np.maximum(pts[..., 2:3], 1.0)
        r2d = (f * pts[..., :2] / z + c - kp) / sigma_px * kw[:, None]
        local = pts - pts.mean(axis=1, keepdims=True)
        # the detector's scale s for this hand: argmin |s local - world|^2 / var + (s - 1)^2 / sigma_scale^2
        scale = ((local * world_c * inv_var).sum((1, 2)) + scale_prec) / ((local**2 * inv_var).sum((1, 2)) + scale_prec)
        r3d = (scale[:, None, None] * local - world_c) * np.sqrt(inv_var) * kw[:, None]
        r_scale = (scale - 1.0) * np.sqrt(scale_prec)
        n = len(joints)
        return np.concatenate([r2d.reshape(n, -1), r3d.reshape(n, -1), r_scale[:, None]], axis=1)

    return residual


def fit_keypoints(
    fitter: Fitter,
    kmap: KeypointMap,
    camera: Camera,
    keypoints_px: np.ndarray,
    world_mm: np.ndarray,
    theta: np.ndarray,
    beta: np.ndarray,
    noise: DetectorNoise | None = None,
    keypoint_weights: np.ndarray | None = None,
    max_iter: int = MAX_ITER,
    trans: np.ndarray | None = None,
    joint_targets: dict[int, np.ndarray] | None = None,
    joint_anchors: dict[int, np.ndarray] | None = None,
) -> FitResult:
    """Fit a right hand to ``keypoints_px [21, 2]`` and camera-aligned ``world_mm [21, 3]`` from ``theta``/``beta``.

    ``keypoint_weights [21]`` scale each keypoint's residuals (0 ignores one). ``trans``: the start's root
    position (default: placed on the keypoints). ``joint_targets``: joint index -> position (mm, the fit's
    frame) that the joint is held to within :data:`JOINT_TARGET_SIGMA_MM` (a person's correction);
    ``joint_anchors`` the same within :data:`JOINT_ANCHOR_SIGMA_MM` (where a joint was before the correction).
    """
    kp = np.asarray(keypoints_px, dtype=np.float64)
    residual = keypoint_residual(kmap, camera, kp, world_mm, noise or DetectorNoise(), keypoint_weights)
    if joint_targets:
        residual = with_joint_targets(residual, joint_targets)
    if joint_anchors:
        residual = with_joint_targets(residual, joint_anchors, JOINT_ANCHOR_SIGMA_MM)
    if trans is None:
        trans = initial_translation(fitter, kmap, theta, beta, kp, camera)
    return fitter.fit(residual, theta=theta, beta=beta, trans=trans, max_iter=max_iter)


def with_joint_targets(
    residual: Residual, targets: dict[int, np.ndarray], sigma_mm: float = JOINT_TARGET_SIGMA_MM
) -> Residual:
    """``residual`` plus, for each ``joint index -> position`` of ``targets``, the joint's offset from it over
    ``sigma_mm``."""
    index = np.array(sorted(targets), dtype=int)
    where = np.stack([np.asarray(targets[j], dtype=np.float64) for j in index])

    def combined(joints: np.ndarray, vertices: np.ndarray | None) -> np.ndarray:
        held = ((joints[:, index] - where) / sigma_mm).reshape(len(joints), -1)
        return np.concatenate([residual(joints, vertices), held], axis=1)

    return combined


def joint_sigma_mm(fitter: Fitter, kmap: KeypointMap, camera: Camera, keypoints_px: np.ndarray,
                   world_mm: np.ndarray, fit: FitResult, noise: DetectorNoise | None = None) -> np.ndarray:  # fmt: skip
    """Standard deviation ``[25, 3]`` (mm, camera axes) of each fitted joint under the detector's noise and
    the fitter's priors (:meth:`piano.fitting.Fitter.joint_covariance` of :func:`fit_keypoints`' problem)."""
    residual = keypoint_residual(kmap, camera, keypoints_px, world_mm, noise or DetectorNoise())
    cov = fitter.joint_covariance(residual, fit)
    return np.sqrt(np.maximum(np.diagonal(cov, axis1=1, axis2=2), 0.0))


def reprojection_error_px(
    kmap: KeypointMap, camera: Camera, joints: np.ndarray, keypoints_px: np.ndarray
) -> np.ndarray:
    """Per-keypoint distance (px) between the projected mapped joints ``[25, 3]`` and ``keypoints_px [21, 2]``."""
    proj = camera.project(kmap(np.asarray(joints, dtype=np.float64)))
    return np.linalg.norm(proj - np.asarray(keypoints_px, dtype=np.float64), axis=-1)
