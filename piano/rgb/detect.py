"""Hand detection and 21 hand keypoints with the MediaPipe Hands models (palm detector + landmark model).

The two networks (``palm_detection_full`` and ``hand_landmark_full`` from the ``mediapipe==0.10.14`` wheel,
converted to ONNX at set-up time by ``model_export.rgb.convert``) are called only through
:class:`piano.runtime.Infer`; everything around them is re-implemented here in numpy, following the
MediaPipe Hands graph (palm detection -> rotated hand ROI -> landmarks):

* Palm detector input: the whole photo letterboxed (aspect kept, zero border) into 192x192, RGB in [0, 1].
  2016 SSD anchors (strides 8, 16, 16, 16; two anchors per cell; fixed unit size), boxes and 7 palm keypoints
  decoded relative to the anchors, sigmoid scores, score threshold 0.5, weighted non-maximum suppression
  (IoU 0.3).
* Hand ROI from a palm: rotated so that the wrist -> middle-finger-base vector points up, shifted half a box
  towards the fingers, square, 2.6 times the palm box.
* Landmark model input: the ROI warped to 224x224 (bilinear, edge-replicated border), RGB in [0, 1]. Outputs:
  21 keypoints (x, y in crop pixels, z relative depth), hand presence, handedness and 21 metric "world"
  keypoints (metres, origin at the hand's centre, rotated back into the image axes).
* Optionally a second landmark pass on the ROI derived from the first pass's keypoints (MediaPipe's
  tracking ROI: rotated box around wrist/bases/PIP joints, scale 2.0, shift 0.1 towards the fingers),
  which centres the crop on the hand rather than on the palm.

Handedness: the landmark model was trained on mirrored (selfie) images and its label is the mirror image's;
on an ordinary photo its "left" score is the probability of a *right* hand, which is how it is read here.

Keypoint order (MediaPipe / OpenPose): 0 wrist; thumb 1 CMC, 2 MCP, 3 IP, 4 tip; index 5 MCP, 6 PIP, 7 DIP,
8 tip; middle 9-12; ring 13-16; little 17-20.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from PIL import Image

from piano.errors import InvalidInputError
from piano.runtime import Infer

PALM_SIZE = 192
LANDMARK_SIZE = 224
N_KEYPOINTS = 21
KEYPOINT_NAMES = (
    "wrist",
    "thumb_cmc", "thumb_mcp", "thumb_ip", "thumb_tip",
    "index_mcp", "index_pip", "index_dip", "index_tip",
    "middle_mcp", "middle_pip", "middle_dip", "middle_tip",
    "ring_mcp", "ring_pip", "ring_dip", "ring_tip",
    "little_mcp", "little_pip", "little_dip", "little_tip",
)  # fmt: skip
# Bones of the 21-keypoint skeleton (parent, child), for drawing.
KEYPOINT_EDGES = (
    (0, 1), (1, 2), (2, 3), (3, 4), (0, 5), (5, 6), (6, 7), (7, 8), (0, 9), (9, 10), (10, 11), (11, 12),
    (0, 13), (13, 14), (14, 15), (15, 16), (0, 17), (17, 18), (18, 19), (19, 20), (5, 9), (9, 13), (13, 17),
)  # fmt: skip

PALM_INPUT, PALM_BOXES, PALM_SCORES = "input_1", "Identity", "Identity_1"
LM_INPUT, LM_SCREEN, LM_PRESENCE, LM_HANDEDNESS, LM_WORLD = (
    "input_1",
    "Identity",
    "Identity_1",
    "Identity_2",
    "Identity_3",
)

_MIN_SCORE = 0.5
# Photos with a longer side of at least this many pixels (the detector sees them at 1/7 or less) are also
# searched tile by tile (three tiles along the longer side, :func:`tiles`; neighbours overlapping by a quarter):
# small hands in large scenes. On the large tuning photos 2x2 grids found 1 of the hands that only tiles find,
# 3x3 grids 3, and 2x2 with 3x3 (13 detector passes) nothing more than 3x3 alone (9); 3x2 grids on 16:9
# photos (6 passes, tiles seen larger) found 3 as well, one of them another.
TILE_MIN_SIDE_PX = 1280
TILE_GRIDS = (3,)
TILE_OVERLAP = 0.25
# A palm box of this share of the photo's longer side (a hand of about a sixth of it) makes the photo a close-up:
# no tiles (on the tuning photos: the two hands of a portrait, 0.1 s of tiles saved, nothing lost).
CLOSE_UP_PALM = 1 / 16
_NMS_IOU = 0.3
# Palm crops whose centres lie closer than this fraction of the crop size find the same hand (two distinct
# hands' crops lie at least ~0.7 crop sizes apart in the sample photos; duplicates 0.03-0.05).
_DUPLICATE_CENTRE = 0.2
_PALM_ROI_SCALE, _PALM_ROI_SHIFT_Y = 2.6, -0.5
_LM_ROI_SCALE, _LM_ROI_SHIFT_Y = 2.0, -0.1
_LM_ROI_POINTS = (0, 1, 2, 3, 5, 6, 9, 10, 13, 14, 17, 18)  # wrist, thumb base joints, finger MCP and PIP joints

# Greyscale captures. The palm detector leans on skin colour: on a greyscale photo its scores drop (hands of the
# tuning photos from 0.7-0.9 to 0.3-0.6 or nothing), while the landmark model still scores the same crops 0.95+.
# So a greyscale photo is searched twice, as it is and with its brightness painted in an average skin colour
# (R:G:B below; on the tuning photos it finds 16 hands where the grey photo gives 5), and palms down to
# GREY_MIN_PALM_SCORE are tried; one under the usual threshold is kept only when the landmark model is sure of
# a hand in its crop (RESCUE_MIN_PRESENCE; the false palms' crops scored below 0.5 there).
SKIN_TINT = (1.0, 0.7, 0.55)
GREY_MIN_PALM_SCORE = 0.25
RESCUE_MIN_PRESENCE = 0.9
# At most this many palms under the usual threshold go to the landmark model (a busy greyscale street scene
# gives a dozen, each crop a landmark pass; the rescued hands of the tuning photos were among the first four).
RESCUE_MAX = 4
# A photo whose channels differ by no more than this (99th percentile of |R-G| + |G-B|) is greyscale: JPEG
# chroma noise of greyscale captures stays under 8, colour photos of the tuning set reach 60 or more.
GREY_MAX_CHROMA = 12


@dataclass(frozen=True)
class PalmDetection:
    """One palm found by the detector, in image pixels."""

    score: float
    box: np.ndarray  # [4] x_center, y_center, width, height
    keypoints: np.ndarray  # [7, 2] palm keypoints (0 wrist centre, 2 middle-finger base, ...)


@dataclass(frozen=True)
class HandRoi:
    """A rotated square crop of the photo, in pixels; ``rotation`` (radians) turns the crop's up axis."""

    center: np.ndarray  # [2]
    size: float
    rotation: float

    def crop_to_image(self, out_size: int) -> np.ndarray:
        """2x3 affine mapping crop pixel coordinates (0..out_size) to image pixel coordinates."""
        c, s = math.cos(self.rotation), math.sin(self.rotation)
        k = self.size / out_size
        a = np.array([[c * k, -s * k], [s * k, c * k]])
        offset = self.center - a @ np.array([out_size / 2.0, out_size / 2.0])
        return np.concatenate([a, offset[:, None]], axis=1)


@dataclass
class HandKeypoints:
    """The 21 keypoints of one hand as the landmark model gives them."""

    keypoints_px: np.ndarray  # [21, 2] image pixels (x right, y down)
    depth_px: np.ndarray  # [21] relative depth in the same pixel scale (smaller = nearer), wrist-relative
    world_m: np.ndarray  # [21, 3] metric keypoints (metres, image-aligned axes, origin at the hand centre)
    presence: float  # hand presence score of the landmark model
    right_score: float  # probability that this is a right hand (ordinary, unmirrored photo)
    palm_score: float
    roi: HandRoi
    extras: dict = field(default_factory=dict)

    @property
    def side(self) -> str:
        return "right" if self.right_score >= 0.5 else "left"

    def box_size(self) -> float:
        """Side of the keypoints' axis-aligned bounding square (pixels), the scale for pixel error bounds."""
        span = self.keypoints_px.max(axis=0) - self.keypoints_px.min(axis=0)
        return float(max(span.max(), 1.0))


def ssd_anchors() -> np.ndarray:
    """``[2016, 2]`` anchor centres (normalised 0..1) of the palm detector, in its output order."""
    centres = []
    for stride, per_cell in ((8, 2), (16, 6)):  # layers of equal stride share a grid: 1 + 3 layers of stride 16
        n = PALM_SIZE // stride
        ys, xs = np.meshgrid((np.arange(n) + 0.5) / n, (np.arange(n) + 0.5) / n, indexing="ij")
        grid = np.stack([xs.ravel(), ys.ravel()], axis=1)
        centres.append(np.repeat(grid, per_cell, axis=0))
    return np.concatenate(centres, axis=0)


_ANCHORS = ssd_anchors()


def warp_bilinear(
    image: np.ndarray,
    dst_to_src: np.ndarray,
    out_hw: tuple[int, int],
    *,
    replicate: bool,
    pil_image: Image.Image | None = None,
) -> np.ndarray:
    """Sample ``image`` (uint8 HxWx3) at ``dst_to_src @ (u, v, 1)`` for every output pixel, bilinearly.

    Returns float32 ``[h, w, 3]`` in 0..1. Outside the image: edge pixels (``replicate``) or black. Pixel
    centres at integer coordinates (OpenCV's ``warpAffine`` convention, which MediaPipe uses), no
    anti-aliasing on downscaling (as there). Runs PIL's affine transform, on ``pil_image`` (the same photo,
    converted once by the caller) when the output stays inside the image or the border is black, else on
    the covered region padded with edge pixels.
    """
    h, w = out_hw
    m = np.asarray(dst_to_src, dtype=np.float64)
    corners = np.array([[0, 0, 1], [w, 0, 1], [0, h, 1], [w, h, 1]], dtype=np.float64) @ m.T
    ih, iw = image.shape[:2]
    lo = np.floor(corners.min(axis=0)).astype(int) - 2
    hi = np.ceil(corners.max(axis=0)).astype(int) + 3
    inside = lo[0] >= 0 and lo[1] >= 0 and hi[0] <= iw and hi[1] <= ih
    if replicate and not inside:
        x0, y0 = int(lo[0]), int(lo[1])
        xs = np.clip(np.arange(lo[0], hi[0]), 0, iw - 1)
        ys = np.clip(np.arange(lo[1], hi[1]), 0, ih - 1)
        src = Image.fromarray(np.ascontiguousarray(image[ys[:, None], xs[None, :]]))
    else:
        x0 = y0 = 0
        src = pil_image if pil_image is not None else Image.fromarray(np.ascontiguousarray(image))
    # PIL samples output pixel centres (u + 0.5) and puts input pixel centres at +0.5: shift both ways.
    a = m[:, :2]
    t = m[:, 2] + 0.5 - a @ np.array([0.5, 0.5]) - np.array([x0, y0])
    coeffs = (a[0, 0], a[0, 1], t[0], a[1, 0], a[1, 1], t[1])
    out = src.transform((w, h), Image.Transform.AFFINE, coeffs, resample=Image.Resampling.BILINEAR, fillcolor=(0, 0, 0))
    return np.asarray(out, dtype=np.float32) * np.float32(1.0 / 255.0)


def palm_input(image: np.ndarray, pil_image: Image.Image | None = None) -> tuple[np.ndarray, float, np.ndarray]:
    """Letterbox the photo into the detector's 192x192 input.

    Returns ``(tensor [192, 192, 3] float32, scale, offset)`` with image px = (input px - offset) / scale.
    """
    ih, iw = image.shape[:2]
    scale = PALM_SIZE / max(ih, iw)
    offset = np.array([(PALM_SIZE - iw * scale) / 2.0, (PALM_SIZE - ih * scale) / 2.0])
    # input pixel (u, v) -> image pixel ((u, v) - offset) / scale, as the rectangle-to-rectangle warp does
    dst_to_src = np.array([[1 / scale, 0, -offset[0] / scale], [0, 1 / scale, -offset[1] / scale]])
    tensor = warp_bilinear(image, dst_to_src, (PALM_SIZE, PALM_SIZE), replicate=False, pil_image=pil_image)
    return tensor, scale, offset


def decode_palms(raw_boxes: np.ndarray, raw_scores: np.ndarray, min_score: float = _MIN_SCORE) -> list[PalmDetection]:
    """Decode one image's detector output (``[2016, 18]``, ``[2016, 1]``) into palms in 192-px input coordinates."""
    logits = np.clip(raw_scores.reshape(-1).astype(np.float64), -100.0, 100.0)
    scores = 1.0 / (1.0 + np.exp(-logits))
    keep = np.flatnonzero(scores >= min_score)
    if keep.size == 0:
        return []
    raw = raw_boxes.reshape(-1, 18)[keep].astype(np.float64)
    anchors = _ANCHORS[keep] * PALM_SIZE
    centre = raw[:, 0:2] + anchors
    size = raw[:, 2:4]
    keypoints = raw[:, 4:18].reshape(-1, 7, 2) + anchors[:, None, :]
    return _weighted_nms(scores[keep], np.concatenate([centre, size], axis=1), keypoints)


def _iou(box: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    lo = np.maximum(box[:2] - box[2:] / 2, boxes[:, :2] - boxes[:, 2:] / 2)
    hi = np.minimum(box[:2] + box[2:] / 2, boxes[:, :2] + boxes[:, 2:] / 2)
    inter = np.prod(np.clip(hi - lo, 0.0, None), axis=1)
    union = np.prod(box[2:]) + np.prod(boxes[:, 2:], axis=1) - inter
    return inter / np.maximum(union, 1e-12)


def _weighted_nms(scores: np.ndarray, boxes: np.ndarray, keypoints: np.ndarray) -> list[PalmDetection]:
    """MediaPipe's weighted NMS: each kept palm is the score-weighted mean of the candidates it suppresses."""
    order = np.argsort(-scores, kind="stable")
    remaining = order
    out: list[PalmDetection] = []
    while remaining.size:
        top = remaining[0]
        overlap = _iou(boxes[top], boxes[remaining])
        group = remaining[overlap > _NMS_IOU]
        group = group if group.size else remaining[:1]
        w = scores[group][:, None]
        box = (boxes[group] * w).sum(axis=0) / w.sum()
        kps = (keypoints[group] * w[:, :, None]).sum(axis=0) / w.sum()
        out.append(PalmDetection(score=float(scores[top]), box=box, keypoints=kps))
        remaining = remaining[overlap <= _NMS_IOU]
    return out


def _normalize_angle(a: float) -> float:
    return a - 2 * math.pi * math.floor((a + math.pi) / (2 * math.pi))


def roi_from_palm(palm: PalmDetection) -> HandRoi:
    """The hand crop MediaPipe derives from a palm detection (image pixels)."""
    (x0, y0), (x1, y1) = palm.keypoints[0], palm.keypoints[2]
    rotation = _normalize_angle(math.pi / 2 - math.atan2(-(y1 - y0), x1 - x0))
    return _transform_rect(palm.box[:2], palm.box[2], palm.box[3], rotation, _PALM_ROI_SCALE, _PALM_ROI_SHIFT_Y)


def roi_from_keypoints(keypoints_px: np.ndarray) -> HandRoi:
    """The hand crop MediaPipe derives from a previous set of 21 keypoints (image pixels)."""
    k = keypoints_px
    x0, y0 = k[0]
    x1, y1 = ((k[5] + k[13]) / 2 + k[9]) / 2
    rotation = _normalize_angle(math.pi / 2 - math.atan2(-(y1 - y0), x1 - x0))
    pts = k[list(_LM_ROI_POINTS)]
    c, s = math.cos(rotation), math.sin(rotation)
    # box of the points in the crop's rotated frame
    local = (pts - pts.mean(axis=0)) @ np.array([[c, -s], [s, c]])  # rotate by -rotation
    lo, hi = local.min(axis=0), local.max(axis=0)
    mid = (lo + hi) / 2
    centre = pts.mean(axis=0) + np.array([[c, -s], [s, c]]) @ mid
    width, height = hi - lo
    return _transform_rect(centre, width, height, rotation, _LM_ROI_SCALE, _LM_ROI_SHIFT_Y)


def _transform_rect(centre, width: float, height: float, rotation: float, scale: float, shift_y: float) -> HandRoi:
    c, s = math.cos(rotation), math.sin(rotation)
    shifted = np.asarray(centre, dtype=np.float64) + np.array([-height * shift_y * s, height * shift_y * c])
    return HandRoi(center=shifted, size=float(max(width, height) * scale), rotation=rotation)


def landmark_input(image: np.ndarray, roi: HandRoi, pil_image: Image.Image | None = None) -> np.ndarray:
    """The landmark model's 224x224 input for one ROI (float32, 0..1)."""
    size = (LANDMARK_SIZE, LANDMARK_SIZE)
    return warp_bilinear(image, roi.crop_to_image(LANDMARK_SIZE), size, replicate=True, pil_image=pil_image)


def decode_landmarks(screen: np.ndarray, world: np.ndarray, roi: HandRoi) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Crop landmarks ``[63]`` and world landmarks ``[63]`` -> (image px [21, 2], depth px [21], world m [21, 3])."""
    pts = screen.reshape(N_KEYPOINTS, 3).astype(np.float64)
    m = roi.crop_to_image(LANDMARK_SIZE)
    px = pts[:, :2] @ m[:, :2].T + m[:, 2]
    depth = pts[:, 2] * roi.size / LANDMARK_SIZE
    c, s = math.cos(roi.rotation), math.sin(roi.rotation)
    w = world.reshape(N_KEYPOINTS, 3).astype(np.float64)
    world_rot = np.stack([c * w[:, 0] - s * w[:, 1], s * w[:, 0] + c * w[:, 1], w[:, 2]], axis=1)
    return px, depth, world_rot


def _check_image(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise InvalidInputError(f"expected an RGB image as uint8 [H, W, 3], got {image.dtype} {list(image.shape)}")
    if min(image.shape[:2]) < 16:
        raise InvalidInputError(f"image of {image.shape[1]}x{image.shape[0]} px is too small to hold a hand")
    return np.ascontiguousarray(image)


def detect_palms(
    image: np.ndarray,
    palm_model: Infer,
    min_score: float = _MIN_SCORE,
    pil_image: Image.Image | None = None,
    tile_grids: tuple[int, ...] = (),
    views: tuple[np.ndarray, ...] = (),
) -> list[PalmDetection]:
    """Run the palm detector on one photo; palms in image pixels, best first.

    ``tile_grids``: also run it on each tile of an ``n x n`` grid of overlapping tiles (:func:`tiles`) for each
    ``n``, and merge every palm found by MediaPipe's weighted NMS: the detector sees the whole photo at 192 px,
    where a hand smaller than about a tenth of the photo's longer side has too few pixels to be found. The
    tiles are skipped when the whole photo shows a close-up hand (:func:`_close_up`).
    ``views``: other renderings of the same photo (same size, e.g. :func:`skin_tinted`), searched whole and
    merged with the photo's palms; with views, only the last view is tiled (a pass costs as much as the
    rest of a one-hand photo's work: each tiling is paid once)."""
    image = _check_image(image)
    palms = _palms_in(image, palm_model, min_score, pil_image)
    for view in views:
        view = _check_image(view)
        if view.shape != image.shape:
            raise InvalidInputError(f"a view of {list(view.shape)} px is not the photo's {list(image.shape)}")
        palms += _palms_in(view, palm_model, min_score)
    if tile_grids and not _close_up(palms, image.shape[:2]):
        source = views[-1] if views else image
        for n in tile_grids:
            for y, x, h, w in tiles(image.shape[0], image.shape[1], n):
                found = _palms_in(np.ascontiguousarray(source[y : y + h, x : x + w]), palm_model, min_score)
                shift = np.array([x, y], dtype=np.float64)
                palms += [PalmDetection(p.score, np.concatenate([p.box[:2] + shift, p.box[2:]]),
                                        p.keypoints + shift) for p in found]  # fmt: skip
    if not (tile_grids or views) or not palms:
        return palms
    return _weighted_nms(np.array([p.score for p in palms]), np.stack([p.box for p in palms]),
                         np.stack([p.keypoints for p in palms]))  # fmt: skip


def _close_up(palms: list[PalmDetection], shape: tuple[int, int]) -> bool:
    """A palm of the usual score whose box spans :data:`CLOSE_UP_PALM` of the photo's longer side or more: a
    close-up, where another hand small enough to need tiles would be a background one."""
    return any(p.score >= _MIN_SCORE and max(p.box[2:]) >= CLOSE_UP_PALM * max(shape) for p in palms)


def sample_pixels(image: np.ndarray, side: int = 128) -> np.ndarray:
    """A regular subsample of the photo's pixels, at most ``side`` per axis (a view, not a copy)."""
    h, w = image.shape[:2]
    return image[:: -(-h // side), :: -(-w // side)]


def is_greyscale(image: np.ndarray) -> bool:
    """True for a greyscale capture stored as RGB: its channels agree to within :data:`GREY_MAX_CHROMA`
    (99th percentile of ``|R - G| + |G - B|`` over :func:`sample_pixels`)."""
    sub = sample_pixels(image).astype(np.int16)
    chroma = np.abs(sub[..., 0] - sub[..., 1]) + np.abs(sub[..., 1] - sub[..., 2])
    return bool(np.percentile(chroma, 99) <= GREY_MAX_CHROMA)


def skin_tinted(image: np.ndarray) -> np.ndarray:
    """The photo's brightness painted in :data:`SKIN_TINT` (uint8 RGB of the same size): gives a greyscale
    capture back the skin colour the palm detector expects (everything else turns skin-coloured too; the
    landmark model, which does not need the colour, decides which crops hold a hand)."""
    # Through a table per channel of the 766 channel sums (the same float32 arithmetic once per sum instead of per
    # pixel: a 1920x1200 photo takes 7 ms instead of 40).
    image = np.asarray(image)
    total = image[..., 0].astype(np.uint16) + image[..., 1] + image[..., 2]
    return np.stack([np.take(channel, total) for channel in _SKIN_TABLE], axis=-1)


_SKIN_TABLE = np.ascontiguousarray(
    np.clip(
        np.asarray(SKIN_TINT, dtype=np.float32)[:, None] * (np.arange(766, dtype=np.float32) / np.float32(3.0)), 0, 255
    ).astype(np.uint8)
)  # [3, 766]: per channel, the tinted value of each channel sum


def tiles(height: int, width: int, n: int, overlap: float = TILE_OVERLAP) -> list[tuple[int, int, int, int]]:
    """``(y, x, h, w)`` of a grid of tiles covering the photo, ``n`` along its longer side and as few along
    the shorter as keep the tiles no longer that way than the other, neighbours overlapping by ``overlap`` of
    a tile (so that a hand on a tile border lies whole in one of them).

    The detector letterboxes each tile into a square: square-ish tiles waste none of its input, so a 16:9
    photo takes a 3x2 grid, whose tiles the detector sees at a larger scale than those of a 3x3 grid."""
    long_side, short_side = max(height, width), min(height, width)
    t_long = long_side / (n - (n - 1) * overlap)
    m = max(1, int(np.ceil((short_side / t_long - overlap) / (1 - overlap) - 1e-9)))
    rows, cols = (n, m) if height >= width else (m, n)
    th = int(np.ceil(height / (rows - (rows - 1) * overlap)))
    tw = int(np.ceil(width / (cols - (cols - 1) * overlap)))
    ys = np.linspace(0, height - th, rows).round().astype(int)
    xs = np.linspace(0, width - tw, cols).round().astype(int)
    return [(int(y), int(x), th, tw) for y in ys for x in xs]


def _palms_in(image: np.ndarray, palm_model: Infer, min_score: float, pil_image: Image.Image | None = None
              ) -> list[PalmDetection]:  # fmt: skip
    tensor, scale, offset = palm_input(image, pil_image)
    out = palm_model({PALM_INPUT: tensor[None]})
    palms = decode_palms(out[PALM_BOXES][0], out[PALM_SCORES][0], min_score)
    return [
        PalmDetection(
            score=p.score,
            box=np.concatenate([(p.box[:2] - offset) / scale, p.box[2:] / scale]),
            keypoints=(p.keypoints - offset) / scale,
        )
        for p in palms
    ]


def run_landmarks(
    image: np.ndarray, rois: list[HandRoi], landmark_model: Infer, pil_image: Image.Image | None = None
) -> list[tuple]:
    """One batched landmark-model call for all ROIs; per ROI (px, depth, world, presence, right_score)."""
    if not rois:
        return []
    batch = np.stack([landmark_input(image, roi, pil_image) for roi in rois])
    out = landmark_model({LM_INPUT: batch})
    results = []
    for k, roi in enumerate(rois):
        px, depth, world = decode_landmarks(out[LM_SCREEN][k], out[LM_WORLD][k], roi)
        # the model's score is P(left) of the mirror image = P(right) of this photo (see the module docstring)
        results.append(
            (px, depth, world, float(out[LM_PRESENCE][k].reshape(-1)[0]), float(out[LM_HANDEDNESS][k].reshape(-1)[0]))
        )
    return results


def detect_hands(
    image: np.ndarray,
    palm_model: Infer,
    landmark_model: Infer,
    *,
    max_hands: int = 6,
    min_palm_score: float = _MIN_SCORE,
    min_presence: float = 0.5,
    refine_roi: bool = True,
    tile_grids: tuple[int, ...] | None = None,
    greyscale: bool | None = None,
) -> list[HandKeypoints]:
    """Every hand in the photo with its 21 keypoints, best palm score first (may be empty).

    ``tile_grids``: the tilings :func:`detect_palms` also searches; None: :data:`TILE_GRIDS` for photos whose
    longer side is at least :data:`TILE_MIN_SIDE_PX`, none for smaller ones. Palms found only in a tile are
    kept when the landmark model finds a hand in their crop (``min_presence``), as every palm is.

    ``greyscale`` (None: :func:`is_greyscale`): the palm detector also searches the :func:`skin_tinted`
    photo, and palms from :data:`GREY_MIN_PALM_SCORE` up are tried, those under ``min_palm_score`` kept only
    when the landmark model's presence reaches :data:`RESCUE_MIN_PRESENCE`. The landmark model always sees
    the photo itself. Each hand's ``extras["greyscale"]`` says whether this search was used.

    ``refine_roi`` runs the landmark model a second time on the crop centred on the first pass's keypoints.
    Hands whose keypoint boxes overlap by more than half (the same hand found from two palms) are merged
    into the one with the higher presence score.
    """
    image = _check_image(image)
    pil_image = Image.fromarray(image)  # converted once for all crops
    if tile_grids is None:
        tile_grids = TILE_GRIDS if max(image.shape[:2]) >= TILE_MIN_SIDE_PX else ()
    if greyscale is None:
        greyscale = is_greyscale(image)
    views = (skin_tinted(image),) if greyscale else ()
    lowest_palm_score = min(min_palm_score, GREY_MIN_PALM_SCORE) if greyscale else min_palm_score
    # Tiles and views find more palms, some of them not hands: more candidates go to the landmark model.
    candidates = max_hands * (2 if tile_grids or views else 1)
    palms = detect_palms(image, palm_model, lowest_palm_score, pil_image, tile_grids, views)
    dropped = set([k for k, p in enumerate(palms) if p.score < min_palm_score][RESCUE_MAX:])
    palms = [p for k, p in enumerate(palms) if k not in dropped][:candidates]
    rois = [roi_from_palm(p) for p in palms]
    # A hand is often found twice: a weaker palm at the same place, turned half round, whose crop gives no
    # hand. Such a duplicate gets its landmark pass only when the stronger palm's crop gives no hand either.
    duplicate_of = _duplicate_of(rois)
    first: list[Any] = [None] * len(rois)  # per crop: run_landmarks' answer, None before it ran

    def landmarks_of(crops: list[int]) -> None:
        if crops:
            results = run_landmarks(image, [rois[k] for k in crops], landmark_model, pil_image)
            for k, r in zip(crops, results, strict=True):
                first[k] = r

    landmarks_of([k for k, d in enumerate(duplicate_of) if d is None])

    def sure(k: int, presence: float) -> bool:
        return presence >= min_presence and (palms[k].score >= min_palm_score or presence >= RESCUE_MIN_PRESENCE)

    landmarks_of([k for k, d in enumerate(duplicate_of) if d is not None and not sure(d, first[d][3])])
    keep = [k for k, r in enumerate(first) if r is not None and sure(k, r[3])]
    palms, rois, results = [palms[k] for k in keep], [rois[k] for k in keep], [first[k] for k in keep]
    if refine_roi and results:
        rois2 = [roi_from_keypoints(r[0]) for r in results]
        second = run_landmarks(image, rois2, landmark_model, pil_image)
        for k, r in enumerate(second):
            if r[3] >= min_presence:
                rois[k], results[k] = rois2[k], r
    hands = [
        HandKeypoints(
            keypoints_px=px,
            depth_px=depth - depth[0],
            world_m=world,
            presence=presence,
            right_score=right,
            palm_score=palm.score,
            roi=roi,
            extras={"greyscale": greyscale},
        )
        for palm, roi, (px, depth, world, presence, right) in zip(palms, rois, results, strict=True)
    ]
    return _dedupe(hands)[:max_hands]


def merge_hands(hands: list[HandKeypoints]) -> list[HandKeypoints]:
    """Hands found more than once (by palms, tiles, views or the body) merged: keypoint boxes overlapping by more
    than half keep the likelier hand, hands nested in a much larger one are dropped; best palm score first."""
    return _dedupe(hands)


def _duplicate_of(rois: list[HandRoi]) -> list[int | None]:
    """For each crop (strongest palm first), the stronger crop it duplicates (centres closer than
    :data:`_DUPLICATE_CENTRE` of the larger crop's size), or None."""
    out: list[int | None] = []
    for k, roi in enumerate(rois):
        out.append(next(
            (j for j in range(k) if out[j] is None and np.linalg.norm(roi.center - rois[j].center)
             < _DUPLICATE_CENTRE * max(roi.size, rois[j].size)),
            None,
        ))  # fmt: skip
    return out


def _box(kp: np.ndarray) -> np.ndarray:
    lo, hi = kp.min(axis=0), kp.max(axis=0)
    return np.concatenate([(lo + hi) / 2, hi - lo])


# A hand whose keypoint box lies mostly (this share of its area) inside the box of a hand at least twice its
# size is a hand-like pattern found on that hand (a finger, a knuckle), not a second hand: a hand in front of
# another is nearer the camera and so not the smaller one.
_NESTED_SHARE = 0.6
_NESTED_SIZE_RATIO = 0.5


def _nested(box: np.ndarray, other: np.ndarray) -> bool:
    """``box`` (centre, size) small and mostly inside ``other``."""
    if max(box[2:]) > _NESTED_SIZE_RATIO * max(other[2:]):
        return False
    lo = np.maximum(box[:2] - box[2:] / 2, other[:2] - other[2:] / 2)
    hi = np.minimum(box[:2] + box[2:] / 2, other[:2] + other[2:] / 2)
    inter = float(np.prod(np.clip(hi - lo, 0.0, None)))
    return inter > _NESTED_SHARE * max(float(np.prod(box[2:])), 1e-12)


def _dedupe(hands: list[HandKeypoints]) -> list[HandKeypoints]:
    """Hands whose keypoint boxes overlap by more than half merged into the likelier one (presence), and hands
    nested in a much larger hand (:func:`_nested`) dropped."""
    kept: list[HandKeypoints] = []
    for hand in sorted(hands, key=lambda h: -h.presence):
        box = _box(hand.keypoints_px)
        if all(_iou(box, _box(other.keypoints_px)[None])[0] <= 0.5 for other in kept):
            kept.append(hand)
    boxes = [_box(h.keypoints_px) for h in kept]
    kept = [h for h, b in zip(kept, boxes, strict=True) if not any(_nested(b, other) for other in boxes)]
    return sorted(kept, key=lambda h: -h.palm_score)
