"""Posed PIANO bones -> a label volume in any voxel grid (shape + 4x4 affine), and the label table files.

Label values: 0 background, ``bone id + 1`` inside each bone (1 carpal, 2 met1, 3 pro1, 4 dis1, 5 met2, ...,
20 dis5), as in :mod:`piano.io.label_table`.

Method (:func:`rasterize_bones`): every PIANO bone is a closed, consistently wound triangle surface (each
bone's faces, :meth:`PianoModel.bone_faces`, are watertight in the official file; the tests check it). The
posed vertices are mapped into voxel index space with the inverse affine, so anisotropic and oblique grids
are handled exactly (a linear map keeps a closed surface closed). Then, per bone, inside the bone's bounding
box in index space, voxel centres are classified by ray parity along one grid axis (the one with most
voxels across the bone, which gives fewest rays): every ray through a column of voxel centres is intersected
with all the bone's triangles at once (numpy, no Python loop over triangles or rays), and a voxel is inside
when an odd number of crossings lies before it (a cumulative sum of crossing toggles along the column).

Robustness: a ray that passes exactly through a mesh edge or vertex would be counted twice or not at all by
a naive test. Here each edge's side test is evaluated once per edge in a canonical direction (lower vertex
index first), so the two triangles that share an edge always get exactly opposite answers, and exact ties
are broken by a fixed symbolic perturbation of the ray (as if it were shifted by an infinitesimal
``(delta, delta * eps)``). So every ray crosses a closed bone surface an even number of times and the parity
is exact, with no random jitter.

Overlaps: bones are rasterised in bone order, so where two posed bones interpenetrate the later bone's label
wins (the finer distal bone over its parent). Posed bones barely touch, so this affects at most a few voxels.

Voxel values are sampled at voxel centres (a voxel is labelled when its centre lies inside), so each bone's
voxel count times the voxel volume is an unbiased estimate of its mesh volume (within 3% at 0.5 mm voxels
for the smallest bone; see tests/piano/io/test_labels.py and benchmarks/results/labels.md).
"""

from __future__ import annotations

import weakref
from collections.abc import Iterable
from typing import TYPE_CHECKING

import numpy as np

from piano.errors import InvalidInputError
from piano.io.label_table import LABEL_TABLE, LabelEntry, label_table, write_itksnap_labels, write_label_table_json

if TYPE_CHECKING:
    from piano.model import PianoModel

__all__ = [
    "LABEL_TABLE",
    "LabelEntry",
    "label_table",
    "rasterize_bones",
    "write_itksnap_labels",
    "write_label_table_json",
]

# Candidate (triangle, ray) pairs evaluated at once; bounds peak memory (~100 bytes per pair) on fine grids.
_MAX_PAIRS = 1_000_000
# Largest grid accepted (voxels); far beyond any scanner volume, guards against absurd shapes.
_MAX_VOXELS = 2**33


class _BoneMesh:
    """Per-bone face and edge tables, computed once per model (pure topology, no vertex positions)."""

    def __init__(self, faces: np.ndarray) -> None:
        self.faces = faces  # [F, 3] indices into the full vertex array
        self.vertices = np.unique(faces)
        # Edge k of a face runs from corner k to corner (k + 1) % 3 and is opposite corner (k + 2) % 3.
        a = faces
        b = np.roll(faces, -1, axis=1)
        self.edge_lo = np.minimum(a, b)  # [F, 3] canonical start vertex of each edge
        self.edge_hi = np.maximum(a, b)
        self.edge_sign = np.where(a < b, 1, -1).astype(np.int8)  # face's direction relative to canonical


_TOPOLOGY: weakref.WeakKeyDictionary[PianoModel, list[_BoneMesh]] = weakref.WeakKeyDictionary()


def _bone_meshes(model: PianoModel) -> list[_BoneMesh]:
    meshes = _TOPOLOGY.get(model)
    if meshes is None:
        meshes = [_BoneMesh(model.bone_faces(b)) for b in range(len(model.bone_names))]
        _TOPOLOGY[model] = meshes
    return meshes


def rasterize_bones(
    model: PianoModel,
    vertices: np.ndarray,
    shape: tuple[int, int, int],
    affine: np.ndarray,
    *,
    bones: Iterable[int] | None = None,
) -> np.ndarray:
    """Rasterise posed bones into a voxel grid.

    Args:
        model: the PIANO model (for its faces and per-vertex bone ids).
        vertices: ``[3345, 3]`` posed vertices in world mm (the frame of ``affine``), e.g. a layer output.
        shape: grid shape ``(I, J, K)``.
        affine: ``4x4`` voxel index -> world mm; any non-singular affine (anisotropic, oblique, flipped).
        bones: only these bone ids (default: all 20, in order; a later bone wins where two overlap).

    Returns:
        ``uint8 [I, J, K]``: 0 background, ``bone id + 1`` where the voxel centre lies inside that bone.
        All zeros when the grid does not contain the hand. The array is Fortran-ordered (NIfTI's on-disk
        voxel order), so writing it as NIfTI needs no transposed copy; indexing is as usual.

    Raises:
        InvalidInputError: wrong vertex array, shape or affine.
    """
    n_vertices = int(model.template.shape[0])
    verts = np.asarray(vertices, dtype=np.float64)
    if verts.shape != (n_vertices, 3):
        raise InvalidInputError(
            f"vertices must have shape [{n_vertices}, 3], got {list(verts.shape)}", code="bad_vertices"
        )
    if not np.all(np.isfinite(verts)):
        raise InvalidInputError("vertices contain NaN or infinite values", code="bad_vertices")
    grid = _check_shape(shape)
    aff = np.asarray(affine, dtype=np.float64)
    if aff.shape != (4, 4) or not np.all(np.isfinite(aff)):
        raise InvalidInputError("the affine must be a finite 4x4 matrix", code="bad_affine")
    if abs(np.linalg.det(aff[:3, :3])) < 1e-12:
        raise InvalidInputError("the affine is singular (zero voxel size)", code="bad_affine")

    meshes = _bone_meshes(model)
    if bones is None:
        selected = list(range(len(meshes)))
    else:
        selected = [int(b) for b in bones]
        if any(not 0 <= b < len(meshes) for b in selected):
            raise InvalidInputError(f"bone ids must lie in 0..{len(meshes) - 1}, got {selected}", code="bad_bones")

    inv = np.linalg.inv(aff)
    ijk = verts @ inv[:3, :3].T + inv[:3, 3]
    labels = np.zeros(grid, dtype=np.uint8, order="F")
    for bone in selected:
        _fill_bone(labels, ijk, meshes[bone], bone + 1)
    return labels


def _check_shape(shape: tuple[int, int, int]) -> tuple[int, int, int]:
    try:
        grid = tuple(int(s) for s in shape)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"shape must be three integers, got {shape!r}", code="bad_shape") from exc
    if len(grid) != 3 or min(grid) < 1:
        raise InvalidInputError(f"shape must be three positive integers, got {shape!r}", code="bad_shape")
    if int(np.prod(grid, dtype=np.int64)) > _MAX_VOXELS:
        raise InvalidInputError(f"grid {grid} is too large", code="bad_shape")
    return grid


def _fill_bone(labels: np.ndarray, ijk: np.ndarray, mesh: _BoneMesh, value: int) -> None:
    """Write ``value`` into ``labels`` at every voxel centre inside one bone's closed surface."""
    grid = np.array(labels.shape)
    pts = ijk[mesh.vertices]
    lo = np.maximum(np.ceil(pts.min(axis=0)).astype(np.int64), 0)
    hi = np.minimum(np.floor(pts.max(axis=0)).astype(np.int64), grid - 1)
    if np.any(hi < lo):
        return  # the bone misses the grid (or falls between voxel centres)
    extent = hi - lo + 1
    r = int(np.argmax(extent))  # ray axis: most voxels along the ray means fewest rays
    u, w = (ax for ax in range(3) if ax != r)
    n_u, n_w, n_r = int(extent[u]), int(extent[w]), int(extent[r])

    tri_u = ijk[mesh.faces, u]  # [F, 3] projected corner coordinates
    tri_w = ijk[mesh.faces, w]
    # Integer ray positions (voxel centres) inside each triangle's projected bounding box, clipped to the box.
    u0 = np.maximum(np.ceil(tri_u.min(axis=1)).astype(np.int64), lo[u])
    u1 = np.minimum(np.floor(tri_u.max(axis=1)).astype(np.int64), hi[u])
    w0 = np.maximum(np.ceil(tri_w.min(axis=1)).astype(np.int64), lo[w])
    w1 = np.minimum(np.floor(tri_w.max(axis=1)).astype(np.int64), hi[w])
    nu = np.maximum(u1 - u0 + 1, 0)
    nw = np.maximum(w1 - w0 + 1, 0)
    counts = nu * nw
    keep = np.flatnonzero(counts)
    if keep.size == 0:
        return

    # Crossing counts per voxel; uint8 wraps at 256, which keeps the parity (all that is used) and a quarter
    # of the memory of int32 on fine grids.
    toggles = np.zeros(n_u * n_w * (n_r + 1), dtype=np.uint8)
    # Chunk the triangles so that the candidate pairs stay within _MAX_PAIRS.
    csum = np.cumsum(counts[keep])
    start = 0
    while start < keep.size:
        base = csum[start - 1] if start else 0
        stop = max(int(np.searchsorted(csum, base + _MAX_PAIRS, side="right")), start + 1)
        tris = keep[start:stop]
        _crossings(ijk, mesh, tris, counts[tris], u0[tris], w0[tris], nw[tris], (u, w, r), lo, (n_u, n_w, n_r), toggles)
        start = stop

    parity = toggles.reshape(n_u, n_w, n_r + 1)
    np.cumsum(parity, axis=2, out=parity)
    parity &= 1
    inside = np.moveaxis(parity[:, :, :n_r].view(bool), 2, r)  # axes (u, w, r) -> grid axis order
    block = labels[lo[0] : hi[0] + 1, lo[1] : hi[1] + 1, lo[2] : hi[2] + 1]
    np.copyto(block, np.uint8(value), where=inside)


def _crossings(
    ijk: np.ndarray,
    mesh: _BoneMesh,
    tris: np.ndarray,
    counts: np.ndarray,
    u0: np.ndarray,
    w0: np.ndarray,
    nw: np.ndarray,
    axes: tuple[int, int, int],
    lo: np.ndarray,
    sizes: tuple[int, int, int],
    toggles: np.ndarray,
) -> None:
    """Intersect the rays with triangles ``tris`` and add one toggle per crossing into ``toggles``."""
    u, w, r = axes
    _, n_w, n_r = sizes
    total = int(counts.sum())
    # Enumerate (triangle, ray) candidates: pair p belongs to triangle tri[p] and ray (cu[p], cw[p]).
    owner = np.repeat(np.arange(tris.size), counts)
    offset = np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)
    nw_p = nw[owner]
    cu = u0[owner] + offset // nw_p
    cw = w0[owner] + offset % nw_p
    tri = tris[owner]

    # Edge functions, each computed in its edge's canonical direction so shared edges agree exactly.
    edge_vals = []
    edge_sides = []
    for k in range(3):
        a = mesh.edge_lo[tri, k]
        b = mesh.edge_hi[tri, k]
        au, aw = ijk[a, u], ijk[a, w]
        du, dw = ijk[b, u] - au, ijk[b, w] - aw
        e = du * (cw - aw) - dw * (cu - au)
        # Tie (ray exactly on the edge's line): sign at the ray shifted by (delta, delta * eps), delta, eps -> 0+.
        tie = np.where(dw != 0, -dw, du)
        side = np.sign(np.where(e != 0, e, tie)).astype(np.int8) * mesh.edge_sign[tri, k]
        edge_vals.append(e * mesh.edge_sign[tri, k])
        edge_sides.append(side)
    hit = (edge_sides[0] == edge_sides[1]) & (edge_sides[1] == edge_sides[2]) & (edge_sides[0] != 0)
    if not np.any(hit):
        return
    hit_idx = np.flatnonzero(hit)
    tri = tri[hit_idx]
    e01, e12, e20 = (ev[hit_idx] for ev in edge_vals)
    # Barycentric weight of a corner = edge function of the opposite edge / sum of all three.
    rr = ijk[mesh.faces[tri], r]  # [H, 3]
    area = e01 + e12 + e20
    safe = np.where(area != 0, area, 1.0)
    depth = np.where(area != 0, (e12 * rr[:, 0] + e20 * rr[:, 1] + e01 * rr[:, 2]) / safe, rr.mean(axis=1))
    # A crossing at depth d flips every voxel centre k > d (local index k - lo[r]).
    pos = np.clip(np.floor(depth - lo[r]).astype(np.int64) + 1, 0, n_r)
    col = (cu[hit_idx] - lo[u]) * n_w + (cw[hit_idx] - lo[w])
    np.add.at(toggles, col * (n_r + 1) + pos, 1)
