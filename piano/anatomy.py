"""Anatomical joint coordinates for PIANO poses: per-bone frames, joint limits, pose sampling.

Pose row ``b`` (b = 1..19) is an axis-angle rotation of bone ``b`` about its base joint, expressed in the
rest-pose (model) axes. Each bone gets a rest-pose anatomical frame with columns

* ``flexion`` axis: a positive rotation about it bends the bone toward the palm,
* ``abduction`` axis (the dorsal direction, minus the palmar one): a positive rotation about it swings the
  bone sideways toward the thumb (radial) side of a right hand,
* ``longitudinal`` axis: from the bone's base joint to its distal joint (positive = twist/pronation).

The *anatomical angles* of a bone are the components of its axis-angle vector in that frame (radians):
a linear, exactly invertible change of coordinates in which joint limits are boxes. For fingers the palmar
direction is the palm normal of the rest pose (the side the fingers curl to); for the thumb it points from
the thumb's carpometacarpal joint toward the palm centre, the same for its three bones (the thumb is rotated
about 90 degrees about its axis against the fingers).

The limits below are generous ranges of active motion (degrees), widened where the official demo poses
go further in these coordinates; they bound pose sampling and the fitting prior, not measurements.
"""

from __future__ import annotations

import numpy as np

from piano.model import N_BONES, PianoModel

# (flexion, abduction, twist) ranges in degrees per bone kind.
_FINGER_LIMITS = {
    "met": ((-15.0, 25.0), (-15.0, 25.0), (-20.0, 30.0)),
    "pro": ((-35.0, 95.0), (-30.0, 30.0), (-25.0, 35.0)),
    "int": ((-35.0, 115.0), (-60.0, 45.0), (-20.0, 15.0)),
    "dis": ((-45.0, 80.0), (-30.0, 45.0), (-30.0, 25.0)),
}
_THUMB_LIMITS = {
    "met1": ((-20.0, 40.0), (-35.0, 35.0), (-20.0, 25.0)),
    "pro1": ((-60.0, 60.0), (-45.0, 65.0), (-25.0, 20.0)),
    "dis1": ((-45.0, 95.0), (-45.0, 25.0), (-30.0, 40.0)),
}


def joint_limits_deg(model: PianoModel) -> np.ndarray:
    """``[20, 3, 2]`` (low, high) anatomical angle limits in degrees; row 0 (global rotation) unbounded."""
    limits = np.zeros((N_BONES, 3, 2))
    limits[0] = [(-180.0, 180.0)] * 3
    for b, name in enumerate(model.bone_names[1:], start=1):
        table = _THUMB_LIMITS.get(name) or _FINGER_LIMITS[name[:3]]
        limits[b] = np.array(table)
    return limits


def bone_frames(model: PianoModel, rest_joints: np.ndarray | None = None) -> np.ndarray:
    """``[20, 3, 3]`` rest-pose anatomical frames (right-handed), columns (flexion, abduction, longitudinal).

    Row 0 (the carpal bone, whose pose row is the global rotation) is the identity.

    ``rest_joints`` ``[25, 3]`` defaults to the mean shape's joints; pass a shaped hand's rest joints to
    follow its geometry.
    """
    joints = model.joint_regressor @ model.template if rest_joints is None else np.asarray(rest_joints, float)
    ray_bases = [model.bone_joint[model.bone_names.index(f"pro{k}")] for k in range(2, 6)]
    palm_centre = joints[[0, *ray_bases]].mean(axis=0)
    # Palm normal toward the palm: the side the resting fingers curl to (fingertips past the MCP line).
    across = joints[ray_bases[0]] - joints[ray_bases[-1]]
    along = palm_centre - joints[0]
    normal = np.cross(across, along)
    tips = joints[[model.bone_joint[model.bone_names.index(f"dis{k}")] + 1 for k in range(2, 6)]]
    if np.dot(normal, tips.mean(axis=0) - palm_centre) < 0:
        normal = -normal

    thumb_base = model.bone_joint[model.bone_names.index("met1")]
    frames = np.tile(np.eye(3), (N_BONES, 1, 1))
    for b in range(1, N_BONES):
        base = model.bone_joint[b]
        longitudinal = _unit(joints[base + 1] - joints[base])
        palmar = palm_centre - joints[thumb_base] if model.finger_of_bone(b) == 1 else normal
        palmar = _unit(palmar - longitudinal * np.dot(palmar, longitudinal))
        flexion = np.cross(longitudinal, palmar)  # rotating the bone about it moves it toward `palmar`
        frames[b] = np.stack([flexion, -palmar, longitudinal], axis=1)
    return frames


def angles_to_theta(frames: np.ndarray, angles: np.ndarray, global_rotation: np.ndarray | None = None) -> np.ndarray:
    """Anatomical angles ``[..., 19, 3]`` (radians) -> theta ``[..., 20, 3]`` (row 0 = ``global_rotation``)."""
    angles = np.asarray(angles, dtype=np.float64)
    bones = np.einsum("bij,...bj->...bi", frames[1:], angles)
    glob = (
        np.zeros((*angles.shape[:-2], 1, 3)) if global_rotation is None else np.asarray(global_rotation)[..., None, :]
    )
    return np.concatenate([np.broadcast_to(glob, (*angles.shape[:-2], 1, 3)), bones], axis=-2)


def theta_to_angles(frames: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Theta ``[..., 20, 3]`` -> anatomical angles ``[..., 19, 3]`` (radians) of bones 1..19."""
    theta = np.asarray(theta, dtype=np.float64)
    return np.einsum("bji,...bj->...bi", frames[1:], theta[..., 1:, :])


def limit_excess(angles: np.ndarray, limits_deg: np.ndarray) -> np.ndarray:
    """How far (radians, >= 0) each anatomical angle ``[..., 19, 3]`` lies outside its limits."""
    lo, hi = np.radians(limits_deg[1:, :, 0]), np.radians(limits_deg[1:, :, 1])
    return np.maximum(angles - hi, 0.0) + np.maximum(lo - angles, 0.0)


# Shapes of the project's synthetic hands (the MRI and RGB training sets): beta_k uniform in +-SHAPE_LIMIT[k].
# The learned estimators have seen no others; the RGB fit's beta prior has their spread.
SHAPE_LIMIT = (500.0, 300.0, 200.0, 200.0, 200.0, 200.0, 200.0, 200.0, 200.0, 200.0)

# The pose distribution of :func:`sample_angles` (and the prior :class:`PosePrior` built on it): a hand-wide
# curl c ~ Beta(*CURL_BETA) (0 = open hand, 1 = fist) moves every flexion to c * FIST_FLEXION of its upper
# limit; each angle then scatters by N(0, (JITTER * half its range)^2) and is clipped to its range.
CURL_BETA = (1.2, 1.8)
FIST_FLEXION = 0.85
JITTER = 0.25


def _pose_distribution(limits_deg: np.ndarray, spread: float) -> tuple[np.ndarray, ...]:
    """(low, high, flexion at a full fist, half range) ``[19, 3]`` each (radians), ranges scaled by ``spread``."""
    lo, hi = np.radians(limits_deg[1:, :, 0]), np.radians(limits_deg[1:, :, 1])
    centre, half = (lo + hi) / 2, (hi - lo) / 2 * spread
    fist = np.zeros_like(lo)
    fist[:, 0] = np.maximum(centre[:, 0] + half[:, 0], 0.0) * FIST_FLEXION
    return centre - half, centre + half, fist, half


def sample_angles(rng: np.random.Generator, n: int, limits_deg: np.ndarray, *, spread: float = 1.0) -> np.ndarray:
    """``[n, 19, 3]`` anatomical angles (radians): per hand one shared curl plus independent jitter.

    Real hands flex their fingers together (grasps, fists) more often than independently: each sample draws
    a hand-wide curl level and per-joint noise, then clips to the limits scaled by ``spread`` about their
    centre (``spread > 1`` goes beyond the anatomical ranges, for out-of-distribution test sets).
    """
    lo, hi, fist, half = _pose_distribution(limits_deg, spread)
    curl = rng.beta(*CURL_BETA, size=(n, 1, 1))
    angles = curl * fist[None] + rng.normal(scale=JITTER, size=(n, *lo.shape)) * half[None]
    return np.clip(angles, lo[None], hi[None])


class PosePrior:
    """The poses of :func:`sample_angles` as a prior for least squares: a whitened residual per angle.

    ``|residual(angles)|^2 / 2`` is the negative log-density of the angles given the hand's curl, up to a
    constant, with the curl profiled out (for each pose the curl in [0, 1] that best explains its flexions,
    flat over that interval). The clipping to the joint limits is left to the limit penalty of the fit.
    This is the pose distribution the learned estimators are trained on, so a fit with this prior is the
    maximum a posteriori hand under the same assumptions about hands.
    """

    def __init__(self, limits_deg: np.ndarray) -> None:
        _, _, self.fist, half = _pose_distribution(limits_deg, 1.0)
        self.scatter = JITTER * half
        # least-squares curl of the flexions: sum(a f / s^2) / sum(f^2 / s^2)
        f, sd = self.fist[:, 0], self.scatter[:, 0]
        self._curl_weights = (f / sd**2) / np.sum(f**2 / sd**2)

    def curl(self, angles: np.ndarray) -> np.ndarray:
        """The best-fitting curl ``[...]`` in [0, 1] of anatomical angles ``[..., 19, 3]``."""
        return np.clip(np.asarray(angles, dtype=np.float64)[..., 0] @ self._curl_weights, 0.0, 1.0)

    def residual(self, angles: np.ndarray) -> np.ndarray:
        """Whitened deviation ``[..., 57]`` of anatomical angles ``[..., 19, 3]`` (radians) from the prior."""
        angles = np.asarray(angles, dtype=np.float64)
        mean = self.curl(angles)[..., None, None] * self.fist
        return ((angles - mean) / self.scatter).reshape(*angles.shape[:-2], -1)

    def nll(self, angles: np.ndarray) -> np.ndarray:
        """The negative log-density ``[...]`` of anatomical angles ``[..., 19, 3]`` (radians) under the prior, up to
        a constant: how unlikely the pose is among hands."""
        return 0.5 * np.sum(self.residual(angles) ** 2, axis=-1)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)
