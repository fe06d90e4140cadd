"""PIANO refitted to the fine bone net's 1 mm maps: the last millimetres of the bone fit.

The bone fit (:mod:`piano.mri.bones`) places the bones on a 2 mm mask whose boundaries are a voxel or so
off, and the fine bone net (:mod:`piano.mri.labels`) then sees the same bones at 1 mm over each part of the
fitted hand. This module fits PIANO once more, to those fine maps:

* **evidence per part**: a fine map's voxels above :data:`THRESHOLD` whose nearest fitted vertex is one of
  the part's own bones', within reach (a finger's box holds bits of its neighbours, and the forearm and
  tendons are no bone of the hand);
* **surface and coverage terms** as in the bone fit, on that evidence: every sampled vertex of a part at
  signed distance 0 from the part's evidence, every boundary voxel of it near a vertex of the part (within
  the round's :data:`COVERAGE_RADIUS_MM`), the fitter's usual priors;
* **passes** (:data:`PASSES`): the evidence is assigned to the parts again from the refitted bones, and the
  fit repeated; a bone that moved changes which voxels are its own.

Chosen on tuning scans (seeds 8000000-39 and shifted 8500000-19, the 51 whose bone fit is trusted; the
committed pipeline's fits and fine maps): mean joint error 6.64 -> 6.07 mm, median 3.81 -> 3.00 mm, the labels'
mean Dice 0.589 -> 0.610 (docs/mri.md has the settings tried).

Frames: the fine maps' grids are oriented boxes (voxel -> world mm affines); the fit runs in the layer frame
of the result (the world, or the world with x negated for a left hand), as the bone fit does.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from piano.fitting import FitResult
from piano.model import N_BONES
from piano.mri.bones import (
    BoneFit,
    PosedPoints,
    cell_steps,
    correspondences,
    layer_sign,
    surface_and_coverage,
    trilinear_gradient,
)
from piano.mri.labels import FineBoneMap
from piano.parallel import thread_map

THRESHOLD = 0.85
"""A fine map's voxel is bone evidence for the fit above this probability."""
REACH_MM = 3.0
"""Evidence farther than this from the part's fitted bones (mm) is left out."""
BONE_RADIUS_MM = 2.0
"""How deep inside a fitted bone its evidence may lie from the bone's nearest vertex (mm)."""
SDF_CLIP_MM = 3.0
"""The signed distance fields are clipped here (mm): a vertex without evidence near pulls no harder."""
COVERAGE_RADIUS_MM = (4.0, 3.0, 2.0)
"""The rounds of one pass: boundary voxels farther than this from the part's vertices are left out."""
PASSES = 2
LM_ITERATIONS = 6
MAX_COVERAGE_POINTS = 800
SURFACE_POINTS_EVERY = 4  # every 4th PIANO vertex (837 of 3345) in both terms
DATA_WEIGHT = 50.0  # both terms weigh like this many millimetre residuals, as in the bone fit


@dataclass(frozen=True)
class PartEvidence:
    """One part's evidence on its fine map's grid: ``sdf [X, Y, Z]`` (mm, > 0 outside, clipped, 0 outside the
    scan), its :func:`~piano.mri.bones.cell_steps`, the boundary voxels ``edge [E, 3]`` (world mm) and
    ``to_grid`` (world -> grid voxel)."""

    sdf: np.ndarray
    steps: tuple[np.ndarray, ...]
    edge: np.ndarray
    to_grid: np.ndarray

    def _index(self, world: np.ndarray) -> np.ndarray:
        return self.to_grid[:3, :3] @ world.reshape(-1, 3).T + self.to_grid[:3, 3:4]

    def sample(self, world: np.ndarray) -> np.ndarray:
        """The signed distance (mm) at world points ``[..., 3]``, trilinearly."""
        at = self._index(world)
        return ndimage.map_coordinates(self.sdf, at, order=1, mode="nearest").reshape(world.shape[:-1])

    def gradient(self, world: np.ndarray) -> np.ndarray:
        """Its gradient (per mm, world axes) at world points ``[N, 3]``: ``[N, 3]``."""
        return trilinear_gradient(self.steps, self._index(world)) @ self.to_grid[:3, :3]


def part_evidence(fine: FineBoneMap, fov: np.ndarray, vertices: cKDTree, vertex_bone: np.ndarray) -> PartEvidence:
    """:class:`PartEvidence` of ``fine`` for the fitted hand's ``vertices`` (a tree of them, world mm; their
    bones ``vertex_bone``); ``fov``: which of the grid's voxels lie inside the scan (there is no evidence beyond
    it either way). A voxel is the part's evidence when its nearest fitted vertex is one of the part's bones'
    and lies within :data:`REACH_MM` plus a bone's radius (the vertices are on the bones' surfaces)."""
    index = np.argwhere((fine.prob > THRESHOLD) & fov)
    dist, nearest = vertices.query(index @ fine.affine[:3, :3].T + fine.affine[:3, 3])
    own = index[np.isin(vertex_bone[nearest], fine.bones) & (dist <= REACH_MM + BONE_RADIUS_MM)]
    mask = np.zeros(fine.prob.shape, bool)
    mask[tuple(own.T)] = True
    edge = mask & ~ndimage.binary_erosion(mask | ~fov, border_value=1)
    # The distance to the boundary voxels' centres, half a voxel added inside and taken off outside: the
    # boundary lies between a bone voxel and its outside neighbour (one distance transform instead of two).
    dist_edge = ndimage.distance_transform_edt(~edge)  # the grid is 1 mm
    sdf = np.clip(np.where(mask, -0.5 - dist_edge, dist_edge - 0.5), -SDF_CLIP_MM, SDF_CLIP_MM)
    sdf[~fov] = 0.0
    world = np.argwhere(edge) @ fine.affine[:3, :3].T + fine.affine[:3, 3]
    return PartEvidence(sdf, cell_steps(sdf), world, np.linalg.inv(fine.affine))


@dataclass(frozen=True)
class FineFitResult:
    """The refitted hand (``fit``, layer frame) and the mean distance (mm) of its visible sampled vertices from
    their parts' evidence before and after (``surface_before_mm``, ``surface_mm``)."""

    fit: FitResult
    surface_before_mm: float
    surface_mm: float


class FineFit:
    """Refits a :class:`~piano.mri.bones.BoneFit`'s result to fine bone maps; reusable per model."""

    def __init__(self, bone_fit: BoneFit) -> None:
        self.bone_fit = bone_fit
        self.model = bone_fit.model
        every = np.arange(0, len(self.model.vertex_bone), SURFACE_POINTS_EVERY)
        self.points = PosedPoints(self.model, bone_fit.fitter, every, bone_fit.points)

    def fit(self, maps: list[FineBoneMap], fovs: list[np.ndarray], theta: np.ndarray, beta: np.ndarray,
            trans: np.ndarray, mirrored: bool) -> FineFitResult:  # fmt: skip
        """Fit from ``theta, beta, trans`` (layer frame; ``mirrored`` as in the bone fit) to ``maps``
        (:func:`piano.mri.labels.fine_grids` order, one per part) with their fields of view ``fovs``."""
        sign = layer_sign(mirrored)
        part_of_bone = np.full(N_BONES, -1)
        for part, fine in enumerate(maps):
            part_of_bone[list(fine.bones)] = part
        parts = part_of_bone[self.points.bone]  # each sampled vertex's map
        theta, beta, trans = (np.asarray(a, dtype=np.float64) for a in (theta, beta, trans))
        rng = np.random.default_rng(0)
        before = None
        fit = None
        for _ in range(PASSES):
            vertices = self.bone_fit.layer(theta[None], beta[None], trans[None]).vertices[0] * sign
            evidence = self._evidence(maps, fovs, vertices)
            groups = [(e, _as_slice(np.flatnonzero(parts == k))) for k, e in enumerate(evidence)]
            if before is None:
                before = self._surface(evidence, parts, self.points(theta[None], beta[None], trans[None])[0] * sign)
            for radius in COVERAGE_RADIUS_MM:
                world = self.points(theta[None], beta[None], trans[None])[0] * sign
                edge, nearest, dist = correspondences(world, parts, [e.edge for e in evidence])
                keep = np.flatnonzero(dist <= radius)
                if len(keep) > MAX_COVERAGE_POINTS:
                    keep = rng.choice(keep, MAX_COVERAGE_POINTS, replace=False)
                residual, derivative = surface_and_coverage(
                    self.points, sign, DATA_WEIGHT, partial(_sample, groups), partial(_gradient, groups),
                    edge[keep], nearest[keep],
                )  # fmt: skip
                fit = self.bone_fit.fitter.fit_parameters(
                    residual, theta=theta, beta=beta, trans=trans, max_iter=LM_ITERATIONS, derivative=derivative
                )
                theta, beta, trans = fit.theta, fit.beta, fit.trans
        assert fit is not None and before is not None
        after = self._surface(evidence, parts, self.points(theta[None], beta[None], trans[None])[0] * sign)
        return FineFitResult(fit, before, after)

    def _evidence(self, maps: list[FineBoneMap], fovs: list[np.ndarray], vertices: np.ndarray) -> list[PartEvidence]:
        """Each part's evidence for the fitted ``vertices`` (world mm), the parts at once."""
        tree, bone = cKDTree(vertices), np.asarray(self.model.vertex_bone)
        return thread_map(lambda k: part_evidence(maps[k], fovs[k], tree, bone), range(len(maps)))

    @staticmethod
    def _surface(evidence: list[PartEvidence], parts: np.ndarray, world: np.ndarray) -> float:
        found = [np.abs(e.sample(world[parts == k])) for k, e in enumerate(evidence)]
        values = np.concatenate(found)
        return float(values.mean()) if values.size else float("inf")


def _sample(groups: list[tuple[PartEvidence, slice | np.ndarray]], world: np.ndarray) -> np.ndarray:
    """Each point's signed distance ``[B, S]`` from its part's evidence (``groups``: each part's evidence and
    its points) at ``world [B, S, 3]``."""
    out = np.zeros(world.shape[:-1])
    for e, index in groups:
        out[:, index] = e.sample(world[:, index])
    return out


def _gradient(groups: list[tuple[PartEvidence, slice | np.ndarray]], world: np.ndarray) -> np.ndarray:
    """The gradient ``[S, 3]`` of :func:`_sample` at ``world [S, 3]``."""
    out = np.zeros(world.shape)
    for e, index in groups:
        out[index] = e.gradient(world[index])
    return out


def _as_slice(index: np.ndarray) -> slice | np.ndarray:
    """``index`` as a slice where it is one run (the points are sorted by bone and a part's bones are
    consecutive ids): views instead of copies in the solver's inner loop."""
    if len(index) and np.all(np.diff(index) == 1):
        return slice(int(index[0]), int(index[-1]) + 1)
    return index
