"""Bone labels from the image's evidence: the label volume follows the scan's bones, the fit names them.

A fit to the 2 mm bone map places a bone to a millimetre or two, and a distal phalanx is only 4-6 mm across,
so the fitted bones rasterised in the scan's grid overlap the true ones poorly. This is the paper's SegNet
refinement in the form this pipeline can afford:

1. :func:`fine_grids` + :func:`fine_bone_map` — the *fine bone net* (the bone net's architecture, trained on
   1 mm patches of every contrast family) on a 1 mm grid over each part of the fitted hand (the carpus, each
   finger with its metacarpal; a box on the part's principal axes, :data:`MARGIN_MM` around its bones): the
   hand's bones fill a small share of its bounding box, and the net's time goes with the voxels it sees.
2. :func:`evidence_labels` — each scan voxel the fine net marks as bone within :data:`REACH_MM` of a fitted
   bone takes the nearest fitted bone's label; a fitted bone the net hardly sees (less than
   :data:`MIN_EVIDENCE` of its voxels marked: outside the field of view, or a contrast the net misreads) is
   rasterised from the fit instead. "Marked" is the net's logit plus the fitted bones' shape as a prior
   (:data:`FIT_PRIOR_LOGIT` x tanh of the signed distance to the fitted bones over :data:`FIT_PRIOR_MM`),
   trilinearly interpolated, above the logit of :data:`THRESHOLD`: at 1 mm the net's boundaries are ragged
   on bones 4-6 mm across, and where it hesitates the fitted bone decides.

The labels are only as right as the fit's identities: evidence near the wrong finger gets the wrong finger's
label.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from piano.io.labels import rasterize_bones
from piano.model import N_BONES, PianoModel
from piano.parallel import thread_map
from piano.runtime import Infer

SPACING_MM = 1.0
"""The fine bone maps' grid spacing (mm)."""
MARGIN_MM = 4.0
"""How far beyond a part's fitted bones its fine bone map reaches (mm)."""
REACH_MM = 3.0
"""Evidence farther than this from every fitted bone (mm) is left unlabelled (tendon, forearm, noise)."""
THRESHOLD = 0.75
"""A scan voxel is bone where the fine map's probability, trilinearly interpolated, is above this."""
MIN_EVIDENCE = 0.3
"""A fitted bone with fewer of its voxels marked as bone than this share is rasterised from the fit."""
FIT_PRIOR_LOGIT = 4.0
"""How far (in logits) the fitted bones' shape moves the fine net's answer, deep inside or far outside them.
Chosen on the 48 tuning scans (seeds 8000000-31, shifted 8500000-15) among 0-12 with :data:`FIT_PRIOR_MM`
1-4 mm: mean Dice of the labels 0.495 without the prior, 0.517 with it (the fits rasterised alone: 0.449)."""
FIT_PRIOR_MM = 2.0
"""The prior's length scale (mm): its weight is half of :data:`FIT_PRIOR_LOGIT` about 1 mm from a fitted
bone's surface."""


@dataclass(frozen=True)
class FineBoneMap:
    """The fine bone net's answer over one part of the hand: ``prob [X, Y, Z]`` (bone probability) on the grid
    ``affine`` (voxel -> world mm, :data:`SPACING_MM`), and the official ids of the ``bones`` it labels."""

    prob: np.ndarray
    affine: np.ndarray
    bones: tuple[int, ...]


Grid = tuple[tuple[int, int, int], np.ndarray]
"""A grid: ``(shape, affine)``, affine voxel -> world mm."""


def fine_grids(model: PianoModel, vertices: np.ndarray) -> list[tuple[tuple[int, ...], *Grid]]:
    """Per part of the fitted hand (``vertices [3345, 3]``, world mm): its bones, and a 1 mm grid ``(shape,
    affine)`` over them plus :data:`MARGIN_MM` on their principal axes, each side a multiple of 4 voxels (the
    net halves the grid twice)."""
    verts = np.asarray(vertices, dtype=np.float64)
    parts: dict[int, list[int]] = {}
    for bone in range(N_BONES):
        parts.setdefault(model.finger_of_bone(bone), []).append(bone)
    out = []
    for bones in parts.values():
        shape, affine = _oriented_grid(verts[np.isin(model.vertex_bone, bones)])
        out.append((tuple(bones), shape, affine))
    return out


def fine_bone_map(net: Infer, image: np.ndarray, affine: np.ndarray, bones: tuple[int, ...]) -> FineBoneMap:
    """The fine bone net on ``image`` (the scan resampled to a :func:`fine_grids` grid ``affine`` and
    normalised, :func:`piano.mri.pipeline.map_image`), for the part made of ``bones``."""
    logits = np.asarray(net({"volume": np.ascontiguousarray(image[None, None], dtype=np.float32)})["logits"])
    prob = 1.0 / (1.0 + np.exp(-logits[0, 0].astype(np.float64)))
    return FineBoneMap(prob.astype(np.float32), affine, bones)


def evidence_labels(
    model: PianoModel, vertices: np.ndarray, maps: list[FineBoneMap], shape: tuple[int, int, int],
    affine: np.ndarray, *, threshold: float = THRESHOLD, reach_mm: float = REACH_MM,
) -> tuple[np.ndarray, list[int]]:  # fmt: skip
    """The label volume (``uint8``, 0 background, bone id + 1) on the scan grid ``(shape, affine)``: the fine
    maps' bone voxels labelled by the nearest fitted bone (``vertices [3345, 3]``, world mm), and the official
    ids of the bones rasterised from the fit instead (too little evidence, see the module). ``threshold`` and
    ``reach_mm``: :data:`THRESHOLD` and :data:`REACH_MM`."""
    verts = np.asarray(vertices, dtype=np.float64)
    scan_affine = np.asarray(affine, dtype=np.float64)
    out = np.zeros(shape, dtype=np.uint8, order="F")
    # The parts are independent (scipy releases the GIL in them); their writes are applied in order, so a
    # voxel two parts claim gets the later one's label as in a plain loop.
    found = thread_map(lambda fine: _part_labels(model, verts, fine, shape, scan_affine, threshold, reach_mm), maps)
    missing = sorted(bone for _, bones in found for bone in bones)
    for writes, _ in found:
        for index, label in writes:
            out[index] = label
    if missing:
        raster = rasterize_bones(model, verts, shape, scan_affine, bones=missing)
        free = (out == 0) & (raster > 0)
        out[free] = raster[free]
    return out, missing


def _part_labels(
    model: PianoModel, verts: np.ndarray, fine: FineBoneMap, shape: tuple[int, int, int], scan_affine: np.ndarray,
    threshold: float, reach_mm: float,
) -> tuple[list[tuple[tuple[np.ndarray, ...], int]], list[int]]:  # fmt: skip
    """One fine map's share of :func:`evidence_labels`: the scan voxels (index arrays) each of its bones
    labels, and its bones with too little evidence."""
    # Every bone is rasterised on the part's grid, so a voxel between two fingers goes to the nearer one.
    fitted = rasterize_bones(model, verts, fine.prob.shape, fine.affine)
    dist, nearest = ndimage.distance_transform_edt(fitted == 0, sampling=SPACING_MM, return_indices=True)
    depth = ndimage.distance_transform_edt(fitted > 0, sampling=SPACING_MM)
    signed = np.where(fitted > 0, 0.5 * SPACING_MM - depth, dist - 0.5 * SPACING_MM)  # mm, < 0 inside
    p = np.clip(fine.prob.astype(np.float64), 1e-6, 1.0 - 1e-6)
    score = (np.log(p / (1.0 - p)) - FIT_PRIOR_LOGIT * np.tanh(signed / FIT_PRIOR_MM)).astype(np.float32)
    candidate = fitted[tuple(nearest)]
    candidate[dist > reach_mm] = 0
    voxels = np.bincount(fitted.ravel(), minlength=N_BONES + 1)
    seen = np.bincount(fitted[fine.prob > threshold], minlength=N_BONES + 1)
    inv = np.linalg.inv(scan_affine)
    to_fine = np.linalg.inv(fine.affine) @ scan_affine
    limit = np.log(threshold / (1.0 - threshold))
    writes, missing = [], []
    for bone in fine.bones:
        if not voxels[bone + 1]:
            continue
        if seen[bone + 1] < MIN_EVIDENCE * voxels[bone + 1]:
            missing.append(bone)
            continue
        # The scan voxels within reach of this bone (its box): nearest neighbour into the fine grid first
        # (cheap), then the probability trilinearly where this bone is the nearest.
        box = _scan_box(verts[model.vertex_bone == bone], reach_mm + SPACING_MM, inv, shape)
        if box is None:
            continue
        lo, size = box
        offset = to_fine[:3, :3] @ lo + to_fine[:3, 3]
        near = ndimage.affine_transform(candidate, to_fine[:3, :3], offset=offset, output_shape=size, order=0,
                                        mode="constant", cval=0, output=np.uint8)  # fmt: skip
        idx = np.nonzero(near == bone + 1)
        at = to_fine[:3, :3] @ np.stack(idx) + offset[:, None]
        marked = ndimage.map_coordinates(score, at, order=1, mode="nearest") > limit
        writes.append((tuple(i[marked] + a for i, a in zip(idx, lo, strict=True)), bone + 1))
    return writes, missing


def _oriented_grid(points: np.ndarray) -> tuple[tuple[int, int, int], np.ndarray]:
    centre = points.mean(axis=0)
    axes = np.linalg.svd(points - centre, full_matrices=False)[2].T  # columns: principal axes
    if np.linalg.det(axes) < 0:
        axes[:, 2] *= -1
    local = (points - centre) @ axes
    lo = local.min(axis=0) - MARGIN_MM
    extent = local.max(axis=0) + MARGIN_MM - lo
    shape = tuple(int(4 * np.ceil(e / SPACING_MM / 4)) for e in extent)
    affine = np.eye(4)
    affine[:3, :3] = axes * SPACING_MM
    affine[:3, 3] = centre + axes @ lo
    return (shape[0], shape[1], shape[2]), affine


def _scan_box(world: np.ndarray, margin_mm: float, inv: np.ndarray, shape: tuple[int, int, int]
              ) -> tuple[np.ndarray, tuple[int, int, int]] | None:  # fmt: skip
    """The scan voxels (first index, size) whose centres may lie within ``margin_mm`` of the points ``world [N,
    3]``; ``inv``: world -> scan voxel. None when they miss the scan.

    The box is taken in the scan's index space (an index moves at most by its row's norm per mm), not around a
    world-aligned box, which for an oblique scan would hold several times the voxels."""
    idx = inv[:3, :3] @ world.T + inv[:3, 3:4]
    reach = margin_mm * np.linalg.norm(inv[:3, :3], axis=1)
    first = np.maximum(np.floor(idx.min(axis=1) - reach).astype(int), 0)
    last = np.minimum(np.ceil(idx.max(axis=1) + reach).astype(int) + 1, shape)
    if np.any(last <= first):
        return None
    size = last - first
    return first, (int(size[0]), int(size[1]), int(size[2]))
