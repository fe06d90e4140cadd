"""Synthetic hand keypoints from random PIANO hands, with detector-like noise (numpy only).

Used to train the keypoint -> PIANO regressor and by the RGB quality benchmark. One sample:

* shape: beta uniform in +-:data:`piano.anatomy.SHAPE_LIMIT` (the project's training ranges);
* pose: :func:`piano.anatomy.sample_angles` inside the joint limits; global rotation uniform, or (for
  camera scenes) a hand facing the camera within ``max_tilt_deg``;
* keypoints: PIANO joints through the calibrated keypoint map (:mod:`piano.rgb.keypoint_map`);
* camera scene (optional): the hand 250-650 mm in front of a pinhole camera of a 1000x750 photo, its centre
  anywhere in the middle 70% of the frame; 2D keypoints projected;
* detector noise, modelled on MediaPipe's (:class:`piano.rgb.fit.DetectorNoise`, which the fit is
  whitened by): 2D keypoints ``N(0, sigma_2d * hand box size)``; metric keypoints (camera-aligned axes)
  ``N(0, sigma_xy)`` in x/y and ``N(0, sigma_z)`` in depth per keypoint, and a per-hand scale error
  ``N(1, sigma_scale)`` (the detector guesses the hand's size from appearance). Defaults: 1.2% of the box in
  2D (the detector's keypoints move by 1-1.5% of the box between a photo and its mirror image); 4 mm per
  axis in 3D (fits to the sample photos leave 2.2-4.2 mm RMS per axis on the metric keypoints, no more in
  depth than across); 4% scale.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from piano.anatomy import SHAPE_LIMIT, angles_to_theta, bone_frames, joint_limits_deg, sample_angles
from piano.lbs import NumpyPiano
from piano.model import PianoModel
from piano.rgb.camera import Camera, camera_for_image
from piano.rgb.fit import DetectorNoise
from piano.rgb.keypoint_map import KeypointMap
from piano.rotations import axis_angle_to_matrix, matrix_to_axis_angle


@dataclass
class SyntheticHands:
    """A batch of random right hands (all arrays have a leading batch axis)."""

    beta: np.ndarray  # [N, 10]
    angles: np.ndarray  # [N, 19, 3]
    theta: np.ndarray  # [N, 20, 3] (row 0: global rotation in camera axes)
    joints: np.ndarray  # [N, 25, 3] mm, root-relative (camera axes) or in camera (with a scene)
    keypoints: np.ndarray  # [N, 21, 3] noise-free, same frame as joints
    world_noisy: np.ndarray  # [N, 21, 3] noisy metric keypoints, centred on their mean (camera axes)
    keypoints_px: np.ndarray | None = None  # [N, 21, 2] noisy 2D keypoints
    trans: np.ndarray | None = None  # [N, 3] root positions in the camera
    camera: Camera | None = None


def random_rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    """``[n, 3, 3]`` uniformly distributed rotations (normalised Gaussian quaternions)."""
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=1,
    )


def facing_rotations(rng: np.random.Generator, n: int, model: PianoModel, max_tilt_deg: float = 60.0) -> np.ndarray:
    """Rotations showing the palm or the back to the camera (tilted up to ``max_tilt_deg``), any in-plane angle."""
    frames = bone_frames(model)
    rest = model.joint_regressor @ model.template
    palm_normal = frames[5][:, 1]  # the index metacarpal's palmar axis = the palm normal of the rest pose
    along = rest[model.bone_joint[model.bone_names.index("pro3")]] - rest[0]
    along = along - (along @ palm_normal) * palm_normal  # in the palm plane, so that base is a rotation
    along = along / np.linalg.norm(along)
    across = np.cross(along, palm_normal)
    base = np.stack([across, along, palm_normal], axis=0)  # maps model axes -> (x, y, z = palm normal)
    flip = np.where(rng.random(n) < 0.5, -1.0, 1.0)  # palm towards / away: diag(1, flip, flip)
    flips = np.zeros((n, 3, 3))
    flips[:, 0, 0], flips[:, 1, 1], flips[:, 2, 2] = 1.0, flip, flip
    spin = axis_angle_to_matrix(np.stack([np.zeros(n), np.zeros(n), rng.uniform(-np.pi, np.pi, n)], -1))
    axis = rng.normal(size=(n, 3))
    axis[:, 2] = 0.0
    axis /= np.linalg.norm(axis, axis=1, keepdims=True) + 1e-12
    tilt = axis_angle_to_matrix(axis * np.radians(rng.uniform(0.0, max_tilt_deg, n))[:, None])
    return tilt @ spin @ flips @ base


class HandSampler:
    """Draws :class:`SyntheticHands` for one model and keypoint map."""

    def __init__(self, model: PianoModel, kmap: KeypointMap, noise: DetectorNoise | None = None) -> None:
        self.model = model
        self.kmap = kmap
        self.noise = noise or DetectorNoise()
        self.layer = NumpyPiano(model, 10)
        self.frames = bone_frames(model)
        self.limits = joint_limits_deg(model)

    def sample(
        self,
        rng: np.random.Generator,
        n: int,
        *,
        scene: bool = False,
        spread: float = 1.0,
        max_tilt_deg: float = 60.0,
        noise: DetectorNoise | None = None,
    ) -> SyntheticHands:
        """``n`` hands; ``scene`` places them in front of a camera (palm or back towards it, tilted up to
        ``max_tilt_deg``) and adds noisy 2D keypoints. ``noise`` overrides the sampler's noise model."""
        beta = rng.uniform(-1.0, 1.0, size=(n, 10)) * np.array(SHAPE_LIMIT)
        angles = sample_angles(rng, n, self.limits, spread=spread)
        rot = facing_rotations(rng, n, self.model, max_tilt_deg) if scene else random_rotations(rng, n)
        theta = angles_to_theta(self.frames, angles, matrix_to_axis_angle(rot))
        joints = self.layer(theta, beta, np.zeros((n, 3)), with_vertices=False).joints
        keypoints = self.kmap(joints)
        nz = noise or self.noise
        scale = rng.normal(1.0, nz.sigma_scale, size=(n, 1, 1))
        centred = keypoints - keypoints.mean(axis=1, keepdims=True)
        jitter = rng.normal(size=keypoints.shape) * np.array([nz.sigma_xy, nz.sigma_xy, nz.sigma_z])
        world = centred * scale + jitter
        world -= world.mean(axis=1, keepdims=True)
        hands = SyntheticHands(
            beta=beta, angles=angles, theta=theta, joints=joints, keypoints=keypoints, world_noisy=world
        )
        if scene:
            self._place(rng, hands, nz)
        return hands

    def _place(self, rng: np.random.Generator, hands: SyntheticHands, noise: DetectorNoise) -> None:
        camera = camera_for_image(1000, 750)
        n = len(hands.beta)
        depth = rng.uniform(250.0, 650.0, size=n)
        u = rng.uniform(0.15, 0.85, size=n) * camera.width
        v = rng.uniform(0.15, 0.85, size=n) * camera.height
        centre = np.stack([(u - camera.cx) / camera.fx * depth, (v - camera.cy) / camera.fy * depth, depth], axis=1)
        offset = centre - hands.keypoints.mean(axis=1)
        hands.joints = hands.joints + offset[:, None]
        hands.keypoints = hands.keypoints + offset[:, None]
        hands.trans = hands.joints[:, 0].copy()
        px = camera.project(hands.keypoints)
        box = (px.max(axis=1) - px.min(axis=1)).max(axis=1)
        hands.keypoints_px = px + rng.normal(size=px.shape) * (noise.sigma_2d * box)[:, None, None]
        hands.camera = camera
