"""Tubular structures of the evaluation-only generator, as polylines in world mm: the distal radius and ulna,
flexor and extensor tendons with their sheaths, dorsal veins, digital arteries and the superficial palmar arch.

Everything is placed from the posed bones (:class:`~model_export.evalsynth.pose.Hand`): each bone's axis,
its palmar direction and its radius (the median distance of its vertices from its axis).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from model_export.evalsynth.pose import Hand
from piano.model import N_BONES, PianoModel

RADIUS_ID, ULNA_ID = N_BONES + 1, N_BONES + 2  # label values of the forearm bones on the tissue grid


@dataclass(frozen=True)
class Tube:
    """A polyline ``points [P, 3]`` (world mm) with a radius per point (mm)."""

    points: np.ndarray
    radius: np.ndarray


@dataclass(frozen=True, eq=False)
class Skeleton:
    """Per bone 0..21 (20 hand bones, then radius and ulna): axis end points, palmar direction, radius (mm)."""

    base: np.ndarray  # [22, 3]
    tip: np.ndarray  # [22, 3]
    palmar: np.ndarray  # [22, 3] unit
    lateral: np.ndarray  # [22, 3] unit, the flexion axis
    radius: np.ndarray  # [22]
    forearm: tuple[Tube, ...]  # () or (radius, ulna)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = b - a
    t = np.clip((p - a) @ d / max(float(d @ d), 1e-9), 0.0, 1.0)
    return np.linalg.norm(p - a - t[:, None] * d, axis=1)


def skeleton(rng: np.random.Generator, model: PianoModel, hand: Hand, forearm: bool) -> Skeleton:
    """The hand's bone axes, with a distal forearm (radius and ulna, 150 mm long) when ``forearm``."""
    joints = hand.joints
    base = np.zeros((N_BONES + 2, 3))
    tip = np.zeros_like(base)
    radius = np.zeros(N_BONES + 2)
    for b in range(N_BONES):
        verts = hand.vertices[model.vertex_bone == b]
        if b == 0:
            base[b], tip[b] = joints[0], verts.mean(axis=0)
            radius[b] = float(np.median(np.linalg.norm(verts - tip[b], axis=1)))
        else:
            base[b], tip[b] = joints[model.bone_joint[b]], joints[model.bone_joint[b] + 1]
            radius[b] = float(np.median(_segment_distance(verts, base[b], tip[b])))
    palmar = np.concatenate([hand.bone_axes[:, :, 1], hand.bone_axes[[0, 0], :, 1]])
    lateral = np.concatenate([hand.bone_axes[:, :, 0], hand.bone_axes[[0, 0], :, 0]])
    tubes: tuple[Tube, ...] = ()
    if forearm:
        tubes = _forearm(rng, model, hand, palmar[0])
        for k, tube in enumerate(tubes):
            base[N_BONES + k], tip[N_BONES + k], radius[N_BONES + k] = tube.points[0], tube.points[-1], tube.radius[-1]
    return Skeleton(base=base, tip=tip, palmar=palmar, lateral=lateral, radius=radius, forearm=tubes)


def _forearm(rng: np.random.Generator, model: PianoModel, hand: Hand, palm_normal: np.ndarray) -> tuple[Tube, Tube]:
    """Radius (thumb side) and ulna (little-finger side) proximal to the carpus, the wrist flexed and deviated."""
    joints = hand.joints
    long = _unit(joints[model.bone_joint[model.bone_names.index("pro3")]] - joints[0])
    across = _unit(np.cross(long, palm_normal))
    if across @ (joints[model.bone_joint[1]] - joints[0]) < 0:
        across = -across  # toward the thumb
    size = float(np.linalg.norm(joints[model.bone_joint[model.bone_names.index("pro3")]] - joints[0])) / 65.0
    carpal = hand.vertices[model.vertex_bone == 0]
    wrist = joints[0] + long * float(((carpal - joints[0]) @ long).min())
    flex, dev = np.radians(rng.uniform(-30.0, 30.0)), np.radians(rng.uniform(-15.0, 15.0))
    axis = -long
    axis = _unit(axis * np.cos(flex) + palm_normal * np.sin(flex))
    axis = _unit(axis * np.cos(dev) + across * np.sin(dev))
    tubes = []
    for side, gap, r_dist, r_shaft in ((1.0, 2.0, 11.0, 7.0), (-1.0, 4.0, 7.5, 5.5)):
        start = wrist + axis * (gap * size + r_dist * 0.6 * size) + across * side * 9.0 * size
        steps = np.array([0.0, 12.0, 30.0, 150.0]) * size
        points = start + steps[:, None] * axis
        radii = np.array([r_dist, 0.5 * (r_dist + r_shaft), r_shaft, r_shaft * 0.9]) * size * rng.uniform(0.9, 1.1)
        tubes.append(Tube(points, radii))
    return tubes[0], tubes[1]


def rays(model: PianoModel) -> list[list[int]]:
    """Bone ids of each finger ray, thumb first, proximal to distal."""
    return [[b for b in range(1, N_BONES) if model.finger_of_bone(b) == f] for f in range(1, 6)]


def tendons(rng: np.random.Generator, model: PianoModel, sk: Skeleton) -> tuple[list[Tube], list[Tube]]:
    """(flexor, extensor) tendons along every ray: palmar and dorsal of the bones, from 20 mm proximal to the
    metacarpal base to just past the distal phalanx's base."""
    flexors, extensors = [], []
    for bones in rays(model):
        for sign, out in ((1.0, flexors), (-1.0, extensors)):
            r_t = rng.uniform(1.1, 1.9) if sign > 0 else rng.uniform(0.7, 1.2)
            gap = rng.uniform(0.3, 1.0)
            first, last = bones[0], bones[-1]
            along = [sk.base[first] - 20.0 * _unit(sk.tip[first] - sk.base[first])]
            along += [sk.base[b] for b in bones] + [sk.base[last] + 3.0 * _unit(sk.tip[last] - sk.base[last])]
            owner = [first, *bones, last]
            points = np.array(
                [p + sign * sk.palmar[b] * (sk.radius[b] + r_t + gap) for p, b in zip(along, owner, strict=True)]
            )
            out.append(Tube(points, np.full(len(points), r_t)))
    return flexors, extensors


def _wavy(rng: np.random.Generator, a: np.ndarray, b: np.ndarray, n: int, amp: float) -> np.ndarray:
    """``n`` points from ``a`` to ``b`` with a smooth random sideways meander of about ``amp`` mm."""
    t = np.linspace(0.0, 1.0, n)[:, None]
    side = _unit(np.cross(b - a, rng.normal(size=3)))
    bend = np.sin(np.pi * t * rng.uniform(1.0, 2.5) + rng.uniform(0, np.pi)) * np.sin(np.pi * t)
    return a + t * (b - a) + amp * bend * side


def vessels(rng: np.random.Generator, model: PianoModel, sk: Skeleton, thickness: np.ndarray) -> list[Tube]:
    """Dorsal veins, digital arteries (both sides of each finger) and the superficial palmar arch.

    ``thickness`` ``[22, 2]`` (palmar, dorsal) soft tissue depth (mm) per bone, to keep vessels under the skin.
    """
    out = []
    finger_rays = rays(model)[1:]
    for k in range(len(finger_rays) - 1):
        if rng.uniform() < 0.75:
            m0, m1 = finger_rays[k][0], finger_rays[k + 1][0]
            depth = 0.5 * (sk.radius[m0] + sk.radius[m1]) + 0.55 * thickness[m0, 1]
            start = 0.5 * (sk.tip[m0] + sk.tip[m1]) - depth * sk.palmar[m0]
            end = sk.base[0] - (sk.radius[0] + 0.55 * thickness[0, 1]) * sk.palmar[0] + rng.normal(scale=6.0, size=3)
            out.append(Tube(_wavy(rng, start, end, 8, 3.0), np.full(8, rng.uniform(0.8, 1.8))))
    for bones in finger_rays:
        for side in (-1.0, 1.0):
            pts = [
                sk.base[b]
                + (sk.radius[b] + 0.45 * thickness[b, 0]) * _unit(0.5 * sk.palmar[b] + 0.85 * side * sk.lateral[b])
                for b in bones[1:]
            ]
            pts.append(sk.tip[bones[-1]] - 3.0 * _unit(sk.tip[bones[-1]] - sk.base[bones[-1]]))
            out.append(Tube(np.array(pts), np.full(len(pts), rng.uniform(0.5, 0.8))))
    mids = [
        0.5 * (sk.base[r[0]] + sk.tip[r[0]]) + (sk.radius[r[0]] + 0.5 * thickness[r[0], 0]) * sk.palmar[r[0]]
        for r in finger_rays
    ]
    out.append(Tube(np.array(mids), np.full(len(mids), rng.uniform(0.7, 1.3))))
    return out
