"""Fit quality of a photo hand: flags for fits not to be trusted.

The reprojection error cannot catch a bad fit: it is measured against the detector's own keypoints, and the fit
follows them closely even when they are wrong (two touching hands merged, fingers collapsed into a ball). The
checks here look at the keypoints themselves and at how the hands of one photo relate:

- ``fingers_collapsed``: a finger's length (MCP to tip along the detector's metric keypoints) relative to the
  palm (wrist to middle MCP), divided by that finger's usual ratio (:data:`REFERENCE_FINGER_RATIO`), below
  :attr:`QualityLimits.finger_ratio_min` for some finger;
- ``keypoints_inconsistent``: no PIANO hand reproduces the detector's metric keypoints: the fitted keypoints
  lie farther than :attr:`QualityLimits.keypoint_fit_max_mm` (RMS, centred) from them, as when a finger's chain
  runs onto another hand;
- ``overlaps_hand``: the hand's keypoint box lies mostly inside another reported hand's (:func:`box_overlap`
  above :attr:`QualityLimits.overlap_max`): one hand reported twice, or two hands sharing keypoints;
- ``side_disagrees_with_arm``: the body (:mod:`piano.rgb.body`) puts the hand on the arm of the other side than
  the landmark model's handedness: one of them is wrong (a small or gripping hand's handedness, or a wrist
  given to the wrong one of two people).

The limits were set on the evaluation photos the project may tune on (``dev`` of
``benchmarks/rgb_wild_manifest.json``) and on synthetic corruptions of their hands (docs/rgb.md); the
``holdout`` photos only report how well they hold.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from piano.result import FitQuality

# MediaPipe keypoint chains per finger, thumb first: the finger's base joint (CMC for the thumb, MCP for the
# others) to its tip.
FINGER_CHAINS = ((1, 2, 3, 4), (5, 6, 7, 8), (9, 10, 11, 12), (13, 14, 15, 16), (17, 18, 19, 20))
WRIST, MIDDLE_MCP = 0, 9
# Each finger's length over the palm's in the landmark model's metric keypoints: the median over the 23 hands
# the pipeline finds in the dev photos and the set-up photos.
REFERENCE_FINGER_RATIO = (0.97, 0.78, 0.92, 0.84, 0.68)


@dataclass(frozen=True)
class QualityLimits:
    """Where a photo fit gets a flag (see the module docstring)."""

    finger_ratio_min: float = 0.5
    keypoint_fit_max_mm: float = 15.0
    overlap_max: float = 0.5


def finger_ratios(world_mm: np.ndarray) -> np.ndarray:
    """``[5]`` each finger's length over the palm's, relative to :data:`REFERENCE_FINGER_RATIO` (1: usual)."""
    world = np.asarray(world_mm, dtype=np.float64)
    palm = max(float(np.linalg.norm(world[MIDDLE_MCP] - world[WRIST])), 1e-6)
    lengths = np.array([np.linalg.norm(np.diff(world[list(chain)], axis=0), axis=1).sum() for chain in FINGER_CHAINS])
    return lengths / palm / np.asarray(REFERENCE_FINGER_RATIO)


def keypoint_fit_mm(world_mm: np.ndarray, fitted_mm: np.ndarray) -> float:
    """RMS distance (mm) between the detector's metric keypoints and the fitted hand's, both centred."""
    a = np.asarray(world_mm, dtype=np.float64)
    b = np.asarray(fitted_mm, dtype=np.float64)
    return float(np.sqrt((((a - a.mean(axis=0)) - (b - b.mean(axis=0))) ** 2).sum(axis=1).mean()))


def box_overlap(a_px: np.ndarray, b_px: np.ndarray) -> float:
    """How much of the smaller of two keypoint boxes the other covers (0: apart, 1: one inside the other)."""
    lo = np.maximum(a_px.min(axis=0), b_px.min(axis=0))
    hi = np.minimum(a_px.max(axis=0), b_px.max(axis=0))
    inter = float(np.prod(np.clip(hi - lo, 0.0, None)))
    area = min(float(np.prod(np.ptp(a_px, axis=0))), float(np.prod(np.ptp(b_px, axis=0))))
    return inter / area if area > 0 else 0.0


def fit_quality(world_mm: np.ndarray, fitted_mm: np.ndarray, presence: float,
                limits: QualityLimits | None = None) -> FitQuality:  # fmt: skip
    """The quality of one hand's fit on its own (``overlap`` 0 until :func:`mark_overlaps` sees the others).

    Args:
        world_mm: ``[21, 3]`` the detector's metric keypoints (any frame, mm).
        fitted_mm: ``[21, 3]`` the fitted hand's keypoints in the same frame.
        presence: the landmark model's hand presence score.
    """
    limits = limits or QualityLimits()
    ratio = float(finger_ratios(world_mm).min())
    fit_mm = keypoint_fit_mm(world_mm, fitted_mm)
    flags = []
    if ratio < limits.finger_ratio_min:
        flags.append("fingers_collapsed")
    if fit_mm > limits.keypoint_fit_max_mm:
        flags.append("keypoints_inconsistent")
    return {"ok": not flags, "flags": flags, "presence": float(presence), "finger_ratio_min": ratio,
            "keypoint_fit_mm": fit_mm, "overlap": 0.0}  # fmt: skip


def mark_overlaps(qualities: list[FitQuality], keypoints_px: list[np.ndarray],
                  limits: QualityLimits | None = None) -> None:  # fmt: skip
    """Record in each quality its largest :func:`box_overlap` with another hand of the photo, and flag it."""
    limits = limits or QualityLimits()
    for i, quality in enumerate(qualities):
        others = [box_overlap(keypoints_px[i], kp) for j, kp in enumerate(keypoints_px) if j != i]
        quality["overlap"] = max(others, default=0.0)
        if quality["overlap"] > limits.overlap_max and "overlaps_hand" not in quality["flags"]:
            quality["flags"].append("overlaps_hand")
            quality["ok"] = False


def mark_side(quality: FitQuality, side: str, arm_side: str | None) -> None:
    """Flag ``side_disagrees_with_arm`` when the body shows the hand on the other side's arm
    (:func:`piano.rgb.body.arm_of`; ``None``: no body seen there, nothing to check)."""
    if arm_side is not None and arm_side != side and "side_disagrees_with_arm" not in quality["flags"]:
        quality["flags"].append("side_disagrees_with_arm")
        quality["ok"] = False
