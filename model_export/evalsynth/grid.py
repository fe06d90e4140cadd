"""Voxel grids that share one set of axes, resampling between them, and shapes painted into them.

Every grid of one scan (the tissue grid, its coarse companion and the acquisition grid) uses the same three
orthonormal world directions, so resampling between them is separable: one 1-D interpolation per axis.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage


@dataclass(frozen=True, eq=False)
class Grid:
    """A voxel grid: ``world = origin + axes @ (index * spacing)``.

    Attributes:
        axes: ``[3, 3]`` orthonormal columns, the world directions of the i, j and k index axes.
        spacing: ``[3]`` voxel size (mm) along i, j, k.
        shape: number of voxels along i, j, k.
        origin: ``[3]`` world position (mm) of the centre of voxel ``(0, 0, 0)``.
    """

    axes: np.ndarray
    spacing: np.ndarray
    shape: tuple[int, int, int]
    origin: np.ndarray

    @property
    def affine(self) -> np.ndarray:
        """``4x4`` voxel index -> world mm."""
        out = np.eye(4)
        out[:3, :3] = self.axes * self.spacing[None, :]
        out[:3, 3] = self.origin
        return out

    def local(self, world: np.ndarray) -> np.ndarray:
        """World points ``[..., 3]`` -> coordinates along the grid axes (mm, relative to voxel 0)."""
        return (np.asarray(world, dtype=np.float64) - self.origin) @ self.axes

    def index(self, world: np.ndarray) -> np.ndarray:
        """World points ``[..., 3]`` -> fractional voxel indices."""
        return self.local(world) / self.spacing

    def ramps(self) -> list[np.ndarray]:
        """Per axis the local coordinate (mm) of each voxel centre, shaped to broadcast over the grid."""
        out = []
        for a, n in enumerate(self.shape):
            shape = [1, 1, 1]
            shape[a] = n
            out.append((np.arange(n, dtype=np.float32) * np.float32(self.spacing[a])).reshape(shape))
        return out


def box_grid(axes: np.ndarray, lo: np.ndarray, hi: np.ndarray, spacing: np.ndarray | float) -> Grid:
    """The grid with ``axes`` and ``spacing`` whose voxel centres cover local box ``[lo, hi]`` (mm along ``axes``,
    measured from the world origin)."""
    spacing = np.broadcast_to(np.asarray(spacing, dtype=np.float64), (3,)).copy()
    shape = tuple(int(n) for n in np.maximum(np.ceil((hi - lo) / spacing).astype(int) + 1, 1))
    return Grid(axes=axes, spacing=spacing, shape=shape, origin=axes @ lo)


def _resample_axis(arr: np.ndarray, axis: int, pos: np.ndarray, fill: float, linear: bool) -> np.ndarray:
    """``arr`` sampled at fractional indices ``pos`` along ``axis`` (``fill`` beyond half a voxel outside)."""
    n = arr.shape[axis]
    shape = [1] * arr.ndim
    shape[axis] = -1
    outside = ((pos < -0.5) | (pos > n - 0.5)).reshape(shape)
    if linear:
        lo = np.floor(pos).astype(np.int64)
        frac = (pos - lo).astype(np.float32).reshape(shape)
        a = np.take(arr, np.clip(lo, 0, n - 1), axis=axis)
        b = np.take(arr, np.clip(lo + 1, 0, n - 1), axis=axis)
        out = a + (b - a) * frac
    else:
        out = np.take(arr, np.clip(np.rint(pos).astype(np.int64), 0, n - 1), axis=axis)
    return np.where(outside, np.asarray(fill, dtype=out.dtype), out)


def resample(arr: np.ndarray, src: Grid, dst: Grid, fill: float = 0.0, *, linear: bool = True) -> np.ndarray:
    """``arr`` on grid ``src`` sampled at the voxel centres of ``dst`` (same axes): trilinear or nearest."""
    if not np.allclose(src.axes, dst.axes, atol=1e-9):
        raise ValueError("grids must share their axes")
    offset = src.local(dst.origin)
    out = arr
    for a in range(3):
        pos = (offset[a] + np.arange(dst.shape[a]) * dst.spacing[a]) / src.spacing[a]
        out = _resample_axis(out, a, pos, fill, linear)
    return out


def smooth_field(rng: np.random.Generator, grid: Grid, cell_mm: float) -> np.ndarray:
    """Unit-variance random field on ``grid`` that varies over about ``cell_mm`` (float32)."""
    coarse = np.maximum(np.ceil(np.array(grid.shape) * grid.spacing / cell_mm).astype(int) + 2, 2)
    knots = rng.standard_normal(tuple(coarse)).astype(np.float32)
    zoom = (np.array(grid.shape) - 1) / np.maximum(coarse - 1, 1)
    pos = [np.arange(n) / max(z, 1e-9) for n, z in zip(grid.shape, zoom, strict=True)]
    out = knots
    for a in range(3):
        out = _resample_axis(out, a, pos[a], 0.0, True)
    # cubic-like smoothness from a light blur of the piecewise-linear interpolant
    sigma = [0.35 * cell_mm / s for s in grid.spacing]
    out = ndimage.gaussian_filter(out, sigma, mode="nearest", truncate=2.0)
    return (out / max(float(out.std()), 1e-6)).astype(np.float32)


def segment_block(grid: Grid, p0: np.ndarray, p1: np.ndarray, reach: float) -> tuple[tuple[slice, ...], np.ndarray]:
    """The voxel block around segment ``p0 -> p1`` (world mm) plus ``reach`` mm, and for each voxel of it
    ``[2, ...]`` (distance to the segment in mm, position along it in 0..1); an empty block if it misses."""
    a, b = grid.local(p0), grid.local(p1)
    lo = np.floor((np.minimum(a, b) - reach) / grid.spacing).astype(int)
    hi = np.ceil((np.maximum(a, b) + reach) / grid.spacing).astype(int) + 1
    lo, hi = np.maximum(lo, 0), np.minimum(hi, grid.shape)
    block = tuple(slice(int(s), int(e)) for s, e in zip(lo, hi, strict=True))
    if np.any(hi <= lo):
        return block, np.zeros((2, 0, 0, 0), np.float32)
    coords = [np.arange(s.start, s.stop, dtype=np.float32) * np.float32(grid.spacing[i]) for i, s in enumerate(block)]
    x, y, z = np.meshgrid(*coords, indexing="ij", sparse=True)
    d = (b - a).astype(np.float32)
    rel = [x - np.float32(a[0]), y - np.float32(a[1]), z - np.float32(a[2])]
    t = np.clip((rel[0] * d[0] + rel[1] * d[1] + rel[2] * d[2]) / max(float(d @ d), 1e-9), 0.0, 1.0)
    dist = np.sqrt(sum((r - t * c) ** 2 for r, c in zip(rel, d, strict=True)))
    return block, np.stack([dist, np.broadcast_to(t, dist.shape)])


def paint_tube(
    target: np.ndarray,
    grid: Grid,
    points: np.ndarray,
    radius: np.ndarray | float,
    value: int,
    where: np.ndarray | None = None,
) -> None:
    """Set ``target`` to ``value`` within a tube along polyline ``points`` ``[P, 3]`` (world mm) whose radius
    runs linearly between the per-point ``radius`` values; only where ``where`` (same shape) is true."""
    radius = np.broadcast_to(np.asarray(radius, dtype=np.float64), (len(points),))
    for k in range(len(points) - 1):
        reach = float(max(radius[k], radius[k + 1]))
        block, (dist, t) = segment_block(grid, points[k], points[k + 1], reach)
        if dist.size == 0:
            continue
        inside = dist <= radius[k] + (radius[k + 1] - radius[k]) * t
        if where is not None:
            inside &= where[block]
        target[block][inside] = value
