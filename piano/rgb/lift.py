"""Lift detected hand keypoints to PIANO parameters with the learned regressor (ONNX, via :class:`Infer`).

The regressor sees two versions of the detector's 21 keypoints of a right hand (mm, camera axes):

* the metric ("world") keypoints as the landmark model gives them (good in depth, about 4 mm of noise per
  axis and a few percent of scale error);
* the *ray-fused* keypoints (:func:`fuse_rays`): the metric keypoints placed in the camera by
  :func:`piano.rgb.camera.solve_translation`, each then moved along the image plane onto the viewing ray of its
  2D keypoint, keeping its depth. Across the image the 2D keypoints are several times more precise than the
  metric ones; in depth they say nothing, so depth stays the metric keypoints'.

Both are put into one canonical palm frame (of the fused keypoints), so the regressor need not learn
rotation equivariance:

* origin at the wrist keypoint,
* ``y`` from the wrist to the middle-finger MCP keypoint,
* ``x`` from the little-finger MCP towards the index MCP, made orthogonal to ``y``,
* ``z = x cross y``, the palm normal completing a right-handed frame,

and the viewing direction (camera to hand, unit vector) is given in that frame too, since it tells the
regressor which of the fused keypoints' axes are precise. The input is ``[N, 129]`` = 63 metric + 63 fused
(mm) + 3 (view direction).

The regressor (``models/rgb/keypoint_lift.onnx``, defined and trained in ``model_export.rgb``) maps the input
to the global rotation *in the palm frame* (6D), the 19 bones' anatomical angles (radians,
:mod:`piano.anatomy`) and beta. The camera-frame global rotation is ``R_palm @ R_local``. Left hands are
mirrored to right hands before (x -> -x), see :mod:`piano.rgb`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from piano.anatomy import angles_to_theta
from piano.errors import InvalidInputError
from piano.rgb.camera import Camera, solve_translation
from piano.rotations import matrix_to_axis_angle, rot6d_to_matrix
from piano.runtime import Infer

LIFT_INPUT = "keypoints"
LIFT_ROT6D, LIFT_ANGLES, LIFT_BETA = "rot6d", "angles", "beta"
WRIST, INDEX_MCP, MIDDLE_MCP, LITTLE_MCP = 0, 5, 9, 17
N_FEATURES = 63 + 63 + 3


def palm_frame(keypoints: np.ndarray) -> np.ndarray:
    """Rotation ``[..., 3, 3]`` whose columns are the palm frame's axes in the keypoints' frame."""
    k = np.asarray(keypoints, dtype=np.float64)
    y = k[..., MIDDLE_MCP, :] - k[..., WRIST, :]
    y = y / np.maximum(np.linalg.norm(y, axis=-1, keepdims=True), 1e-9)
    a = k[..., INDEX_MCP, :] - k[..., LITTLE_MCP, :]
    x = a - np.sum(a * y, axis=-1, keepdims=True) * y
    x = x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-9)
    z = np.cross(x, y)
    return np.stack([x, y, z], axis=-1)


def canonicalize(keypoints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Keypoints ``[..., 21, 3]`` -> (canonical keypoints ``[..., 21, 3]``, palm frame ``[..., 3, 3]``)."""
    k = np.asarray(keypoints, dtype=np.float64)
    if k.shape[-2:] != (21, 3) or not np.all(np.isfinite(k)):
        raise InvalidInputError(f"keypoints must be finite [..., 21, 3], got {list(k.shape)}")
    frame = palm_frame(k)
    local = np.einsum("...ji,...kj->...ki", frame, k - k[..., WRIST : WRIST + 1, :])
    return local, frame


def fuse_rays(world_mm: np.ndarray, keypoints_px: np.ndarray, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Ray-fused keypoints (see the module docstring) of ``[N, 21, 3]`` metric keypoints and ``[N, 21, 2]`` pixels.

    Returns (fused keypoints ``[N, 21, 3]`` centred on their mean, unit viewing directions ``[N, 3]`` from the
    camera to that mean), both in camera axes.
    """
    world = np.asarray(world_mm, dtype=np.float64)
    px = np.asarray(keypoints_px, dtype=np.float64)
    if world.ndim != 3 or world.shape[1:] != (21, 3) or px.shape != (*world.shape[:2], 2):
        shapes = f"{list(world.shape)} and {list(px.shape)}"
        raise InvalidInputError(f"expected [N, 21, 3] metric and [N, 21, 2] pixel keypoints, got {shapes}")
    if not (np.all(np.isfinite(world)) and np.all(np.isfinite(px))):
        raise InvalidInputError("keypoints must be finite")
    world = world - world.mean(axis=1, keepdims=True)
    z = world[..., 2] + solve_translation(world, px, camera)[:, None, 2]
    fused = np.stack([(px[..., 0] - camera.cx) / camera.fx * z, (px[..., 1] - camera.cy) / camera.fy * z, z], -1)
    centre = fused.mean(axis=1)
    return fused - centre[:, None], centre / np.linalg.norm(centre, axis=1, keepdims=True)


def lift_features(world_mm: np.ndarray, keypoints_px: np.ndarray, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """The regressor's input ``[N, 129]`` (float32) and the palm frames ``[N, 3, 3]`` it is expressed in."""
    world = np.asarray(world_mm, dtype=np.float64)
    fused, view = fuse_rays(world, keypoints_px, camera)
    local_fused, frame = canonicalize(fused)
    local_world = np.einsum("nji,nkj->nki", frame, world - world[:, WRIST : WRIST + 1, :])
    local_view = np.einsum("nji,nj->ni", frame, view)
    n = len(world)
    features = np.concatenate([local_world.reshape(n, 63), local_fused.reshape(n, 63), local_view], axis=1)
    return features.astype(np.float32), frame


@dataclass(frozen=True)
class LiftResult:
    """Initial PIANO parameters for each hand (right-hand layer, camera-aligned axes)."""

    theta: np.ndarray  # [N, 20, 3]
    beta: np.ndarray  # [N, n_shape]
    angles: np.ndarray  # [N, 19, 3]


def lift(
    world_mm: np.ndarray, keypoints_px: np.ndarray, camera: Camera, regressor: Infer, frames: np.ndarray
) -> LiftResult:
    """Regress theta and beta of right hands from metric keypoints ``[N, 21, 3]`` (mm, camera axes) and their
    2D keypoints ``[N, 21, 2]`` (px) in ``camera``.

    ``frames`` are the anatomical bone frames (:func:`piano.anatomy.bone_frames`) the regressor's angles
    refer to.
    """
    features, frame = lift_features(world_mm, keypoints_px, camera)
    n = features.shape[0]
    out = regressor({LIFT_INPUT: features})
    r_local = rot6d_to_matrix(np.asarray(out[LIFT_ROT6D], dtype=np.float64).reshape(n, 6))
    angles = np.asarray(out[LIFT_ANGLES], dtype=np.float64).reshape(n, 19, 3)
    beta = np.asarray(out[LIFT_BETA], dtype=np.float64).reshape(n, -1)
    glob = matrix_to_axis_angle(frame @ r_local)
    theta = angles_to_theta(frames, angles, glob)
    return LiftResult(theta=theta, beta=beta, angles=angles)
