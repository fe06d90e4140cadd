"""What a pipeline returns for one hand, and the one JSON document of a hand that the CLI and the service write.

A :class:`HandResult` carries three kinds of data: the hand itself (side, PIANO parameters, joints, vertices),
``extras`` (:class:`Diagnostics`: how it was made and how sure it is, small and JSON-ready, the ``extras`` of
the JSON) and ``artifacts`` (:class:`Artifacts`: images, label maps and bone maps, kept as files, never put in
JSON). :func:`hand_record` is the serializer: ``piano mri`` / ``piano rgb`` files and the service's ``hands[i]``
are the same document (the service adds the URLs of a hand's files).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol, TypedDict

import numpy as np

if TYPE_CHECKING:
    from piano.io.volume import Volume
    from piano.model import PianoModel


class Camera(TypedDict):
    """The pinhole camera a photo's hands were placed with (pixels; ``focal_source``: exif / default / given)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    focal_source: str


class AnatomyCheck(TypedDict):
    """How far a photo fit strays from anatomy: the largest joint-limit excess and ``|beta| / beta_sigma``."""

    joint_limit_excess_deg_max: float
    beta_over_sigma_max: float


class FitQuality(TypedDict):
    """Whether a photo fit is to be trusted (:mod:`piano.rgb.quality`): ``ok`` when no flag is raised;
    ``flags`` among fingers_collapsed, keypoints_inconsistent, overlaps_hand, side_disagrees_with_arm; and the
    numbers behind them."""

    ok: bool
    flags: list[str]
    presence: float
    finger_ratio_min: float
    keypoint_fit_mm: float
    overlap: float


class Diagnostics(TypedDict, total=False):
    """How a hand was found and how sure the pipeline is, per key (all optional; arrays become nested lists).

    Both pipelines: ``joint_sigma_mm [25, 3]`` each joint's standard deviation (mm) per axis of the frame.

    MRI (``world_ras_mm``): ``refinement`` ("bones": fitted to the bone map, "joints": the encoder's
    estimate), ``side_source`` (encoder / bone_fit / centroids / request), ``side_checked`` (the other side's
    hand was fitted to the bones too: the first side's fit was poor or its pose unlikely), ``bone_surface_mm``
    (mean distance of the fitted bones from the bone map's boundaries), ``bone_coverage``, ``bone_pose_nll``
    (how unlikely the fitted pose is among hands: the pose prior's negative log-density, up to a constant),
    ``bone_fit_restarted`` (the first bone fit was poor and the fit was made again from other starts),
    ``finger_surface_mm`` (per finger,
    ``None`` where not seen), ``fingers_uncertain`` (finger names not to rely on), ``p_right`` (the encoder's
    side probability), ``crop_affine [4, 4]`` (encoder crop voxel -> world), ``foreground_ml``,
    ``hand_bone_ml``, ``centroid_mm`` (the weighted RMS distance of the fitted bones' centroids from the
    labelled ones, evidence pipeline), ``labels_source`` (what the label volume is made from: ``"evidence"``,
    the image's bones labelled by the fit, or ``"piano_fit"``, the fitted bones rasterised),
    ``labels_fit_bones`` (with evidence: the bones rasterised from the fit for want of it), ``fine_refit``
    (with evidence: the bones were refitted to the 1 mm evidence, :mod:`piano.mri.finefit`) and
    ``fine_surface_mm`` (the mean distance of the bones from that evidence's boundaries).

    Photos (``camera_mm``): ``keypoints_2d_px [21, 2]`` (the detector's, MediaPipe order),
    ``fitted_keypoints_2d_px [21, 2]``, ``joints_2d_px [25, 2]``, ``world_keypoints_mm [21, 3]`` (the
    detector's metric keypoints, camera axes, centred), ``reprojection_error_px`` (mean) and
    ``reprojection_error_px_at_256`` (scaled to a 256 px hand box), ``hand_box_px``, ``right_score``,
    ``palm_score``, ``camera``, ``anatomy``, ``fit_iterations``, ``contrast_stretched``, ``quality``
    (:class:`FitQuality`: flags for fits not to be trusted), ``side_source`` (landmarks: the landmark model's
    handedness / request), ``arm_side`` (the person's side of the arm the body puts the hand on, ``None`` where
    no body is seen at the hand; checked against the side in ``quality``).
    """

    joint_sigma_mm: np.ndarray
    # MRI
    refinement: str
    side_source: str
    side_checked: bool
    bone_surface_mm: float
    bone_coverage: float
    bone_pose_nll: float
    bone_fit_restarted: bool
    finger_surface_mm: dict[str, float | None]
    fingers_uncertain: list[str]
    p_right: float
    crop_affine: np.ndarray
    foreground_ml: float
    hand_bone_ml: float
    centroid_mm: float
    labels_source: str
    labels_fit_bones: list[int]
    fine_refit: bool
    fine_surface_mm: float
    # photos
    keypoints_2d_px: np.ndarray
    fitted_keypoints_2d_px: np.ndarray
    joints_2d_px: np.ndarray
    world_keypoints_mm: np.ndarray
    reprojection_error_px: float
    reprojection_error_px_at_256: float
    hand_box_px: float
    right_score: float
    palm_score: float
    camera: Camera
    anatomy: AnatomyCheck
    fit_iterations: int
    contrast_stretched: bool
    quality: FitQuality
    arm_side: str | None


class ArrayBundle(Protocol):
    """Something stored as the arrays of an ``.npz`` (an MRI bone map: :class:`piano.mri.bones.BoneMap`)."""

    def arrays(self) -> dict[str, np.ndarray]: ...


class Artifacts(TypedDict, total=False):
    """A hand's large outputs, kept as files (never JSON).

    MRI: ``bone_map`` (the bone map the hand was fitted to; what :func:`piano.mri.refit` fits to again) and
    ``labels`` (a :class:`~piano.io.volume.Volume` of uint8 bone labels on the input's grid, from evidence).
    Photos: ``label_image [H, W] uint8`` (bone id + 1, 0 background), ``inverse_depth_image [H, W] float32``
    (1 / depth in mm of the drawn bone surface, 0 elsewhere: how hands are combined) and ``overlay [H, W, 3]
    uint8`` (this hand's bones over the photo).
    """

    bone_map: ArrayBundle
    labels: Volume
    label_image: np.ndarray
    inverse_depth_image: np.ndarray
    overlay: np.ndarray


@dataclass(eq=False)
class HandResult:
    """One hand found in an input.

    All positions are in the ``frame`` named (``"world_ras_mm"`` for MRI: the input's NIfTI world;
    ``"camera_mm"`` for photos: x right, y down, z forward from the camera centre, OpenCV style).

    ``theta``, ``beta`` and ``translation_mm`` reproduce ``vertices`` and ``joints`` through the PIANO layer
    (``layer(theta, beta, trans=translation_mm)``); for a left hand the layer's right-hand output is
    mirrored by negating x in the frame given by ``mirror`` (a 4x4 applied after the layer; identity for
    right hands), as documented in the README's conventions.
    """

    side: str  # "right" | "left"
    confidence: float
    beta: np.ndarray  # [n_shape]
    theta: np.ndarray  # [20, 3] axis-angle
    translation_mm: np.ndarray  # [3] root (carpal) joint position in the layer's output frame
    joints: np.ndarray  # [25, 3] mm in frame
    vertices: np.ndarray  # [3345, 3] mm in frame
    frame: str = "world_ras_mm"
    mirror: np.ndarray = field(default_factory=lambda: np.eye(4))
    extras: Diagnostics = field(default_factory=lambda: Diagnostics())
    artifacts: Artifacts = field(default_factory=lambda: Artifacts())


def hand_record(result: HandResult, model: PianoModel, measurements: dict[str, Any] | None = None) -> dict[str, Any]:
    """The JSON document of one hand (schema :class:`service.schemas.Hand`, less the URLs the service adds):
    side, confidence, beta, theta, translation, the 25 joints as ``{name, parent, position_mm}`` in the
    official order, ``measurements`` (:func:`piano.measurements.measure`, or None), frame, mirror, and
    ``extras`` (the :class:`Diagnostics` present, as plain JSON) when there are any."""
    joints = np.asarray(result.joints, dtype=np.float64)
    names = model.joint_names
    doc: dict[str, Any] = {
        "side": result.side,
        "confidence": float(np.clip(result.confidence, 0.0, 1.0)),
        "beta": np.asarray(result.beta, dtype=np.float64).tolist(),
        "theta": np.asarray(result.theta, dtype=np.float64).reshape(-1, 3).tolist(),
        "translation_mm": np.asarray(result.translation_mm, dtype=np.float64).tolist(),
        "joints": [
            {
                "name": names[j],
                "parent": names[int(model.parents[j])] if model.parents[j] >= 0 else None,
                "position_mm": joints[j].tolist(),
            }
            for j in range(len(names))
        ],
        "measurements": measurements,
        "frame": result.frame,
        "mirror": np.asarray(result.mirror, dtype=np.float64).tolist(),
    }
    if result.extras:
        doc["extras"] = {key: _plain(value) for key, value in result.extras.items()}
    return doc


def joints_by_name(doc: dict[str, Any]) -> dict[str, list[float]]:
    """Joint name -> position (mm) of a :func:`hand_record` document."""
    return {joint["name"]: joint["position_mm"] for joint in doc["joints"]}


def _plain(value: object) -> object:
    if isinstance(value, np.ndarray | np.generic):
        return value.tolist()
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value


def result_to_json(result: HandResult, model: PianoModel) -> dict[str, Any]:
    """:func:`hand_record` with the hand's measurements (bone lengths, joint angles, volumes): what ``piano mri``
    and ``piano rgb`` write per hand."""
    from piano.measurements import measure

    return hand_record(result, model, measure(model, result.theta, result.beta))
