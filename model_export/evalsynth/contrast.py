"""Tissue intensities of the evaluation-only generator for four contrast families.

Reference signal levels (0..1) per tissue class follow the usual appearance of hand MRI: on T1 fat and
fatty marrow are brightest and fluid dark; on PD fat stays bright and fluid is intermediate; on T2 (fast
spin echo) fluid is brightest and fat intermediate; on fat-suppressed images (PD/T2 with fat saturation, or
STIR) fat and marrow are dark and fluid bright. Cortex, tendons and skin's dermis are dark on all. Each scan
scales every level by its own random factor and offset, picks whether vessels show flow voids, and adds
tissue texture: trabecular marrow, fibrous septa in fat, muscle striation, and for fat suppression a
spatially uneven suppression failure.
"""

from __future__ import annotations

import numpy as np

from model_export.evalsynth import grid as g
from model_export.evalsynth.envelope import CLASSES, CORTEX, FAT, MARROW, MUSCLE, VESSEL
from model_export.evalsynth.grid import Grid

FAMILIES = ("t1", "pd", "t2", "fs")
_FAMILY_P = (0.3, 0.25, 0.2, 0.25)
# Levels in CLASSES order: air, cortex, marrow, muscle, tendon, sheath, fat, skin, vessel, fluid.
LEVELS = {
    "t1": (0.0, 0.04, 0.85, 0.3, 0.06, 0.22, 0.95, 0.45, 0.5, 0.22),
    "pd": (0.0, 0.05, 0.75, 0.42, 0.07, 0.6, 0.85, 0.55, 0.5, 0.68),
    "t2": (0.0, 0.03, 0.55, 0.22, 0.04, 0.85, 0.65, 0.35, 0.6, 0.95),
    "fs": (0.0, 0.04, 0.12, 0.28, 0.05, 0.8, 0.08, 0.4, 0.7, 0.95),
}


def draw_levels(rng: np.random.Generator, family: str) -> np.ndarray:
    """``[10]`` this scan's level per class: the family's reference, scaled and shifted at random."""
    ref = np.array(LEVELS[family])
    levels = ref * np.exp(rng.normal(scale=0.15, size=ref.size)) + rng.normal(scale=0.03, size=ref.size)
    if rng.uniform() < 0.4:
        levels[VESSEL] = rng.uniform(0.0, 0.1)  # flow void
    levels[0] = 0.0
    return np.clip(levels, 0.0, 1.2).astype(np.float32)


def render(
    rng: np.random.Generator, classes: np.ndarray, fine: Grid, family: str | None = None
) -> tuple[np.ndarray, dict]:
    """Noise-free image (float32, bright tissue near 1) of the tissue ``classes`` on ``fine``, and a record.

    ``family``: one of :data:`FAMILIES` (default: drawn, T1 30%, PD 25%, T2 20%, fat-suppressed 25%).
    """
    drawn = FAMILIES[int(rng.choice(len(FAMILIES), p=_FAMILY_P))]
    family = family or drawn
    levels = draw_levels(rng, family)
    image = levels[classes]
    fine_tex = g.smooth_field(rng, fine, 1.6)
    coarse_tex = g.smooth_field(rng, fine, 6.0)
    marrow = classes == MARROW
    image[marrow] *= 1.0 + np.float32(rng.uniform(0.04, 0.12)) * fine_tex[marrow]
    fat = classes == FAT
    septa = fat & (np.abs(fine_tex) < np.float32(rng.uniform(0.03, 0.1)))
    image[septa] *= np.float32(rng.uniform(0.35, 0.7))
    muscle = classes == MUSCLE
    image[muscle] *= 1.0 + np.float32(rng.uniform(0.03, 0.08)) * coarse_tex[muscle]
    failure = 0.0
    if family == "fs" and rng.uniform() < 0.5:
        failure = float(rng.uniform(0.1, 0.5))
        uneven = np.maximum(g.smooth_field(rng, fine, 40.0), 0.0)
        image[fat] += np.float32(failure) * uneven[fat]
    image[classes == CORTEX] *= 1.0 + np.float32(0.3) * coarse_tex[classes == CORTEX]
    record = {
        "contrast": family,
        "levels": {name: round(float(v), 4) for name, v in zip(CLASSES, levels, strict=True)},
        "fat_suppression_failure": failure,
    }
    return np.maximum(image, 0.0), record
