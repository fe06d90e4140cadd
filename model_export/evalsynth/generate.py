"""One scan of the evaluation-only generator from a seed: hand -> plan -> bones -> tissue -> contrast -> scan."""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from model_export.evalsynth import contrast, envelope, pose, scanner, structures
from model_export.evalsynth import grid as g
from model_export.evalsynth.grid import Grid
from piano.io.labels import rasterize_bones
from piano.io.volume import Volume
from piano.lbs import NumpyPiano
from piano.model import PianoModel, load_demo_poses

# Bump when the generated distribution changes (evaluation caches are keyed by it).
VERSION = "1.0.0"
# Mixed into every seed so that no seed gives this generator the random streams of another.
_SALT = 0xE7A15
_FOREARM_PROB = 0.6


@dataclass(frozen=True, eq=False)
class EvalScan:
    """A scan with its ground truth (world RAS mm).

    Attributes:
        volume: int16 image and its affine (voxel -> world).
        labels: uint8 on the same grid: 0 background, bone id + 1 (1..20); the forearm bones are not labelled.
        theta: ``[20, 3]`` axis-angle of the right-hand layer (row 0 the global rotation).
        beta: ``[10]``.  side: ``"right"`` or ``"left"``.
        world_from_layer: ``4x4`` layer output -> world; the x-mirror for left hands.
        joints_world: ``[25, 3]``.  vertices_world: ``[3345, 3]``.
        seed: what generated it.  meta: every drawn parameter (JSON-friendly).
    """

    volume: Volume
    labels: np.ndarray
    theta: np.ndarray
    beta: np.ndarray
    side: str
    world_from_layer: np.ndarray
    joints_world: np.ndarray
    vertices_world: np.ndarray
    seed: int
    meta: dict = field(default_factory=dict)


@functools.cache
def _context(model_path: str | None) -> tuple[PianoModel, NumpyPiano, np.ndarray]:
    model = PianoModel.load(model_path)
    demo = load_demo_poses(None if model_path is None else Path(model_path).with_name("demo_pose.pkl"))
    return model, NumpyPiano(model, 10), demo


def _bones(model: PianoModel, hand: pose.Hand, sk: structures.Skeleton, grid: Grid) -> np.ndarray:
    """Bone labels on ``grid``: bone id + 1 for the hand, then the radius and the ulna."""
    labels = np.ascontiguousarray(rasterize_bones(model, hand.vertices, grid.shape, grid.affine))
    for value, tube in zip((structures.RADIUS_ID, structures.ULNA_ID), sk.forearm, strict=False):
        g.paint_tube(labels, grid, tube.points, tube.radius, value, labels == 0)
    return labels


def generate_scan(seed: int, model_path: str | None = None) -> EvalScan:
    """Generate one scan, deterministic in ``seed`` (any non-negative integer).

    ``model_path``: the PIANO model file (default ``$PIANO_MODEL`` / the user cache; the demo poses beside it).
    """
    model, layer, demo = _context(model_path)
    r_pose, r_arm, r_scan, r_tissue, r_contrast, r_noise = (
        np.random.default_rng(s) for s in np.random.SeedSequence([int(seed), _SALT]).spawn(6)
    )
    hand = pose.draw_hand(r_pose, model, layer, demo)
    sk = structures.skeleton(r_arm, model, hand, bool(r_arm.uniform() < _FOREARM_PROB))
    long = hand.joints[model.bone_joint[model.bone_names.index("pro3")]] - hand.joints[0]
    long /= np.linalg.norm(long)
    stub = [t.points[:3] for t in sk.forearm]  # the FOV is planned on the hand and the distal forearm
    acq = scanner.plan(r_scan, long, sk.palmar[0], np.concatenate([hand.vertices, *stub]))
    everything = np.concatenate([hand.vertices, *(t.points for t in sk.forearm)])
    fine, coarse = scanner.tissue_grids(acq, everything, envelope.MAX_MM + 3.0)
    classes, tissue = envelope.tissue_classes(
        r_tissue, model, sk, _bones(model, hand, sk, fine), fine, _bones(model, hand, sk, coarse), coarse
    )
    image, levels = contrast.render(r_contrast, classes, fine)
    del classes
    data, scan = scanner.acquire(r_noise, image, fine, acq, hand.vertices.mean(axis=0))
    del image
    labels = rasterize_bones(model, hand.vertices, acq.grid.shape, acq.grid.affine)
    index = acq.grid.index(hand.vertices)
    inside = np.all((index >= -0.5) & (index <= np.array(acq.grid.shape) - 0.5), axis=1)
    meta = {
        "generator": f"evalsynth {VERSION}",
        "side": hand.side,
        "posture": hand.posture,
        "contrast": levels["contrast"],
        "forearm": bool(sk.forearm),
        "plane": acq.plane,
        "snapped_to_scanner_axes": acq.snapped,
        "planned_cut": acq.cut,
        "fov_cut": bool(not inside.all()),
        "spacing_mm": acq.grid.spacing.round(4).tolist(),
        "shape": list(acq.grid.shape),
        "tissue_grid_mm": float(fine.spacing[0]),
        "tissue": tissue,
        "levels": levels,
        "scanner": scan,
    }
    return EvalScan(
        volume=Volume(data, acq.grid.affine),
        labels=labels,
        theta=hand.theta,
        beta=hand.beta,
        side=hand.side,
        world_from_layer=hand.world_from_layer,
        joints_world=hand.joints,
        vertices_world=hand.vertices,
        seed=int(seed),
        meta=meta,
    )
