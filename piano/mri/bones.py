"""PIANO fitted to a bone map on a 2 mm grid: each bone's surface on the boundary of its labelled bones.

The bone net (``models/mri/bonenet.onnx``, :mod:`model_export.mri.bonenet`) answers a local question on a
grid fine enough for finger bones: which voxels are bone. The bone identity net (:mod:`piano.mri.geometry`)
says which bone each of them is; with a map's :attr:`BoneMap.parts` every term below is taken per part (a
bone's vertices against its own part's boundary only), which keeps a finger off its neighbour's bones, and
the search includes the metacarpals. This module moves PIANO so its bone surfaces lie on the map:

* **surface term**: every (sampled) PIANO vertex should sit on the mask's boundary, i.e. at signed distance 0
  (a distance field, so no correspondences and a smooth objective; clipped at :data:`SDF_CLIP_MM` so a
  finger the mask does not show pulls no harder than a little);
* **coverage term**: every mask boundary voxel near the hand should have a PIANO vertex on it (nearest-vertex
  correspondences, refreshed each round); without it the surface term is content with two fingers on one;
* **finger search**: a finger the start bent the wrong way is beyond any local fit's reach, so before the
  rounds in :data:`SEARCH_ROUNDS` each finger's bones are searched on a grid of flexion/abduction angles,
  proximal bone first (a beam of :data:`BEAM`); on a mask without parts, bone that the other bones already
  explain counts as a miss.

The priors are those of every fit (:class:`piano.fitting.Fitter`: joint limits, beta prior, a pull toward
the start). The solver's Jacobian of the data term is its linearisation (the posed points' first-order
motion, :meth:`PosedPoints.linearised`, times the trilinear distance field's own gradient), not differences of
distance samples: that skips 70-odd posings of the points and resamplings of the field per iteration. Voxels
outside the scan's field of view carry no evidence: there the fit's distance field is 0 and the FOV's edge is
no bone surface, so cut-off bones keep their start.

Frames: the bone map is on a world-aligned grid (world RAS mm); the fit runs in the layer frame of the
result (the world, or the world with x negated for a left hand, as in :mod:`piano.mri`).
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass, replace
from functools import cached_property

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from piano.anatomy import angles_to_theta, theta_to_angles
from piano.fitting import FitResult, Fitter, ParamDerivative, ParamResidual
from piano.io.labels import rasterize_bones
from piano.io.volume import Volume
from piano.model import N_BONES, PianoModel
from piano.parallel import thread_map
from piano.result import Artifacts, Diagnostics, HandResult
from piano.rotations import axis_angle_left_jacobian, axis_angle_to_matrix

SPACING_MM = 2.0
MARGIN_MM = 20.0
SDF_CLIP_MM = 10.0
# What a vertex outside the scan costs in the finger search (mm, as a distance): less than a miss inside the
# scan, but not nothing, or fingers would escape the evidence by leaving the field of view. The fit's own
# distance field is 0 there (no pull at the FOV's edge either way).
OUTSIDE_FOV_MM = 4.0
# Coverage correspondences farther than this (mm) from the current bones are left out, round by round:
# the distal forearm is bone too, and it is not the hand's.
COVERAGE_RADIUS_MM = (15.0, 10.0, 8.0, 6.0)
LM_ITERATIONS = 8
SURFACE_POINTS_EVERY = 2  # every 2nd PIANO vertex (1673 of 3345) in both terms
MAX_COVERAGE_POINTS = 1200
# Both terms weigh like this many millimetre residuals (the joint fit's 25 x 3), whatever their point counts.
DATA_WEIGHT = 50.0
BEAM = 3
# The rounds (after the first, which settles the palm) that start with a finger search.
SEARCH_ROUNDS = (1, 2)
# A joint placed by hand (a refit's constraint) weighs this many times the mean squared surface distance.
JOINT_TARGET_WEIGHT = 25.0
# A finger found by the search replaces the fitted one only when its cost is this much lower.
SEARCH_GAIN = 0.8
# How far (voxels) around the other bones the search treats bone as theirs. A finger should not lie along a
# neighbour's surface either. On 48 tuning scans 2, 3 and 5 voxels fit alike (12.6-12.7 mm), as well as taking
# the other bones' voxels out of the mask and recomputing the distance field for each finger (12.6 mm), which
# costs five distance transforms more per search.
PENALTY_DILATION = 3
# Fingers by bone id (thumb: met1, pro1, dis1; fingers: pro, int, dis; the metacarpals move with the palm).
FINGERS = ((1, 2, 3), (5, 6, 7), (9, 10, 11), (13, 14, 15), (17, 18, 19))
# The restarts of :meth:`BoneFit.fit_restarted`: the fingers' flexion at these shares of each joint's range
# (abduction 0), and the estimate with the phalanges' angles of these neighbouring fingers (indices into
# FINGERS) swapped, as when an estimate curls the wrong one of two fingers.
RESTART_CURLS = (0.0, 0.35, 0.7)
RESTART_SWAPS = ((1, 2), (2, 3), (3, 4))
RESTART_ROUNDS = 2  # of COVERAGE_RADIUS_MM for each restart (the composed pose gets all of them)
# The bones that the curled restarts bend: the phalanges (the metacarpals, the thumb's too, stay with the palm).
PHALANGES = (2, 3, 5, 6, 7, 9, 10, 11, 13, 14, 15, 17, 18, 19)
N_PARTS = 6  # parts by finger: the carpus and five fingers (metacarpals with their finger)
PRIOR_BLUR, PRIOR_BOX = 3, 5


def part_of_bone(model: PianoModel) -> np.ndarray:
    """``[20]`` each bone's part (:attr:`BoneMap.parts`): 0 carpus, 1 thumb .. 5 little finger."""
    return np.array([model.finger_of_bone(b) for b in range(N_BONES)])


def prior_channels(model: PianoModel, labels: np.ndarray) -> np.ndarray:
    """The finger net's ``prior`` input: ``[6, X, Y, Z]`` float32, per part (carpus, thumb .. little finger) the
    estimated bones' mask from their label volume (bone id + 1, :func:`piano.io.labels.rasterize_bones`), blurred
    by :data:`PRIOR_BLUR` box filters of :data:`PRIOR_BOX` voxels (a 2.5-voxel Gaussian, reaching 12 mm): the
    estimate is that far off, and the blur says which part is near a voxel that the estimate misses."""
    parts = np.concatenate([[-1], part_of_bone(model)])[labels]
    prior = np.stack([parts == p for p in range(N_PARTS)]).astype(np.float32)
    for _ in range(PRIOR_BLUR):
        prior = ndimage.uniform_filter(prior, size=(1, PRIOR_BOX, PRIOR_BOX, PRIOR_BOX), mode="constant")
    return prior


def layer_sign(mirrored: bool) -> np.ndarray:
    """Per-axis factors between the layer frame of a result and the world (its own inverse): x negated for a
    mirrored (left) hand, the identity otherwise."""
    return np.array([-1.0, 1.0, 1.0]) if mirrored else np.ones(3)


def _deg_range(lo: float, hi: float, step: float) -> np.ndarray:
    return np.radians(np.arange(lo, hi + 1e-6, step))


# Per bone of a finger, proximal first: the (flexion, abduction) values searched (degrees, inside the joint
# limits; the synthetic hands use all of them). Steps of 10-15 degrees put a fingertip within ~5 mm of any pose.
_THUMB_SEARCH = (
    (_deg_range(-20, 40, 10), _deg_range(-35, 35, 10)),
    (_deg_range(-60, 60, 15), _deg_range(-45, 65, 15)),
    (_deg_range(-45, 95, 15), _deg_range(-45, 25, 15)),
)
_FINGER_SEARCH = (
    (_deg_range(-30, 100, 10), _deg_range(-25, 25, 10)),
    (_deg_range(-20, 115, 10), _deg_range(-45, 45, 15)),
    (_deg_range(-30, 80, 10), _deg_range(-30, 30, 15)),
)


# A finger's metacarpal (its joint limits), searched with the finger where the map tells the fingers apart.
# On the bone net's single mask searching it made the fit worse (any metacarpal pose that lays the finger on
# some bone scores well there); with parts (true parts on the bone net's mask, 24 held-out scans) it takes
# the mean joint error from 3.29 to 3.01 mm.
_MET_SEARCH = (_deg_range(-15, 25, 10), _deg_range(-15, 25, 10))


def _search_grid(finger: tuple[int, ...], metacarpal: bool) -> list[tuple[int, np.ndarray, np.ndarray]]:
    grid = _THUMB_SEARCH if finger[0] == 1 else _FINGER_SEARCH
    out = [(bone, *values) for bone, values in zip(finger, grid, strict=True)]
    if metacarpal and finger[0] != 1:
        out.insert(0, (finger[0] - 1, *_MET_SEARCH))
    return out


def _edge(mask: np.ndarray, fov: np.ndarray) -> np.ndarray:
    return mask & ~ndimage.binary_erosion(mask | ~fov, border_value=1)


def _signed_distance(mask: np.ndarray, fov: np.ndarray) -> np.ndarray:
    outside = ndimage.distance_transform_edt(~mask)
    inside = ndimage.distance_transform_edt(mask | ~fov)  # the FOV's edge is no boundary
    sdf = np.clip((outside - inside) * SPACING_MM, -SDF_CLIP_MM, SDF_CLIP_MM).astype(np.float32)
    sdf[~fov] = 0.0
    return sdf


def _boundary_distance(mask: np.ndarray, fov: np.ndarray) -> np.ndarray:
    dist = ndimage.distance_transform_edt(~_edge(mask, fov)) * SPACING_MM
    dist = np.minimum(dist, SDF_CLIP_MM).astype(np.float32)
    dist[~fov] = OUTSIDE_FOV_MM
    return dist


@dataclass(frozen=True)
class MaskFields:
    """What a fit needs of a mask, per part (the whole mask as one part, or the map's parts): ``sdf
    [P, X, Y, Z]`` (:meth:`BoneMap.signed_distance`), ``search [P, X, Y, Z]`` (:meth:`BoneMap.boundary_distance`)
    and ``edges`` (per part, the world positions of its boundary voxels, :meth:`BoneMap.edge`)."""

    sdf: np.ndarray
    search: np.ndarray
    edges: list[np.ndarray]


@dataclass(frozen=True)
class BoneMap:
    """The bone net's answer on a world-aligned grid: ``prob`` (hand bone probability), ``affine`` (voxel ->
    world mm, axes world-aligned, spacing :data:`SPACING_MM`), ``fov`` (voxel inside the scan) and, from the
    bone identity net, ``parts`` (per voxel its part: by default 0 carpus, 1 thumb .. 5 little finger, as
    :meth:`PianoModel.finger_of_bone`, or any grouping ``part_of_bone`` names; ``None`` from the bone net
    alone, which does not tell the bones apart)."""

    prob: np.ndarray
    affine: np.ndarray
    fov: np.ndarray
    parts: np.ndarray | None = None
    part_of_bone: np.ndarray | None = None  # [20] each bone's part in ``parts`` (default: its finger)

    def bone_parts(self, model: PianoModel) -> np.ndarray:
        """``[20]`` each bone's index into :meth:`fields` (all 0 without :attr:`parts`)."""
        if self.parts is None:
            return np.zeros(N_BONES, int)
        return part_of_bone(model) if self.part_of_bone is None else np.asarray(self.part_of_bone, int)

    @classmethod
    def fov_of(cls, volume: Volume, shape: tuple[int, int, int], affine: np.ndarray) -> np.ndarray:
        """Which voxels of the grid ``(shape, affine)`` lie inside ``volume``'s field of view."""
        m = np.linalg.inv(volume.affine) @ np.asarray(affine, dtype=np.float64)  # grid voxel -> scan voxel
        ramps = [np.arange(n, dtype=np.float32) for n in shape]
        inside = np.ones(shape, bool)
        for axis, size in enumerate(volume.shape):  # one scan axis at a time, as separable ramps
            src = (m[axis, 3] + m[axis, 0] * ramps[0][:, None, None] + m[axis, 1] * ramps[1][None, :, None]
                   + m[axis, 2] * ramps[2][None, None, :])  # fmt: skip
            inside &= (src >= -0.5) & (src <= size - 0.5)
        return inside

    def covers(self, world: np.ndarray, margin_mm: float) -> bool:
        """Whether every point ``[N, 3]`` (world mm) lies inside the grid, at least ``margin_mm`` from its faces."""
        idx = (np.asarray(world) - self.origin) / SPACING_MM
        inner = margin_mm / SPACING_MM
        return bool(np.all(idx >= inner) and np.all(idx <= np.array(self.prob.shape) - 1 - inner))

    def arrays(self) -> dict[str, np.ndarray]:
        """The map as small arrays to store, for :meth:`from_arrays`: the fit reads only which voxels are bone
        (``prob > 0.5``), so the bone voxels and the field of view go bit-packed (a few tens of kB)."""
        return {"bone_bits": np.packbits(self.prob > 0.5), "fov_bits": np.packbits(self.fov),
                "shape": np.array(self.prob.shape), "affine": np.asarray(self.affine)}  # fmt: skip

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> BoneMap:
        """A map (without parts; probability 1 on bone, 0 elsewhere) from :meth:`arrays`."""
        shape = tuple(int(s) for s in arrays["shape"])
        n = int(np.prod(shape))
        bone = np.unpackbits(arrays["bone_bits"])[:n].reshape(shape).astype(np.float32)
        fov = np.unpackbits(arrays["fov_bits"])[:n].reshape(shape).astype(bool)
        return cls(bone, np.asarray(arrays["affine"], np.float64), fov)

    @property
    def mask(self) -> np.ndarray:
        return (self.prob > 0.5) & self.fov

    @property
    def origin(self) -> np.ndarray:
        return self.affine[:3, 3]

    def edge(self, mask: np.ndarray | None = None) -> np.ndarray:
        """The boundary voxels of ``mask`` (default :attr:`mask`): bone voxels next to non-bone inside the scan
        (where the field of view cuts a bone is no bone surface)."""
        return _edge(self.mask if mask is None else mask, self.fov)

    def signed_distance(self, mask: np.ndarray | None = None) -> np.ndarray:
        """Signed distance (mm, > 0 outside bone) to the boundary of ``mask`` (default :attr:`mask`), clipped
        to :data:`SDF_CLIP_MM`; 0 outside the scan."""
        return _signed_distance(self.mask if mask is None else mask, self.fov)

    def boundary_distance(self, mask: np.ndarray) -> np.ndarray:
        """Distance (mm) to :meth:`edge` of ``mask`` on either side, clipped as :meth:`signed_distance` (one
        distance transform instead of two: enough where only its square counts), :data:`OUTSIDE_FOV_MM`
        outside the scan."""
        return _boundary_distance(mask, self.fov)

    def fields(self) -> MaskFields:
        """:class:`MaskFields` of the whole mask (one part) or, with :attr:`parts`, of each of the six parts.

        A part's fields are computed on its bounding box plus the clip distance (beyond it they are the clip
        value anyway): six small distance transforms instead of six of the whole grid. They are computed once
        per map: every fit on it (the other side's, the polish with the pose prior, restarts) reads the same."""
        return self._fields

    @cached_property
    def _fields(self) -> MaskFields:
        mask = self.mask
        if self.parts is None:
            edge = np.argwhere(self.edge(mask)) * SPACING_MM + self.origin
            return MaskFields(self.signed_distance(mask)[None], self.boundary_distance(mask)[None], [edge])
        n = N_PARTS if self.part_of_bone is None else int(np.max(self.part_of_bone)) + 1
        sdf = np.full((n, *mask.shape), SDF_CLIP_MM, np.float32)
        search = np.full((n, *mask.shape), SDF_CLIP_MM, np.float32)
        sdf[:, ~self.fov] = 0.0
        search[:, ~self.fov] = OUTSIDE_FOV_MM
        pad = int(np.ceil(SDF_CLIP_MM / SPACING_MM)) + 1

        def part_fields(part: int) -> tuple[tuple[slice, ...], np.ndarray, np.ndarray, np.ndarray] | None:
            m = mask & (self.parts == part)
            found = np.argwhere(m)
            if not len(found):
                return None
            lo = np.maximum(found.min(axis=0) - pad, 0)
            hi = np.minimum(found.max(axis=0) + pad + 1, mask.shape)
            box: tuple[slice, ...] = tuple(slice(int(a), int(b)) for a, b in zip(lo, hi, strict=True))
            edge = (np.argwhere(_edge(m[box], self.fov[box])) + lo) * SPACING_MM + self.origin
            return box, _signed_distance(m[box], self.fov[box]), _boundary_distance(m[box], self.fov[box]), edge

        edges = []
        for part, found in enumerate(thread_map(part_fields, range(n))):  # the parts' distance transforms at once
            if found is None:
                edges.append(np.zeros((0, 3)))
                continue
            box, signed, boundary, edge = found
            sdf[part][box] = signed
            search[part][box] = boundary
            edges.append(edge)
        return MaskFields(sdf, search, edges)

    def sample(self, field: np.ndarray, world: np.ndarray, part: np.ndarray | None = None) -> np.ndarray:
        """``field`` trilinearly at world points ``[..., 3]`` (nearest edge value beyond the grid); with
        ``part`` (per point, broadcast against ``world[..., 0]``), ``field [P, X, Y, Z]`` at each point's part."""
        idx = ((world - self.origin) / SPACING_MM).reshape(-1, 3).T
        if part is not None:
            idx = np.vstack([np.broadcast_to(part, world.shape[:-1]).reshape(1, -1), idx])
        return ndimage.map_coordinates(field, idx, order=1, mode="nearest").reshape(world.shape[:-1])

    def sample_gradient(self, steps: tuple[np.ndarray, ...], world: np.ndarray, part: np.ndarray | None = None
                        ) -> np.ndarray:  # fmt: skip
        """The gradient (per mm) of :meth:`sample` of a field at world points ``[..., 3]``: ``[..., 3]``, 0 beyond
        the grid. ``steps``: the field's differences along each axis (:func:`cell_steps`); ``part`` as in
        :meth:`sample` (:func:`trilinear_gradient`)."""
        idx = ((world - self.origin) / SPACING_MM).reshape(-1, 3).T
        lead = None if part is None else np.broadcast_to(part, world.shape[:-1]).reshape(-1)
        return (trilinear_gradient(steps, idx, lead) / SPACING_MM).reshape(world.shape)


def trilinear_gradient(steps: tuple[np.ndarray, ...], idx: np.ndarray, part: np.ndarray | None = None) -> np.ndarray:
    """The gradient (per voxel step) of a trilinearly interpolated field at grid positions ``idx [3, N]``
    (voxel indices): ``[N, 3]``, 0 beyond the grid. ``steps``: the field's differences along each axis
    (:func:`cell_steps`); ``part [N]``: the leading index of a stack of fields ``[P, X, Y, Z]`` per position.

    Along an axis the trilinear field is linear within a cell, so its derivative there is the cell's
    difference along that axis, interpolated bilinearly across the other two (clamped at the grid's edges,
    as the field's own samples are)."""
    out = np.zeros(idx.shape[::-1])
    for axis in range(3):
        field = steps[axis]
        shape = field.shape[-3:]
        flat = field.reshape(-1)
        base = (
            np.zeros(idx.shape[1], dtype=np.int64) if part is None else np.asarray(part, np.int64) * int(np.prod(shape))
        )
        stride = np.array([shape[1] * shape[2], shape[2], 1])
        cell = np.clip(np.floor(idx[axis]), 0, shape[axis] - 1).astype(np.int64)  # on the differences' own grid
        base = base + cell * stride[axis]
        corners = [(base, np.ones(idx.shape[1]))]
        for other in (a for a in range(3) if a != axis):
            x = np.clip(idx[other], 0, shape[other] - 1)
            lo = np.minimum(np.floor(x), max(shape[other] - 2, 0)).astype(np.int64)
            f = x - lo
            hi = np.minimum(lo + 1, shape[other] - 1)
            corners = [(i + j * stride[other], w * g) for i, w in corners for j, g in ((lo, 1 - f), (hi, f))]
        inside = (idx[axis] >= 0) & (idx[axis] <= shape[axis])
        out[:, axis] = np.where(inside, sum(w * flat[i] for i, w in corners), 0.0)
    return out


def cell_steps(field: np.ndarray) -> tuple[np.ndarray, ...]:
    """``field``'s differences between neighbouring voxels along each of its last three (spatial) axes (for
    :meth:`BoneMap.sample_gradient`)."""
    return tuple(np.diff(field, axis=field.ndim - 3 + axis) for axis in range(3))


def map_grid(vertices: np.ndarray, margin_mm: float = MARGIN_MM) -> tuple[tuple[int, int, int], np.ndarray]:
    """The world-aligned :data:`SPACING_MM` grid (shape divisible by 4, as the bone net needs) around
    ``vertices [V, 3]`` (world mm) plus a margin: ``(shape, affine)``."""
    lo = vertices.min(axis=0) - margin_mm
    size = np.ceil(((vertices.max(axis=0) + margin_mm - lo) / SPACING_MM + 1.0) / 4.0).astype(int) * 4
    affine = np.diag([SPACING_MM, SPACING_MM, SPACING_MM, 1.0])
    affine[:3, 3] = lo
    return (int(size[0]), int(size[1]), int(size[2])), affine


@dataclass(frozen=True)
class PointMotion:
    """Points and their first-order motion from :meth:`PosedPoints.linearised`: a point's change to row ``k``
    is ``rates[bone, k] @ basis[:, point]`` (its bone's turn, its joint's move and the shape's change, each
    times what a unit of it does to the point), so a Jacobian's projections need no ``[K, S, 3]`` array."""

    points: np.ndarray  # [S, 3] row 0's points
    rates: np.ndarray  # [20, K, R] per bone and row: turn (3), joint move (3), shape change (n)
    basis: np.ndarray  # [R, S, 3] per point, its motion per unit of each rate
    bone: np.ndarray  # [S] each point's bone
    runs: list[tuple[int, slice]]  # each bone's points (they are sorted by bone)

    def along(self, direction: np.ndarray) -> np.ndarray:
        """``[K, S]``: each point's change along its ``direction [S, 3]`` (e.g. a distance field's gradient)."""
        projected = np.einsum("rsc,sc->rs", self.basis, direction)
        out = np.empty((self.rates.shape[1], len(self.bone)))
        for b, run in self.runs:
            out[:, run] = self.rates[b] @ projected[:, run]
        return out

    def at(self, index: np.ndarray | None = None) -> np.ndarray:
        """``[K, len(index), 3]``: the change of the points ``index`` (default: all; fastest sorted by bone)."""
        index = np.arange(len(self.bone)) if index is None else np.asarray(index)
        order = np.argsort(self.bone[index], kind="stable")  # one product per bone, on contiguous runs
        bone, basis = self.bone[index[order]], self.basis[:, index[order]]
        cuts = [0, *(np.flatnonzero(np.diff(bone)) + 1), len(bone)] if len(bone) else []
        r, k = len(basis), self.rates.shape[1]
        out = np.empty((k, len(bone), 3))
        for lo, hi in itertools.pairwise(cuts):
            out[:, lo:hi] = (self.rates[bone[lo]] @ basis[:, lo:hi].reshape(r, -1)).reshape(k, -1, 3)
        if np.any(np.diff(order) < 0):
            out[:, order] = out.copy()
        return out


class PosedPoints:
    """Posed positions of a subset of PIANO vertices, several times cheaper than the whole layer.

    Skinning is one bone per vertex, so a vertex is its rest position (template + shape) about its bone's
    joint, turned by the bone's world rotation and carried to the bone's posed joint (from a joints-only
    pass of the layer, which also applies ``trans``)."""

    joint_rest: np.ndarray  # [25 * 3] rest joints
    joint_shape: np.ndarray  # [n_shape, 25 * 3] their shape displacements
    parent_bone: np.ndarray  # [20] each bone's parent bone (-1 for the root)
    subtree: np.ndarray  # [20, 20] bool: bone c moves with bone b

    def __init__(
        self, model: PianoModel, fitter: Fitter, index: np.ndarray, like: PosedPoints | None = None,
        rest: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> None:  # fmt: skip
        """``like``: another instance for the same model to take the joint tables from (they do not depend on
        ``index``). ``rest``: other points to pose instead of the vertices ``index`` names, each moving with the
        bone of its vertex: rest positions ``[S, 3]`` and shape displacements ``[n_shape, S, 3]``, in the order
        of ``index`` sorted by bone."""
        n = fitter.n_shape
        self.layer = fitter.layer
        bone_of = np.asarray(model.vertex_bone)
        index = np.asarray(index)
        self.index = index[np.argsort(bone_of[index], kind="stable")]  # grouped by bone: a product per bone
        bones = bone_of[self.index]
        members = [(b, np.flatnonzero(bones == b)) for b in range(N_BONES)]
        self.runs = [(b, slice(int(i[0]), int(i[-1]) + 1)) for b, i in members if len(i)]
        self.bone_joint = np.asarray(model.bone_joint)
        self.rest = model.template[self.index].ravel()  # [S * 3]
        self.rest_shape = model.shape_basis[:n, self.index].reshape(n, -1)  # [n, S * 3]
        if rest is not None:
            self.rest, self.rest_shape = np.ravel(rest[0]), np.reshape(rest[1][:n], (n, -1))
        self.bone = bones  # [S] bone of each point
        if like is not None:
            self.joint_rest, self.joint_shape = like.joint_rest, like.joint_shape
            self.parent_bone, self.subtree = like.parent_bone, like.subtree
            return
        regressor = model.joint_regressor
        self.joint_rest = (regressor @ model.template).ravel()  # [25 * 3]
        self.joint_shape = np.einsum("jv,kvc->kjc", regressor, model.shape_basis[:n]).reshape(n, -1)
        parent_joint = np.asarray(model.parents)[self.bone_joint]
        joint_bone = np.asarray(model.joint_bone)
        self.parent_bone = np.where(parent_joint >= 0, joint_bone[np.maximum(parent_joint, 0)], -1)
        # subtree[b, c]: bone c moves with bone b (c is b or below it).
        self.subtree = np.eye(N_BONES, dtype=bool)
        for c in range(N_BONES):
            p = self.parent_bone[c]
            while p >= 0:
                self.subtree[p, c] = True
                p = self.parent_bone[p]

    def _world_rotations(self, theta: np.ndarray) -> np.ndarray:
        """``[B, 20, 3, 3]``: each bone's rotation in the layer frame (its own and its ancestors')."""
        local = axis_angle_to_matrix(np.asarray(theta, dtype=np.float64))
        world = np.empty_like(local)
        for b, p in enumerate(self.parent_bone):  # bones are in tree order
            world[:, b] = local[:, b] if p < 0 else world[:, p] @ local[:, b]
        return world

    def __call__(self, theta: np.ndarray, beta: np.ndarray, trans: np.ndarray) -> np.ndarray:
        """``[B, S, 3]`` (vertices :attr:`index`, sorted by bone) for ``theta [B, 20, 3]``, ``beta [B, n]``,
        ``trans [B, 3]``."""
        k = len(theta)
        world = self._world_rotations(theta)
        posed_joints = self.layer(theta, beta, trans, with_vertices=False).joints  # [B, 25, 3]
        rest = (self.rest + beta @ self.rest_shape).reshape(k, -1, 3)
        joint_rest = (self.joint_rest + beta @ self.joint_shape).reshape(k, -1, 3)
        out = np.empty_like(rest)
        for b, run in self.runs:
            j = self.bone_joint[b]
            out[:, run] = (rest[:, run] - joint_rest[:, j, None]) @ np.swapaxes(world[:, b], 1, 2)
            out[:, run] += posed_joints[:, j, None]
        return out

    def linearised(self, theta: np.ndarray, beta: np.ndarray, trans: np.ndarray) -> PointMotion:
        """The points of row 0 and their change to each other row, to first order (rows 1.. are row 0 moved
        by a tiny step, as a Jacobian's rows are), without posing every row.

        A point moves with its joint, turns with its bone (a small change ``d`` of a bone's axis-angle turns
        it and its subtree by ``R_parent J_l(theta) d`` about its joint: :func:`axis_angle_left_jacobian`)
        and stretches with the shape; the joints' own change comes from one joints-only pass of the layer.
        """
        n = len(self.rest_shape)
        theta0 = np.asarray(theta[0], dtype=np.float64)
        world = self._world_rotations(theta0[None])[0]  # [20, 3, 3]
        parent = np.where((self.parent_bone >= 0)[:, None, None], world[np.maximum(self.parent_bone, 0)], np.eye(3))
        turn = np.einsum("bij,bjk->bik", parent, axis_angle_left_jacobian(theta0))
        spin = np.einsum("bij,kbj->kbi", turn, theta[1:] - theta0)  # [K, 20, 3] each bone's own turn
        spin = np.einsum("kbi,bc->kci", spin, self.subtree.astype(np.float64))  # with its ancestors'
        joints = self.layer(theta, beta, trans, with_vertices=False).joints  # [B, 25, 3]
        moves = (joints[1:] - joints[0])[:, self.bone_joint]  # [K, 20, 3] each bone's joint
        dbeta = np.broadcast_to((beta[1:] - beta[0])[:, None], (len(spin), N_BONES, n))
        joint = self.bone_joint[self.bone]  # [S]
        arm = (self.rest + beta[0] @ self.rest_shape).reshape(-1, 3)
        arm = arm - (self.joint_rest + beta[0] @ self.joint_shape).reshape(-1, 3)[joint]
        for b, run in self.runs:
            arm[run] = arm[run] @ world[b].T  # the point from its joint, posed
        shape_arm = self.rest_shape.reshape(n, -1, 3) - self.joint_shape.reshape(n, -1, 3)[:, joint]
        # Per point, its motion per unit of (spin, joint move, shape): rows e_i x arm, e_i, the turned shape arm.
        basis = np.zeros((6 + n, len(arm), 3))
        basis[0, :, 1], basis[0, :, 2] = -arm[:, 2], arm[:, 1]
        basis[1, :, 0], basis[1, :, 2] = arm[:, 2], -arm[:, 0]
        basis[2, :, 0], basis[2, :, 1] = -arm[:, 1], arm[:, 0]
        basis[3:6] = np.eye(3)[:, None, :]
        for b, run in self.runs:
            basis[6:, run] = shape_arm[:, run] @ world[b].T
        rates = np.ascontiguousarray(np.concatenate([spin, moves, dbeta], axis=2).transpose(1, 0, 2))  # [20, K, 6 + n]
        return PointMotion(arm + joints[0, joint], rates, basis, self.bone, self.runs)


@dataclass(frozen=True)
class BoneFitResult:
    """A :class:`FitResult` in the layer frame plus how well the bones sit on the mask: ``surface_mm`` (mean
    absolute signed distance of the visible vertices), ``finger_surface_mm [5]`` (the same per finger, thumb
    to little, each with its metacarpal; NaN for a finger outside the field of view) and ``coverage`` (share
    of the mask's boundary voxels near the hand within 2 voxels of a vertex), and ``pose_nll``: how unlikely the
    fitted pose is among hands (:meth:`BoneFit.pose_nll`)."""

    fit: FitResult
    surface_mm: float
    coverage: float
    finger_surface_mm: np.ndarray
    pose_nll: float


class BoneFit:
    """Fits PIANO to a :class:`BoneMap` from an estimate; reusable per model."""

    def __init__(self, model: PianoModel, fitter: Fitter | None = None) -> None:
        self.model = model
        self.fitter = fitter or Fitter(model, 10)
        self.layer = self.fitter.layer
        vertex_bone = np.asarray(model.vertex_bone)
        self.points = PosedPoints(model, self.fitter, np.arange(0, len(vertex_bone), SURFACE_POINTS_EVERY))
        self.bone_points = [
            PosedPoints(model, self.fitter, np.flatnonzero(vertex_bone == b)[::SURFACE_POINTS_EVERY], self.points)
            for b in range(N_BONES)
        ]
        self.bone_part = part_of_bone(model)
        self.vertex_finger = self.bone_part[vertex_bone]
        self._with_pose_prior: dict[float, BoneFit] = {}

    def with_pose_prior(self, weight: float) -> BoneFit:
        """A bone fit of the same model whose fits also weigh the pose prior of the synthetic hands
        (:class:`piano.fitting.Priors` ``pose_weight``), built once per weight."""
        if weight not in self._with_pose_prior:
            priors = replace(self.fitter.priors, pose_weight=weight)
            self._with_pose_prior[weight] = BoneFit(self.model, Fitter(self.model, self.fitter.n_shape, priors))
        return self._with_pose_prior[weight]

    def pose_nll(self, theta: np.ndarray) -> float:
        """The negative log-density (up to a constant) of the pose ``theta [20, 3]`` under the pose prior of the
        synthetic hands (:meth:`piano.anatomy.PosePrior.nll`; the global rotation does not count). A hand of one side
        fitted to the other side's bones can lay them on the mask only with fingers bent as hands seldom bend, so
        this tells the sides apart where the bone surface distance alone cannot (``piano.mri.pipeline``)."""
        return float(self.fitter.pose_prior.nll(theta_to_angles(self.fitter.frames, np.asarray(theta, np.float64))))

    def point_parts(self, bones: BoneMap) -> np.ndarray:
        """The part (index into :class:`MaskFields`) of each of :attr:`points`: its part with the map's
        parts, 0 (the whole mask) otherwise."""
        return bones.bone_parts(self.model)[self.points.bone]

    def fit(
        self, bones: BoneMap, theta: np.ndarray, beta: np.ndarray, trans: np.ndarray, mirrored: bool,
        joint_targets: dict[int, np.ndarray] | None = None, search: bool = True, rounds: int | None = None,
    ) -> BoneFitResult:  # fmt: skip
        """Fit from ``theta, beta, trans`` (layer frame; ``mirrored``: the layer frame is the world with x
        negated). ``joint_targets``: joint index -> position (layer frame, mm) the joint is held to, with the
        weight of :data:`JOINT_TARGET_WEIGHT` (a person's correction); ``search``: the finger search rounds;
        ``rounds``: only the first so many of :data:`COVERAGE_RADIUS_MM` (a quick fit)."""
        sign = layer_sign(mirrored)
        mask = bones.mask
        fields = bones.fields()
        steps = cell_steps(fields.sdf)
        parts = self.point_parts(bones)
        theta, beta, trans = (np.asarray(a, dtype=np.float64) for a in (theta, beta, trans))
        rng = np.random.default_rng(0)
        fit = None
        for round_, radius in enumerate(COVERAGE_RADIUS_MM[:rounds]):
            if search and round_ in SEARCH_ROUNDS:
                theta = self.search_fingers(bones, mask, fields, theta, beta, trans, sign)
            world = self.points(theta[None], beta[None], trans[None])[0] * sign
            edge, nearest, dist = correspondences(world, parts, fields.edges)
            keep = np.flatnonzero(dist <= radius)
            if len(keep) > MAX_COVERAGE_POINTS:
                keep = rng.choice(keep, MAX_COVERAGE_POINTS, replace=False)
            residual, derivative = surface_and_coverage(
                self.points, sign, DATA_WEIGHT, lambda v: bones.sample(fields.sdf, v, parts),
                lambda v: bones.sample_gradient(steps, v, parts), edge[keep], nearest[keep],
            )  # fmt: skip
            if joint_targets:
                residual, derivative = self._held(residual, derivative, joint_targets)
            fit = self.fitter.fit_parameters(
                residual, theta=theta, beta=beta, trans=trans, max_iter=LM_ITERATIONS, derivative=derivative
            )
            theta, beta, trans = fit.theta, fit.beta, fit.trans
        assert fit is not None
        return self._quality(bones, fields, fit, sign)

    def _held(self, residual: ParamResidual, derivative: ParamDerivative, targets: dict[int, np.ndarray]
              ) -> tuple[ParamResidual, ParamDerivative]:  # fmt: skip
        """The data term and its linearisation with the joints of ``targets`` held to their positions."""
        index = np.array(sorted(targets), dtype=int)
        where = np.stack([np.asarray(targets[j], dtype=np.float64) for j in index])
        w = np.sqrt(DATA_WEIGHT * JOINT_TARGET_WEIGHT)

        def joints(theta: np.ndarray, beta: np.ndarray, trans: np.ndarray) -> np.ndarray:
            return self.layer(theta, beta, trans, with_vertices=False).joints[:, index]

        def held_residual(theta: np.ndarray, beta: np.ndarray, trans: np.ndarray) -> np.ndarray:
            rows = w * (joints(theta, beta, trans) - where).reshape(len(theta), -1)
            return np.concatenate([residual(theta, beta, trans), rows], axis=1)

        def held_derivative(theta: np.ndarray, beta: np.ndarray, trans: np.ndarray) -> np.ndarray:
            j = joints(theta, beta, trans)
            rows = w * (j[1:] - j[0]).reshape(len(theta) - 1, -1)
            return np.concatenate([derivative(theta, beta, trans), rows], axis=1)

        return held_residual, held_derivative

    def _quality(self, bones: BoneMap, fields: MaskFields, fit: FitResult, sign: np.ndarray) -> BoneFitResult:
        world = fit.vertices * sign
        parts = bones.bone_parts(self.model)[np.asarray(self.model.vertex_bone)]
        visible = bones.sample(bones.fov.astype(np.float32), world) > 0.5
        sdf = np.abs(bones.sample(fields.sdf, world, parts))
        surface = float(sdf[visible].mean()) if visible.any() else float("inf")
        fingers = [visible & (self.vertex_finger == f) for f in range(1, 6)]
        by_finger = np.array([sdf[f].mean() if f.any() else np.nan for f in fingers])
        coverage = 0.0
        _, _, dist = correspondences(world, np.broadcast_to(parts, len(world)), fields.edges)
        near = dist <= COVERAGE_RADIUS_MM[0]
        if near.any():
            coverage = float(np.mean(dist[near] <= 2 * SPACING_MM))
        return BoneFitResult(fit, surface, coverage, by_finger, self.pose_nll(fit.theta))

    def search_fingers(
        self, bones: BoneMap, mask: np.ndarray, fields: MaskFields, theta: np.ndarray, beta: np.ndarray,
        trans: np.ndarray, sign: np.ndarray,
    ) -> np.ndarray:  # fmt: skip
        """Theta with each finger replaced by the best of a beam search over its bones' angles (or kept).

        With the map's parts each bone is scored on its own part's boundary distance; on the bone
        net's single mask, bone that the other (current) bones explain costs as much as a miss."""
        frames = self.fitter.frames
        angles = theta_to_angles(frames, theta)
        bone_parts = bones.bone_parts(self.model)
        if bones.parts is not None:  # each finger on its own parts' fields: the fingers are independent
            found = thread_map(lambda f: self._search_finger(bones, fields.search, bone_parts, angles, f, theta, beta,
                                                             trans, sign), FINGERS)  # fmt: skip
            for rows, better in found:
                if better is not None:
                    angles[rows] = better[rows]
            return angles_to_theta(frames, angles, theta[0])
        labels = None
        for finger in FINGERS:
            if labels is None:  # the current bones (again after a finger changed)
                world = self.layer(angles_to_theta(frames, angles[None], theta[0][None]), beta[None], trans[None])
                labels = rasterize_bones(self.model, world.vertices[0] * sign, mask.shape, bones.affine)
            others = (labels > 0) & ~np.isin(labels - 1, finger)
            others = ndimage.binary_dilation(others, iterations=PENALTY_DILATION)
            free = np.where(others & mask, np.float32(SDF_CLIP_MM), fields.search[0])
            _, better = self._search_finger(bones, free[None], bone_parts, angles, finger, theta, beta, trans, sign)
            if better is not None:
                angles, labels = better, None
        return angles_to_theta(frames, angles, theta[0])

    def _search_finger(
        self, bones: BoneMap, search: np.ndarray, bone_parts: np.ndarray, angles: np.ndarray, finger: tuple[int, ...],
        theta: np.ndarray, beta: np.ndarray, trans: np.ndarray, sign: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray | None]:  # fmt: skip
        """One finger of :meth:`search_fingers`: the angle rows it searches, and ``angles`` with the beam's best
        for them, or None when that is not enough better (:data:`SEARCH_GAIN`) than the current angles.
        ``search [P, X, Y, Z]``: the boundary distance each bone is scored on, at its part ``bone_parts``
        (:meth:`BoneMap.bone_parts`; without the map's parts one field for all)."""
        beam = [(0.0, angles)]
        levels = _search_grid(finger, metacarpal=bones.parts is not None)
        for bone, flexion, abduction in levels:
            candidates = []
            for cost, a0 in beam:
                for f, b in [(a0[bone - 1, 0], a0[bone - 1, 1]), *itertools.product(flexion, abduction)]:
                    a = a0.copy()
                    a[bone - 1, :2] = f, b
                    candidates.append((cost, a))
            costs = np.array([c for c, _ in candidates]) + self._bone_cost(
                bones, search[bone_parts[bone]], np.stack([a for _, a in candidates]), theta[0], beta, trans, sign,
                bone,
            )  # fmt: skip
            beam = [(costs[k], candidates[k][1]) for k in np.argsort(costs)[:BEAM]]
        current = sum(
            float(self._bone_cost(bones, search[bone_parts[b]], angles[None], theta[0], beta, trans, sign, b)[0])
            for b, _, _ in levels
        )
        rows = np.array([bone - 1 for bone, _, _ in levels])
        return rows, beam[0][1] if beam[0][0] < SEARCH_GAIN * current else None

    def restart_thetas(self, theta: np.ndarray) -> list[np.ndarray]:
        """The starts of :meth:`fit_restarted` from ``theta [20, 3]`` (the palm and global rotation kept): the
        fingers flat and curled (:data:`RESTART_CURLS`), and neighbouring fingers' angles swapped
        (:data:`RESTART_SWAPS`)."""
        frames = self.fitter.frames
        angles = theta_to_angles(frames, theta)
        fingers = np.array(PHALANGES) - 1  # angle rows: bone id - 1
        lo, hi = np.radians(self.fitter.limits[1:, 0, 0]), np.radians(self.fitter.limits[1:, 0, 1])
        out = []
        for curl in RESTART_CURLS:
            a = angles.copy()
            a[fingers, 0] = lo[fingers] + curl * (hi[fingers] - lo[fingers])
            a[fingers, 1] = 0.0
            out.append(angles_to_theta(frames, a, theta[0]))
        for f, g in RESTART_SWAPS:
            a = angles.copy()
            rows_f, rows_g = np.array(FINGERS[f]) - 1, np.array(FINGERS[g]) - 1
            a[rows_f], a[rows_g] = angles[rows_g], angles[rows_f]
            out.append(angles_to_theta(frames, a, theta[0]))
        return out

    def fit_restarted(self, bones: BoneMap, first: BoneFitResult, theta: np.ndarray, beta: np.ndarray,
                      trans: np.ndarray, mirrored: bool) -> BoneFitResult:  # fmt: skip
        """A second chance for a poor fit ``first`` (from ``theta, beta, trans``): fits from
        :meth:`restart_thetas` (quick fits, :data:`RESTART_ROUNDS` rounds), then one more fit from ``first``'s
        palm with each finger (its metacarpal included) as the fit where that finger sat closest to the mask
        (``finger_surface_mm``). The fit's surface distance prefers the right pose (see docs/mri.md), so the
        lower of ``first`` and that fit is returned. About four times the time of one fit."""
        fits = [first] + [self.fit(bones, t, beta, trans, mirrored, rounds=RESTART_ROUNDS)
                          for t in self.restart_thetas(theta)]  # fmt: skip
        frames = self.fitter.frames
        composed = theta_to_angles(frames, first.fit.theta)
        by_finger = np.array([np.asarray(f.finger_surface_mm, np.float64) for f in fits])  # [fits, 5]
        finger_of = self.bone_part[1:]  # per angle row (bone id - 1): its finger, 1 thumb .. 5 little
        for finger in range(5):
            if np.all(np.isnan(by_finger[:, finger])):
                continue
            best = fits[int(np.nanargmin(by_finger[:, finger]))]
            rows = finger_of == finger + 1
            composed[rows] = theta_to_angles(frames, best.fit.theta)[rows]
        start = angles_to_theta(frames, composed, first.fit.theta[0])
        final = self.fit(bones, start, first.fit.beta, first.fit.trans, mirrored)
        return final if final.surface_mm < first.surface_mm else first

    def _bone_cost(
        self, bones: BoneMap, field: np.ndarray, angles: np.ndarray, glob: np.ndarray, beta: np.ndarray,
        trans: np.ndarray, sign: np.ndarray, bone: int,
    ) -> np.ndarray:  # fmt: skip
        """Mean squared distance ``field`` at ``bone``'s vertices, per candidate ``angles [K, 19, 3]``."""
        k = len(angles)
        theta = angles_to_theta(self.fitter.frames, angles, np.broadcast_to(glob, (k, 3)))
        points = self.bone_points[bone]
        world = points(theta, np.broadcast_to(beta, (k, len(beta))), np.broadcast_to(trans, (k, 3))) * sign
        return np.mean(bones.sample(field, world) ** 2, axis=1)


def surface_and_coverage(
    points: PosedPoints, sign: np.ndarray, weight: float, distance: Callable[[np.ndarray], np.ndarray],
    gradient: Callable[[np.ndarray], np.ndarray], targets: np.ndarray, corr: np.ndarray,
) -> tuple[ParamResidual, ParamDerivative]:  # fmt: skip
    """The data terms of a fit to bone evidence, for :meth:`Fitter.fit_parameters`, and their linearisation:
    the signed distance of the posed ``points`` (world: the layer frame times ``sign``; ``distance(world [B, S,
    3]) -> [B, S]`` mm, ``gradient(world [S, 3]) -> [S, 3]`` per mm) and the offsets of the evidence's boundary
    voxels ``targets [C, 3]`` (world mm) from their points ``corr [C]``; each term weighs like ``weight``
    millimetre residuals. The Jacobian is the points' first-order motion (:meth:`PosedPoints.linearised`)
    times the field's own gradient."""
    w_surface = np.sqrt(weight / len(points.index))
    w_cover = np.sqrt(weight / max(3 * len(targets), 1))
    order = np.argsort(points.bone[corr], kind="stable")  # the Jacobian's products then run per bone
    targets, corr = targets[order], corr[order]

    def residual(theta: np.ndarray, beta: np.ndarray, trans: np.ndarray) -> np.ndarray:
        v = points(theta, beta, trans) * sign
        cover = (v[:, corr] - targets).reshape(len(v), -1)
        return np.concatenate([w_surface * distance(v), w_cover * cover], axis=1)

    def derivative(theta: np.ndarray, beta: np.ndarray, trans: np.ndarray) -> np.ndarray:
        motion = points.linearised(theta, beta, trans)
        g = gradient(motion.points * sign)  # [S, 3] world
        cover = (motion.at(corr) * sign).reshape(len(theta) - 1, -1)
        return np.concatenate([w_surface * motion.along(g * sign), w_cover * cover], axis=1)

    return residual, derivative


def correspondences(
    world: np.ndarray, parts: np.ndarray, edges: list[np.ndarray]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each part's boundary voxels (world) with their nearest point of ``world [S, 3]`` of the same part
    (``parts [S]``): ``(edge points [E, 3], point index [E], distance [E])``."""
    out: tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray]] = ([], [], [])
    for part, edge in enumerate(edges):
        own = np.flatnonzero(parts == part)
        if not len(edge) or not len(own):
            continue
        dist, nearest = cKDTree(world[own]).query(edge)
        for acc, value in zip(out, (edge, own[nearest], dist), strict=True):
            acc.append(value)
    if not out[0]:
        return np.zeros((0, 3)), np.zeros(0, int), np.zeros(0)
    return tuple(np.concatenate(acc) for acc in out)  # type: ignore[return-value]


def joint_surface_mm(model: PianoModel, fitted: BoneFitResult) -> np.ndarray:
    """``[25]`` the surface distance (mm) that speaks for each joint: its finger's (the carpal joint: the
    whole hand's); a finger outside the field of view counts as far off (inf)."""
    finger = np.array([model.finger_of_joint(j) for j in range(len(model.joint_names))])
    per_finger = np.nan_to_num(np.asarray(fitted.finger_surface_mm, np.float64), nan=np.inf)
    return np.where(finger > 0, per_finger[np.maximum(finger, 1) - 1], fitted.surface_mm)


def binned_sigma(surface_mm: np.ndarray, edges_mm: tuple[float, ...], sigma_mm: tuple[float, ...]) -> np.ndarray:
    """``[J, 3]`` a standard deviation per joint and world axis: ``sigma_mm[k]`` for the joints whose surface
    distance falls in bin ``k`` of ``edges_mm`` (``len(sigma_mm) == len(edges_mm) + 1``; the last bin takes
    what lies beyond the last edge, inf included)."""
    bins = np.digitize(np.asarray(surface_mm, np.float64), edges_mm)
    return np.repeat(np.asarray(sigma_mm, np.float64)[bins][:, None], 3, axis=1)


def world_result(fit: FitResult, mirrored: bool, confidence: float, extras: Diagnostics,
                 artifacts: Artifacts | None = None) -> HandResult:  # fmt: skip
    """A layer-frame fit as the :class:`HandResult` of an MRI scan: joints and vertices in world RAS mm, a left
    hand (``mirrored``) with x negated and its ``mirror``."""
    sign = layer_sign(mirrored)
    return HandResult(
        side="left" if mirrored else "right",
        confidence=confidence,
        beta=fit.beta,
        theta=fit.theta,
        translation_mm=fit.trans,
        joints=fit.joints * sign,
        vertices=fit.vertices * sign,
        frame="world_ras_mm",
        mirror=np.diag([-1.0, 1.0, 1.0, 1.0]) if mirrored else np.eye(4),
        extras=extras,
        artifacts=artifacts if artifacts is not None else {},
    )
