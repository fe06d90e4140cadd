"""The MRI pipeline as plain functions: a :class:`~piano.io.volume.Volume` in, :class:`~piano.result.HandResult` out.

Steps (each a public function so the service, the CLI, training and evaluation share them):

1. :func:`find_hand` — coarse (~3 mm) box-filtered copy, Otsu threshold, largest connected component: the
   centre of its bounding box in world mm, robust to background noise. A volume without a compact foreground raises
   :class:`~piano.errors.NoHandFoundError`.
2. :func:`crop_affine` + :func:`resample` + :func:`normalise` — the *encoder grid*: ``GRID^3`` voxels of
   ``SPACING_MM`` on world (RAS) axes, centred on the hand, box-filtered before trilinear sampling (no
   aliasing from 0.3 mm in-plane data), intensities scaled by robust percentiles. Left hands are mirrored
   (``x -> -x`` about the grid centre) so the encoder only ever sees right hands.
3. The encoder, through a :class:`~piano.runtime.Infer` callable (the service may batch it): both the crop and
   its mirror image go in as one batch of two, each turned into its tissue's principal-axes frame
   (:func:`canonical_crop`), where hands lie alike whatever their orientation in the scanner; the
   encoder's "right hand" logit decides the side when ``side="auto"``; its "hand present" logit is the
   confidence.
4. :func:`decode` — 6D rotations to axis-angle, de-normalised beta and translation, mapped from the crop frame
   back to the input's world (for left hands the layer frame is the world with x negated:
   ``HandResult.mirror = diag(-1, 1, 1, 1)``).
5. With a bone net, :func:`bone_map` and :class:`piano.mri.bones.BoneFit` — the image resampled to a 2 mm grid
   around the estimate, the bone net's bone mask, PIANO fitted onto its boundaries (fingers searched). With
   ``side="auto"``, a poor fit (:data:`SIDE_CHECK_SURFACE_MM`) or an unlikely pose (:data:`SIDE_CHECK_POSE_NLL`)
   is tried again as the other side's hand (from the encoder's other view), which wins if its fit is better
   (bone surface and pose together), trusted or not: ``extras["side_source"]`` says ``"bone_fit"`` then
   (``extras["side_checked"]``: whether the other side was fitted). The side is decided on fits without the
   pose prior, whose implausible bending gives a wrong side away; the winner's trusted fit is then fitted once
   more with the prior (:attr:`MriTrust.polish_pose_weight`), which pulls fingers stuck between local minima
   towards the way hands bend.
6. With a fine bone net, :mod:`piano.mri.labels` and :mod:`piano.mri.finefit` — the scan resampled to 1 mm over
   each part of the fitted hand, PIANO refitted to the fine net's bone voxels, and those voxels in the input's own
   grid named by the nearest refitted bone (``artifacts["labels"]``).
7. :func:`label_volume` — those labels, or the posed bones rasterised in the input's own grid
   (:func:`piano.io.labels.rasterize_bones`).

Crop frame: origin at the grid centre, world axes (mirrored in x for mirrored crops), millimetres. The encoder
predicts the root position divided by :data:`TRANS_SCALE_MM` and beta divided by :data:`BETA_SCALE`.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy import ndimage

from piano.errors import InvalidInputError, ModelRuntimeError, NoHandFoundError
from piano.fitting import FitResult, Fitter
from piano.io.labels import rasterize_bones
from piano.io.volume import Volume
from piano.lbs import NumpyPiano, PianoOutput
from piano.model import FINGER_NAMES, N_BONES, N_JOINTS, PianoModel
from piano.mri import fingerpose
from piano.mri.bones import (
    MARGIN_MM,
    N_PARTS,
    BoneFit,
    BoneFitResult,
    BoneMap,
    binned_sigma,
    joint_surface_mm,
    layer_sign,
    map_grid,
    prior_channels,
    world_result,
)  # fmt: skip
from piano.mri.bones import SPACING_MM as BONE_SPACING_MM
from piano.mri.finefit import FineFit
from piano.mri.geometry import principal_axes_of
from piano.mri.labels import SPACING_MM as FINE_SPACING_MM
from piano.mri.labels import Grid, evidence_labels, fine_bone_map, fine_grids
from piano.parallel import thread_map
from piano.result import Artifacts, Diagnostics, HandResult, result_to_json
from piano.rotations import axis_angle_to_matrix, kabsch, matrix_to_axis_angle, rot6d_to_matrix
from piano.runtime import Infer, OnnxModel, check_manifest

GRID = 64
SPACING_MM = 3.0
TRANS_SCALE_MM = 100.0
BETA_SCALE = 300.0
MIRROR = np.diag([-1.0, 1.0, 1.0, 1.0])

# A hand's soft tissue is a few hundred cm^3; anything far outside is not a hand (or not a whole one).
_MIN_FOREGROUND_ML = 40.0
_MAX_FOREGROUND_ML = 6000.0
_MIN_CONFIDENCE = 0.5
# Hand plausibility from how well a PIANO right hand fits the encoder's regressed skeleton (fit_rms, mm):
# 1 up to the first value, falling linearly to 0 at the second. Calibrated on validation hands only by
# `python -m model_export.mri.evaluate --calibrate` (95th and 99.5th percentile of their fit_rms; written to
# models/mri/manifest.json "no_hand_calibration"). On its own this does not reject small brain images (the
# encoder regresses skeletons for them that fit as well as a hard hand's, 6.2 to 7.9 mm): the encoder's "hand
# present" logit does, refitted on head phantoms (model_export.mri.presence).
FIT_RMS_PLAUSIBLE_MM = (6.0, 9.93)


@dataclass(frozen=True)
class HandLocation:
    """Where :func:`find_hand` found the hand: centroid (world mm) and foreground volume (ml)."""

    center: np.ndarray
    volume_ml: float
    extent_mm: np.ndarray  # bounding box of the component along world axes


def box_downsample(data: np.ndarray, factors: tuple[int, int, int]) -> np.ndarray:
    """Average non-overlapping ``factors`` blocks (float32); trailing voxels that do not fill a block are dropped."""
    f = tuple(max(1, int(x)) for x in factors)
    data = np.asarray(data)
    if f == (1, 1, 1):
        return data.astype(np.float32, copy=False)
    shape = [s // k for s, k in zip(data.shape, f, strict=True)]
    if min(shape) < 1:
        raise InvalidInputError(f"volume {list(data.shape)} too small to downsample by {list(f)}", code="too_small")
    blocks = data[: shape[0] * f[0], : shape[1] * f[1], : shape[2] * f[2]]
    blocks = blocks.reshape(shape[0], f[0], shape[1], f[1], shape[2], f[2])
    # One axis at a time, innermost first (each sum shrinks what the next reads): half the time of one
    # mean over three strided axes, and no float32 copy of the whole scan.
    total = blocks.sum(axis=5, dtype=np.float32).sum(axis=3).sum(axis=1)
    return total / np.float32(f[0] * f[1] * f[2])


def _downsampled(volume: Volume, target_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Box-filtered copy with voxels of at most ``target_mm`` per axis and its affine (voxel -> world)."""
    factors = tuple(max(1, int(np.floor(target_mm / s + 1e-6))) for s in volume.spacing)
    data = box_downsample(volume.data, factors)  # type: ignore[arg-type]
    scale = np.diag([*factors, 1.0])
    shift = np.eye(4)
    shift[:3, 3] = [(f - 1) / 2.0 for f in factors]  # block centre in fine voxel indices
    return data, volume.affine @ shift @ scale


def encoder_resolution(volume: Volume) -> Volume:
    """``volume`` box-filtered to voxels of at most :data:`SPACING_MM`: what :func:`find_hand` and
    :func:`encoder_input` would compute from it themselves (they leave such a volume as it is)."""
    return Volume(*_downsampled(volume, SPACING_MM))


def otsu_threshold(values: np.ndarray, bins: int = 256) -> float:
    """Otsu's threshold of a 1D sample (maximum between-class variance)."""
    lo, hi = float(values.min()), float(values.max())
    if hi <= lo:
        return hi
    hist, edges = np.histogram(values, bins=bins, range=(lo, hi))
    centres = (edges[:-1] + edges[1:]) / 2
    w0 = np.cumsum(hist)
    w1 = w0[-1] - w0
    m0 = np.cumsum(hist * centres)
    mean0 = m0 / np.maximum(w0, 1)
    mean1 = (m0[-1] - m0) / np.maximum(w1, 1)
    between = w0 * w1 * (mean0 - mean1) ** 2
    return float(centres[int(np.argmax(between))])


def find_hand(volume: Volume) -> HandLocation:
    """Locate the hand: centroid of the largest bright connected component of a ~3 mm copy.

    Raises:
        NoHandFoundError: empty/constant volume, or no component of hand-like size.
    """
    data, affine = _downsampled(volume, SPACING_MM)
    if not np.all(np.isfinite(data)):
        data = np.nan_to_num(data)
    # Light smoothing so Rician background noise does not form a connected foam.
    smooth = ndimage.uniform_filter(data, 3) if min(data.shape) >= 3 else data
    hi = float(np.percentile(smooth, 99.5))
    lo = float(np.percentile(smooth, 0.5))
    if hi - lo <= 1e-6 * max(1.0, abs(hi)):
        raise NoHandFoundError("the volume is constant: no hand found", confidence=0.0)
    thr = otsu_threshold(np.clip(smooth, lo, hi).ravel())
    mask = smooth > thr
    labels, n = ndimage.label(mask)
    voxel_ml = abs(np.linalg.det(affine[:3, :3])) / 1000.0
    if n == 0:
        raise NoHandFoundError("no foreground in the volume: no hand found", confidence=0.0)
    sizes = np.bincount(labels.ravel())[1:]
    best = int(np.argmax(sizes)) + 1
    volume_ml = float(sizes[best - 1] * voxel_ml)
    if not _MIN_FOREGROUND_ML <= volume_ml <= _MAX_FOREGROUND_ML:
        raise NoHandFoundError(
            f"the largest foreground component is {volume_ml:.0f} ml, not hand-sized "
            f"({_MIN_FOREGROUND_ML:.0f}-{_MAX_FOREGROUND_ML:.0f} ml): no hand found",
            confidence=0.0,
        )
    ijk = np.argwhere(labels == best).astype(np.float64)
    world = ijk @ affine[:3, :3].T + affine[:3, 3]
    lo, hi = world.min(axis=0), world.max(axis=0)
    # The box centre, not the centroid: the encoder was trained on crops centred on the hand's box
    # (the palm's bulk would pull a centroid away from the fingers).
    return HandLocation(center=(lo + hi) / 2.0, volume_ml=volume_ml, extent_mm=hi - lo)


def crop_affine(center: np.ndarray, grid: int = GRID, spacing: float = SPACING_MM) -> np.ndarray:
    """Voxel -> world affine of the encoder grid: world-aligned axes, ``grid^3`` voxels centred on ``center``."""
    affine = np.diag([spacing, spacing, spacing, 1.0])
    affine[:3, 3] = np.asarray(center, dtype=np.float64) - spacing * (grid - 1) / 2.0
    return affine


def resample(
    volume: Volume, affine: np.ndarray, shape: tuple[int, int, int], background: float | None = None
) -> np.ndarray:
    """Sample ``volume`` on the grid ``(shape, affine)``: box pre-filter to the target spacing, then trilinear.

    Outside the input the value is ``background``, by default the input's 1st percentile, not zero, so that
    cropping at the FOV edge does not paint an artificial dark frame for int16 data with an offset.
    """
    target = float(np.min(np.linalg.norm(np.asarray(affine)[:3, :3], axis=0)))
    data, src_affine = _downsampled(volume, target)
    if np.issubdtype(np.asarray(volume.data).dtype, np.floating) and not np.all(np.isfinite(data)):  # ints are finite
        data = np.nan_to_num(data, nan=0.0, posinf=0.0, neginf=0.0)
    # Output voxel -> source (downsampled) voxel.
    m = np.linalg.inv(src_affine) @ np.asarray(affine, dtype=np.float64)
    if background is None:
        background = float(np.percentile(data[:: max(1, data.shape[0] // 32)], 1))
    return ndimage.affine_transform(
        data,
        m[:3, :3],
        offset=m[:3, 3],
        output_shape=shape,
        order=1,
        mode="constant",
        cval=background,
        prefilter=False,
        output=np.float32,
    )


def normalise(crop: np.ndarray) -> np.ndarray:
    """Scale intensities so the 1st percentile maps to 0 and the 99.5th to 1 (float32)."""
    lo, hi = np.percentile(crop, [1.0, 99.5])
    return ((crop - lo) / max(float(hi - lo), 1e-6)).astype(np.float32)


def encoder_input(volume: Volume, center: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The normalised ``[GRID]^3`` crop around the hand (found unless ``center`` is given) and its affine."""
    if center is None:
        center = find_hand(volume).center
    affine = crop_affine(center)
    crop = normalise(resample(volume, affine, (GRID, GRID, GRID)))
    return crop, affine


VIEW = "principal_axes"
"""How the encoder sees a crop (:func:`canonical_crop`); its manifest must say the same."""


def principal_axes(crop: np.ndarray) -> np.ndarray:
    """``Q [3,3]``, a proper rotation whose rows are the principal axes of the tissue in a normalised crop.

    The tissue is the crop's Otsu foreground (skin, fat, muscle and bone alike); its axes by decreasing
    spread are, for most poses, along the fingers (or the forearm), across the palm and the palm normal. Each
    eigenvector's sign is an arbitrary choice of the solver, so the first and third are turned toward the
    side with the longer tail (third moment): toward the fingertips or the forearm stump, and toward the
    palmar side, whose soft tissue is thicker. The second is their cross product (``det Q = +1``, so a left
    hand never turns into a right one).

    Why: the encoder regresses far better in a frame where hands lie alike than from any of the scanner's
    orientations (see :func:`canonical_crop`).
    """
    g = crop.shape[0]
    ax = (np.arange(g) - (g - 1) / 2.0) * SPACING_MM
    idx = np.argwhere(crop > otsu_threshold(crop.ravel()))
    if len(idx) < 10:
        return np.eye(3)
    return principal_axes_of(ax[idx])


def rotate_crop_by(crop: np.ndarray, q: np.ndarray) -> np.ndarray:
    """The crop resampled (trilinear) so that crop-frame coordinates become ``q @ old``; outside is 0."""
    c = (np.asarray(crop.shape, dtype=np.float64) - 1.0) / 2.0
    m = np.asarray(q, dtype=np.float64).T  # output voxel -> input voxel (the grid spacing is isotropic)
    return ndimage.affine_transform(crop, m, offset=c - m @ c, order=1, mode="constant", cval=0.0).astype(np.float32)


def canonical_crop(crop: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The crop turned into its principal-axes frame (:func:`principal_axes`): ``(crop', Q)``, new
    crop-frame coordinates ``Q @ old``."""
    q = principal_axes(crop)
    return rotate_crop_by(crop, q), q


def mirror_view(view: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``canonical_crop(mirror_crop(crop))`` from ``(view, Q) = canonical_crop(crop)``, without resampling:
    mirroring keeps the first and third principal axes and their third-moment signs and negates the second,
    so the view is flipped along its second axis and ``Q' = diag(1, -1, 1) Q diag(-1, 1, 1)``. (Works for
    any array on the view's grid, e.g. labels.)"""
    return np.ascontiguousarray(view[:, ::-1]), np.diag([1.0, -1.0, 1.0]) @ q @ np.diag([-1.0, 1.0, 1.0])


def side_views(crop: np.ndarray, mirrored: tuple[bool, ...]) -> list[tuple[np.ndarray, np.ndarray]]:
    """``(view, Q)`` of the crop (``False``) and/or of its mirror image (``True``): one resampling for both."""
    view, q = canonical_crop(crop)
    return [mirror_view(view, q) if m else (view, q) for m in mirrored]


def _turn_global(theta: np.ndarray, r: np.ndarray) -> np.ndarray:
    """``theta`` with its global rotation turned by ``r`` (bone rotations are relative to their parents)."""
    out = np.array(theta, dtype=np.float64)
    out[0] = matrix_to_axis_angle(r @ axis_angle_to_matrix(out[0]))
    return out


def mirror_crop(crop: np.ndarray) -> np.ndarray:
    """The crop mirrored in x about its centre (a left hand becomes a right hand)."""
    return np.ascontiguousarray(crop[::-1])


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-np.asarray(x, dtype=np.float64)))


@dataclass(frozen=True)
class CropPrediction:
    """Decoded encoder output for one crop, in the crop frame (mm, origin at the grid centre)."""

    theta: np.ndarray  # [20, 3]
    beta: np.ndarray  # [10]
    trans: np.ndarray  # [3] mm
    p_hand: float
    p_right: float
    joints: np.ndarray | None = None  # [25, 3] mm, regressed directly (encoders with a "joints" output)
    fit_rms: float | None = None  # mm, joint residual of fit_to_joints (None before fitting)


def decode_outputs(outputs: dict[str, np.ndarray], index: int) -> CropPrediction:
    """Encoder outputs (batched) -> parameters of item ``index`` in the crop frame."""
    rot = rot6d_to_matrix(np.asarray(outputs["rot6d"][index], dtype=np.float64).reshape(N_BONES, 6))
    logits = np.asarray(outputs["logits"][index], dtype=np.float64).reshape(2)
    return CropPrediction(
        theta=matrix_to_axis_angle(rot),
        beta=np.asarray(outputs["beta"][index], dtype=np.float64) * BETA_SCALE,
        trans=np.asarray(outputs["trans"][index], dtype=np.float64) * TRANS_SCALE_MM,
        p_hand=float(_sigmoid(logits[0])),
        p_right=float(_sigmoid(logits[1])),
        joints=np.asarray(outputs["joints"][index], dtype=np.float64) * TRANS_SCALE_MM if "joints" in outputs else None,
    )


# Joints that move almost rigidly with the carpal bone: carpal, the metacarpal bases, the finger MCP joints.
PALM_JOINTS = np.array([0, 1, 5, 10, 15, 20, 6, 11, 16, 21])


def fit_to_joints(pred: CropPrediction, fitter: Fitter, max_iter: int = 25) -> CropPrediction:
    """Replace the encoder's parameters by PIANO fitted to its directly regressed joints (crop frame).

    Two starts are tried on the joints alone and the better one is fitted: the parameter heads as they are,
    and the same finger angles with the global rotation and root from a Kabsch fit of the palm joints.
    The fit (:class:`piano.fitting.Fitter`) keeps the joint limits and the shape prior.
    """
    if pred.joints is None:
        return pred
    target = pred.joints
    layer = fitter.layer
    local = pred.theta.copy()
    local[0] = 0.0
    rest = layer(local[None], pred.beta[None]).joints[0]
    r, t = kabsch(rest[PALM_JOINTS] - rest[0], target[PALM_JOINTS])
    kabsch_theta = local.copy()
    kabsch_theta[0] = matrix_to_axis_angle(r)
    starts = [(pred.theta, pred.trans), (kabsch_theta, t)]
    errors = [
        float(np.linalg.norm(layer(th[None], pred.beta[None], tr[None]).joints[0] - target, axis=1).mean())
        for th, tr in starts
    ]
    theta0, trans0 = starts[int(np.argmin(errors))]
    fit = fitter.fit_joints(target, theta=theta0, beta=pred.beta, trans=trans0, max_iter=max_iter)
    rms = float(np.linalg.norm(fit.joints - target, axis=1).mean())
    return CropPrediction(fit.theta, fit.beta, fit.trans, pred.p_hand, pred.p_right, target, rms)


def hand_confidence(pred: CropPrediction, trust: MriTrust | None = None) -> float:
    """Encoder's "hand present" probability times its skeleton's plausibility
    (:attr:`MriTrust.fit_rms_plausible_mm`)."""
    if pred.fit_rms is None:
        return pred.p_hand
    lo, hi = (trust or MriTrust()).fit_rms_plausible_mm
    plausible = float(np.clip((hi - pred.fit_rms) / (hi - lo), 0.0, 1.0))
    return pred.p_hand * plausible


def crop_centre(affine: np.ndarray) -> np.ndarray:
    """World position (mm) of the centre of an encoder-grid crop with voxel -> world ``affine``: the crop
    frame's origin."""
    return (np.asarray(affine, dtype=np.float64) @ np.array([(GRID - 1) / 2.0] * 3 + [1.0]))[:3]


def crop_to_layer_frame(pred: CropPrediction, affine: np.ndarray, mirrored: bool) -> tuple[np.ndarray, np.ndarray]:
    """(theta, translation) in the layer frame of the result: the world, or the world with x negated if mirrored.

    The crop's axes are world-aligned, so the rotation is unchanged and only the origin moves: the crop
    centre is ``c`` in the world, ``Mx c`` in the mirrored world (crop mirroring is about ``c``).
    """
    c = crop_centre(affine) * layer_sign(mirrored)
    return pred.theta.copy(), pred.trans + c


def predict(
    volume: Volume,
    encoder: Infer,
    model: PianoModel,
    *,
    side: str = "auto",
    layer: NumpyPiano | None = None,
    recenter: bool = True,
    fitter: Fitter | None = None,
    refine: bool = True,
    bonenet: Infer | None = None,
    bone_fit: BoneFit | None = None,
    trust: MriTrust | None = None,
    fine_bonenet: Infer | None = None,
    finger_pose: Infer | None = None,
) -> list[HandResult]:
    """Run the MRI pipeline on one volume: at most one hand (the largest foreground component).

    Args:
        volume: any grid (oblique, anisotropic), world RAS mm.
        encoder: the MRI encoder (``{"volume": [B,1,G,G,G]} -> rot6d, beta, trans, logits``).
        model: the PIANO model (for the layer).
        side: ``"auto"`` (the encoder decides; with a ``bonenet``, a fit farther than
            :data:`SIDE_CHECK_SURFACE_MM` from the bone mask or with a pose less likely than
            :data:`SIDE_CHECK_POSE_NLL` is checked against the other side's), ``"left"`` or ``"right"`` (kept as
            given).
        layer: a prebuilt :class:`NumpyPiano` (saves ~10 ms per call).
        recenter: crop a second time around the first estimate's hand centre and predict again
            (the encoder was trained on crops centred on the tissue centroid ± jitter; the second crop puts
            the bones where the encoder is most accurate).
        fitter: a prebuilt :class:`piano.fitting.Fitter` for ``refine``.
        refine: fit PIANO to the encoder's directly regressed joints (:func:`fit_to_joints`), for encoders
            that have them.
        bonenet: the bone net (``{"volume": [1,1,X,Y,Z]} -> logits``, see :func:`bone_map`). With it, the
            estimate is finally fitted to the image's bones on a 2 mm grid (:mod:`piano.mri.bones`).
        bone_fit: a prebuilt :class:`piano.mri.bones.BoneFit` for ``bonenet``.
        trust: the calibrated limits (:class:`MriTrust`; default: the committed models').
        fine_bonenet: the fine bone net (:func:`load_fine_bonenet`). With it and a trusted bone fit, the bones are
            refitted to its 1 mm maps (:mod:`piano.mri.finefit`) and the label volume is the image's bone evidence
            labelled by the refitted bones (:mod:`piano.mri.labels`), kept in ``artifacts["labels"]`` for
            :func:`label_volume`.
        finger_pose: the finger pose net (:func:`load_finger_pose`). With it and a ``bonenet``, the bone fit starts
            from the fingers the net reads on the bone map (:func:`finger_pose_start`), not the encoder's.

    Returns:
        One :class:`HandResult` in ``frame="world_ras_mm"``; its ``extras`` say how it was made:
        ``refinement`` (``"bones"`` or ``"joints"``), ``side_source`` (``"encoder"``, ``"bone_fit"`` or
        ``"request"``), ``side_checked`` (the other side was bone-fitted too) and, with a bone net,
        ``bone_surface_mm``, ``bone_coverage`` and ``bone_pose_nll`` of the kept side's fit (after the polish with
        the pose prior, :data:`POLISH_POSE_WEIGHT`), its ``finger_surface_mm`` and the ``fingers_uncertain``
        (see :func:`finger_quality`), ``bone_fit_restarted`` (the first fit was poor, above
        :attr:`MriTrust.restart_surface_mm`, and was fitted again from other starts); ``joint_sigma_mm [25, 3]``
        each joint's standard deviation per world axis (:data:`JOINT_SIGMA_MM`); ``labels_source``
        (``"evidence"`` or ``"piano_fit"``) and, from evidence, ``labels_fit_bones`` (the bones rasterised from the
        fit instead: too little evidence), ``fine_refit`` and ``fine_surface_mm`` (the refit to the fine maps was
        kept; the bones' mean distance from that evidence).

    Raises:
        NoHandFoundError: no hand-sized foreground, or the encoder's hand confidence is below 0.5.
        InvalidInputError: ``side`` not one of auto/left/right.
    """
    if side not in ("auto", "left", "right"):
        raise InvalidInputError(f"side must be auto, left or right, got {side!r}", code="bad_side")
    layer = layer or NumpyPiano(model, 10)
    if refine and fitter is None:
        fitter = Fitter(model, 10)
    coarse = encoder_resolution(volume)  # box-filtered once for hand finding and both encoder crops
    location = find_hand(coarse)
    crop, affine = encoder_input(coarse, location.center)
    mirrored, first, other = _run(encoder, crop, side, fitter if refine else None)
    trust = trust or MriTrust()
    confidence = hand_confidence(first, trust)
    if confidence < trust.min_confidence:
        raise NoHandFoundError(
            f"no hand found (confidence {confidence:.2f}: encoder {first.p_hand:.2f}, skeleton fit "
            f"{first.fit_rms if first.fit_rms is not None else float('nan'):.1f} mm)",
            confidence=confidence,
        )
    args = (coarse, affine, encoder, layer, fitter if refine else None, recenter)
    est = _estimate(first, mirrored, *args)
    side_source = "request" if side != "auto" else "encoder"
    kept_bones: BoneMap | None = None
    side_checked = False
    if bonenet is not None:
        bone_fit = bone_fit or BoneFit(model, fitter)
        bones = bone_map(bonenet, volume, est.world_vertices, model)
        est = _bone_refined(est, bones, bone_fit, layer, trust, finger_pose)
        kept = bones
        if other is not None and _side_in_doubt(est.surface_mm, est.pose_nll, trust):
            side_checked = True
            # A poor fit is often the other side's hand (a right hand turned over is a fair likeness of a left
            # one, but its bones fit badly or only bent as hands seldom bend): the other side's estimate, refined
            # the same way, wins if its fit is better, even where neither is trusted (the side is then still the
            # better fit's, and the result that side's estimate). Both cover the same tissue, so the bone map is
            # usually reused.
            alt = _estimate(other, not mirrored, *args)
            if not bones.covers(alt.world_vertices, MARGIN_MM / 2):
                bones = bone_map(bonenet, volume, alt.world_vertices, model)
            alt = _bone_refined(alt, bones, bone_fit, layer, trust, finger_pose)
            better = _side_score(alt, trust) < _side_score(est, trust)
            if better and hand_confidence(alt.pred, trust) >= trust.min_confidence:
                est, side_source, kept = alt, "bone_fit", bones
        if est.refinement == "bones" and trust.polish_pose_weight > 0:
            est = _polished(est, kept, bone_fit, layer, trust)
        kept_bones = kept
    artifacts = Artifacts(bone_map=kept_bones) if kept_bones is not None else Artifacts()
    labels: Diagnostics = {"labels_source": "piano_fit"}
    if fine_bonenet is not None and est.refinement == "bones":
        assert bone_fit is not None  # a trusted bone fit was made
        est, artifacts["labels"], labels = _evidence_refined(fine_bonenet, volume, est, bone_fit, layer)
    pred = est.pred
    return [
        HandResult(
            side="left" if est.mirrored else "right",
            confidence=hand_confidence(pred, trust),
            beta=est.beta,
            theta=est.theta,
            translation_mm=est.trans,
            joints=est.out.joints[0] * est.sign,
            vertices=est.world_vertices,
            frame="world_ras_mm",
            mirror=MIRROR.copy() if est.mirrored else np.eye(4),
            extras={
                "p_right": pred.p_right,
                "crop_affine": est.crop_affine,
                "foreground_ml": location.volume_ml,
                "refinement": est.refinement,
                "side_source": side_source,
                "side_checked": side_checked,
                "joint_sigma_mm": np.full((N_JOINTS, 3), trust.encoder_joint_sigma_mm),  # replaced by a bone fit's
                **est.bone_quality,
                **labels,
            },
            artifacts=artifacts,
        )
    ]


@dataclass(frozen=True)
class _Estimate:
    """One side's estimate in its layer frame (world, or world with x negated when ``mirrored``)."""

    mirrored: bool
    pred: CropPrediction  # the encoder's, in the frame of ``crop_affine``'s crop
    crop_affine: np.ndarray
    theta: np.ndarray
    beta: np.ndarray
    trans: np.ndarray
    out: PianoOutput  # the layer's output for (theta, beta, trans)
    refinement: str = "joints"
    bone_quality: Diagnostics = dataclasses.field(default_factory=lambda: Diagnostics())

    @property
    def surface_mm(self) -> float:
        return float(self.bone_quality.get("bone_surface_mm", np.inf))

    @property
    def pose_nll(self) -> float:
        return float(self.bone_quality.get("bone_pose_nll", 0.0))

    @property
    def sign(self) -> np.ndarray:
        """Layer frame -> world, per axis."""
        return layer_sign(self.mirrored)

    @property
    def world_vertices(self) -> np.ndarray:
        """The layer's vertices ``[V, 3]`` in world mm."""
        return self.out.vertices[0] * self.sign


def _estimate(pred: CropPrediction, mirrored: bool, coarse: Volume, affine: np.ndarray, encoder: Infer,
              layer: NumpyPiano, fitter: Fitter | None, recenter: bool) -> _Estimate:  # fmt: skip
    """The encoder's estimate for one side from its first-pass prediction ``pred`` (crop ``affine``):
    re-cropped around the estimated bones and predicted again (``recenter``), fitted to its joints (``fitter``)."""
    if recenter:
        theta, trans = crop_to_layer_frame(pred, affine, mirrored)
        out = layer(theta[None], pred.beta[None], trans[None])
        verts = out.vertices[0] * layer_sign(mirrored)
        # The bounding box centre of the estimated bones: how the training crops were centred.
        crop, affine = encoder_input(coarse, (verts.min(axis=0) + verts.max(axis=0)) / 2.0)
        p_hand = pred.p_hand  # the first pass saw both views (see _run)
        (pred,) = encode(encoder, side_views(crop, (mirrored,)))
        pred = dataclasses.replace(pred, p_hand=max(pred.p_hand, p_hand))
    if fitter is not None and pred.joints is not None:
        pred = fit_to_joints(pred, fitter)
    theta, trans = crop_to_layer_frame(pred, affine, mirrored)
    out = layer(theta[None], pred.beta[None], trans[None])
    return _Estimate(mirrored, pred, affine, theta, pred.beta, trans, out)


def _side_in_doubt(surface_mm: float, pose_nll: float, trust: MriTrust) -> bool:
    """Whether a bone fit this far from the mask (``bone_surface_mm``) and with this pose (``bone_pose_nll``) is
    poor or implausible enough to be checked against the other side's."""
    return surface_mm > trust.side_check_surface_mm or pose_nll > trust.side_check_pose_nll


def _side_score(est: _Estimate, trust: MriTrust) -> float:
    """How well ``est``'s bone fit explains the bones, lower is better: its bone surface (mm) plus its pose's
    implausibility (:attr:`MriTrust.side_pose_mm_per_nll` mm per unit of ``pose_nll``)."""
    return est.surface_mm + trust.side_pose_mm_per_nll * est.pose_nll


def finger_pose_start(est: _Estimate, bones: BoneMap, finger_pose: Infer, fitter: Fitter) -> FitResult:
    """The bone fit's start for ``est``: its palm, with each finger's joints where the finger pose net reads
    them on ``bones`` (:mod:`piano.mri.fingerpose`), PIANO fitted to those joints (layer frame)."""
    joints = fingerpose.predict_joints(finger_pose, bones, est.out.joints[0], est.sign)
    return fitter.fit_joints(joints, theta=est.theta, beta=est.beta, trans=est.trans, max_iter=25)


def _bone_refined(est: _Estimate, bones: BoneMap, bone_fit: BoneFit, layer: NumpyPiano, trust: MriTrust,
                  finger_pose: Infer | None = None) -> _Estimate:  # fmt: skip
    """``est`` fitted to the bone net's mask ``bones`` (:mod:`piano.mri.bones`), from its fingers as the finger
    pose net reads them when there is one (:func:`finger_pose_start`); the fit replaces it only if trusted
    (:attr:`MriTrust.bone_surface_max_mm`), and its quality is recorded either way."""
    theta, beta, trans = est.theta, est.beta, est.trans
    if finger_pose is not None:
        start = finger_pose_start(est, bones, finger_pose, bone_fit.fitter)
        theta, beta, trans = start.theta, start.beta, start.trans
    fitted = bone_fit.fit(bones, theta, beta, trans, est.mirrored)
    restarted = fitted.surface_mm > trust.restart_surface_mm
    if restarted:  # a poor fit, most often fingers started bent the wrong way: fitted again from other starts
        fitted = bone_fit.fit_restarted(bones, fitted, est.theta, est.beta, est.trans, est.mirrored)
    return _with_bone_fit(est, fitted, restarted, bone_fit.model, layer, trust)


def _polished(est: _Estimate, bones: BoneMap, bone_fit: BoneFit, layer: NumpyPiano, trust: MriTrust) -> _Estimate:
    """``est``'s trusted bone fit fitted once more from where it ended, with the pose prior weighed
    (:attr:`MriTrust.polish_pose_weight`, no finger search); kept if still trusted, else ``est`` as it is."""
    polisher = bone_fit.with_pose_prior(trust.polish_pose_weight)
    fitted = polisher.fit(bones, est.theta, est.beta, est.trans, est.mirrored, search=False)
    if fitted.surface_mm > trust.bone_surface_max_mm:
        return est
    return _with_bone_fit(est, fitted, bool(est.bone_quality.get("bone_fit_restarted")), bone_fit.model, layer,
                          trust)  # fmt: skip


def _with_bone_fit(est: _Estimate, fitted: BoneFitResult, restarted: bool, model: PianoModel, layer: NumpyPiano,
                   trust: MriTrust) -> _Estimate:  # fmt: skip
    """``est`` with the bone fit's quality recorded, and its parameters replaced by the fit's if it is trusted."""
    trusted = fitted.surface_mm <= trust.bone_surface_max_mm
    quality: Diagnostics = {"bone_surface_mm": fitted.surface_mm, "bone_coverage": fitted.coverage,
                            "bone_pose_nll": fitted.pose_nll, "bone_fit_restarted": restarted,
                            **finger_quality(fitted, trusted, trust)}  # fmt: skip
    if not trusted:
        return dataclasses.replace(est, bone_quality=quality)
    quality["joint_sigma_mm"] = trust.joint_sigma(model, fitted)
    theta, beta, trans = fitted.fit.theta, fitted.fit.beta, fitted.fit.trans
    out = layer(theta[None], beta[None], trans[None])
    return dataclasses.replace(est, theta=theta, beta=beta, trans=trans, out=out, refinement="bones",
                               bone_quality=quality)  # fmt: skip


# A bone fit whose visible vertices lie farther than this (mean mm) from the bone net's boundaries is not
# trusted: the estimate before it is kept (a bone net that misreads a contrast marks soft tissue as bone, and
# no hand fits that). `python -m model_export.mri.evaluate --calibrate-bones 32` prints the limit with the
# lowest mean joint error on tuning scans (seeds 8000000-31 and shifted 8500000-15, never evaluated) and
# stores it in bonenet.json: for the committed bone net and finger pose net 2.13 mm (37 of 48 fits trusted; mean
# joint error 15.4 mm without the refinement, 11.8 mm trusting every fit, 11.6 mm at the limit).
BONE_SURFACE_MAX_MM = 2.13
# With restarts asked for (:meth:`MriTrust.with_restarts`, `piano mri --restart-fits`), a
# bone fit whose visible vertices lie farther than this (mean mm) from the bone net's boundaries is fitted again
# from other starts (piano.mri.bones.BoneFit.fit_restarted: about four fits' time more). On 48 tuning scans
# (seeds 8000000-31 and shifted 8500000-15, the side given) the mean joint error was 9.93 mm without restarts,
# 9.09 at 1.8 mm (20 scans restarted), 9.13 at 1.9 (18), 9.52 at 2.0 (9), 8.92 restarting all; median 6.63 ->
# 5.12 mm at 1.9, the limit kept (as good as 1.8 with fewer restarts). Off by default: on the evaluation sets
# (64 scans each, docs/mri.md) it raised the mean Dice by 0.02-0.04 and left the mean joint error within noise
# (held-out 8.33 -> 8.18 mm, shifted 13.80 -> 12.82, independent 6.25 -> 6.65) while the p50 time per scan went
# from about 1 s to 1.35, 3.9 and 3.5 s.
RESTART_SURFACE_MM = 1.9
# A finger of a trusted bone fit whose visible bones lie farther than this (mean mm) from the bone net's
# boundaries is reported uncertain (``fingers_uncertain``). `python -m model_export.mri.evaluate
# --calibrate-bones 32` chooses it on tuning scans (the limit that best tells fingers more than 10 mm off from
# the others, Youden's J) and stores it in bonenet.json (the fits refitted to the fine net's evidence, as the
# pipeline returns them: 1.78 mm; 1.85 for the bone fit alone).
FINGER_SURFACE_TRUST_MM = 1.78
# Each joint's standard deviation per world axis (mm), ``extras["joint_sigma_mm"]``: for a trusted bone fit,
# binned by how far the joint's finger sits from the mask's boundaries (JOINT_SIGMA_EDGES_MM; the carpal
# joint by the whole hand's distance, a finger outside the field of view in the last bin); for the encoder's
# estimate, one value. `python -m model_export.mri.evaluate --calibrate-bones 32` chooses them on the tuning
# scans (the root mean square error per axis of the joints in each bin) and stores them in bonenet.json.
# For the committed bone net, finger pose net and fine bone net, the trusted fits refitted to the fine net's
# evidence (48 tuning scans, 37 fits trusted; 925 joints, about 230 per bin; the bone fit alone: 2.41, 7.0, 6.64,
# 13.63 mm):
JOINT_SIGMA_EDGES_MM = (1.4, 1.57, 1.78)
JOINT_SIGMA_MM = (1.97, 6.98, 6.51, 13.51)
ENCODER_JOINT_SIGMA_MM = 21.07


def finger_quality(fitted: BoneFitResult, trusted: bool, trust: MriTrust | None = None) -> Diagnostics:
    """``finger_surface_mm`` (finger name -> mean mm of its visible bones from the mask's boundaries, ``None``
    outside the field of view) and ``fingers_uncertain``: the fingers a reader should not rely on. Those
    outside the field of view, those above :attr:`MriTrust.finger_surface_trust_mm`, and all five when the fit as a
    whole is not ``trusted`` (the result is then the encoder's estimate)."""
    surface = {
        name: None if np.isnan(mm) else float(mm)
        for name, mm in zip(FINGER_NAMES, fitted.finger_surface_mm, strict=True)
    }
    limit = (trust or MriTrust()).finger_surface_trust_mm
    uncertain = [n for n, mm in surface.items() if not trusted or mm is None or mm > limit]
    return {"finger_surface_mm": surface, "fingers_uncertain": uncertain}


# With side="auto", a bone fit farther than this (mean mm) from the mask's boundaries is checked against the
# other side's (see predict). On 102 tuning scans (seeds 8000000-79 and shifted 8500000-39, both sides fitted
# on each) the encoder's side was wrong for 12; any value from 1.5 to 2.1 mm gives the same sides: 8 of those
# put right, 1 right side made wrong (mean joint error 11.99 -> 10.29 mm, median 7.19 -> 6.19 mm); at 2.0 mm
# 36 of the 102 scans get a second bone fit (~0.8 s). Checking only untrusted fits (above BONE_SURFACE_MAX_MM):
# 6 put right, 1 made wrong (10.86 mm). With the finger pose net's starts (48 tuning scans 8000000-31 and
# shifted 8500000-15, both sides fitted on each): the encoder's side wrong on 5, the better fit's side right on
# all 48, and any limit from 1.0 to 2.0 mm keeps that (12 second fits at 2.0, 37 at 1.5); the alternative used
# to win only where its fit was trusted, which kept 1 of the 5 wrong (mean joint error 9.72 -> 9.17 mm); on 120
# tuning scans (8000000-79, shifted 8500000-39) 115 -> 118 sides right. Between two untrusted fits the comparison
# is weak evidence (docs/mri.md, Accuracy: on the evaluation sets it put 3 sides right and 6 wrong).
# On 240 tuning scans (8000000-159, shifted 8500000-79) a limit of 1.7 mm put 3 more sides right (229 -> 232 of
# 239) but doubled the second fits (66 -> 124); on the evaluation sets it put none right and one wrong and
# raised the p50 time per scan by 20-60% (docs/mri.md, In detail, the side check): not adopted.
SIDE_CHECK_SURFACE_MM = 2.0
# A bone fit whose pose is this unlikely (piano.mri.bones.BoneFit.pose_nll) is checked against the other side's
# too, however close it sits to the mask, and of the two fits the one with the lower bone surface plus
# SIDE_POSE_MM_PER_NLL times its pose_nll wins (a hand of the wrong side lays its bones on the mask only with
# fingers bent as hands seldom bend). Chosen on 240 tuning scans (8000000-159, shifted 8500000-79, both sides
# fitted on each; median pose_nll 112 for the true side's fit, 185 for the other's): 230 -> 236 of 240 sides right,
# 67 -> 94 second fits; weights 0.015-0.03 mm and limits 100-140 give the same 236 (the four left: neither fit
# trusted, the true side's 11-75 mm off). The three wrong sides the surface limit never checked were fits 1.74,
# 1.95 and 1.97 mm from the mask with pose_nll 148-208.
SIDE_CHECK_POSE_NLL = 140.0
SIDE_POSE_MM_PER_NLL = 0.02
# The side decided, the winner's trusted bone fit is fitted once more from where it ended with the pose prior
# weighed this much (piano.fitting.Priors.pose_weight; 0: not at all), no finger search: a fit stuck between
# local minima has fingers bent as hands seldom bend, and the prior pulls them towards the way hands bend while
# the bones stay on the mask (a fit that leaves them is not kept). The side itself is decided on fits without the
# prior: pulled towards likely poses, a wrong side's fit no longer shows the bending that gives it away (the
# prior in every fit: 236 -> 228 of 240 tuning scans' sides right). Chosen on 240 tuning scans (8000000-159,
# shifted 8500000-79, no fine net): mean joint error 9.03 mm without it, 8.59 at weight 1 (36 scans better and 4
# worse by more than 1 mm, median 5.64 -> 5.13 mm), 8.61 at 0.5, 8.83 at 2, 8.56 when the winner is fitted again
# from its start with the prior instead (a whole second fit); sides 236 in each. It costs one bone fit without the
# finger search: 0.17 s a scan at the tuning scans' median, 0.4-0.5 s on the 384x384x128 scan of mri_bench.md.
POLISH_POSE_WEIGHT = 1.0


# A finger a person rejects ("not this one") loses the bone voxels this close (mm) to its bones as fitted.
REJECT_RADIUS_MM = 4.0


def refit(
    bones: BoneMap,
    result: HandResult,
    model: PianoModel,
    *,
    joints: dict[int, np.ndarray] | None = None,
    reject_fingers: tuple[str, ...] = (),
    bone_fit: BoneFit | None = None,
    trust: MriTrust | None = None,
) -> HandResult:
    """``result`` fitted again to the bone map it was refined on (``artifacts["bone_map"]`` of :func:`predict`,
    kept by the service) with a person's corrections: ``joints`` (joint index -> where it is, world RAS mm)
    held with :data:`piano.mri.bones.JOINT_TARGET_WEIGHT`, and for each of ``reject_fingers`` the bone voxels
    within :data:`REJECT_RADIUS_MM` of that finger's bones set aside, then the finger searched for again.
    Starts from the result's own parameters; the side stays. The fit weighs the pose prior as :func:`predict`'s
    polish does (:attr:`MriTrust.polish_pose_weight`), so the fingers nobody moved stay where it left them.

    Raises:
        InvalidInputError: ``bad_refit`` for an unknown finger.
    """
    unknown = [f for f in reject_fingers if f not in FINGER_NAMES]
    if unknown:
        raise InvalidInputError(f"unknown finger(s) {unknown}; fingers are {list(FINGER_NAMES)}", code="bad_refit")
    bone_fit = bone_fit or BoneFit(model, Fitter(model, 10))
    trust = trust or MriTrust()
    if trust.polish_pose_weight > 0:
        bone_fit = bone_fit.with_pose_prior(trust.polish_pose_weight)
    mirrored = result.side == "left"
    sign = layer_sign(mirrored)
    if reject_fingers:
        bones = _without_fingers(bones, model, np.asarray(result.vertices), reject_fingers)
    targets = {int(j): np.asarray(p, dtype=np.float64) * sign for j, p in (joints or {}).items()}
    fitted = bone_fit.fit(bones, np.asarray(result.theta), np.asarray(result.beta), np.asarray(result.translation_mm),
                          mirrored, joint_targets=targets, search=bool(reject_fingers))  # fmt: skip
    return world_result(
        fitted.fit,
        mirrored,
        result.confidence,
        {
            "refinement": "bones",
            "side_source": result.extras.get("side_source", "request"),
            "bone_surface_mm": fitted.surface_mm,
            "bone_coverage": fitted.coverage,
            **finger_quality(fitted, True, trust),
            "joint_sigma_mm": trust.joint_sigma(model, fitted),
            "labels_source": "piano_fit",
        },
        {"bone_map": bones},
    )


def _without_fingers(bones: BoneMap, model: PianoModel, vertices: np.ndarray, fingers: tuple[str, ...]) -> BoneMap:
    from scipy.spatial import cKDTree

    finger_of_vertex = np.array([model.finger_of_bone(b) for b in range(N_BONES)])[np.asarray(model.vertex_bone)]
    chosen = np.isin(finger_of_vertex, [FINGER_NAMES.index(f) + 1 for f in fingers])
    idx = np.argwhere(bones.prob > 0.5)
    world = idx * np.diag(bones.affine)[:3] + bones.affine[:3, 3]
    near = cKDTree(vertices[chosen]).query(world, distance_upper_bound=REJECT_RADIUS_MM)[0] <= REJECT_RADIUS_MM
    prob = bones.prob.copy()
    prob[tuple(idx[near].T)] = 0.0
    return dataclasses.replace(bones, prob=prob)


@dataclass(frozen=True)
class MriTrust:
    """The pipeline's calibrated limits, passed to :func:`predict` (a calibration run passes its own instead of
    changing any module value). The defaults are the committed models' values, the module constants above,
    chosen by ``python -m model_export.mri.evaluate --calibrate`` and ``--calibrate-bones`` and stored in the
    models' manifests."""

    fit_rms_plausible_mm: tuple[float, float] = FIT_RMS_PLAUSIBLE_MM
    min_confidence: float = _MIN_CONFIDENCE
    bone_surface_max_mm: float = BONE_SURFACE_MAX_MM
    finger_surface_trust_mm: float = FINGER_SURFACE_TRUST_MM
    side_check_surface_mm: float = SIDE_CHECK_SURFACE_MM
    side_check_pose_nll: float = SIDE_CHECK_POSE_NLL
    side_pose_mm_per_nll: float = SIDE_POSE_MM_PER_NLL
    polish_pose_weight: float = POLISH_POSE_WEIGHT
    restart_surface_mm: float = float("inf")  # no restarts; RESTART_SURFACE_MM restarts poor fits
    joint_sigma_edges_mm: tuple[float, ...] = JOINT_SIGMA_EDGES_MM
    joint_sigma_mm: tuple[float, ...] = JOINT_SIGMA_MM
    encoder_joint_sigma_mm: float = ENCODER_JOINT_SIGMA_MM

    def with_restarts(self) -> MriTrust:
        """These limits with poor bone fits fitted again from other starts (:data:`RESTART_SURFACE_MM`)."""
        return dataclasses.replace(self, restart_surface_mm=RESTART_SURFACE_MM)

    def joint_sigma(self, model: PianoModel, fitted: BoneFitResult) -> np.ndarray:
        """``[25, 3]`` the joints' standard deviations of a trusted bone fit (:func:`piano.mri.bones.binned_sigma`)."""
        return binned_sigma(joint_surface_mm(model, fitted), self.joint_sigma_edges_mm, self.joint_sigma_mm)

    @classmethod
    def from_manifests(cls, encoder: str | Path | None = None, bonenet: str | Path | None = None) -> MriTrust:
        """The limits the calibrations stored beside the models: ``no_hand_calibration`` of the encoder's
        manifest, ``surface_calibration`` of the bone net's (``<model>.json`` / ``manifest.json`` next to the
        ``.onnx`` files given, default the committed ones); the defaults where a manifest lacks a value."""
        encoder = Path(encoder) if encoder is not None else default_encoder_path()
        bonenet = Path(bonenet) if bonenet is not None else default_bonenet_path()
        found: dict = {}
        no_hand = _json_of(encoder.with_name("manifest.json")).get("no_hand_calibration", {})
        if "fit_rms_plausible_mm" in no_hand:
            found["fit_rms_plausible_mm"] = tuple(no_hand["fit_rms_plausible_mm"])
        surface = _json_of(bonenet.with_suffix(".json")).get("surface_calibration", {})
        for key in ("bone_surface_max_mm", "finger_surface_trust_mm", "joint_sigma_edges_mm", "joint_sigma_mm",
                    "encoder_joint_sigma_mm"):  # fmt: skip
            if key in surface:
                value = surface[key]
                found[key] = tuple(value) if isinstance(value, list) else float(value)
        return cls(**found)


def _json_of(path: Path) -> dict:
    return json.loads(path.read_text()) if path.is_file() else {}


def side_was_checked(result: HandResult) -> bool:
    """Whether :func:`predict` bone-fitted the other side too (``extras["side_checked"]``): the encoder's side
    had a fit farther than :attr:`MriTrust.side_check_surface_mm` from the mask or a pose less likely than
    :attr:`MriTrust.side_check_pose_nll`."""
    return bool(result.extras.get("side_checked", False))


def from_principal_frame(pred: CropPrediction, q: np.ndarray) -> CropPrediction:
    """A prediction made in a crop's principal-axes frame (coordinates ``Q u``) back in the crop frame: the
    global rotation and the root turn by ``Q^T``; bone rotations are relative to their parents and do not."""
    joints = None if pred.joints is None else pred.joints @ q  # rows: (Q^T j)^T
    return dataclasses.replace(pred, theta=_turn_global(pred.theta, q.T), trans=q.T @ pred.trans, joints=joints)


def encode(encoder: Infer, views: list[tuple[np.ndarray, np.ndarray]]) -> list[CropPrediction]:
    """The encoder on principal-axes views ``(view, Q)`` of crops (:func:`side_views`; one batch), the
    predictions back in each crop's own frame. The encoder was trained on such views: hands lie alike in
    them, whatever their orientation in the scanner."""
    batch = np.stack([v for v, _ in views])[:, None]
    outputs = encoder({"volume": np.ascontiguousarray(batch, dtype=np.float32)})
    return [from_principal_frame(decode_outputs(outputs, k), q) for k, (_, q) in enumerate(views)]


# Side evidence: the difference of the "right hand" logits of the crop and its mirror image, plus this weight
# times the difference of their skeleton fit residuals (mm): a left hand seen as it is gives joints no right
# hand fits as well as its mirror image's. The logit read-out is fitted to that difference
# (model_export.mri.presence). Checked on 120 tuning scans (seeds 8000000-79, which only the "hand present"
# refit also sees, and shifted 8500000-39; no evaluation scan) for the committed encoder: weight 0 picks
# the side for 86% / 90% (normal / shifted), 0.5 for 88% / 90%, 1 for 89% / 90%, 2 for 89% / 85%.
SIDE_RMS_WEIGHT = 1.0


def _logit(p: float) -> float:
    p = min(max(p, 1e-9), 1.0 - 1e-9)
    return float(np.log(p / (1.0 - p)))


def _run(
    encoder: Infer, crop: np.ndarray, side: str, fitter: Fitter | None = None
) -> tuple[bool, CropPrediction, CropPrediction | None]:
    """Run the encoder on the crop and/or its mirror; returns (mirrored, prediction) of the chosen side and,
    for ``side="auto"``, the other side's prediction (else ``None``).

    With a ``fitter`` (and an encoder that regresses joints) the predictions are fitted (:func:`fit_to_joints`),
    and for ``side="auto"`` the side logits and the fit residuals decide together (:data:`SIDE_RMS_WEIGHT`).
    """
    preds = encode(encoder, side_views(crop, {"right": (False,), "left": (True,), "auto": (False, True)}[side]))
    if fitter is not None and preds[0].joints is not None:
        preds = [fit_to_joints(p, fitter, max_iter=12) for p in preds]
    if side != "auto":
        return side == "left", preds[0], None
    plain, mirrored = preds
    evidence = _logit(mirrored.p_right) - _logit(plain.p_right)  # > 0: the mirror image is the right hand
    if plain.fit_rms is not None and mirrored.fit_rms is not None:
        evidence += SIDE_RMS_WEIGHT * (plain.fit_rms - mirrored.fit_rms)
    use_mirror = evidence > 0
    # Whether there is a hand does not depend on the side: either view may show it best.
    p_hand = max(plain.p_hand, mirrored.p_hand)
    chosen, other = (mirrored, plain) if use_mirror else (plain, mirrored)
    return use_mirror, dataclasses.replace(chosen, p_hand=p_hand), dataclasses.replace(other, p_hand=p_hand)


def label_volume(model: PianoModel, result: HandResult, shape: tuple[int, int, int], affine: np.ndarray) -> np.ndarray:
    """The result's bones as a ``uint8`` label volume (0 background, bone id + 1) on the grid ``(shape, affine)``:
    the labels from evidence :func:`predict` made on that grid (``artifacts["labels"]``), else the fitted bones
    rasterised."""
    made = result.artifacts.get("labels")
    if made is not None and made.shape == tuple(shape) and np.allclose(made.affine, affine, atol=1e-6):
        return np.asarray(made.data)
    return rasterize_bones(model, result.vertices, shape, affine)


def default_encoder_path() -> Path:
    """The committed encoder: ``models/mri/encoder.onnx`` in the repository (next to its ``manifest.json``)."""
    return Path(__file__).resolve().parents[2] / "models" / "mri" / "encoder.onnx"


def map_image(volume: Volume, shape: tuple[int, int, int], affine: np.ndarray) -> np.ndarray:
    """``volume`` resampled (:func:`resample`, :func:`normalise`) to a bone net's 2 mm world-aligned grid
    ``(shape, affine)``: float32 ``[X, Y, Z]``."""
    lo = affine[:3, 3]
    # Only the map's region is box-filtered (not the whole scan), padded with the whole scan's background.
    try:
        region = volume.crop_world(lo, lo + BONE_SPACING_MM * (np.array(shape) - 1), margin_mm=2 * BONE_SPACING_MM)
    except InvalidInputError:  # the map lies outside the scan: nothing to see, and nothing to crop
        region = volume
    return normalise(resample(region, affine, shape, background=_scan_background(volume)))


def _evidence_refined(fine_bonenet: Infer, volume: Volume, est: _Estimate, bone_fit: BoneFit, layer: NumpyPiano
                      ) -> tuple[_Estimate, Volume, Diagnostics]:  # fmt: skip
    """The fine bone net over each part of ``est``'s fitted hand (:mod:`piano.mri.labels`), PIANO refitted to
    its maps (:mod:`piano.mri.finefit`; kept where its bones sit closer to them), and the label volume on the
    scan's grid from that evidence named by the refitted bones, with what the result's ``extras`` say of it."""
    model = bone_fit.model
    parts = fine_grids(model, est.world_vertices)
    images = fine_images(volume, [(shape, grid) for _, shape, grid in parts])
    fine = [fine_bone_map(fine_bonenet, image, grid, bones)
            for (bones, _, grid), image in zip(parts, images, strict=True)]  # fmt: skip
    fovs = [BoneMap.fov_of(volume, m.prob.shape, m.affine) for m in fine]
    refit = FineFit(bone_fit).fit(fine, fovs, est.theta, est.beta, est.trans, est.mirrored)
    refitted = refit.surface_mm < refit.surface_before_mm
    if refitted:
        theta, beta, trans = refit.fit.theta, refit.fit.beta, refit.fit.trans
        out = layer(theta[None], beta[None], trans[None])
        est = dataclasses.replace(est, theta=theta, beta=beta, trans=trans, out=out)
    labels, fit_bones = evidence_labels(model, est.world_vertices, fine, volume.shape, volume.affine)
    quality: Diagnostics = {**est.bone_quality}
    quality["fine_refit"] = refitted
    quality["fine_surface_mm"] = refit.surface_mm if refitted else refit.surface_before_mm
    est = dataclasses.replace(est, bone_quality=quality)
    return est, Volume(labels, volume.affine), {"labels_source": "evidence", "labels_fit_bones": fit_bones}


def _scan_background(volume: Volume) -> float:
    """The whole scan's background level (its 1st percentile, on a strided sample): what the bone nets' grids
    are padded with beyond the scan."""
    step = tuple(max(1, n // 48) for n in volume.shape)
    return float(np.percentile(volume.data[:: step[0], :: step[1], :: step[2]], 1))


def fine_images(volume: Volume, grids: list[Grid]) -> list[np.ndarray]:
    """``volume`` resampled (:func:`resample`) to each of the fine bone net's grids
    (:func:`piano.mri.labels.fine_grids`), each from a crop of the scan around it, and normalised together (as
    :func:`normalise`, over all of them: one hand's worth of tissue, as the net's training patches show)."""
    corners = np.array(np.meshgrid([0, 1], [0, 1], [0, 1], indexing="ij")).reshape(3, -1)
    background = _scan_background(volume)
    margin = 2 * FINE_SPACING_MM * np.linalg.norm(np.linalg.inv(volume.affine)[:3, :3], axis=1)  # in voxels

    def image(grid: Grid) -> np.ndarray:
        shape, affine = grid
        world = affine[:3, :3] @ (corners * (np.array(shape)[:, None] - 1)) + affine[:3, 3:4]
        # The grid's own corners in the scan's index space (a world-aligned box around an oblique grid in an
        # oblique scan would crop several times the voxels); the fingers' boxes cover far less than the hand's.
        ijk = volume.world_to_voxel(world.T)
        try:
            region = volume.crop(np.floor(ijk.min(axis=0) - margin), np.ceil(ijk.max(axis=0) + margin) + 1)
        except InvalidInputError:  # the grid lies outside the scan
            region = volume
        return resample(region, affine, shape, background=background)

    images = thread_map(image, grids)
    lo, hi = np.percentile(np.concatenate([i.ravel() for i in images]), [1.0, 99.5])
    return [((i - lo) / max(float(hi - lo), 1e-6)).astype(np.float32) for i in images]


def bone_map(bonenet: Infer, volume: Volume, vertices: np.ndarray, model: PianoModel) -> BoneMap:
    """The bone net on ``volume`` resampled (:func:`resample`, :func:`normalise`) to the 2 mm grid around the
    estimated bones ``vertices [V, 3]`` (world mm; :func:`piano.mri.bones.map_grid`).

    A finger net (``logits`` per part: background, carpus, thumb .. little finger, forearm; it also takes the
    estimate, rasterised per part, as ``prior``) gives the map its :attr:`BoneMap.parts`; a bone net (one
    ``logits`` channel) the bone mask alone. The prior is made unless ``bonenet`` names its inputs
    (``input_names``, as :class:`piano.runtime.OnnxModel` and the service's batcher do) without it."""
    shape, affine = map_grid(vertices)
    inputs = {"volume": map_image(volume, shape, affine)[None, None]}
    if "prior" in (getattr(bonenet, "input_names", None) or ("prior",)):  # a bone net has no use for it
        inputs["prior"] = prior_channels(model, rasterize_bones(model, vertices, shape, affine))[None]
    logits = np.asarray(bonenet({k: np.ascontiguousarray(v, dtype=np.float32) for k, v in inputs.items()})["logits"])
    fov = BoneMap.fov_of(volume, shape, affine)
    if logits.shape[1] == 1:
        return BoneMap(_sigmoid(logits[0, 0].astype(np.float64)).astype(np.float32), affine, fov)
    z = logits[0].astype(np.float64)
    p = np.exp(z - z.max(axis=0))
    hand = p[1 : 1 + N_PARTS]
    prob = (hand.sum(axis=0) / p.sum(axis=0)).astype(np.float32)
    return BoneMap(prob, affine, fov, parts=np.argmax(hand, axis=0).astype(np.int8))


def default_bonenet_path() -> Path:
    """The committed bone net: ``models/mri/bonenet.onnx`` (next to its ``bonenet.json``)."""
    return default_encoder_path().with_name("bonenet.onnx")


def load_bonenet(path: str | Path | None = None, *, intra_threads: int = 0, verify: bool = True) -> OnnxModel:
    """Open the MRI bone net (or finger net, see :func:`bone_map`); with ``verify``, check its sha256 against
    the manifest beside it (``bonenet.json`` for ``bonenet.onnx``, ``fingernet.json`` for ``fingernet.onnx``).

    Raises:
        ModelRuntimeError: missing file, checksum mismatch, or a file onnxruntime cannot load.
    """
    return _load_beside_json(path, default_bonenet_path(), intra_threads, verify)


def _load_beside_json(path: str | Path | None, default: Path, intra_threads: int, verify: bool) -> OnnxModel:
    """A net ``path`` (``default`` when None) checked against the manifest of its own name beside it."""
    path = Path(path) if path is not None else default
    return _load_checked(path, path.with_suffix(".json"), intra_threads, verify, view=None)


def default_fine_bonenet_path() -> Path:
    """The committed fine bone net: ``models/mri/bonenet_fine.onnx`` (next to its ``bonenet_fine.json``)."""
    return default_encoder_path().with_name("bonenet_fine.onnx")


def load_fine_bonenet(path: str | Path | None = None, *, intra_threads: int = 0, verify: bool = True) -> OnnxModel:
    """Open the fine bone net (:mod:`piano.mri.labels`), as :func:`load_bonenet`.

    Raises:
        ModelRuntimeError: missing file, checksum mismatch, or a file onnxruntime cannot load.
    """
    return _load_beside_json(path, default_fine_bonenet_path(), intra_threads, verify)


def default_finger_pose_path() -> Path:
    """The committed finger pose net: ``models/mri/fingerpose.onnx`` (next to its ``fingerpose.json``)."""
    return default_encoder_path().with_name("fingerpose.onnx")


def load_finger_pose(path: str | Path | None = None, *, intra_threads: int = 0, verify: bool = True) -> OnnxModel:
    """Open the finger pose net (:mod:`piano.mri.fingerpose`), as :func:`load_bonenet`.

    Raises:
        ModelRuntimeError: missing file, checksum mismatch, or a file onnxruntime cannot load.
    """
    return _load_beside_json(path, default_finger_pose_path(), intra_threads, verify)


def load_encoder(path: str | Path | None = None, *, intra_threads: int = 0, verify: bool = True) -> OnnxModel:
    """Open the MRI encoder; with ``verify``, check its sha256 against ``manifest.json`` beside it.

    Raises:
        ModelRuntimeError: missing file, checksum mismatch, or a file onnxruntime cannot load.
    """
    path = Path(path) if path is not None else default_encoder_path()
    return _load_checked(path, path.with_name("manifest.json"), intra_threads, verify)


def _load_checked(
    path: Path, manifest_path: Path, intra_threads: int, verify: bool, view: str | None = VIEW
) -> OnnxModel:
    if not path.is_file():
        raise ModelRuntimeError(f"MRI model not found: {path}")
    if verify and manifest_path.is_file():
        manifest = check_manifest(path, manifest_path)
        if view is not None and manifest.get("view", "world_axes") != view:
            raise ModelRuntimeError(
                f"{path} was trained on {manifest.get('view', 'world_axes')} crops, this pipeline shows it {view} "
                "views (see piano.mri.pipeline.canonical_crop): train it again with model_export.mri"
            )
    return OnnxModel(path, intra_threads=intra_threads)


def process_file(
    path: str | Path,
    out_dir: str | Path,
    encoder: Infer,
    model: PianoModel,
    *,
    side: str = "auto",
    layer: NumpyPiano | None = None,
    fitter: Fitter | None = None,
    bonenet: Infer | None = None,
    bone_fit: BoneFit | None = None,
    trust: MriTrust | None = None,
    fine_bonenet: Infer | None = None,
    finger_pose: Infer | None = None,
) -> dict:
    """Run the pipeline on one NIfTI file and write ``<stem>.json``, ``<stem>.glb``, ``<stem>_labels.nii.gz``
    (:func:`write_files`)."""

    def run(volume: Volume) -> list[HandResult]:
        return predict(
            volume, encoder, model, side=side, layer=layer, fitter=fitter, bonenet=bonenet, bone_fit=bone_fit,
            trust=trust, fine_bonenet=fine_bonenet, finger_pose=finger_pose,
        )  # fmt: skip

    return write_files(path, out_dir, model, run, result_to_json)


def write_files(
    path: str | Path, out_dir: str | Path, model: PianoModel, run, to_json
) -> dict:  # fmt: skip
    """``run(volume) -> [HandResult]`` on one scan file (NIfTI, a DICOM series .zip or a DICOM .dcm:
    :func:`piano.io.scan.read_scan`); writes ``<stem>.json`` (``to_json(hand, model)`` per hand), ``<stem>.glb``
    and ``<stem>_labels.nii.gz`` (in the scan's world RAS grid, whatever the input's format). A scan without a
    hand writes only ``<stem>.json`` with ``{"error": "no_hand_found", ...}``. Returns the JSON written (plus
    ``"files"``).

    Raises:
        InvalidInputError: unreadable or non-3D input (nothing written).
    """
    import time

    from piano.io.mesh import bones_to_glb
    from piano.io.scan import read_scan, scan_stem

    path, out_dir = Path(path), Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    stem = scan_stem(path)
    t0 = time.perf_counter()
    volume = read_scan(path)
    try:
        (hand,) = run(volume)
    except NoHandFoundError as exc:
        record: dict[str, Any] = {
            "input": str(path), "error": exc.code, "detail": exc.message, "confidence": exc.confidence
        }  # fmt: skip
        (out_dir / f"{stem}.json").write_text(json.dumps(record, indent=1))
        return record | {"files": [f"{stem}.json"]}
    labels = label_volume(model, hand, volume.shape, volume.affine)
    files = [f"{stem}.json", f"{stem}.glb", f"{stem}_labels.nii.gz"]
    (out_dir / files[1]).write_bytes(bones_to_glb(model, hand.vertices, hand.joints, name=stem))
    Volume(labels, volume.affine).to_nifti(out_dir / files[2])
    record = {"input": str(path), "hands": [to_json(hand, model)], "seconds": time.perf_counter() - t0}
    (out_dir / files[0]).write_text(json.dumps(record, indent=1))
    return record | {"files": files}
