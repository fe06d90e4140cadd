"""The finger pose net's view of a hand: each finger's bones seen from its own metacarpal.

The encoder gets the palm nearly right and the fingers' bending often wrong, and a fit to the bone net's mask
cannot undo a finger started on its neighbour's bones (docs/mri.md). Given the palm, which tube is which
finger is easy: the one that leaves this metacarpal's head. So the finger pose net looks at the bone map
(:class:`piano.mri.bones.BoneMap`, the bone net's probability, never the image's intensities) in a box fixed
to each finger's metacarpal as estimated, and answers where that finger's next three joints are.

Each finger's *frame* (layer frame, mm) is made from the estimated joints: its origin the finger's base joint
(:data:`BASE_JOINTS`: the thumb's carpometacarpal joint, the other fingers' metacarpophalangeal joints), its
first axis along the metacarpal, its third the palm's normal made orthogonal to it, the second their cross
product. The net's input is the bone probability on :data:`CROP_SHAPE` voxels of :data:`CROP_MM` in that
frame (:func:`finger_crops`, ``volume [5, 1, X, Y, Z]``, with the finger's index one-hot in ``finger [5, 5]``);
its output ``joints [5, 3, 3]`` the three joints after the base (:data:`PREDICTED_JOINTS`) in the frame's mm.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from piano.mri.bones import SPACING_MM, BoneMap
from piano.runtime import Infer

# Per finger (thumb .. little): the base joint the frame hangs from, the joint before it (the metacarpal
# runs from that one to the base), and the three joints the net places.
BASE_JOINTS = np.array([1, 6, 11, 16, 21])
METACARPAL = np.array([[1, 2], [5, 6], [10, 11], [15, 16], [20, 21]])  # each metacarpal's two joints
PREDICTED_JOINTS = np.stack([BASE_JOINTS + k for k in (1, 2, 3)], axis=1)  # [5, 3]
N_FINGERS = 5
CROP_MM = 3.5
CROP_SHAPE = (48, 32, 40)
# The box in the finger's frame (mm), from the joints of random training hands: along the metacarpal from
# 50 mm behind the base (a fist's fingertips curl back under their knuckles) to 118 mm ahead (a straight
# thumb's tip from its CMC joint), across the palm -52 to 60 mm, and along the palm's normal from 50 mm
# above to 90 mm below (a finger bent 90 degrees at its knuckle).
CROP_LO_MM = np.array([-50.0, -52.0, -50.0])


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-9)


def finger_frames(joints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each finger's frame from the estimated joints ``[25, 3]`` (layer frame, mm): ``(origins [5, 3],
    rotations [5, 3, 3])``, each rotation's columns the frame's axes, so ``layer = origin + R @ local``."""
    origins = joints[BASE_JOINTS]
    along = _unit(joints[METACARPAL[:, 1]] - joints[METACARPAL[:, 0]])
    normal = _unit(np.cross(joints[6] - joints[0], joints[21] - joints[0]))
    third = _unit(normal[None] - (along @ normal)[:, None] * along)
    second = np.cross(third, along)
    return origins, np.stack([along, second, third], axis=2)


def crop_points(origins: np.ndarray, rotations: np.ndarray) -> np.ndarray:
    """The layer-frame centres ``[5, X, Y, Z, 3]`` of every finger's crop voxels."""
    axes = [CROP_LO_MM[d] + CROP_MM * np.arange(CROP_SHAPE[d]) for d in range(3)]
    local = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)  # [X, Y, Z, 3]
    return origins[:, None, None, None] + np.einsum("fij,xyzj->fxyzi", rotations, local)


def finger_crops(bones: BoneMap, joints: np.ndarray, sign: np.ndarray) -> dict[str, np.ndarray]:
    """The finger pose net's inputs for a hand estimated at ``joints [25, 3]`` (layer frame; ``sign`` turns the
    layer frame into world, :func:`piano.mri.bones.layer_sign`): ``{"volume": [5, 1, X, Y, Z], "finger":
    [5, 5]}``, the bone probability trilinear (0 beyond the map) in each finger's frame."""
    origins, rotations = finger_frames(joints)
    world = crop_points(origins, rotations) * sign
    idx = ((world - bones.origin) / SPACING_MM).reshape(-1, 3).T
    prob = ndimage.map_coordinates(bones.prob, idx, order=1, mode="constant", cval=0.0)
    volume = prob.reshape(N_FINGERS, 1, *CROP_SHAPE).astype(np.float32)
    return {"volume": volume, "finger": np.eye(N_FINGERS, dtype=np.float32)}


def to_local(joints: np.ndarray, estimate: np.ndarray) -> np.ndarray:
    """The true ``joints [25, 3]`` (layer frame) as the net answers them for the hand estimated at
    ``estimate [25, 3]``: ``[5, 3, 3]`` in each finger's frame (mm)."""
    origins, rotations = finger_frames(estimate)
    return np.einsum("fji,fkj->fki", rotations, joints[PREDICTED_JOINTS] - origins[:, None])


def to_layer(local: np.ndarray, estimate: np.ndarray) -> np.ndarray:
    """The net's answer ``local [5, 3, 3]`` for the hand estimated at ``estimate [25, 3]`` as joints
    ``[25, 3]`` (layer frame): ``estimate`` with each finger's :data:`PREDICTED_JOINTS` replaced."""
    origins, rotations = finger_frames(estimate)
    out = estimate.copy()
    out[PREDICTED_JOINTS] = origins[:, None] + np.einsum("fij,fkj->fki", rotations, local)
    return out


def predict_joints(net: Infer, bones: BoneMap, joints: np.ndarray, sign: np.ndarray) -> np.ndarray:
    """The hand estimated at ``joints [25, 3]`` (layer frame) with each finger's joints placed by the finger pose
    ``net`` on ``bones``: joints ``[25, 3]`` in the layer frame (the palm's as estimated)."""
    local = np.asarray(net(finger_crops(bones, joints, sign))["joints"], dtype=np.float64)
    return to_layer(local, joints)
