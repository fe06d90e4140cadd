"""Geometry of an MRI hand from its bone map alone: which bone each bone voxel is, and a first PIANO pose.

Local evidence transfers across contrasts and patients, global appearance does not. So the hand's identity
and pose are read from the bone net's map (:mod:`piano.mri.bones`), never from image intensities:

1. :func:`region_grid`: a 2 mm world-aligned grid over the whole region :func:`piano.mri.find_hand` returns;
2. the bone identity net (``models/mri/boneid.onnx``, :mod:`model_export.mri.boneid`) on the bone map
   (:func:`id_input`: 4 mm voxels, the mean and the maximum of each 2x2x2 block of bone probability) says
   which bone each voxel is (:func:`identify`: 0 not bone, bone id + 1, or :data:`FOREARM_CLASS`);
3. :func:`bone_centroids` and :class:`CentroidFit`: PIANO posed so that each bone's centroid lies on its
   labelled voxels' centroid, for a right hand and for a left one (the layer frame mirrored); the better fit
   gives the start of the per-bone fit and the side.

Frames: the grids are world-aligned (world RAS mm); fits run in the layer frame (the world, or the world with
x negated for a left hand, :func:`piano.mri.bones.layer_sign`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from piano.anatomy import angles_to_theta
from piano.fitting import FitResult, Fitter
from piano.io.labels import rasterize_bones
from piano.model import N_BONES, PianoModel
from piano.mri.bones import SPACING_MM as MAP_SPACING_MM
from piano.mri.bones import BoneMap, PosedPoints, layer_sign
from piano.rotations import kabsch, matrix_to_axis_angle
from piano.runtime import Infer

SPACING_MM = 2 * MAP_SPACING_MM
FOREARM_CLASS = N_BONES + 1
N_CLASSES = N_BONES + 2  # not bone, the 20 bones (bone id + 1), the forearm
N_FEATURES = 5  # per point of the identity net: view x, y, z (/ POINT_SCALE_MM), block mean and maximum
# Each class's part (as piano.mri.bones' parts): -1 not bone or forearm, 0 carpus, 1 thumb .. 5 little finger.
PART_OF_CLASS = np.array([-1, 0, 1, 1, 1, 2, 2, 2, 2, 3, 3, 3, 3, 4, 4, 4, 4, 5, 5, 5, 5, -1])
# The identity net's view: this many 2 mm voxels per axis (224 mm) in the map's principal frame.
VIEW_VOXELS = 112
# The map reaches this far beyond the hand's tissue box (mm), and at most this many 2 mm voxels per axis.
REGION_MARGIN_MM = 12.0
MAX_REGION_VOXELS = 176
# The identity net reads the view's 4 mm voxels that may be bone (block maximum above this) as points.
POINT_THRESHOLD = 0.3
POINT_SCALE_MM = 100.0  # point coordinates in units of 10 cm from the view's centre
MAX_POINTS = 6000  # the likeliest bone voxels beyond this are dropped (a map flooded with false positives)
# The net sees the points in random groups of this many, each a sparse copy of the whole map (as in training).
POINT_GROUP = 512
# A map voxel keeps its bone class only where the identity net thinks it is bone at all.
NOT_BONE_MAX = 0.5
# Each bone's parent bone (the metacarpals' is the carpal bone; the official order lists a finger proximal first).
PARENT_BONE = np.array([-1] + [0 if b in (1, 4, 8, 12, 16) else b - 1 for b in range(1, N_BONES)])
# Bones (ids) that move almost rigidly together: the carpus and the metacarpals (the palm).
PALM_BONES = (0, 1, 4, 8, 12, 16)
# A bone whose labelled voxels are fewer than this share of its expected volume gives no centroid.
MIN_VISIBLE_SHARE = 0.25
START_CURLS = (0.0, 0.35, 0.7)  # of each finger joint's flexion range (CentroidFit's starts)
FINE_MM = 1.0  # the grid of the mean hand's bone centroids and volumes
# The per-part fit takes each bone on its own, or each finger with its metacarpal.
PER_BONE = True


def id_input(prob: np.ndarray) -> np.ndarray:
    """The identity net's input from a 2 mm bone probability ``[X, Y, Z]``: ``[2, X/2, Y/2, Z/2]`` float32,
    the mean and the maximum over each 2x2x2 block (the mean says how much bone, the maximum keeps thin
    bones that a mean would fade)."""
    x, y, z = (s // 2 for s in prob.shape)
    blocks = np.asarray(prob, np.float32)[: 2 * x, : 2 * y, : 2 * z].reshape(x, 2, y, 2, z, 2)
    return np.stack([blocks.mean(axis=(1, 3, 5)), blocks.max(axis=(1, 3, 5))]).astype(np.float32)


def id_points(bones: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The identity net's input from an :func:`id_input` ``[2, X, Y, Z]`` of the view: ``(points [N, 5]
    float32, voxels [N, 3])``, one point per 4 mm voxel whose maximum exceeds :data:`POINT_THRESHOLD` (at
    most :data:`MAX_POINTS`, the likeliest bone first): its position (principal frame, from the view's centre,
    in :data:`POINT_SCALE_MM`), the block mean and the block maximum. Points, not a grid: a hand's bone is
    2-5% of its view, and the net's attention spans all of it at once."""
    idx = np.argwhere(bones[1] > POINT_THRESHOLD)
    if len(idx) > MAX_POINTS:
        idx = idx[np.sort(np.argsort(-bones[0][tuple(idx.T)], kind="stable")[:MAX_POINTS])]
    centre = (np.array(bones.shape[1:]) - 1) / 2
    xyz = (idx - centre) * SPACING_MM / POINT_SCALE_MM
    values = bones[:, idx[:, 0], idx[:, 1], idx[:, 2]].T
    return np.column_stack([xyz, values]).astype(np.float32), idx


def region_grid(center: np.ndarray, extent_mm: np.ndarray) -> tuple[tuple[int, int, int], np.ndarray]:
    """The 2 mm world-aligned grid ``(shape, affine)`` over a box (centre, extent; world mm) plus
    :data:`REGION_MARGIN_MM`, each axis a multiple of 16 voxels (the identity net halves it three times after
    its own 2x2x2 blocks) and at most :data:`MAX_REGION_VOXELS`."""
    size = (np.asarray(extent_mm, np.float64) + 2 * REGION_MARGIN_MM) / MAP_SPACING_MM + 1
    shape = np.clip(np.ceil(size / 16).astype(int) * 16, 16, MAX_REGION_VOXELS)
    affine = np.diag([MAP_SPACING_MM] * 3 + [1.0])
    affine[:3, 3] = np.asarray(center, np.float64) - MAP_SPACING_MM * (shape - 1) / 2
    return (int(shape[0]), int(shape[1]), int(shape[2])), affine


def principal_axes_of(points: np.ndarray) -> np.ndarray:
    """A proper rotation ``Q [3, 3]`` whose rows are the principal axes of ``points [N, 3]`` by decreasing
    spread. Each eigenvector's sign is the solver's choice, so the first and third are turned toward the side
    with the longer tail (third moment) and the second is their cross product (``det Q = +1``: a left hand
    never turns into a right one)."""
    d = points - points.mean(axis=0)
    _, vecs = np.linalg.eigh(d.T @ d)
    e = vecs[:, ::-1].copy()
    for k in (0, 2):
        if np.sum((d @ e[:, k]) ** 3) < 0:
            e[:, k] = -e[:, k]
    e[:, 1] = np.cross(e[:, 2], e[:, 0])
    return e.T


def principal_frame(prob: np.ndarray, affine: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(Q [3, 3], centre [3])`` of the bone voxels (``prob > 0.5``) of a world-aligned map: their
    :func:`principal_axes_of` (for most hands along the fingers or forearm, across the palm, the palm's normal)
    and their centroid (world mm). The identity net sees every map in this frame: hands lie alike in it,
    whatever their orientation in the scanner."""
    idx = np.argwhere(prob > 0.5)
    if len(idx) < 10:
        return np.eye(3), affine[:3, 3] + np.diag(affine)[:3] * (np.array(prob.shape) - 1) / 2
    pts = idx * np.diag(affine)[:3] + affine[:3, 3]
    return principal_axes_of(pts), pts.mean(axis=0)


def canonical_view(
    data: np.ndarray, affine: np.ndarray, q: np.ndarray, centre: np.ndarray, order: int = 1
) -> np.ndarray:
    """``data`` on a world-aligned map grid resampled to the :data:`VIEW_VOXELS`^3 grid of 2 mm voxels whose
    axes are the rows of ``q``, centred on ``centre`` (trilinear, ``order=0``: nearest for labels; 0 outside)."""
    from scipy import ndimage

    n = VIEW_VOXELS
    step = np.diag(affine)[:3]
    # view voxel u -> world centre + q^T (2 mm (u - c)) -> map voxel (world - origin) / step
    m = (q.T * MAP_SPACING_MM) / step[:, None]
    offset = (centre - affine[:3, 3]) / step - m @ np.full(3, (n - 1) / 2)
    return ndimage.affine_transform(data, m, offset=offset, output_shape=(n, n, n), order=order, mode="constant",
                                    cval=0, prefilter=False)  # fmt: skip


def identify(boneid: Infer, bones: BoneMap) -> np.ndarray:
    """Each voxel of ``bones``' mask as a class (``int8 [X, Y, Z]``): its likeliest bone or the forearm where
    the identity net gives "not bone" less than :data:`NOT_BONE_MAX`, else 0 (also off the mask). The net
    reads the map in its principal frame (:func:`principal_frame`, :func:`canonical_view`) as points
    (:func:`id_points`)."""
    prob = np.where(bones.fov, bones.prob, 0.0).astype(np.float32)
    q, centre = principal_frame(prob, bones.affine)
    view = id_input(canonical_view(prob, bones.affine, q, centre))
    points, voxels = id_points(view)
    best = np.zeros(view.shape[1:], np.int8)
    if len(points):
        logits = point_logits(boneid, points)
        p = np.exp(logits - logits.max(axis=1, keepdims=True))
        p /= p.sum(axis=1, keepdims=True)
        best[tuple(voxels.T)] = np.where(p[:, 0] < NOT_BONE_MAX, np.argmax(p[:, 1:], axis=1) + 1, 0)
    # Each mask voxel takes the class of the view's 4 mm voxel it falls in.
    idx = np.argwhere(bones.mask)
    world = idx * np.diag(bones.affine)[:3] + bones.affine[:3, 3]
    u = np.floor(((world - centre) @ q.T / MAP_SPACING_MM + (VIEW_VOXELS - 1) / 2 + 0.5) / 2).astype(int)
    inside = np.all((u >= 0) & (u < VIEW_VOXELS // 2), axis=1)
    classes = np.zeros(bones.prob.shape, np.int8)
    classes[tuple(idx[inside].T)] = best[tuple(u[inside].T)]
    return classes


def point_logits(boneid: Infer, points: np.ndarray) -> np.ndarray:
    """``[N, classes]`` the identity net's logits for ``points [N, 5]``, run on random groups of
    :data:`POINT_GROUP` points (one batch; the last group filled up with repeated points), each group a sparse
    sample of the whole map as the net was trained on. The grouping is seeded: the same map, the same answer."""
    n = len(points)
    groups = max(1, int(np.ceil(n / POINT_GROUP)))
    order = np.random.default_rng(0).permutation(groups * POINT_GROUP) % n
    logits = np.asarray(boneid({"points": points[order].reshape(groups, POINT_GROUP, -1)})["logits"], np.float64)
    out = np.zeros((n, logits.shape[-1]))
    out[order] = logits.reshape(groups * POINT_GROUP, -1)  # a repeated point keeps one of its answers
    return out


def hand_map(bones: BoneMap, classes: np.ndarray, min_voxels: np.ndarray | None = None,
             per_bone: bool = PER_BONE) -> BoneMap:  # fmt: skip
    """``bones`` restricted to the voxels :func:`identify` gave a hand bone, with their parts for the per-part
    fit of :class:`piano.mri.bones.BoneFit`: each bone on its own (``per_bone``), or per finger (carpus,
    thumb .. little finger, each with its metacarpal).

    A bone with fewer labelled voxels than ``min_voxels [20]`` (a small distal phalanx at the identity net's
    4 mm can lose its voxels to its neighbour) shares its parent's part: its vertices are fitted to the
    parent's and its own voxels together, rather than to nothing."""
    hand = (classes > 0) & (classes < FOREARM_CLASS)
    prob = np.where(hand, bones.prob, 0.0).astype(np.float32)
    if not per_bone:
        parts = np.maximum(PART_OF_CLASS[classes], 0).astype(np.int8)
        return BoneMap(prob, bones.affine, bones.fov, parts=parts, part_of_bone=np.maximum(PART_OF_CLASS[1:-1], 0))
    part = np.arange(N_BONES)
    if min_voxels is not None:
        count = np.bincount(classes[hand].astype(int) - 1, minlength=N_BONES)
        for b in range(1, N_BONES):  # parents come first
            if count[b] < min_voxels[b]:
                part[b] = part[PARENT_BONE[b]]
    parts = part[np.clip(classes.astype(np.int16) - 1, 0, N_BONES - 1)].astype(np.int8)  # off-hand: any
    return BoneMap(prob, bones.affine, bones.fov, parts=parts, part_of_bone=part)


@dataclass(frozen=True)
class Centroids:
    """Per bone, the world centroid ``[20, 3]`` (mm) of its labelled voxels and their count ``[20]``."""

    world: np.ndarray
    count: np.ndarray


def bone_centroids(classes: np.ndarray, affine: np.ndarray) -> Centroids:
    """:class:`Centroids` of the 20 bone classes of a :func:`identify` map on a world-aligned grid."""
    idx = np.argwhere((classes > 0) & (classes < FOREARM_CLASS))
    bone = classes[tuple(idx.T)].astype(int) - 1
    count = np.bincount(bone, minlength=N_BONES).astype(np.float64)
    world = idx * np.diag(affine)[:3] + affine[:3, 3]
    sums = np.stack([np.bincount(bone, weights=world[:, d], minlength=N_BONES) for d in range(3)], axis=1)
    return Centroids(sums / np.maximum(count, 1)[:, None], count)


class CentroidFit:
    """PIANO fitted to bone centroids (:class:`Centroids`): the first pose of the per-bone fit."""

    def __init__(self, model: PianoModel, fitter: Fitter) -> None:
        self.model, self.fitter = model, fitter
        vertex_bone = np.asarray(model.vertex_bone)
        rest = fitter.layer(np.zeros((1, N_BONES, 3)), np.zeros((1, fitter.n_shape)))
        # Each bone's volume centroid in the mean hand (what labelled voxels average to; the mean of a bone's
        # vertices lies millimetres away where its surface is finely meshed), and its voxel count at the
        # map's spacing. The centroid moves with its bone, and with the shape as the bone's vertices do.
        labels = rasterize_bones(model, rest.vertices[0], *_box_grid(rest.vertices[0], FINE_MM))
        idx = np.argwhere(labels > 0)
        bone = labels[tuple(idx.T)].astype(int) - 1
        world = idx * FINE_MM + _box_grid(rest.vertices[0], FINE_MM)[1][:3, 3]
        count = np.bincount(bone, minlength=N_BONES)
        centroid = np.stack([np.bincount(bone, weights=world[:, d], minlength=N_BONES) for d in range(3)], 1)
        self.rest_centroids = centroid / np.maximum(count, 1)[:, None]
        self.expected = count * (FINE_MM / MAP_SPACING_MM) ** 3
        shape = np.stack([model.shape_basis[:, vertex_bone == b].mean(axis=1) for b in range(N_BONES)], axis=1)
        first = np.array([np.flatnonzero(vertex_bone == b)[0] for b in range(N_BONES)])  # one vertex per bone
        self.points = PosedPoints(model, fitter, first, rest=(self.rest_centroids, shape))
        self.rest_root = rest.joints[0, 0]

    def _starts(self, global_rotation: np.ndarray) -> list[np.ndarray]:
        """Theta of the fits' starts: the palm flat, the fingers' flexion at :data:`START_CURLS` of its range."""
        lo, hi = np.radians(self.fitter.limits[1:, 0, 0]), np.radians(self.fitter.limits[1:, 0, 1])
        out = []
        for curl in START_CURLS:
            angles = np.zeros((N_BONES - 1, 3))
            angles[:, 0] = np.where(np.isin(np.arange(1, N_BONES), PALM_BONES), 0.0, lo + curl * (hi - lo))
            out.append(angles_to_theta(self.fitter.frames, angles, global_rotation))
        return out

    def weights(self, centroids: Centroids) -> np.ndarray:
        """Per bone, how much its centroid counts: 0 below :data:`MIN_VISIBLE_SHARE` of its expected
        volume, rising to 1 at the whole of it (a bone cut by the field of view has a biased centroid)."""
        share = centroids.count / np.maximum(self.expected, 1.0)
        return np.where(share >= MIN_VISIBLE_SHARE, np.clip(share, 0.0, 1.0), 0.0)

    def fit(self, centroids: Centroids, mirrored: bool, max_iter: int = 20) -> tuple[FitResult, float]:
        """The fit in the layer frame for one side (``mirrored``: a left hand) and its cost, the weighted RMS
        distance (mm) of the fitted bones' centroids from the labelled ones (``inf`` without a visible palm)."""
        w = self.weights(centroids)
        target = centroids.world * layer_sign(mirrored)
        palm = [b for b in PALM_BONES if w[b] > 0]
        if len(palm) < 3:
            return self.fitter.fit_joints(np.zeros((25, 3)), max_iter=1), float("inf")
        r, t = kabsch(self.rest_centroids[palm] - self.rest_root, target[palm], w[palm])
        sw = np.sqrt(w)[:, None]

        def residual(th: np.ndarray, beta: np.ndarray, trans: np.ndarray) -> np.ndarray:
            return ((self.points(th, beta, trans) - target) * sw).reshape(len(th), -1)

        def derivative(th: np.ndarray, beta: np.ndarray, trans: np.ndarray) -> np.ndarray:
            return (self.points.linearised(th, beta, trans).at() * sw).reshape(len(th) - 1, -1)

        # Fingers straight, half and well curled: a curled hand is out of a straight start's reach, and
        # the shape is held until the pose is found (else a shrunken hand can stand in for a curled one).
        fits = [
            self.fitter.fit_parameters(residual, theta=start, trans=t, fit_shape=False, max_iter=max_iter,
                                       derivative=derivative)
            for start in self._starts(matrix_to_axis_angle(r))
        ]  # fmt: skip
        best = min(fits, key=lambda f: f.data_rms)
        fit = self.fitter.fit_parameters(residual, theta=best.theta, beta=best.beta, trans=best.trans,
                                         max_iter=max_iter // 2, derivative=derivative)  # fmt: skip
        c = self.points(fit.theta[None], fit.beta[None], fit.trans[None])[0]
        cost = float(np.sqrt(np.sum(w * np.sum((c - target) ** 2, axis=1)) / max(w.sum(), 1e-9)))
        return fit, cost


def _box_grid(vertices: np.ndarray, spacing: float) -> tuple[tuple[int, int, int], np.ndarray]:
    lo = vertices.min(axis=0) - 2 * spacing
    shape = np.ceil((vertices.max(axis=0) - lo) / spacing).astype(int) + 3
    affine = np.diag([spacing] * 3 + [1.0])
    affine[:3, 3] = lo
    return (int(shape[0]), int(shape[1]), int(shape[2])), affine
