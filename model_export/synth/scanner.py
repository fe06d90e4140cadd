"""The simulated scanner: acquisition planning (grid, FOV, voxel sizes, oblique affine) and image formation
(point-spread function, bias field, Rician noise, int16 storage).

Conventions: an acquisition grid has in-plane axes i, j and slice axis k; its affine maps voxel indices to
world RAS mm, ``A[:3, :3] = R @ diag(spacing)`` with ``R`` a rotation or a rotation times a reflection
(scanners and DICOM->NIfTI converters write both), so the affine determinant may be negative.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage, sparse

from model_export.synth.config import Ranges, SynthConfig

# Soft tissue reaches this far (mm) beyond the bones at most (see tissue.py); grids are planned around it.
ENVELOPE_MARGIN_MM = 16.0
_INPLANE_MATRIX = (64, 512)
_SLICE_MATRIX = (8, 256)


@dataclass(frozen=True)
class Grid:
    """A voxel grid: ``shape`` and ``affine`` (voxel index -> world mm)."""

    shape: tuple[int, int, int]
    affine: np.ndarray

    @property
    def spacing(self) -> np.ndarray:
        return np.linalg.norm(self.affine[:3, :3], axis=0)

    @property
    def axes(self) -> np.ndarray:
        """Unit direction (world) of each voxel axis, as columns."""
        return self.affine[:3, :3] / self.spacing

    def world_to_index(self, xyz: np.ndarray) -> np.ndarray:
        inv = np.linalg.inv(self.affine)
        return np.asarray(xyz) @ inv[:3, :3].T + inv[:3, 3]

    def contains(self, xyz: np.ndarray) -> np.ndarray:
        """Whether world points lie within the grid's voxel box (half a voxel beyond the outer centres)."""
        ijk = self.world_to_index(xyz)
        return np.all((ijk >= -0.5) & (ijk <= np.array(self.shape) - 0.5), axis=-1)


def make_grid(axes: np.ndarray, spacing: np.ndarray, shape: tuple[int, int, int], centre: np.ndarray) -> Grid:
    """Grid with unit axis directions ``axes`` (columns), voxel sizes, shape and world centre."""
    spacing = np.asarray(spacing, dtype=np.float64)
    lin = axes * spacing
    affine = np.eye(4)
    affine[:3, :3] = lin
    affine[:3, 3] = np.asarray(centre) - lin @ ((np.array(shape) - 1) / 2.0)
    return Grid(tuple(int(s) for s in shape), affine)


@dataclass(frozen=True)
class Acquisition:
    """A planned acquisition: its grid, resolution (PSF widths) and whether the FOV was planned short."""

    grid: Grid
    psf_fwhm_mm: np.ndarray  # [3] along the grid axes: in-plane blur and slice profile
    planned_cut: bool


def _random_axes(rng: np.random.Generator, hand_axes: np.ndarray) -> np.ndarray:
    """Acquisition axes: aligned to the hand (as a technologist plans) or to the magnet, then tilted."""
    base = hand_axes if rng.random() < 0.5 else np.eye(3)
    axes = base[:, rng.permutation(3)] * rng.choice([-1.0, 1.0], size=3)
    if rng.random() < 0.6:
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = np.radians(20.0) * rng.random()
        k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        tilt = np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)
        axes = tilt @ axes
    return axes


def _spacings(rng: np.random.Generator, ranges: Ranges) -> tuple[float, float]:
    lo, hi = ranges.inplane_mm
    inplane = float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
    if rng.random() < ranges.iso_prob:
        thickness = inplane * rng.uniform(1.0, 1.3)
    else:
        thickness = float(rng.uniform(max(ranges.slice_mm[0], inplane), max(ranges.slice_mm[1], inplane)))
    return inplane, thickness


def plan_acquisition(rng: np.random.Generator, points: np.ndarray, cfg: SynthConfig) -> Acquisition:
    """Plan a scanner acquisition around the hand (``points``: posed bone vertices, world mm).

    The FOV covers the hand plus its soft-tissue envelope with some slack; with ``cfg.fov_cut_prob`` it is
    planned short along the hand's long axis, keeping one end (so fingertips or wrist fall outside).
    Matrices are capped (``_INPLANE_MATRIX``, ``cfg.max_scanner_voxels``): fine grids cut large hands too.
    """
    ranges = cfg.ranges
    centred = points - points.mean(axis=0)
    hand_axes = np.linalg.svd(centred, full_matrices=False)[2].T  # columns: principal axes, longest first
    axes = _random_axes(rng, hand_axes)
    proj = points @ axes
    lo = proj.min(axis=0) - ENVELOPE_MARGIN_MM
    hi = proj.max(axis=0) + ENVELOPE_MARGIN_MM
    extent = hi - lo
    fov = extent * rng.uniform(1.02, 1.25, size=3)
    centre_proj = (lo + hi) / 2 + rng.uniform(-0.04, 0.04, size=3) * extent
    cut = bool(rng.random() < cfg.fov_cut_prob)
    if cut:
        a = int(np.argmax(np.abs(axes.T @ hand_axes[:, 0])))  # grid axis closest to the hand's long axis
        fov[a] = extent[a] * rng.uniform(0.55, 0.85)
        keep_low = rng.random() < 0.5
        centre_proj[a] = lo[a] + fov[a] / 2 if keep_low else hi[a] - fov[a] / 2

    inplane, thickness = _spacings(rng, ranges)
    if cfg.scanner_shape is not None:
        shape = np.array(cfg.scanner_shape)
        inplane = float(np.clip(max(fov[0] / shape[0], fov[1] / shape[1]), *ranges.inplane_mm))
        thickness = float(np.clip(fov[2] / shape[2], min(ranges.slice_mm[0], inplane), ranges.slice_mm[1]))
    else:
        while True:
            n_ip = np.ceil(fov[:2] / inplane / 16.0) * 16
            n_ip = np.clip(n_ip, *_INPLANE_MATRIX)
            n_sl = np.clip(np.ceil(fov[2] / thickness), *_SLICE_MATRIX)
            shape = np.array([n_ip[0], n_ip[1], n_sl]).astype(int)
            if np.prod(shape) <= cfg.max_scanner_voxels:
                break
            inplane *= 1.1
    spacing = np.array([inplane, inplane, thickness])
    centre = axes @ centre_proj
    grid = make_grid(axes, spacing, tuple(int(s) for s in shape), centre)
    psf = np.array([inplane, inplane, thickness]) * np.array([*rng.uniform(1.0, 1.4, size=2), rng.uniform(0.9, 1.1)])
    psf[1] = psf[0]
    return Acquisition(grid=grid, psf_fwhm_mm=psf, planned_cut=cut)


def box_factors(spacing: np.ndarray, target_mm: float) -> np.ndarray:
    """Voxels per axis that a box filter to ``target_mm`` averages (as :func:`piano.mri.pipeline.resample` does)."""
    return np.maximum(1, np.floor(target_mm / np.asarray(spacing) + 1e-6)).astype(int)


def _fwhm_to_sigma(fwhm: np.ndarray) -> np.ndarray:
    return np.asarray(fwhm) / 2.3548


def _resample_matrix(n_out: int, n_in: int, scale: float, offset: float, sigma: float) -> sparse.csr_matrix:
    """Rows: output samples at input position ``scale * t + offset``; Gaussian weights of width ``sigma``
    (input voxels; at least linear-interpolation width), normalised over the full kernel so that samples
    near or beyond the input's edge fade to zero (the caller resamples ``image - background``)."""
    sigma = max(float(sigma), 0.42)
    half = int(np.ceil(3 * sigma)) + 1
    pos = scale * np.arange(n_out) + offset
    base = np.floor(pos).astype(np.int64)
    taps = np.arange(-half + 1, half + 1)
    cols = base[:, None] + taps[None, :]
    w = np.exp(-0.5 * ((cols - pos[:, None]) / sigma) ** 2)
    w /= w.sum(axis=1, keepdims=True)
    valid = (cols >= 0) & (cols < n_in)
    rows = np.broadcast_to(np.arange(n_out)[:, None], cols.shape)
    return sparse.csr_matrix((w[valid], (rows[valid], cols[valid])), shape=(n_out, n_in), dtype=np.float32)


def _apply_along(mat: sparse.csr_matrix, data: np.ndarray, axis: int) -> np.ndarray:
    moved = np.moveaxis(data, axis, 0)
    flat = np.ascontiguousarray(moved).reshape(moved.shape[0], -1)
    out = (mat @ flat).reshape((mat.shape[0], *moved.shape[1:]))
    return np.moveaxis(out, 0, axis)


def resample(image: np.ndarray, src: Grid, dst: Grid, psf_sigma_mm: np.ndarray, acq_axes: np.ndarray) -> np.ndarray:
    """Image formation: blur ``image`` (on ``src``) by the PSF and sample it on ``dst`` (values fade to 0
    outside ``src``).

    ``psf_sigma_mm`` is the PSF standard deviation along the acquisition axes ``acq_axes`` (columns), which
    are ``src``'s axes. When ``dst`` shares those axes (scanner grids) the work is separable: one sparse
    matrix per axis combining blur, partial-volume integration and sampling. Otherwise (training grids) the
    image is blurred on ``src`` by the PSF combined with an anti-aliasing width for ``dst``'s spacing, then
    sampled trilinearly.
    """
    m = np.linalg.inv(src.affine) @ dst.affine
    w = src.spacing
    if np.allclose(m[:3, :3], np.diag(np.diag(m[:3, :3])), atol=1e-6 * np.abs(m[:3, :3]).max()):
        out = image.astype(np.float32, copy=False)
        for a in range(3):
            mat = _resample_matrix(dst.shape[a], src.shape[a], m[a, a], m[a, 3], psf_sigma_mm[a] / w[a])
            out = _apply_along(mat, out, a)
        return out
    aa_sigma = _fwhm_to_sigma(dst.spacing.max())
    sigma = np.sqrt(np.asarray(psf_sigma_mm) ** 2 + aa_sigma**2) / w
    blurred = ndimage.gaussian_filter(image.astype(np.float32, copy=False), sigma, mode="constant", truncate=3.0)
    idx = np.indices(dst.shape, dtype=np.float32).reshape(3, -1)
    coords = m[:3, :3].astype(np.float32) @ idx + m[:3, 3:4].astype(np.float32)
    return ndimage.map_coordinates(blurred, coords, order=1, mode="constant", cval=0.0).reshape(dst.shape)


def smooth_field(rng: np.random.Generator, shape: tuple[int, ...], coarse: int) -> np.ndarray:
    """Smooth random field ``[shape]`` in about [-1, 1]: a ``coarse^3`` Gaussian grid upsampled linearly
    (separably, so it costs little more than writing the output)."""
    field = rng.normal(size=(coarse,) * 3).astype(np.float32)
    for a, n in enumerate(shape):
        pos = np.linspace(0, coarse - 1, n)
        i0 = np.clip(np.floor(pos).astype(int), 0, coarse - 2)
        t = (pos - i0).astype(np.float32)
        mat = np.zeros((n, coarse), dtype=np.float32)
        mat[np.arange(n), i0] = 1 - t
        mat[np.arange(n), i0 + 1] = t
        field = np.moveaxis(np.tensordot(mat, np.moveaxis(field, a, 0), axes=(1, 0)), 0, a)
    return field


def rician(rng: np.random.Generator, image: np.ndarray, sigma: float) -> np.ndarray:
    """Magnitude of the image plus complex Gaussian noise of standard deviation ``sigma`` (Rician)."""
    real = image + rng.standard_normal(image.shape, dtype=np.float32) * np.float32(sigma)
    imag = rng.standard_normal(image.shape, dtype=np.float32) * np.float32(sigma)
    return np.sqrt(real * real + imag * imag)


def to_int16(image: np.ndarray, gain: float) -> np.ndarray:
    """Scale to scanner units and store as int16 (clipped to 0..32767, as magnitude images are)."""
    return np.clip(np.rint(image * np.float32(gain)), 0, 32767).astype(np.int16)
