"""Hands of the evaluation-only generator: side, shape, a posture-driven pose, orientation and place.

The pose rule is a grasp synergy, written for this generator alone: a posture (flat, relaxed, grip, fist,
pointing, or a blend of two official demo poses) sets a hand-wide curl; each finger's curl scatters about
it with a cascade toward the little finger; MCP, PIP and DIP flexions follow from the curl (the DIP at about
two thirds of the PIP, the tendon coupling of real fingers); the spread of the fingers shrinks as they curl;
the thumb has its own opposition and curl. Every anatomical angle ends clipped to
:func:`piano.anatomy.joint_limits_deg`. The hand is oriented either as it lies in a hand or wrist coil
(fingers along the magnet's bore, palm facing anywhere about it, a tilt) or uniformly at random; left hands
are the x-mirror of the right-hand model.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from piano import anatomy
from piano.lbs import NumpyPiano
from piano.model import N_BONES, PianoModel
from piano.rotations import axis_angle_to_matrix, matrix_to_axis_angle, quaternion_to_matrix

POSTURES = ("flat", "relaxed", "grip", "fist", "point", "demo")
_POSTURE_P = (0.12, 0.26, 0.2, 0.1, 0.1, 0.22)
_CURL = {"flat": (0.0, 0.08), "relaxed": (0.08, 0.45), "grip": (0.4, 0.75), "fist": (0.75, 1.0), "point": (0.55, 1.0)}
# Finger spread per unit of "spread" (deg of abduction of the proximal phalanx, index .. little).
_SPREAD_DEG = np.array([18.0, 2.0, -10.0, -20.0])
_COIL_PROB = 0.65
_PLACE_MM = 40.0


@dataclass(frozen=True, eq=False)
class Hand:
    """One posed hand in world mm.

    Attributes:
        side: ``"right"`` or ``"left"``.  posture: one of :data:`POSTURES`.
        theta: ``[20, 3]`` axis-angle of the right-hand layer (row 0 the global rotation).
        beta: ``[10]`` shape.
        world_from_layer: ``4x4``; for left hands its rotation part is the x-mirror ``diag(-1, 1, 1)``.
        vertices: ``[3345, 3]``.  joints: ``[25, 3]``.
        bone_axes: ``[20, 3, 3]`` world directions of each bone's anatomical frame (columns flexion axis,
            palmar direction, longitudinal), mirrored with the hand.
    """

    side: str
    posture: str
    theta: np.ndarray
    beta: np.ndarray
    world_from_layer: np.ndarray
    vertices: np.ndarray
    joints: np.ndarray
    bone_axes: np.ndarray


def _lerp(a: float, b: float, t: float) -> float:
    return a + (b - a) * t


def finger_angles(rng: np.random.Generator, model: PianoModel, frames: np.ndarray, demo: np.ndarray) -> tuple:
    """``(posture, [19, 3] anatomical angles in radians)`` drawn from the grasp-synergy rule."""
    limits = np.radians(anatomy.joint_limits_deg(model)[1:])
    posture = POSTURES[int(rng.choice(len(POSTURES), p=_POSTURE_P))]
    if posture == "demo":
        i, j = rng.choice(len(demo), size=2, replace=False)
        w = rng.uniform()
        mix = (1 - w) * anatomy.theta_to_angles(frames, demo[i]) + w * anatomy.theta_to_angles(frames, demo[j])
        angles = mix + rng.normal(scale=np.radians(4.0), size=mix.shape)
        return posture, np.clip(angles, limits[..., 0], limits[..., 1])

    deg = np.zeros((N_BONES - 1, 3))  # degrees, rows = bones 1..19
    names = model.bone_names
    c0 = rng.uniform(*_CURL[posture])
    cascade = rng.uniform(0.0, 0.15)
    spread = rng.uniform(-0.2, 1.0) * (1.0 - 0.8 * c0)
    hi = np.degrees(limits[..., 1])
    for k, f in enumerate(range(2, 6)):
        c = float(np.clip(c0 + rng.normal(scale=0.08) + cascade * k / 3, 0.0, 1.0))
        if posture == "point" and f == 2:
            c = rng.uniform(0.0, 0.15)
        met, pro, mid, dis = (names.index(f"{p}{f}") - 1 for p in ("met", "pro", "int", "dis"))
        deg[pro, 0] = _lerp(rng.uniform(-10.0, 5.0), 0.85 * hi[pro, 0], c)
        deg[mid, 0] = _lerp(rng.uniform(-5.0, 5.0), 0.9 * hi[mid, 0], c**0.8)
        deg[dis, 0] = 0.65 * deg[mid, 0] * hi[dis, 0] / hi[mid, 0] + rng.normal(scale=4.0)
        deg[met, 0] = rng.uniform(0.0, 5.0 * k) * c + rng.normal(scale=2.0)  # palm cups toward the little side
        deg[pro, 1] = _SPREAD_DEG[k] * spread + rng.normal(scale=3.0)
    opposition = rng.uniform()
    thumb_curl = float(np.clip(c0 + rng.normal(scale=0.2), 0.0, 1.0))
    met1, pro1, dis1 = (names.index(n) - 1 for n in ("met1", "pro1", "dis1"))
    deg[met1, :2] = _lerp(-10.0, 35.0, opposition), _lerp(20.0, -20.0, opposition) + rng.normal(scale=5.0)
    deg[pro1, :2] = _lerp(-10.0, 45.0, thumb_curl), rng.normal(scale=8.0)
    deg[dis1, 0] = _lerp(-10.0, 70.0, thumb_curl)
    deg[:, 2] += rng.normal(scale=4.0, size=N_BONES - 1)
    deg[:, 1] += rng.normal(scale=2.0, size=N_BONES - 1)
    return posture, np.clip(np.radians(deg), limits[..., 0], limits[..., 1])


def _basis(u: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Right-handed orthonormal ``[3, 3]`` with columns (u, n orthogonalised, u x n)."""
    u = u / np.linalg.norm(u)
    n = n - u * (n @ u)
    n /= np.linalg.norm(n)
    return np.stack([u, n, np.cross(u, n)], axis=1)


def orientation(rng: np.random.Generator, rest_basis: np.ndarray) -> np.ndarray:
    """``[3, 3]`` rotation of the layer: the hand as it lies in a coil, or uniformly random."""
    if rng.uniform() >= _COIL_PROB:
        q = rng.normal(size=4)  # a normal 4-vector's direction is a uniform random rotation
        return quaternion_to_matrix(q / np.linalg.norm(q))
    fingers = np.array([0.0, 0.0, 1.0 if rng.uniform() < 0.6 else -1.0])  # overhead (superman) or by the side
    roll = rng.uniform(0, 2 * np.pi)
    palm = np.array([np.cos(roll), np.sin(roll), 0.0])
    coil = _basis(fingers, palm) @ rest_basis.T
    axis = rng.normal(size=3)
    tilt = axis_angle_to_matrix(axis / np.linalg.norm(axis) * np.radians(rng.normal(scale=12.0)))
    return tilt @ coil


def draw_hand(rng: np.random.Generator, model: PianoModel, layer: NumpyPiano, demo: np.ndarray) -> Hand:
    """A random hand (side, shape, pose, orientation, position within +-40 mm of the isocentre)."""
    frames = anatomy.bone_frames(model)
    side = "left" if rng.uniform() < 0.5 else "right"
    limit = np.asarray(anatomy.SHAPE_LIMIT)
    beta = np.clip(rng.normal(scale=0.45 * limit), -limit, limit)
    posture, angles = finger_angles(rng, model, frames, demo)
    rest = model.joint_regressor @ model.template
    rest_basis = _basis(rest[model.bone_joint[model.bone_names.index("pro3")]] - rest[0], -frames[8][:, 1])
    theta = anatomy.angles_to_theta(frames, angles, matrix_to_axis_angle(orientation(rng, rest_basis)))
    out = layer(theta[None], beta[None])
    mirror = np.diag([-1.0 if side == "left" else 1.0, 1.0, 1.0])
    shift = rng.uniform(-_PLACE_MM, _PLACE_MM, size=3) - out.vertices[0].mean(axis=0) @ mirror
    world_from_layer = np.eye(4)
    world_from_layer[:3, :3], world_from_layer[:3, 3] = mirror, shift
    # Each bone's world rotation composes its parents' (rest-pose axes, as the layer does).
    local = axis_angle_to_matrix(theta)
    glob = np.empty_like(local)
    parent_bone = [-1] + [int(model.joint_bone[model.parents[model.bone_joint[b]]]) for b in range(1, N_BONES)]
    for b in range(N_BONES):
        glob[b] = local[b] if parent_bone[b] < 0 else glob[parent_bone[b]] @ local[b]
    rest_axes = frames.copy()
    rest_axes[:, :, 1] *= -1.0  # frame column 1 is dorsal; keep the palmar direction
    rest_axes[0] = rest_axes[8]  # the carpal bone faces as the middle metacarpal
    return Hand(
        side=side,
        posture=posture,
        theta=theta,
        beta=beta,
        world_from_layer=world_from_layer,
        vertices=out.vertices[0] @ mirror + shift,
        joints=out.joints[0] @ mirror + shift,
        bone_axes=mirror @ glob @ rest_axes,
    )
