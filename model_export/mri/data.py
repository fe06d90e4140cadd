"""Training items for the MRI encoder: synthetic crops on the encoder grid plus their targets, cached on disk.

One *item* is a normalised ``[G,G,G]`` crop as the encoder sees it (left hands already mirrored, as the
pipeline does) and its targets in the crop frame: rotation matrices ``rot [20,3,3]`` (row 0 the global
rotation in the crop frame), ``beta / BETA_SCALE``, root position ``/ TRANS_SCALE_MM``; or a *negative*
(no hand: blobs and noise) that only trains the "hand present" logit.

Items are produced by :func:`make_item` from a seed (deterministic) and stored in shards of
:data:`SHARD` items under a cache directory (crops as uint8, targets as float32), so the generator can run in
a separate process while training reads what is there (see :mod:`model_export.mri.train`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import ndimage

from piano.mri import pipeline as mri
from piano.rotations import axis_angle_to_matrix

SHARD = 64
NEGATIVE_EVERY = 10  # every 10th item is a negative (no hand)
_Q_LO, _Q_SCALE = -0.25, 127.5  # uint8 quantisation of normalised crops: value = q / _Q_SCALE + _Q_LO
_MX = np.diag([-1.0, 1.0, 1.0])


@dataclass
class Item:
    """One training item (see module docstring)."""

    crop: np.ndarray  # float32 [G,G,G]
    rot: np.ndarray  # [20,3,3]
    beta: np.ndarray  # [10] normalised
    trans: np.ndarray  # [3] normalised
    present: float


def crop_targets(sample: object, crop_affine: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
    """Targets of a synthetic sample in the frame of a crop with axes along the world's (mirrored if left).

    Returns ``(rot [20,3,3], beta [10], trans_mm [3], mirrored)``; ``trans_mm`` relative to the grid centre.
    """
    grid = mri.GRID
    centre = (crop_affine @ np.array([(grid - 1) / 2.0] * 3 + [1.0]))[:3]
    w = np.asarray(sample.world_from_layer, dtype=np.float64)  # type: ignore[attr-defined]
    mirrored = sample.side == "left"  # type: ignore[attr-defined]
    f = _MX if mirrored else np.eye(3)
    lin = f @ w[:3, :3]
    rot = axis_angle_to_matrix(np.asarray(sample.theta, dtype=np.float64))  # type: ignore[attr-defined]
    rot[0] = lin @ rot[0]
    root_world = w[:3, :3] @ np.asarray(sample.trans, dtype=np.float64) + w[:3, 3]  # type: ignore[attr-defined]
    trans = f @ (root_world - centre)
    return rot, np.asarray(sample.beta, dtype=np.float64), trans, mirrored  # type: ignore[attr-defined]


def negative_crop(rng: np.random.Generator, grid: int = mri.GRID) -> np.ndarray:
    """A crop with no hand: smooth blobs (ellipsoids with texture, brain- or phantom-like), bias and noise."""
    ax = (np.arange(grid) - (grid - 1) / 2.0) * mri.SPACING_MM
    x, y, z = np.meshgrid(ax, ax, ax, indexing="ij")
    vol = np.zeros((grid, grid, grid), np.float32)
    for _ in range(int(rng.integers(1, 4))):
        c = rng.normal(0, 30, 3)
        r = rng.uniform(15, 90, 3)
        inside = ((x - c[0]) / r[0]) ** 2 + ((y - c[1]) / r[1]) ** 2 + ((z - c[2]) / r[2]) ** 2 < 1
        texture = ndimage.gaussian_filter(rng.normal(0, 1, vol.shape).astype(np.float32), rng.uniform(0.8, 4))
        vol = np.where(inside, rng.uniform(0.3, 1.0) + rng.uniform(0, 3) * texture, vol)
    if rng.random() < 0.3:  # tubes / rods (phantoms, cables)
        for _ in range(int(rng.integers(1, 5))):
            d = rng.normal(size=3)
            d /= np.linalg.norm(d)
            c = rng.normal(0, 25, 3)
            p = np.stack([x - c[0], y - c[1], z - c[2]], -1)
            dist = np.linalg.norm(p - (p @ d)[..., None] * d, axis=-1)
            vol = np.where(dist < rng.uniform(3, 12), rng.uniform(0.2, 1.0), vol)
    vol = ndimage.gaussian_filter(vol, rng.uniform(0.3, 1.2))
    vol = vol + np.abs(rng.normal(0, rng.uniform(0.005, 0.08), vol.shape)).astype(np.float32)
    return mri.normalise(vol.astype(np.float32))


def head_crop(rng: np.random.Generator, grid: int = mri.GRID) -> np.ndarray:
    """A crop with a head in it and no hand (the scan most often sent to the wrong service): an ellipsoidal
    head with scalp (fat, bright), skull (dark), CSF and a brain of two tissues with smooth folds and dark
    ventricles, any orientation, often seen through a small or cut field of view, at coarse resolution."""
    ax = (np.arange(grid) - (grid - 1) / 2.0) * mri.SPACING_MM
    pts = np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    local = (pts - rng.normal(0, 15, 3)) @ q
    rho = np.linalg.norm(local / rng.uniform([60, 50, 45], [95, 80, 75]), axis=1).reshape((grid,) * 3)
    shells = np.cumsum([0.0, rng.uniform(0.05, 0.1), rng.uniform(0.04, 0.08), rng.uniform(0.01, 0.04)])
    scalp, skull, csf = 1.0 - shells[1:]
    folds = ndimage.gaussian_filter(rng.normal(size=(grid,) * 3), rng.uniform(1.0, 2.5))
    grey, white = rng.uniform(0.25, 0.75, 2)
    brain = np.where(folds > np.percentile(folds, rng.uniform(30, 70)), grey, white)
    vent = np.linalg.norm(local / rng.uniform([8, 15, 8], [20, 35, 15]), axis=1).reshape((grid,) * 3) < 1.0
    vol = np.select(
        [rho > 1.0, rho > scalp, rho > skull, rho > csf, vent],
        [0.0, rng.uniform(0.5, 1.0), rng.uniform(0.0, 0.2), rng.uniform(0.0, 0.3), rng.uniform(0.0, 0.3)],
        brain,
    ).astype(np.float32)
    if rng.random() < 0.7:  # a small or cut field of view: only a box of the head was scanned
        lo = rng.uniform(-100, 30, 3)
        hi = lo + rng.uniform(40, 200, 3)
        box = np.all((pts >= lo) & (pts <= hi), axis=1).reshape((grid,) * 3)
        vol = np.where(box, vol, 0.0).astype(np.float32)
    inside = np.argwhere(vol > 0.05)
    if len(inside) < 500:  # hardly any head in the crop: draw again (find_hand would not get this far)
        return head_crop(rng, grid)
    # Centred on what is there, as the pipeline centres its crops on the foreground (find_hand).
    shift = np.round((grid - 1) / 2.0 - (inside.min(axis=0) + inside.max(axis=0)) / 2.0)
    vol = ndimage.shift(vol, shift, order=0, mode="constant", cval=0.0)
    sigma = rng.uniform(0.3, 1.5, 3)
    sigma[rng.integers(3)] *= rng.uniform(1.0, 3.0)  # thick slices
    vol = ndimage.gaussian_filter(vol, sigma)
    vol = vol + np.abs(rng.normal(0, rng.uniform(0.005, 0.05), vol.shape)).astype(np.float32)
    return mri.normalise(vol.astype(np.float32))


def make_item(index: int, base_seed: int, synth_config: object) -> Item:
    """Item ``index`` of the dataset with ``base_seed``: deterministic."""
    if index % NEGATIVE_EVERY == NEGATIVE_EVERY - 1:
        rng = np.random.default_rng([base_seed, index, 7])
        crop = negative_crop(rng)
        return Item(crop, np.tile(np.eye(3), (20, 1, 1)), np.zeros(10), np.zeros(3), 0.0)
    from model_export.synth import generate_sample

    sample = generate_sample(base_seed * 1_000_003 + index, synth_config)
    rot, beta, trans, mirrored = crop_targets(sample, sample.volume.affine)
    crop = mri.normalise(np.asarray(sample.volume.data, dtype=np.float32))
    if mirrored:
        crop = mri.mirror_crop(crop)
    return Item(crop, rot, beta / mri.BETA_SCALE, trans / mri.TRANS_SCALE_MM, 1.0)


def quantise(crop: np.ndarray) -> np.ndarray:
    """float32 normalised crop(s) -> uint8 (the inverse of :func:`dequantise`, to 1/127.5)."""
    return np.clip(np.round((crop - _Q_LO) * _Q_SCALE), 0, 255).astype(np.uint8)


def write_shard(path: Path, items: list[Item]) -> None:
    """Store items (crops quantised to uint8); written to a temporary name first, so readers never see half."""
    q = np.stack([quantise(it.crop) for it in items])
    tmp = path.with_suffix(".tmp.npz")
    np.savez(
        tmp,
        crop=q,
        rot=np.stack([it.rot for it in items]).astype(np.float32),
        beta=np.stack([it.beta for it in items]).astype(np.float32),
        trans=np.stack([it.trans for it in items]).astype(np.float32),
        present=np.array([it.present for it in items], np.float32),
    )
    tmp.rename(path)


def read_shard(path: Path) -> dict[str, np.ndarray]:
    """A shard as arrays (crops still uint8; see :func:`dequantise`)."""
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def dequantise(q: np.ndarray) -> np.ndarray:
    """uint8 crop(s) -> float32 normalised intensities."""
    return q.astype(np.float32) / _Q_SCALE + _Q_LO


def shard_path(cache: Path, shard: int) -> Path:
    return cache / f"shard_{shard:05d}.npz"


def write_meta(cache: Path, meta: dict) -> None:
    cache.mkdir(parents=True, exist_ok=True)
    (cache / "meta.json").write_text(json.dumps(meta, indent=2))
