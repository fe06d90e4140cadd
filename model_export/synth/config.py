"""Configuration of the synthetic hand MRI generator and the parameter ranges it samples from.

Two families of ranges: the *training* ranges and the *shifted* ranges (``SynthConfig(shifted=True)``) used
for the out-of-distribution evaluation set. Every shifted range lies outside (or straddles the edge of) the
corresponding training range, so a model trained on the first family is tested on conditions it never saw:

* contrast: other MRI weightings (fat-suppressed, proton-density-like, low-contrast T1) instead of T1;
* noise: higher Rician noise levels; stronger bias fields;
* resolution: coarser in-plane voxels (1.5-2.2 mm) and thicker slices (3-5 mm);
* pose: joint-angle limits widened by ``pose_spread`` about their centres (hyperextension, over-flexion);
* shape: hand size component beta0 beyond +-500 (larger or smaller hands than in training).
"""

from __future__ import annotations

import dataclasses
from dataclasses import asdict, dataclass, field
from typing import Literal

from piano.anatomy import SHAPE_LIMIT

# Bump when the generated distribution changes (recorded in every dataset manifest and sample JSON).
GENERATOR_VERSION = "1.2.0"

GridKind = Literal["scanner", "training"]


@dataclass(frozen=True)
class Ranges:
    """Sampling ranges (uniform unless stated) for one family (training or shifted)."""

    inplane_mm: tuple[float, float]  # in-plane voxel size, log-uniform
    slice_mm: tuple[float, float]  # slice thickness for 2D-like acquisitions
    iso_prob: float  # probability of a near-isotropic 3D acquisition (thickness ~ in-plane size)
    noise: tuple[float, float]  # Rician sigma / bright-tissue level for a 1 mm^3 voxel (scales as 1/sqrt(volume))
    bias: tuple[float, float]  # amplitude of the log bias field
    contrasts: tuple[str, ...]  # contrast families drawn from (see tissue.CONTRASTS)
    random_contrast_prob: float  # SynthSeg-style: tissue intensities drawn freely in [0, 1]
    envelope_scale: tuple[float, float]  # soft-tissue envelope radius factor (thin to very thick hands)
    pose_spread: float  # joint-limit boxes scaled about their centres by this factor
    beta_limit: tuple[float, ...]  # |beta_k| bound per component (uniform in [-b, b])
    beta0_min: float  # |beta0| lower bound (0 in training; > training bound in the shifted set)


TRAINING = Ranges(
    inplane_mm=(0.3, 1.5),
    slice_mm=(1.0, 3.0),
    iso_prob=0.4,
    noise=(0.005, 0.08),
    bias=(0.0, 0.35),
    contrasts=("t1",),
    random_contrast_prob=0.15,
    envelope_scale=(0.8, 1.25),
    pose_spread=1.0,
    beta_limit=SHAPE_LIMIT,
    beta0_min=0.0,
)

# Every contrast family (T1, PD-like, T2-like, fat-suppressed, low-contrast T1) and SynthSeg-style free
# intensities in most samples, with soft-tissue envelopes from thin to very thick (about 2-15 mm around the
# bones): a hospital sends T1, PD and T2 hands alike. The bone net is trained on these for contrast-agnostic
# evidence (``python -m model_export.mri.bonenet --ranges full``); the encoder's training ranges stay T1.
FULL_CONTRASTS = dataclasses.replace(
    TRAINING,
    contrasts=("t1", "pd", "t2", "fatsat", "t1_low"),
    random_contrast_prob=0.6,
    envelope_scale=(0.45, 1.8),
)

SHIFTED = Ranges(
    inplane_mm=(1.5, 2.2),
    slice_mm=(3.0, 5.0),
    iso_prob=0.0,
    noise=(0.1, 0.2),
    bias=(0.35, 0.6),
    contrasts=("fatsat", "pd", "t1_low"),
    random_contrast_prob=0.0,
    envelope_scale=(0.8, 1.25),
    pose_spread=1.3,
    beta_limit=(700.0, 420.0, 280.0, 280.0, 280.0, 280.0, 280.0, 280.0, 280.0, 280.0),
    beta0_min=500.0,
)


@dataclass(frozen=True)
class SynthConfig:
    """What to generate. Everything random is drawn from the ranges of ``shifted`` and the seed.

    Attributes:
        shifted: draw from the shifted (out-of-distribution) ranges instead of the training ranges.
        grid: ``"scanner"`` writes the volume on the simulated acquisition grid (oblique affine, scanner
            voxel sizes, FOV as planned); ``"training"`` writes it directly on a small world-axis-aligned
            cubic grid around the hand (``train_shape`` x ``train_spacing_mm``), as the MRI preprocessing
            would crop and resample it, with the acquisition's resolution, blur and FOV still simulated.
        scanner_shape: fix the scanner matrix (e.g. ``(384, 384, 128)``); voxel sizes then follow from the
            planned FOV (clipped to the ranges). ``None`` picks scanner-like matrices.
        train_shape, train_spacing_mm: the training grid.
        train_center_jitter_mm: standard deviation of the training grid centre around the bounding box
            centre of the bone vertices inside the acquired FOV (the preprocessing finds the visible hand,
            and only approximately).
        train_center_on_bone: centre the training grid on a random bone vertex inside the acquired FOV
            (plus the jitter) instead: for grids finer and smaller than the hand, so that every part of the
            hand, fingertips included, is seen as often as the palm.
        left_prob: probability of a left hand (mirror of the PIANO right hand).
        fov_cut_prob: probability of planning the FOV short along the hand's long axis (fingertips or
            wrist cut off). High-resolution grids also cut hands that do not fit their matrix.
        uniform_rotation_prob: probability of a uniformly random hand orientation; otherwise one of the 24
            axis-aligned orientations perturbed by up to ``max_tilt_deg``.
        n_shape: number of beta components.
        work_spacing_mm: spacing of the internal bone rendering grid (cortex, marrow); ``None``: 1.5 mm
            for the training grid, the in-plane size clipped to 0.5-1.0 mm for scanner grids.
        soft_spacing_mm: spacing of the internal soft-tissue rendering grid; ``None``: 2.0 mm for the
            training grid, twice the bone grid's clipped to 1.0-1.5 mm for scanner grids.
        max_scanner_voxels: cap on scanner grid size (voxels); larger plans get a smaller matrix (and cut).
    """

    shifted: bool = False
    grid: GridKind = "scanner"
    scanner_shape: tuple[int, int, int] | None = None
    train_shape: tuple[int, int, int] = (64, 64, 64)
    train_spacing_mm: float = 3.0
    train_center_jitter_mm: float = 6.0
    train_center_on_bone: bool = False
    left_prob: float = 0.5
    fov_cut_prob: float = 0.25
    uniform_rotation_prob: float = 0.3
    max_tilt_deg: float = 35.0
    n_shape: int = 10
    work_spacing_mm: float | None = None
    soft_spacing_mm: float | None = None
    max_scanner_voxels: int = 40_000_000
    ranges_override: Ranges | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if self.grid not in ("scanner", "training"):
            raise ValueError(f"grid must be 'scanner' or 'training', got {self.grid!r}")
        if len(self.train_shape) != 3 or min(self.train_shape) < 8:
            raise ValueError(f"train_shape must be three sizes >= 8, got {self.train_shape}")
        if self.scanner_shape is not None and (len(self.scanner_shape) != 3 or min(self.scanner_shape) < 8):
            raise ValueError(f"scanner_shape must be three sizes >= 8, got {self.scanner_shape}")
        if not 1 <= self.n_shape <= 10:
            raise ValueError(f"n_shape must be in 1..10, got {self.n_shape}")

    @property
    def ranges(self) -> Ranges:
        """The sampling ranges in effect."""
        if self.ranges_override is not None:
            return self.ranges_override
        return SHIFTED if self.shifted else TRAINING

    def to_dict(self) -> dict:
        """JSON-serialisable form (for manifests)."""
        d = asdict(self)
        d["ranges"] = asdict(self.ranges)
        d.pop("ranges_override")
        d["generator_version"] = GENERATOR_VERSION
        return d
