"""Soft tissue of the evaluation-only generator: an envelope defined by the distance from the bones.

The skin lies where the distance from the nearest bone reaches a local thickness ``T(x)`` (2-15 mm). ``T``
depends on which bone is nearest (fingers thin, palm and thenar thick, forearm thickest), on which side of
that bone the point lies (palmar pads thicker than the dorsum), on the scan's habitus (thin to very thick
hands) and on a smooth random factor; it is smoothed over a few millimetres so the skin has no seams.
A web joins the thumb to the index finger. Inside the envelope, tissue classes follow rules of their own:
cortex and marrow in the bones, intrinsic muscle in the deep palmar half of the palm (and around the forearm
bones), tendons with fluid-filled sheaths, vessels, joint fluid hugging the joints, fat elsewhere, and skin.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from model_export.evalsynth import grid as g
from model_export.evalsynth import structures
from model_export.evalsynth.grid import Grid
from model_export.evalsynth.structures import Skeleton
from piano.model import N_BONES, PianoModel

CLASSES = ("air", "cortex", "marrow", "muscle", "tendon", "sheath", "fat", "skin", "vessel", "fluid")
AIR, CORTEX, MARROW, MUSCLE, TENDON, SHEATH, FAT, SKIN, VESSEL, FLUID = range(len(CLASSES))
MIN_MM, MAX_MM = 2.0, 15.0  # the envelope's thickness range


def bone_kinds(model: PianoModel) -> list[str]:
    """Per bone 0..21 one of carpal, thumb_met, met, phalanx, tip, forearm (the thickness regions)."""
    kinds = []
    for name in model.bone_names:
        if name == "carpal":
            kinds.append("carpal")
        elif name.startswith("met"):
            kinds.append("thumb_met" if name == "met1" else "met")
        else:
            kinds.append("tip" if name.startswith("dis") else "phalanx")
    return [*kinds, "forearm", "forearm"]


# (palmar, dorsal) thickness in mm for the thinnest and the thickest habitus.
_THICKNESS = {
    "phalanx": ((2.5, 2.0), (8.0, 4.5)),
    "tip": ((3.0, 2.0), (9.0, 4.0)),
    "met": ((5.0, 2.0), (15.0, 7.0)),
    "thumb_met": ((6.0, 2.5), (15.0, 7.0)),
    "carpal": ((5.0, 2.5), (14.0, 8.0)),
    "forearm": ((8.0, 5.0), (15.0, 12.0)),
}
_CORTEX_MM = {"phalanx": (0.5, 0.9), "tip": (0.4, 0.8), "met": (0.8, 1.4), "thumb_met": (0.8, 1.4),
              "carpal": (0.4, 0.8), "forearm": (1.2, 2.2)}  # fmt: skip


def bone_thickness(rng: np.random.Generator, kinds: list[str], habitus: float) -> np.ndarray:
    """``[22, 2]`` (palmar, dorsal) envelope thickness (mm) per bone for a habitus in 0 (thin) .. 1 (thick)."""
    out = np.array([np.array(_THICKNESS[k][0]) + habitus * np.subtract(*_THICKNESS[k][::-1]) for k in kinds])
    out *= np.exp(rng.normal(scale=0.12, size=out.shape))
    return np.clip(out, MIN_MM, MAX_MM)


def _thickness_field(
    rng: np.random.Generator, bones: np.ndarray, coarse: Grid, sk: Skeleton, thick: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """On the coarse grid: the smooth thickness ``T`` (mm), the nearest bone's id (0-based) and the cosine
    between the direction from that bone and its palmar direction (1 palmar, -1 dorsal)."""
    dist, idx = ndimage.distance_transform_edt(bones == 0, sampling=coarse.spacing, return_indices=True)
    nearest = bones[tuple(idx)].astype(np.int16) - 1
    offset = (np.indices(coarse.shape, dtype=np.float32) - idx) * coarse.spacing.astype(np.float32)[:, None, None, None]
    del idx
    palmar = (sk.palmar @ coarse.axes).astype(np.float32)  # bone palmar directions in grid coordinates
    near = np.maximum(nearest, 0)
    cos = np.einsum("a...,...a->...", offset, palmar[near]) / np.maximum(dist, 1e-3).astype(np.float32)
    cos[dist == 0] = 0.5
    side = ((1.0 + np.clip(cos, -1.0, 1.0)) / 2.0) ** 1.5
    field = thick[near, 1] + (thick[near, 0] - thick[near, 1]) * side
    field = ndimage.gaussian_filter(field.astype(np.float32), 3.0 / coarse.spacing, mode="nearest")
    field *= np.exp(np.float32(0.15) * g.smooth_field(rng, coarse, 25.0))
    return np.clip(field, MIN_MM, MAX_MM), nearest, np.clip(cos, -1.0, 1.0).astype(np.float32)


def _web_depth(fine: Grid, sk: Skeleton, model: PianoModel, habitus: float) -> np.ndarray:
    """Depth (mm, radius minus distance) inside the web between thumb and index; -inf elsewhere."""
    names = model.bone_names
    cmc, mcp1 = sk.base[names.index("met1")], sk.base[names.index("pro1")]
    mcp2 = sk.base[names.index("pro2")]
    radius = 3.5 + 4.5 * habitus
    depth = np.full(fine.shape, -np.inf, np.float32)
    for t in np.linspace(0.0, 1.0, 6):
        block, (dist, frac) = g.segment_block(fine, cmc, mcp1 + t * (mcp2 - mcp1), radius)
        if dist.size:
            # thinner toward the free edge of the web
            np.maximum(depth[block], radius * (1.0 - 0.45 * frac) - dist, out=depth[block])
    return depth


def _bone_classes(classes: np.ndarray, bones: np.ndarray, fine: Grid, cortex: np.ndarray) -> None:
    """Cortex (within the bone's cortical thickness of its surface) and marrow inside each bone."""
    for b, block in enumerate(ndimage.find_objects(bones)):
        if block is None:
            continue
        padded = tuple(slice(max(s.start - 1, 0), s.stop + 1) for s in block)
        inside = bones[padded] == b + 1
        depth = ndimage.distance_transform_edt(np.pad(inside, 1), sampling=fine.spacing)[1:-1, 1:-1, 1:-1]
        view = classes[padded]
        view[inside] = np.where(depth[inside] <= cortex[b] + 0.5 * fine.spacing.min(), CORTEX, MARROW)


def tissue_classes(
    rng: np.random.Generator,
    model: PianoModel,
    sk: Skeleton,
    bones_fine: np.ndarray,
    fine: Grid,
    bones_coarse: np.ndarray,
    coarse: Grid,
) -> tuple[np.ndarray, dict]:
    """``uint8`` tissue class per voxel of ``fine`` (:data:`CLASSES`) and a record of the drawn parameters.

    ``bones_*``: bone labels on each grid (bone id + 1 for the 20 hand bones, then radius and ulna).
    """
    kinds = bone_kinds(model)
    habitus = float(rng.uniform() ** 1.2)
    thick = bone_thickness(rng, kinds, habitus)
    t_coarse, near_coarse, cos_coarse = _thickness_field(rng, bones_coarse, coarse, sk, thick)
    thickness = g.resample(t_coarse, coarse, fine, MIN_MM)
    nearest = g.resample(near_coarse, coarse, fine, -1, linear=False)
    palmar = g.resample(cos_coarse, coarse, fine, 0.0)
    del t_coarse, near_coarse, cos_coarse
    bone = bones_fine > 0
    d_out = ndimage.distance_transform_edt(~bone, sampling=fine.spacing).astype(np.float32)
    depth = thickness - d_out
    np.maximum(depth, _web_depth(fine, sk, model, habitus), out=depth)
    envelope = depth >= 0
    skin_mm = rng.uniform(1.0, 2.2)
    interior = depth >= skin_mm

    classes = np.where(envelope, np.uint8(FAT), np.uint8(AIR))
    kind = np.array(kinds)
    # Interossei and thenar/hypothenar muscles: beside and palmar of the metacarpals, palmar of the carpus.
    palm = np.isin(nearest, np.flatnonzero(np.isin(kind, ("met", "thumb_met")))) & (palmar > -0.25)
    palm |= (nearest == kinds.index("carpal")) & (palmar > 0.5)
    muscle_frac = rng.uniform(0.45, 0.8)
    muscle = interior & palm & (d_out < muscle_frac * thickness) & (depth > skin_mm + 1.0)
    muscle |= interior & np.isin(nearest, (N_BONES, N_BONES + 1)) & (d_out < 0.85 * thickness)
    classes[muscle] = MUSCLE
    del muscle, palm, palmar, nearest

    flexors, extensors = structures.tendons(rng, model, sk)
    sheath_mm = rng.uniform(0.3, 1.2) if rng.uniform() < 0.6 else 0.0
    for tube in flexors:
        if sheath_mm:
            g.paint_tube(classes, fine, tube.points[1:], tube.radius[1:] + sheath_mm, SHEATH, interior & ~bone)
    for tube in flexors + extensors:
        g.paint_tube(classes, fine, tube.points, tube.radius, TENDON, interior & ~bone)
    for tube in structures.vessels(rng, model, sk, thick):
        g.paint_tube(classes, fine, tube.points, tube.radius, VESSEL, interior & ~bone)
    fluid_mm = rng.uniform(0.6, 1.5)
    effusion = set(rng.choice(np.arange(1, N_BONES), size=int(rng.integers(0, 4)), replace=False).tolist())
    for b in range(1, N_BONES):
        extra = rng.uniform(1.0, 2.5) if b in effusion else 0.0
        centre = sk.base[b]
        reach = sk.radius[b] + 1.5 + extra
        block, (dist, _) = g.segment_block(fine, centre, centre, reach)
        if dist.size:
            joint = (dist <= reach) & (d_out[block] <= fluid_mm + extra) & ~bone[block] & envelope[block]
            classes[block][joint] = FLUID
    classes[envelope & ~interior] = SKIN
    cortex = np.array([rng.uniform(*_CORTEX_MM[k]) for k in kinds])
    _bone_classes(classes, bones_fine, fine, cortex)
    record = {
        "habitus": habitus,
        "thickness_mm": {"min": float(thick.min()), "max": float(thick.max()),
                         "palm_palmar": float(thick[kinds.index("met"), 0]),
                         "finger_dorsal": float(thick[kinds.index("phalanx"), 1])},
        "skin_mm": skin_mm,
        "sheath_mm": sheath_mm,
        "fluid_mm": fluid_mm,
        "effusions": len(effusion),
        "muscle_fraction": muscle_frac,
    }  # fmt: skip
    return classes, record
