"""The RGB pipeline: hand bones from one photograph, as plain functions.

    models = load_models("artifacts/rgb")            # detector ONNX (set-up) + regressor/map (models/rgb)
    hands = predict(image, models, model, exif=exif)  # image: decoded RGB uint8 [H, W, 3]

Steps per photo (models are called only through :class:`piano.runtime.Infer`, batched over the hands):

1. camera intrinsics from EXIF or the default (:mod:`piano.rgb.camera`);
2. every hand and its 21 keypoints (:mod:`piano.rgb.detect`; palm detector, then the landmark model on all
   hand crops in one batch); none -> :class:`NoHandFoundError` (``no_hand_detected``);
3. left hands are mirrored (x -> -x in the camera frame, ``u -> 2 cx - u`` in the image) and fitted as right
   hands, since PIANO is a right-hand model; results are mirrored back and carry ``mirror = diag(-1,1,1,1)``;
4. the detector's metric keypoints, turned from the hand crop's viewing direction into camera axes, and its 2D
   keypoints are lifted to initial theta/beta by the learned regressor (:mod:`piano.rgb.lift`: metric
   keypoints plus their ray-fused version, one batch for all hands);
5. least-squares refinement against the 2D and metric keypoints with joint-limit and beta priors
   (:mod:`piano.rgb.fit`), which also places the hand in the camera;
6. per hand: joints/vertices in ``camera_mm``, 2D keypoints, a z-buffered bone label image of the photo's
   size and an overlay of that hand's bones (:mod:`piano.rgb.render`).

What each :class:`HandResult` holds in ``extras`` is listed in :func:`predict`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from piano.anatomy import SHAPE_LIMIT, limit_excess, theta_to_angles
from piano.errors import InvalidInputError, ModelRuntimeError, NoHandFoundError
from piano.fitting import FitResult, Fitter, Priors
from piano.model import FINGER_NAMES, PianoModel
from piano.result import Diagnostics, HandResult, result_to_json
from piano.rgb.body import ArmProposal, BodyModels, arm_of, arm_proposals, hands_from_body
from piano.rgb.camera import Camera, camera_for_image, exif_tags
from piano.rgb.detect import HandKeypoints, detect_hands, is_greyscale, merge_hands, sample_pixels
from piano.rgb.fit import DetectorNoise, fit_keypoints, joint_sigma_mm, reprojection_error_px
from piano.rgb.keypoint_map import KeypointMap
from piano.rgb.lift import lift
from piano.rgb.quality import fit_quality, mark_overlaps, mark_side
from piano.rgb.render import composite, overlay, rasterize
from piano.runtime import Infer, OnnxModel, check_manifest

DEFAULT_MODELS_DIR = Path(__file__).resolve().parents[2] / "models" / "rgb"
DEFAULT_DETECTOR_DIR = Path(__file__).resolve().parents[2] / "artifacts" / "rgb"  # built by scripts/setup.sh
PALM_FILE, LANDMARK_FILE = "palm_detection_full.onnx", "hand_landmark_full.onnx"
BODY_FILES = ("pose_detection.onnx", "pose_landmark_full.onnx", "hand_recrop.onnx")
LIFT_FILE, KEYPOINT_MAP_FILE = "keypoint_lift.onnx", "keypoint_map.json"
REFERENCE_BOX_PX = 256.0  # reprojection errors are also reported scaled to a hand box of this size
# The fit is the maximum a posteriori hand: the data term whitened by the detector's noise (keypoint_fit), the
# priors those of the synthetic hands the regressor learned from: the pose distribution (anatomy.PosePrior)
# and beta with the spread of the uniform shapes (limit / sqrt(3) per component). The regressor's estimate is
# where the fit starts; started at the true hand, the fit ends at the same place (rgb_quality.md).
FIT_PRIORS = Priors(beta_sigma=tuple(b / np.sqrt(3.0) for b in SHAPE_LIMIT), pose_weight=1.0, init_weight=0.0)
MIRROR = np.diag([-1.0, 1.0, 1.0, 1.0])
_FLIP = np.array([-1.0, 1.0, 1.0])


@dataclass(frozen=True)
class RgbModels:
    """The networks and the keypoint map of the RGB path; ``body``: the hand proposals from the body
    (:mod:`piano.rgb.body`), None when set-up did not build them."""

    palm: Infer
    landmarks: Infer
    lift: Infer
    keypoint_map: KeypointMap
    body: BodyModels | None = None


def load_models(
    artifacts_dir: str | Path, models_dir: str | Path | None = None, *, intra_threads: int = 1
) -> RgbModels:
    """Load the detector models built at set-up (``artifacts_dir``) and the committed regressor and map (the
    regressor checked against the sha256 of ``manifest.json`` beside it).

    Raises:
        ModelRuntimeError: a model file is missing (run ``python -m model_export.rgb.convert`` for the
            detector), does not match its manifest, or cannot be loaded.
    """
    artifacts_dir = Path(artifacts_dir)
    models_dir = Path(models_dir) if models_dir is not None else DEFAULT_MODELS_DIR
    for path in (artifacts_dir / PALM_FILE, artifacts_dir / LANDMARK_FILE):
        if not path.is_file():
            raise ModelRuntimeError(
                f"hand detector model {path} not found; build it with "
                f"`python -m model_export.rgb.convert --out {artifacts_dir}`"
            )
    if (models_dir / LIFT_FILE).is_file():
        check_manifest(models_dir / LIFT_FILE, models_dir / "manifest.json")
    body = None
    if all((artifacts_dir / f).is_file() for f in BODY_FILES):
        body = BodyModels(*(OnnxModel(artifacts_dir / f, intra_threads=intra_threads) for f in BODY_FILES))
    return RgbModels(
        palm=OnnxModel(artifacts_dir / PALM_FILE, intra_threads=intra_threads),
        landmarks=OnnxModel(artifacts_dir / LANDMARK_FILE, intra_threads=intra_threads),
        lift=OnnxModel(models_dir / LIFT_FILE, intra_threads=intra_threads),
        keypoint_map=KeypointMap.load(models_dir / KEYPOINT_MAP_FILE),
        body=body,
    )


class RgbContext:
    """Per-model precomputations reused across photos (fitter, face labels); build once per process."""

    def __init__(self, model: PianoModel, n_shape: int = 10, noise: DetectorNoise | None = None) -> None:
        self.model = model
        self.fitter = Fitter(model, n_shape, FIT_PRIORS)
        self.noise = noise or DetectorNoise()
        self.face_values = (model.vertex_bone[model.faces[:, 0]] + 1).astype(np.uint8)
        self.bone_edges = [(int(model.parents[j]), j) for j in range(1, len(model.parents))]


def ray_rotation(direction: np.ndarray) -> np.ndarray:
    """The smallest rotation taking the optical axis ``(0, 0, 1)`` to the unit vector ``direction``."""
    d = np.asarray(direction, dtype=np.float64)
    axis = np.cross([0.0, 0.0, 1.0], d)
    s, c = np.linalg.norm(axis), d[2]
    if s < 1e-12:
        return np.eye(3)
    k = axis / s
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * kx + (1 - c) * kx @ kx


def _check_image(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise InvalidInputError(f"expected a decoded RGB image, uint8 [H, W, 3]; got {image.dtype} {list(image.shape)}")
    return image


# The hand landmark model's presence for a hand the body proposes (MediaPipe's hand threshold): on the tuning
# photos the body found 5 hands the palm detector missed (presence 0.70-1.0), none off a hand in the overlays.
BODY_MIN_PRESENCE = 0.5
# A photo whose 1st-99th percentile range of brightness spans less than this (of 255) is low in contrast.
LOW_CONTRAST_RANGE = 160


def stretch_contrast(image: np.ndarray) -> np.ndarray | None:
    """``image`` with its brightness range (1st to 99th percentile of the channel mean) stretched to 0..255,
    the same gain for every channel (hues kept); None when the photo already spans :data:`LOW_CONTRAST_RANGE`.
    The detectors were trained on well exposed photos; under-exposed or washed-out ones lose hands to them."""
    # percentiles of a subsample of at most 128 x 128 pixels: every photo pays for this check, and the whole
    # photo's brightness costs a few milliseconds, a tenth of a palm detector pass
    grey = sample_pixels(image).mean(axis=2)
    lo, hi = np.percentile(grey, [1, 99])
    if hi - lo >= LOW_CONTRAST_RANGE:
        return None
    gain = 255.0 / max(hi - lo, 1.0)
    return np.clip((image.astype(np.float32) - lo) * gain, 0, 255).astype(np.uint8)


def _prepare(hand: HandKeypoints, camera: Camera, side: str) -> tuple[np.ndarray, np.ndarray]:
    """(2D keypoints px, metric keypoints mm in camera axes) of the hand as a right hand."""
    kp = hand.keypoints_px.copy()
    world = hand.world_m * 1000.0
    centre = hand.roi.center.copy()
    if side == "left":
        kp = camera.mirrored_pixels(kp)
        world = world * _FLIP
        centre = camera.mirrored_pixels(centre)
    # The landmark model sees the hand from the crop's viewing direction: turn its axes into the camera's.
    world = world @ ray_rotation(camera.ray(centre)).T
    return kp, world


def predict(
    image: np.ndarray,
    models: RgbModels,
    model: PianoModel,
    *,
    focal_px: float | None = None,
    exif: Mapping[int, Any] | None = None,
    context: RgbContext | None = None,
    max_hands: int = 6,
    side: str = "auto",
    refine_roi: bool = False,
    render: bool = True,
    body: bool = True,
) -> list[HandResult]:
    """Run the RGB pipeline on one decoded photo.

    Args:
        image: RGB ``uint8 [H, W, 3]`` (EXIF orientation already applied by the decoder).
        models: from :func:`load_models` (or batching wrappers with the same call interface).
        model: the PIANO model.
        focal_px: focal length in pixels, overriding EXIF; ``exif``: the photo's EXIF tags (PIL
            ``Image.getexif()`` or a flat tag -> value mapping), for the focal length.
        context: a prebuilt :class:`RgbContext` (saves ~15 ms per call).
        max_hands: at most this many hands (best palm scores first).
        side: ``"auto"`` (the landmark model's handedness), or force ``"left"``/``"right"`` for every hand.
        refine_roi: a second landmark pass on crops centred on the first pass's keypoints.
        render: compute the label image and overlay (``artifacts["label_image"]``, ``artifacts["overlay"]``).
        body: also take the hands the body proposes (:mod:`piano.rgb.body`) where ``models.body`` is set: one per
            visible wrist without a found hand, kept at a landmark presence of :data:`BODY_MIN_PRESENCE`.

    Returns:
        One :class:`HandResult` per hand, ``frame="camera_mm"``, best palm score first. ``extras``:
        ``keypoints_2d_px [21, 2]`` (detector, MediaPipe order), ``fitted_keypoints_2d_px [21, 2]`` (the fit's
        keypoints projected), ``joints_2d_px [25, 2]`` (PIANO joints projected), ``world_keypoints_mm
        [21, 3]`` (detector's metric keypoints, camera axes, centred), ``joint_sigma_mm [25, 3]`` (each
        joint's standard deviation along the camera axes under the detector noise model and the priors:
        :func:`piano.rgb.fit.joint_sigma_mm`; depth dominates), ``reprojection_error_px`` (mean),
        ``reprojection_error_px_at_256`` (scaled to a 256 px hand box), ``hand_box_px``, ``right_score``,
        ``palm_score``, ``camera`` (fx, fy, cx, cy, width, height, focal_source), ``anatomy``
        (largest joint-limit excess in degrees, largest ``|beta| / beta_sigma``), ``fit_iterations``,
        ``quality`` (flags for fits not to be trusted: :mod:`piano.rgb.quality`); all typed in
        :class:`piano.result.Diagnostics`; ``artifacts``, with ``render``: ``label_image [H, W] uint8`` (bone
        id + 1, 0 background), ``inverse_depth_image [H, W] float32`` (1 / depth in mm of the drawn bone
        surface, 0 elsewhere; :func:`label_image` uses it to combine hands) and ``overlay [H, W, 3] uint8``
        (this hand's bones over the photo; :func:`draw_overlay` draws all hands at once).

    Raises:
        NoHandFoundError: ``no_hand_detected`` when the detector finds no hand.
        InvalidInputError: not an RGB uint8 image, or a bad ``side``/``focal_px``.
    """
    image = _check_image(image)
    if side not in ("auto", "left", "right"):
        raise InvalidInputError(f"side must be auto, left or right, got {side!r}", code="bad_side")
    ctx = context or RgbContext(model)
    height, width = image.shape[:2]
    camera = camera_for_image(width, height, focal_px=focal_px, exif=exif)
    hands = detect_hands(image, models.palm, models.landmarks, max_hands=max_hands, refine_roi=refine_roi)
    stretched = None if hands else stretch_contrast(image)
    if stretched is not None:  # a dark or washed-out capture: the detectors see it with its range stretched
        # Greyscale as the photo is (the gain multiplies JPEG chroma noise too), and the whole photo only: the
        # tiles of a large photo cost nine detector passes, paid once.
        hands = detect_hands(stretched, models.palm, models.landmarks, max_hands=max_hands, refine_roi=refine_roi,
                             tile_grids=(), greyscale=is_greyscale(image))  # fmt: skip
    proposals: list[ArmProposal] = []
    if models.body is not None and body:
        seen = stretched if stretched is not None else image
        proposals = arm_proposals(seen, models.body.pose, models.body.pose_landmarks, models.body.recrop)
        hands = merge_hands(hands + hands_from_body(seen, hands, proposals, models.landmarks, BODY_MIN_PRESENCE))
        hands = hands[:max_hands]
    if not hands:
        raise NoHandFoundError("no hand detected in the photo", code="no_hand_detected", confidence=0.0)

    # The side is the landmark model's handedness, checked against the arm the body puts the hand on (flagged
    # where they disagree): the arm is not taken instead, since the pose model gives a wrist near two people's
    # hands to either of them (photo1: a girl's thumbs-up as the woman's left wrist).
    sides = [hand.side if side == "auto" else side for hand in hands]
    side_source = "request" if side != "auto" else "landmarks"
    prepared = [_prepare(hand, camera, s) for hand, s in zip(hands, sides, strict=True)]
    init = lift(
        np.stack([w for _, w in prepared]), np.stack([kp for kp, _ in prepared]), camera, models.lift, ctx.fitter.frames
    )

    kmap = models.keypoint_map
    results = []
    for k, (hand, hand_side, (kp, world)) in enumerate(zip(hands, sides, prepared, strict=True)):
        fit = fit_keypoints(ctx.fitter, kmap, camera, kp, world, init.theta[k], init.beta[k], ctx.noise)
        evidence = _Evidence(hand.keypoints_px, hand.box_size(), hand.right_score, hand.palm_score, hand.presence,
                             stretched is not None, side_source, arm_of(hand, proposals))  # fmt: skip
        results.append(_hand_result(image, model, ctx, kmap, camera, fit, kp, world, hand_side, evidence, render))
    mark_overlaps([r.extras["quality"] for r in results], [hand.keypoints_px for hand in hands])
    return results


@dataclass(frozen=True)
class _Evidence:
    """What the detector said of one hand, kept in the result (and read back by :func:`refit`)."""

    keypoints_px: np.ndarray  # [21, 2] in the photo
    box: float  # the keypoints' box size (px)
    right_score: float
    palm_score: float
    presence: float
    contrast_stretched: bool
    side_source: str  # where the side came from: "landmarks" or "request"
    arm_side: str | None  # the side of the arm the body puts the hand on (None: no body seen there)


def _hand_result(
    image: np.ndarray, model: PianoModel, ctx: RgbContext, kmap: KeypointMap, camera: Camera, fit: FitResult,
    kp: np.ndarray, world: np.ndarray, hand_side: str, evidence: _Evidence, render: bool,
) -> HandResult:  # fmt: skip
    """The :class:`HandResult` of a fit to one hand's keypoints (``kp``, ``world``: as a right hand)."""
    sigma = joint_sigma_mm(ctx.fitter, kmap, camera, kp, world, fit, ctx.noise)  # mirroring keeps it
    flip = _FLIP if hand_side == "left" else np.ones(3)
    joints = fit.joints * flip
    vertices = fit.vertices * flip
    errors = reprojection_error_px(kmap, camera, joints, evidence.keypoints_px)
    box = evidence.box
    excess = limit_excess(theta_to_angles(ctx.fitter.frames, fit.theta), ctx.fitter.limits)
    height, width = image.shape[:2]
    extras: Diagnostics = {
        "keypoints_2d_px": evidence.keypoints_px,
        "fitted_keypoints_2d_px": camera.project(kmap(joints)),
        "joints_2d_px": camera.project(joints),
        "world_keypoints_mm": world * flip - (world * flip).mean(axis=0),
        "joint_sigma_mm": sigma,
        "reprojection_error_px": float(errors.mean()),
        "reprojection_error_px_at_256": float(errors.mean() * REFERENCE_BOX_PX / box),
        "hand_box_px": box,
        "right_score": evidence.right_score,
        "palm_score": evidence.palm_score,
        "camera": {
            "fx": camera.fx,
            "fy": camera.fy,
            "cx": camera.cx,
            "cy": camera.cy,
            "width": width,
            "height": height,
            "focal_source": camera.focal_source,
        },
        "anatomy": {
            "joint_limit_excess_deg_max": float(np.degrees(excess.max())),
            "beta_over_sigma_max": float(np.max(np.abs(fit.beta) / ctx.fitter.beta_sigma)),
        },
        "fit_iterations": fit.iterations,
        "contrast_stretched": evidence.contrast_stretched,
        "quality": fit_quality(world, kmap(fit.joints), evidence.presence),
        "side_source": evidence.side_source,
        "arm_side": evidence.arm_side,
    }
    mark_side(extras["quality"], hand_side, evidence.arm_side)
    result = HandResult(
        side=hand_side,
        confidence=float(evidence.presence),
        beta=fit.beta,
        theta=fit.theta,
        translation_mm=fit.trans,
        joints=joints,
        vertices=vertices,
        frame="camera_mm",
        mirror=MIRROR.copy() if hand_side == "left" else np.eye(4),
        extras=extras,
    )
    if render:
        # the mirrored mesh of a left hand has its winding reversed
        labels, depth = rasterize(vertices, model.faces, ctx.face_values, camera, cull=-1 if hand_side == "left" else 1)
        result.artifacts["label_image"] = labels
        result.artifacts["inverse_depth_image"] = depth
        result.artifacts["overlay"] = draw_overlay(image, [result], model, ctx, labels=labels)
    return result


def _anchors(model: PianoModel, result: HandResult, flip: np.ndarray, targets: dict, reject_fingers: tuple[str, ...]
             ) -> dict[int, np.ndarray] | None:  # fmt: skip
    """The joints a correction leaves alone, where they were (layer frame): those of the fingers neither dragged
    nor rejected, and the carpal joint."""
    if not targets:
        return None
    finger = np.array([model.finger_of_joint(j) for j in range(len(model.joint_names))])
    moved = {int(finger[j]) for j in targets} | {FINGER_NAMES.index(f) + 1 for f in reject_fingers}
    return {j: np.asarray(result.joints[j]) * flip for j in range(len(finger))
            if j not in targets and (finger[j] not in moved or finger[j] == 0)}  # fmt: skip


REFIT_MAX_ITER = 30  # a correction can move a finger far from where the first fit left it
# The detector's keypoints of each finger (MediaPipe order: 0 the wrist, then four per finger, thumb first).
FINGER_KEYPOINTS = {name: range(1 + 4 * k, 5 + 4 * k) for k, name in enumerate(FINGER_NAMES)}


def refit(
    image: np.ndarray,
    result: HandResult,
    models: RgbModels,
    model: PianoModel,
    *,
    joints: dict[int, np.ndarray] | None = None,
    reject_fingers: tuple[str, ...] = (),
    context: RgbContext | None = None,
    render: bool = True,
) -> HandResult:
    """``result`` (a hand of :func:`predict` on ``image``) fitted again to its own detector keypoints (kept in
    its ``extras``) with a person's corrections: ``joints`` (joint index -> where it is, ``camera_mm``) held to
    :data:`piano.rgb.fit.JOINT_TARGET_SIGMA_MM` (the detector's keypoint at each is set aside, and the
    joints of the other fingers are anchored where they were, :func:`_anchors`), and the keypoints of
    ``reject_fingers`` (finger names,
    :data:`piano.model.FINGER_NAMES`) ignored. Starts from the result's own parameters.

    Raises:
        InvalidInputError: ``bad_refit`` for an unknown finger or joint, or a result without keypoints.
    """
    e = result.extras
    if "keypoints_2d_px" not in e or "camera" not in e:
        raise InvalidInputError("this hand has no detector keypoints to refit to", code="bad_refit")
    unknown = [f for f in reject_fingers if f not in FINGER_KEYPOINTS]
    if unknown:
        raise InvalidInputError(f"unknown finger(s) {unknown}; fingers are {list(FINGER_NAMES)}", code="bad_refit")
    ctx = context or RgbContext(model)
    camera = _camera_of(result)
    flip = _FLIP if result.side == "left" else np.ones(3)
    keypoints_px = np.asarray(e["keypoints_2d_px"], dtype=np.float64)
    kp = camera.mirrored_pixels(keypoints_px) if result.side == "left" else keypoints_px
    world = np.asarray(e["world_keypoints_mm"], dtype=np.float64) * flip
    weights = np.ones(len(kp))
    for finger in reject_fingers:
        weights[list(FINGER_KEYPOINTS[finger])] = 0.0
    targets = {int(j): np.asarray(p, dtype=np.float64) * flip for j, p in (joints or {}).items()}
    # A joint placed by hand overrules the detector's keypoint there (the keypoint it weighs most in).
    keypoint_of_joint = np.argmax(np.abs(models.keypoint_map.matrix), axis=0)
    for j in targets:
        weights[keypoint_of_joint[j]] = 0.0
    fit = fit_keypoints(ctx.fitter, models.keypoint_map, camera, kp, world, np.asarray(result.theta),
                        np.asarray(result.beta), ctx.noise, keypoint_weights=weights, max_iter=REFIT_MAX_ITER,
                        trans=np.asarray(result.translation_mm), joint_targets=targets,
                        joint_anchors=_anchors(model, result, flip, targets, reject_fingers))  # fmt: skip
    evidence = _Evidence(keypoints_px, float(e["hand_box_px"]), float(e["right_score"]), float(e["palm_score"]),
                         float(result.confidence), bool(e.get("contrast_stretched", False)),
                         str(e.get("side_source", "landmarks")), e.get("arm_side"))  # fmt: skip
    return _hand_result(image, model, ctx, models.keypoint_map, camera, fit, kp, world, result.side, evidence, render)


def label_image(results: list[HandResult], model: PianoModel, camera: Camera | None = None) -> np.ndarray:
    """One label image for all hands of a photo (nearest bone per pixel across hands), ``[H, W]`` uint8."""
    layers = []
    for r in results:
        if "inverse_depth_image" in r.artifacts:
            layers.append((r.artifacts["label_image"], r.artifacts["inverse_depth_image"]))
        else:
            cam = camera or _camera_of(r)
            values = (model.vertex_bone[model.faces[:, 0]] + 1).astype(np.uint8)
            layers.append(rasterize(r.vertices, model.faces, values, cam, cull=-1 if r.side == "left" else 1))
    return composite(layers)


def _camera_of(result: HandResult) -> Camera:
    c = result.extras["camera"]
    return Camera(c["width"], c["height"], c["fx"], c["fy"], c["cx"], c["cy"], c["focal_source"])


def draw_overlay(
    image: np.ndarray,
    results: list[HandResult],
    model: PianoModel,
    context: RgbContext | None = None,
    *,
    labels: np.ndarray | None = None,
) -> np.ndarray:
    """The photo with the hands' bones blended in, their PIANO skeletons (white) and detector keypoints (red)."""
    ctx = context or RgbContext(model)
    if labels is None:
        labels = label_image(results, model)
    skeletons = [(r.extras["joints_2d_px"], ctx.bone_edges) for r in results]
    points = [r.extras["keypoints_2d_px"] for r in results]
    return overlay(image, labels, model.bone_colours, skeletons=skeletons, points=points)


def read_photo(path: str | Path) -> tuple[np.ndarray, dict[int, Any]]:
    """A JPEG/PNG file as (RGB ``uint8 [H, W, 3]`` with its EXIF orientation applied, flat EXIF tags).

    Raises:
        InvalidInputError: the file cannot be read or decoded as an image.
    """
    from PIL import Image

    try:
        with Image.open(path) as img:
            return photo_pixels(img)
    except (OSError, ValueError, SyntaxError, Image.DecompressionBombError) as exc:
        raise InvalidInputError(f"cannot read {path} as a photo: {exc}", code="unreadable_image") from None


def photo_pixels(img: Any) -> tuple[np.ndarray, dict[int, Any]]:
    """An opened PIL image as (RGB ``uint8 [H, W, 3]`` with its EXIF orientation applied, flat EXIF tags for the
    focal length); what :func:`read_photo` and the service's decoder both use."""
    from PIL import ImageOps

    img.load()
    exif = exif_tags(img)
    upright = ImageOps.exif_transpose(img)
    if upright.mode.startswith("I"):
        # 16-bit greyscale (I;16*, or I from some PNGs): PIL's convert would clip every value above 255 to white.
        grey = np.rint(np.clip(np.asarray(upright, dtype=np.float64), 0.0, 65535.0) / 257.0).astype(np.uint8)
        return np.repeat(grey[:, :, None], 3, axis=2), exif
    return np.asarray(upright.convert("RGB"), dtype=np.uint8), exif


def process_photo(
    path: str | Path,
    out_dir: str | Path,
    models: RgbModels,
    model: PianoModel,
    *,
    context: RgbContext | None = None,
    side: str = "auto",
    focal_px: float | None = None,
) -> dict:
    """Run :func:`predict` on one photo file and write ``<stem>.json``, ``<stem>_hand<k>.glb`` per hand (bones in
    camera space, metres), ``<stem>_labels.png`` (bone id + 1 per pixel, all hands, the photo's size) and
    ``<stem>_overlay.png``.

    A photo without a hand writes only ``<stem>.json`` with ``{"error": "no_hand_detected", ...}``.
    Returns the JSON written (plus ``"files"``).

    Raises:
        InvalidInputError: unreadable image, bad ``side`` or ``focal_px`` (nothing written).
    """
    import json
    import time

    from PIL import Image

    from piano.io.mesh import bones_to_glb

    path, out_dir = Path(path), Path(out_dir)
    t0 = time.perf_counter()
    image, exif = read_photo(path)
    ctx = context or RgbContext(model)
    out_dir.mkdir(parents=True, exist_ok=True)
    stem = path.stem
    try:
        hands = predict(image, models, model, focal_px=focal_px, exif=exif, context=ctx, side=side)
    except NoHandFoundError as exc:
        record: dict[str, Any] = {"input": str(path), "error": exc.code, "detail": exc.message}
        (out_dir / f"{stem}.json").write_text(json.dumps(record, indent=1))
        return record | {"files": [f"{stem}.json"]}
    files = [f"{stem}.json", f"{stem}_labels.png", f"{stem}_overlay.png"]
    labels = label_image(hands, model)
    Image.fromarray(labels).save(out_dir / files[1])
    Image.fromarray(draw_overlay(image, hands, model, ctx, labels=labels)).save(out_dir / files[2])
    for k, hand in enumerate(hands):
        files.append(f"{stem}_hand{k}.glb")
        (out_dir / files[-1]).write_bytes(bones_to_glb(model, hand.vertices, hand.joints, name=f"{stem}_hand{k}"))
    record = {
        "input": str(path),
        "image_size": [int(image.shape[1]), int(image.shape[0])],
        "hands": [result_to_json(h, model) for h in hands],
        "seconds": time.perf_counter() - t0,
    }
    (out_dir / files[0]).write_text(json.dumps(record, indent=1))
    return record | {"files": files}
