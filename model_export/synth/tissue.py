"""Tissue model: bone labels on the rendering grid -> tissue classes -> intensities (before the scanner).

Geometry from the bone mask on isotropic rendering grids (mm): a fine grid over the bones, a coarser one
over the whole hand (soft tissue needs less detail and a distance transform there is the main cost):

* inside a bone (fine grid, by erosion): cortical shell within ``cortex`` of the surface, marrow deeper;
* outside (coarse grid, one Euclidean feature transform), ``dist`` to the nearest bone voxel and that
  bone's id and direction: a soft-tissue envelope of
  radius ``R(x) = R_bone * (1 + palmar * max(0, u.palm) - dorsal * max(0, -u.palm))`` (thick on the palmar
  side: pulp, thenar and hypothenar eminences; thin dorsally), ``u`` the unit direction from the nearest
  bone voxel, ``palm`` that bone's palmar direction. Envelopes of neighbouring rays merge (palm, webs).
  Inside it: tendons (a thin dark band palmar and dorsal of metacarpals and phalanges), muscle/tendon
  (inner part), subcutaneous fat (outer part), skin (the outermost mm). Outside: air/background.

Intensities: one mean per class from a contrast family (T1: cortex and tendon dark, marrow and
fat bright) or, SynthSeg-style, drawn freely; a smooth multiplicative texture per class.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from model_export.synth.config import Ranges
from model_export.synth.scanner import smooth_field

CLASSES = ("background", "cortex", "marrow", "tendon", "muscle", "fat", "skin", "support")
BACKGROUND, CORTEX, MARROW, TENDON, MUSCLE, FAT, SKIN, SUPPORT = range(len(CLASSES))

# Intensity ranges (relative units, bright tissue ~ 1) per contrast family and class.
CONTRASTS: dict[str, dict[str, tuple[float, float]]] = {
    "t1": {
        "background": (0.0, 0.04), "cortex": (0.02, 0.15), "marrow": (0.6, 0.95), "tendon": (0.02, 0.15),
        "muscle": (0.2, 0.45), "fat": (0.7, 1.0), "skin": (0.3, 0.6), "support": (0.05, 0.5),
    },
    # Other weightings: the shifted set draws from fatsat, pd and t1_low; config.FULL_CONTRASTS from all.
    "fatsat": {
        "background": (0.0, 0.04), "cortex": (0.02, 0.1), "marrow": (0.1, 0.25), "tendon": (0.02, 0.1),
        "muscle": (0.3, 0.45), "fat": (0.08, 0.2), "skin": (0.35, 0.6), "support": (0.05, 0.4),
    },
    "pd": {
        "background": (0.0, 0.04), "cortex": (0.02, 0.12), "marrow": (0.7, 0.9), "tendon": (0.05, 0.15),
        "muscle": (0.45, 0.6), "fat": (0.75, 1.0), "skin": (0.5, 0.7), "support": (0.05, 0.5),
    },
    "t2": {  # fast spin echo T2: fat stays fairly bright, muscle dark, fluid-rich tendon sheaths brighter
        "background": (0.0, 0.04), "cortex": (0.02, 0.1), "marrow": (0.45, 0.75), "tendon": (0.05, 0.2),
        "muscle": (0.12, 0.3), "fat": (0.55, 0.85), "skin": (0.3, 0.55), "support": (0.05, 0.5),
    },
    "t1_low": {
        "background": (0.0, 0.04), "cortex": (0.15, 0.3), "marrow": (0.45, 0.6), "tendon": (0.1, 0.2),
        "muscle": (0.3, 0.4), "fat": (0.5, 0.65), "skin": (0.35, 0.5), "support": (0.05, 0.4),
    },
}  # fmt: skip

_FACES = ndimage.generate_binary_structure(3, 1)

# Envelope radius (mm) by bone kind, before per-sample scaling.
FOREARM_RADIUS_MM = 9.0  # soft tissue around radius and ulna (rendering labels 21, 22)
_RADIUS = {"carpal": 9.0, "met1": 8.0, "met": 6.5, "pro1": 5.0, "pro": 4.5, "int": 4.0, "dis1": 5.0, "dis": 4.5}


@dataclass(frozen=True)
class TissueParams:
    """Per-sample tissue parameters (all JSON-friendly floats)."""

    contrast: str
    means: tuple[float, ...]  # per class, CLASSES order
    texture: tuple[float, ...]  # multiplicative texture amplitude per class
    cortex_mm: float
    tendon_mm: float
    skin_mm: float
    muscle_fraction: float
    radius_scale: float
    palmar: float
    dorsal: float

    def to_dict(self) -> dict:
        return {
            "contrast": self.contrast,
            "means": dict(zip(CLASSES, self.means, strict=True)),
            "texture": dict(zip(CLASSES, self.texture, strict=True)),
            "cortex_mm": self.cortex_mm,
            "tendon_mm": self.tendon_mm,
            "skin_mm": self.skin_mm,
            "muscle_fraction": self.muscle_fraction,
            "radius_scale": self.radius_scale,
            "palmar": self.palmar,
            "dorsal": self.dorsal,
        }


def sample_tissue(rng: np.random.Generator, ranges: Ranges) -> TissueParams:
    """Draw the tissue parameters: a contrast family from ``ranges`` (or free SynthSeg-style intensities)."""
    if rng.random() < ranges.random_contrast_prob:
        contrast = "random"
        means = rng.uniform(0.0, 1.0, size=len(CLASSES))
        means[BACKGROUND] = rng.uniform(0.0, 0.1)
    else:
        contrast = str(rng.choice(ranges.contrasts))
        table = CONTRASTS[contrast]
        means = np.array([rng.uniform(*table[c]) for c in CLASSES])
    texture = rng.uniform(0.0, 0.12, size=len(CLASSES))
    texture[BACKGROUND] = 0.0
    return TissueParams(
        contrast=contrast,
        means=tuple(float(m) for m in means),
        texture=tuple(float(t) for t in texture),
        cortex_mm=float(rng.uniform(0.8, 2.0)),
        tendon_mm=float(rng.uniform(1.2, 2.5)),
        skin_mm=float(rng.uniform(0.7, 1.5)),
        muscle_fraction=float(rng.uniform(0.3, 0.65)),
        radius_scale=float(rng.uniform(*ranges.envelope_scale)),
        palmar=float(rng.uniform(0.3, 0.9)),
        dorsal=float(rng.uniform(0.1, 0.35)),
    )


def bone_radii(bone_names: tuple[str, ...]) -> np.ndarray:
    """``[20]`` base envelope radius per bone (mm)."""
    out = []
    for name in bone_names:
        out.append(_RADIUS.get(name) or _RADIUS[name[:3]])
    return np.array(out)


def tissue_classes(
    labels: np.ndarray,
    spacing_mm: float,
    axes: np.ndarray,
    palm_dirs: np.ndarray,
    radii: np.ndarray,
    params: TissueParams,
    rng: np.random.Generator,
) -> np.ndarray:
    """``uint8`` tissue class per voxel of the rendering grid (see module docstring).

    Args:
        labels: bone labels on the isotropic rendering grid (0 background, bone id + 1; 21, 22 radius and ulna).
        spacing_mm: its voxel size.
        axes: its axis directions in world (columns), to turn index directions into world directions.
        palm_dirs: ``[B, 3]`` palmar unit direction of each posed bone (world), B = 22 with the forearm.
        radii: ``[B]`` envelope radius per bone (mm), before ``params.radius_scale``.
    """
    bone = labels > 0
    classes = np.full(labels.shape, BACKGROUND, dtype=np.uint8)
    if not bone.any():
        return classes
    # One feature transform to the bone *surface* voxels serves both sides: outside, the nearest bone voxel is
    # always a surface voxel; inside, the distance to the surface plus half a voxel is the depth.
    surface = bone & ~ndimage.binary_erosion(bone, structure=_FACES, border_value=1)
    dist, nearest = ndimage.distance_transform_edt(~surface, sampling=spacing_mm, return_indices=True)
    classes[bone] = MARROW
    classes[bone & (dist + 0.5 * spacing_mm < params.cortex_mm)] = CORTEX

    # Outside: only voxels that can lie in any envelope are worked on (flat index arrays).
    r_bone = (radii * params.radius_scale * rng.uniform(0.9, 1.1, size=radii.shape)).astype(np.float32)
    r_max = float(r_bone.max()) * (1.0 + params.palmar)
    cand = np.flatnonzero(~bone & (dist < r_max))
    # Distance to the bone surface, which lies about half a voxel beyond the nearest bone voxel's centre.
    d = dist.ravel()[cand].astype(np.float32) - np.float32(0.5 * spacing_mm)
    near = nearest.reshape(3, -1)[:, cand]
    del nearest
    near_bone = labels.ravel()[np.ravel_multi_index(near, labels.shape)].astype(np.int64) - 1
    # Unit direction (world) from the nearest bone voxel (index offsets are mm / spacing: isotropic grid).
    offset = (np.array(np.unravel_index(cand, labels.shape)) - near).astype(np.float32)
    del near
    u_world = axes.astype(np.float32) @ offset
    u_world /= np.sqrt((u_world * u_world).sum(axis=0)) + 1e-6
    cos_palm = np.einsum("in,ni->n", u_world, palm_dirs.astype(np.float32)[near_bone])
    del u_world, offset
    radius = r_bone[near_bone] * (
        1.0 + params.palmar * np.maximum(cos_palm, 0.0) - params.dorsal * np.maximum(-cos_palm, 0.0)
    )
    out = np.full(cand.shape, BACKGROUND, dtype=np.uint8)
    inside = d < radius
    out[inside] = FAT
    out[inside & (d < radius * params.muscle_fraction)] = MUSCLE
    # Flexor and extensor tendons: a thin band right on the palmar/dorsal faces of rays (not carpus, thumb met).
    tendon_bone = np.zeros(len(radii), dtype=bool)
    tendon_bone[2:20] = True  # not carpal (id 0), met1 (id 1: muscle covers it) nor the forearm (ids 20, 21)
    out[inside & (d < params.tendon_mm) & (np.abs(cos_palm) > 0.75) & tendon_bone[near_bone]] = TENDON
    out[inside & (d > radius - params.skin_mm)] = SKIN
    classes.ravel()[cand] = out
    return classes


def bone_classes(labels: np.ndarray, spacing_mm: float, cortex_mm: float) -> np.ndarray:
    """``uint8`` classes of bone voxels only (CORTEX within ``cortex_mm`` of the surface, MARROW deeper,
    BACKGROUND elsewhere), by erosion: cheap on the fine bone grid where a distance transform is not.

    ``k = round(cortex_mm / spacing_mm)`` erosions (alternately by face and full neighbourhoods, a near-round
    element) strip the voxels whose centres lie within about ``k`` voxels of the surface.
    """
    bone = labels > 0
    classes = np.where(bone, np.uint8(MARROW), np.uint8(BACKGROUND))
    k = max(1, round(cortex_mm / spacing_mm))
    core = bone
    full = ndimage.generate_binary_structure(3, 3)
    for i in range(k):
        core = ndimage.binary_erosion(core, structure=_FACES if i % 2 == 0 else full, border_value=1)
    classes[bone & ~core] = CORTEX
    return classes


def intensities(classes: np.ndarray, params: TissueParams, rng: np.random.Generator, spacing_mm: float) -> np.ndarray:
    """``float32`` image: class means times ``1 + texture * smooth field`` (one field, ~15 mm features)."""
    coarse = int(np.clip(max(classes.shape) * spacing_mm / 15.0, 3, 24))
    field = smooth_field(rng, classes.shape, coarse)
    means = np.asarray(params.means, dtype=np.float32)
    texture = np.asarray(params.texture, dtype=np.float32)
    return means[classes] * (1.0 + texture[classes] * field)
