"""Hand proposals from the body, as MediaPipe Holistic makes them (pose detector -> pose landmarks -> a hand
region from each arm's wrist, index and pinky landmarks -> hand re-crop model).

The palm detector misses hands whose palm it cannot see (a hand gripping a trumpet, a can, a bottle), while
the person holding them is in plain view. Holistic finds the person first and asks where their hands must be.
The three networks (``pose_detection``, ``pose_landmark_full`` with its landmark, presence and world outputs,
and ``hand_recrop``, from the ``mediapipe==0.10.14`` wheel, converted by ``model_export.rgb.convert --body``)
are called through :class:`piano.runtime.Infer`; the graph around them follows MediaPipe's:

* pose detector: the photo letterboxed into 224x224, RGB in [-1, 1]; 2254 SSD anchors (strides 8, 16, 32,
  32, 32; two anchors per layer and cell), a box and 4 keypoints per anchor (0 mid-hip, 1 a point whose
  distance from it is the body's radius, 2 mid-shoulder, 3 the upper body's), weighted NMS (IoU 0.3);
* body crop: centred on the mid-hip, rotated so that mid-hip -> keypoint 1 points up, side 2.5 radii (twice
  the radius, times 1.25);
* pose landmark model: the crop at 256x256, RGB in [0, 1]; 39 landmarks (x, y, z, visibility, presence; the
  33 BlazePose points first: 15/16 left/right wrist, 17/18 pinky, 19/20 index), a presence score;
* hand region per arm whose wrist is visible (visibility > 0.1): centred on the middle-finger estimate
  (2 index + pinky) / 3, side twice its distance from the wrist, rotated so that wrist -> middle points up,
  scaled 2.7 and shifted a tenth towards the fingers;
* re-crop model: that region at 256x256, RGB in [0, 1]; two points (the new centre and a point at half the new
  side from it), giving the hand crop (rotated so that centre -> point points down, shifted a tenth).

The hand landmark model then runs on the re-cropped region (:func:`piano.rgb.detect.run_landmarks`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from PIL import Image

from piano.rgb.detect import (
    HandKeypoints,
    HandRoi,
    _normalize_angle,
    _transform_rect,
    _weighted_nms,
    run_landmarks,
    warp_bilinear,
)
from piano.runtime import Infer

POSE_SIZE, POSE_LANDMARK_SIZE, RECROP_SIZE = 224, 256, 256
POSE_INPUT, POSE_BOXES, POSE_SCORES = "input_1", "Identity", "Identity_1"
POSE_LM_INPUT, POSE_LM_LANDMARKS, POSE_LM_PRESENCE = "input_1", "Identity", "Identity_1"
RECROP_INPUT, RECROP_OUTPUT = "input_1", "output_crop"
N_POSE_LANDMARKS = 39
# (wrist, pinky, index) of each arm in the BlazePose topology, and the side of the body they belong to
ARMS = {"left": (15, 17, 19), "right": (16, 18, 20)}
# MediaPipe's decoder keeps pose detections from 0.2; people seen in part (photo2: a trumpet player's face cut
# at the nose) score 0.3-0.45. The pose landmark model's presence and the hand landmark model decide after it.
_MIN_POSE_SCORE = 0.3
_MIN_POSE_PRESENCE = 0.5
_MIN_WRIST_VISIBILITY = 0.1
# People searched for hands per photo: each costs a pose landmark pass and a hand landmark pass per free wrist.
MAX_PEOPLE = 3
_BODY_ROI_SCALE = 1.25
_HAND_ROI_SCALE, _HAND_ROI_SHIFT_Y = 2.7, -0.1
_RECROP_SHIFT_Y = -0.1


@dataclass(frozen=True)
class BodyModels:
    """The three networks of the body's hand proposals."""

    pose: Infer
    pose_landmarks: Infer
    recrop: Infer


@dataclass(frozen=True)
class Person:
    """One person's pose landmarks (image pixels) and how sure the pose model is of them."""

    landmarks_px: np.ndarray  # [39, 2]
    visibility: np.ndarray  # [39] probability that each landmark is in view
    presence: float  # the pose landmark model's presence score
    score: float  # the pose detector's score


@dataclass(frozen=True)
class ArmProposal:
    """Where a person's hand must be: the wrist seen by the pose model and the re-cropped hand region."""

    side: str  # the body's side the arm belongs to ("left" / "right" of the person)
    wrist_px: np.ndarray  # [2]
    roi: HandRoi
    person: Person


def pose_anchors() -> np.ndarray:
    """``[2254, 2]`` anchor centres (normalised 0..1) of the pose detector, in its output order."""
    centres = []
    for stride, per_cell in ((8, 2), (16, 2), (32, 6)):  # the three stride-32 layers share one grid
        n = POSE_SIZE // stride
        ys, xs = np.meshgrid((np.arange(n) + 0.5) / n, (np.arange(n) + 0.5) / n, indexing="ij")
        centres.append(np.repeat(np.stack([xs.ravel(), ys.ravel()], axis=1), per_cell, axis=0))
    return np.concatenate(centres, axis=0)


_POSE_ANCHORS = pose_anchors()


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-np.clip(x, -100.0, 100.0)))


def detect_people(image: np.ndarray, pose_model: Infer, min_score: float = _MIN_POSE_SCORE,
                  pil_image: Image.Image | None = None) -> list[tuple[float, np.ndarray]]:  # fmt: skip
    """Each person the pose detector finds: (score, ``[4, 2]`` keypoints in image pixels), best first."""
    ih, iw = image.shape[:2]
    scale = POSE_SIZE / max(ih, iw)
    offset = np.array([(POSE_SIZE - iw * scale) / 2.0, (POSE_SIZE - ih * scale) / 2.0])
    dst_to_src = np.array([[1 / scale, 0, -offset[0] / scale], [0, 1 / scale, -offset[1] / scale]])
    tensor = warp_bilinear(image, dst_to_src, (POSE_SIZE, POSE_SIZE), replicate=False, pil_image=pil_image)
    out = pose_model({POSE_INPUT: (tensor * 2.0 - 1.0)[None]})
    scores = _sigmoid(out[POSE_SCORES][0].reshape(-1).astype(np.float64))
    keep = np.flatnonzero(scores >= min_score)
    if keep.size == 0:
        return []
    raw = out[POSE_BOXES][0].reshape(-1, 12)[keep].astype(np.float64)
    anchors = _POSE_ANCHORS[keep] * POSE_SIZE
    boxes = np.concatenate([raw[:, 0:2] + anchors, raw[:, 2:4]], axis=1)
    keypoints = raw[:, 4:12].reshape(-1, 4, 2) + anchors[:, None, :]
    people = _weighted_nms(scores[keep], boxes, keypoints)
    return [(p.score, (p.keypoints - offset) / scale) for p in people]


def body_roi(keypoints_px: np.ndarray) -> HandRoi:
    """The pose landmark model's crop for a person detection (centred on the mid-hip, upright)."""
    (x0, y0), (x1, y1) = keypoints_px[0], keypoints_px[1]
    rotation = _normalize_angle(math.pi / 2 - math.atan2(-(y1 - y0), x1 - x0))
    size = 2.0 * math.hypot(x1 - x0, y1 - y0)
    return _transform_rect(keypoints_px[0], size, size, rotation, _BODY_ROI_SCALE, 0.0)


def pose_landmarks(image: np.ndarray, rois: list[HandRoi], model: Infer, pil_image: Image.Image | None = None,
                   scores: list[float] | None = None) -> list[Person]:  # fmt: skip
    """One batched pose landmark call for all body crops; the people the model says are present."""
    if not rois:
        return []
    size = (POSE_LANDMARK_SIZE, POSE_LANDMARK_SIZE)
    # a black border (MediaPipe's crops replicate the edge): a body crop reaches far outside most photos, and
    # replicating the edge there copies a region of up to several times the photo
    batch = np.stack([warp_bilinear(image, r.crop_to_image(POSE_LANDMARK_SIZE), size, replicate=False,
                                    pil_image=pil_image) for r in rois])  # fmt: skip
    out = model({POSE_LM_INPUT: batch})
    people = []
    for k, roi in enumerate(rois):
        presence = float(np.asarray(out[POSE_LM_PRESENCE][k]).reshape(-1)[0])
        if presence < _MIN_POSE_PRESENCE:
            continue
        lm = np.asarray(out[POSE_LM_LANDMARKS][k], dtype=np.float64).reshape(N_POSE_LANDMARKS, 5)
        m = roi.crop_to_image(POSE_LANDMARK_SIZE)
        people.append(Person(lm[:, :2] @ m[:, :2].T + m[:, 2], _sigmoid(lm[:, 3]), presence,
                             scores[k] if scores else 1.0))  # fmt: skip
    return people


def hand_roi_from_arm(wrist: np.ndarray, pinky: np.ndarray, index: np.ndarray) -> HandRoi:
    """Holistic's re-crop region for a hand from its arm's wrist, pinky and index landmarks (image pixels)."""
    middle = (2.0 * index + pinky) / 3.0
    rotation = _normalize_angle(math.pi / 2 - math.atan2(-(middle[1] - wrist[1]), middle[0] - wrist[0]))
    size = 2.0 * float(np.linalg.norm(middle - wrist))
    return _transform_rect(middle, size, size, rotation, _HAND_ROI_SCALE, _HAND_ROI_SHIFT_Y)


def recrop(image: np.ndarray, rois: list[HandRoi], model: Infer, pil_image: Image.Image | None = None
           ) -> list[HandRoi]:  # fmt: skip
    """The re-crop model's hand crop for each region (one batched call)."""
    if not rois:
        return []
    size = (RECROP_SIZE, RECROP_SIZE)
    batch = np.stack([warp_bilinear(image, r.crop_to_image(RECROP_SIZE), size, replicate=False, pil_image=pil_image)
                      for r in rois])  # fmt: skip
    out = np.asarray(model({RECROP_INPUT: batch})[RECROP_OUTPUT], dtype=np.float64).reshape(len(rois), 2, 2)
    refined = []
    for roi, points in zip(rois, out, strict=True):
        m = roi.crop_to_image(RECROP_SIZE)
        (x0, y0), (x1, y1) = points @ m[:, :2].T + m[:, 2]
        rotation = _normalize_angle(-math.pi / 2 - math.atan2(-(y1 - y0), x1 - x0))
        side = 2.0 * math.hypot(x1 - x0, y1 - y0)
        refined.append(_transform_rect((x0, y0), side, side, rotation, 1.0, _RECROP_SHIFT_Y))
    return refined


def hands_from_body(
    image: np.ndarray, hands: list[HandKeypoints], proposals: list[ArmProposal], landmark_model: Infer,
    min_presence: float, pil_image: Image.Image | None = None,
) -> list[HandKeypoints]:  # fmt: skip
    """The hands the body proposes that the palm detector did not find: one hand per wrist (a proposal whose
    wrist has a found hand's wrist within half that hand's size is that hand), the landmark model run on the
    re-cropped region of the others and kept at ``min_presence``."""
    free = [p for p in proposals if not any(_at_wrist(h, p) for h in hands)]
    found = []
    results = run_landmarks(image, [p.roi for p in free], landmark_model, pil_image)
    for p, (px, depth, world, presence, right) in zip(free, results, strict=True):
        if presence >= min_presence:
            found.append(HandKeypoints(px, depth - depth[0], world, presence, right, 0.0, p.roi,
                                       extras={"source": "body", "arm": p.side, "greyscale": False}))  # fmt: skip
    return found


def _wrist_distance(hand: HandKeypoints, proposal: ArmProposal) -> float:
    return float(np.linalg.norm(hand.keypoints_px[0] - proposal.wrist_px))


def _at_wrist(hand: HandKeypoints, proposal: ArmProposal) -> bool:
    """Whether the hand is the one at the proposal's wrist: its wrist keypoint within half the hand's size."""
    return _wrist_distance(hand, proposal) <= 0.5 * hand.box_size()


def arm_of(hand: HandKeypoints, proposals: list[ArmProposal]) -> str | None:
    """The side of the body (``"left"``/``"right"`` of the person) of the arm this hand is on: the nearest arm
    whose wrist the hand is at (:func:`_at_wrist`, as :func:`hands_from_body` matches them), the arm a
    body-proposed hand came from, or None when no body is seen there."""
    if "arm" in hand.extras:
        return str(hand.extras["arm"])
    at = [p for p in proposals if _at_wrist(hand, p)]
    return min(at, key=lambda p: _wrist_distance(hand, p)).side if at else None


def arm_proposals(image: np.ndarray, pose_model: Infer, pose_landmark_model: Infer, recrop_model: Infer,
                  pil_image: Image.Image | None = None, max_people: int = MAX_PEOPLE) -> list[ArmProposal]:  # fmt: skip
    """A hand crop for each visible wrist of each person in the photo (at most ``max_people``)."""
    pil_image = pil_image if pil_image is not None else Image.fromarray(np.ascontiguousarray(image))
    found = detect_people(image, pose_model, pil_image=pil_image)[:max_people]
    people = pose_landmarks(image, [body_roi(kp) for _, kp in found], pose_landmark_model, pil_image,
                            [s for s, _ in found])  # fmt: skip
    arms = [(person, side, idx) for person in people for side, idx in ARMS.items()
            if person.visibility[idx[0]] > _MIN_WRIST_VISIBILITY]  # fmt: skip
    regions = [hand_roi_from_arm(*(p.landmarks_px[i] for i in idx)) for p, _, idx in arms]
    rois = recrop(image, regions, recrop_model, pil_image)
    return [ArmProposal(side, p.landmarks_px[idx[0]].copy(), roi, p)
            for (p, side, idx), roi in zip(arms, rois, strict=True)]  # fmt: skip
