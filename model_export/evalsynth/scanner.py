"""Acquisition of the evaluation-only generator: slice planning around the hand and image formation.

Planning: slices parallel to the palm (coronal to the hand), across the hand's long axis (axial) or
along it (sagittal), either tilted obliquely by up to 20 degrees or snapped to the scanner's own axes;
in-plane voxels 0.3-0.8 mm, slices 0.8-3 mm (thicker when the matrix would get too large); a matrix of at
most 512 in-plane; sometimes the field of view is planned short so that part of the hand is cut.

Image formation: the slice profile (a box as thick as the slice) on the tissue grid (never coarser than
the in-plane voxels), then trilinear sampling at the voxel centres; a receive-coil sensitivity
(a surface coil near the hand on top of a uniform body-coil share) and a linear drift; Rician noise that
grows as voxels shrink; scaled into int16.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from model_export.evalsynth import grid as g
from model_export.evalsynth.grid import Grid
from piano.rotations import axis_angle_to_matrix

PLANES = ("coronal", "axial", "sagittal")
_PLANE_P = (0.5, 0.25, 0.25)
MAX_MATRIX = 512
MAX_VOXELS = 20_000_000
ENVELOPE_MARGIN_MM = 18.0  # the planned FOV covers the bones plus about the thickest envelope


@dataclass(frozen=True, eq=False)
class Acquisition:
    """The planned scan: its grid (the output volume's), slice thickness, plane and any planned cut."""

    grid: Grid
    slice_mm: float
    plane: str
    snapped: bool
    cut: str | None


def _snap(axes: np.ndarray) -> np.ndarray:
    """The signed permutation of the world axes nearest to ``axes`` (a plan on the scanner's own axes)."""
    out = np.zeros((3, 3))
    free = [0, 1, 2]
    for c in np.argsort(-np.abs(axes).max(axis=0)):
        r = max(free, key=lambda i: abs(axes[i, c]))
        out[r, c] = np.sign(axes[r, c]) or 1.0
        free.remove(r)
    return out


def plan(rng: np.random.Generator, long: np.ndarray, palmar: np.ndarray, points: np.ndarray) -> Acquisition:
    """Plan a scan of the hand whose fingers point along ``long`` and palm faces ``palmar`` (world unit vectors)
    covering ``points`` (world mm: bone vertices and a few cm of forearm)."""
    long = long / np.linalg.norm(long)
    palmar = palmar - long * (palmar @ long)  # the palm's normal is not quite square to the fingers
    palmar = palmar / np.linalg.norm(palmar)
    lateral = np.cross(long, palmar)
    plane = PLANES[int(rng.choice(3, p=_PLANE_P))]
    normal, first, second = {"coronal": (palmar, long, lateral), "axial": (long, palmar, lateral),
                             "sagittal": (lateral, long, palmar)}[plane]  # fmt: skip
    axes = np.stack([first, second, normal], axis=1)
    spin = axis_angle_to_matrix(normal * np.radians(rng.uniform(-15.0, 15.0)))
    axes = spin @ axes
    snapped = bool(rng.uniform() < 0.25)
    if snapped:
        axes = _snap(axes)
    else:
        tilt_axis = rng.normal(size=3)
        tilt = axis_angle_to_matrix(tilt_axis / np.linalg.norm(tilt_axis) * np.radians(rng.uniform(0.0, 20.0)))
        axes = tilt @ axes
    if rng.uniform() < 0.5:
        axes[:, [0, 1]] = axes[:, [1, 0]]  # phase and readout swapped
    axes = axes * rng.choice([-1.0, 1.0], size=3)[None, :]

    inplane = float(np.exp(rng.uniform(np.log(0.3), np.log(0.8))))
    thick = float(np.clip(inplane * rng.uniform(1.0, 2.0), 0.8, 3.0)) if rng.uniform() < 0.3 else rng.uniform(1.5, 3.0)
    local = points @ axes
    lo = local.min(axis=0) - ENVELOPE_MARGIN_MM - rng.uniform(0.0, 15.0, size=3)
    hi = local.max(axis=0) + ENVELOPE_MARGIN_MM + rng.uniform(0.0, 15.0, size=3)
    cut = None
    if rng.uniform() < 0.25:
        a = int(rng.integers(3))
        end = int(rng.integers(2))
        span = (hi[a] - lo[a]) * rng.uniform(0.12, 0.35)
        if end:
            hi[a] -= span
        else:
            lo[a] += span
        cut = f"axis {a} {'high' if end else 'low'} end by {span:.0f} mm"
    centre = (lo + hi) / 2
    matrix = [min(MAX_MATRIX, int(np.ceil((hi[a] - lo[a]) / inplane / 8.0) * 8)) for a in range(2)]
    slices = int(np.ceil((hi[2] - lo[2]) / thick))
    if matrix[0] * matrix[1] * slices > MAX_VOXELS:
        thick = min(3.0, thick * matrix[0] * matrix[1] * slices / MAX_VOXELS)
        slices = min(int(np.ceil((hi[2] - lo[2]) / thick)), MAX_VOXELS // (matrix[0] * matrix[1]))
    spacing = np.array([inplane, inplane, thick])
    shape = (matrix[0], matrix[1], max(slices, 1))
    origin = axes @ (centre - (np.array(shape) - 1) / 2 * spacing)
    return Acquisition(Grid(axes, spacing, shape, origin), thick, plane, snapped, cut)


def tissue_grids(acq: Acquisition, points: np.ndarray, margin: float) -> tuple[Grid, Grid]:
    """(fine, coarse) grids along the acquisition axes over ``points`` plus ``margin`` mm, within the FOV.

    The fine grid is isotropic, as fine as the in-plane voxels but 0.6-0.8 mm; the coarse one is 2 mm.
    """
    axes = acq.grid.axes
    fov_lo = axes.T @ acq.grid.origin - 0.5 * acq.grid.spacing
    fov_hi = fov_lo + np.array(acq.grid.shape) * acq.grid.spacing
    local = points @ axes
    lo = np.maximum(local.min(axis=0) - margin, fov_lo - 3.0)
    hi = np.minimum(local.max(axis=0) + margin, fov_hi + 3.0)
    hi = np.maximum(hi, lo + 2.0)
    fine = g.box_grid(axes, lo, hi, float(np.clip(acq.grid.spacing[0], 0.6, 0.8)))
    coarse = g.box_grid(axes, lo - 4.0, hi + 4.0, 2.0)
    return fine, coarse


def _coil(rng: np.random.Generator, out: Grid, centre: np.ndarray) -> tuple[np.ndarray, dict]:
    """Receive sensitivity on ``out``: a surface coil 40-90 mm from the hand's centre, a body-coil share and
    a linear drift (float32, 1 near the hand's centre)."""
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    coil = centre + direction * rng.uniform(40.0, 90.0)
    size = rng.uniform(60.0, 120.0)
    share = rng.uniform(0.0, 0.7)
    drift = rng.normal(scale=0.1, size=3) / 100.0  # fraction per mm
    rel_coil, rel_centre = out.local(coil), out.local(centre)
    r2 = sum((ramp - np.float32(rel_coil[a])) ** 2 for a, ramp in enumerate(out.ramps()))
    at_centre = (1.0 + float(np.sum((rel_centre - rel_coil) ** 2)) / size**2) ** -1.5
    sens = (1.0 + r2 / np.float32(size**2)) ** np.float32(-1.5) / np.float32(at_centre)
    field = np.float32(1.0 - share) + np.float32(share) * sens
    field = field * (1.0 + sum(np.float32(drift[a]) * (ramp - np.float32(rel_centre[a])) for a, ramp in
                               enumerate(out.ramps())))  # fmt: skip
    record = {"coil_distance_mm": float(np.linalg.norm(coil - centre)), "coil_size_mm": size,
              "surface_share": share, "drift_per_100mm": (drift * 100).tolist()}  # fmt: skip
    return np.clip(field, 0.2, 3.0).astype(np.float32), record


def acquire(
    rng: np.random.Generator, image: np.ndarray, fine: Grid, acq: Acquisition, centre: np.ndarray
) -> tuple[np.ndarray, dict]:
    """The int16 scan of the noise-free tissue ``image`` on ``fine`` as ``acq`` records it, and a record."""
    out = acq.grid
    width = max(1, round(float(acq.slice_mm / fine.spacing[2])))
    blurred = ndimage.uniform_filter1d(image, width, axis=2, mode="constant")
    signal = g.resample(blurred, fine, out, 0.0)
    del blurred
    field, coil = _coil(rng, out, centre)
    signal *= field
    del field
    voxel_ml = float(np.prod(out.spacing))
    noise_1mm = float(rng.uniform(0.01, 0.05))
    sigma = min(noise_1mm / voxel_ml**0.35, 0.12)
    real = signal + rng.standard_normal(signal.shape, dtype=np.float32) * np.float32(sigma)
    imag = rng.standard_normal(signal.shape, dtype=np.float32) * np.float32(sigma)
    magnitude = np.sqrt(real * real + imag * imag)
    del real, imag, signal
    gain = float(np.exp(rng.uniform(np.log(600.0), np.log(3500.0))))
    data = np.clip(np.rint(magnitude * np.float32(gain)), 0, 32767).astype(np.int16)
    record = {"noise_sigma": sigma, "noise_1mm3": noise_1mm, "gain": gain, "slice_profile_voxels": width, **coil}
    return data, record
