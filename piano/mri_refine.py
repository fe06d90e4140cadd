"""Refinement of an MRI estimate: fit PIANO to the SegNet's bone segmentation (numpy, no torch).

The SegNet (``models/mri/segnet.onnx``, :mod:`model_export.mri.segnet`) gives, on the encoder crop, the
probability of background and of each of the 20 bones per voxel. For each bone the segmentation has a
mass (ml), a centroid and a covariance (the first and second moments of its probability). The posed PIANO
bone has the same three as a solid, exactly, from its closed surface (divergence theorem over the faces:
:func:`solid_moments`). The fit moves beta, theta and the root so the two agree for every bone the
segmentation sees, under the same anatomical priors as every other fit (:class:`piano.fitting.Fitter`).

Why moments rather than surface distances: they need no correspondences (each bone is matched to its own
class), they average over hundreds of voxels (sub-voxel precision from a 3 mm grid), and they are smooth in
the parameters, which the Levenberg-Marquardt solver needs.

The start matters more than the solver: the palm bones (carpal, metacarpals) move almost rigidly, so a
Kabsch fit of their centroids places the hand before any finger is fitted (:func:`rigid_start`).

Frames: everything here is in the crop frame of :mod:`piano.mri` (mm, origin at the grid centre).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from piano.fitting import FitResult, Fitter, ParamResidual
from piano.model import N_BONES, PianoModel
from piano.rotations import axis_angle_to_matrix, kabsch, matrix_to_axis_angle

# A bone enters the fit with weight min(1, seen / expected mass): a bone cut by the FOV or missed by the
# SegNet pulls less; under this share it is left out (its moments would be noise).
_MIN_MASS_SHARE = 0.15
# The segmentation's second moments include the blur of its voxels and soft boundaries: an isotropic variance,
# in voxels^2 (a box one voxel wide has 1/12), added to the solid's before comparing.
BLUR_VAR_VOXELS = 1.0 / 12.0
PROBABILITY_FLOOR = 0.05
# The carpal bone and the five metacarpals, by official bone id (PianoModel.bone_names: 4 is met2, 5 pro2).
PALM_BONES = np.array([0, 1, 4, 8, 12, 16])


@dataclass(frozen=True)
class BoneMoments:
    """Per-bone moments ``[20]``: ``mass`` (ml), ``centroid [20,3]`` (mm), ``cov [20,3,3]`` (mm^2), and the
    isotropic variance (mm^2) by which a segmentation's voxels blur its covariances (0 for a solid)."""

    mass: np.ndarray
    centroid: np.ndarray
    cov: np.ndarray
    blur_var_mm2: float = 0.0

    def mirrored(self) -> BoneMoments:
        """The same segmentation seen in the crop mirrored in x (a left hand as a right one)."""
        f = np.diag([-1.0, 1.0, 1.0])
        return BoneMoments(self.mass, self.centroid @ f, f @ self.cov @ f, self.blur_var_mm2)


def segmentation_moments(prob: np.ndarray, spacing_mm: float, floor: float = PROBABILITY_FLOOR) -> BoneMoments:
    """Moments of the bone classes ``prob[1:]`` of ``prob [21, G, G, G]`` on a cubic crop grid centred at 0.

    Probabilities under ``floor`` count as zero: a softmax never quite reaches 0, and a 1e-4 floor over a
    whole crop would hold as much mass as a phalanx, all of it at the crop centre.
    """
    g = prob.shape[1]
    ax = (np.arange(g) - (g - 1) / 2.0) * spacing_mm
    voxel_ml = spacing_mm**3 / 1000.0
    p = np.asarray(prob[1:], dtype=np.float64).reshape(N_BONES, -1)
    p = np.where(p >= floor, p, 0.0)
    # Separable sums: the moments along each axis from the marginals, cross terms from 2D marginals.
    p3 = p.reshape(N_BONES, g, g, g)
    mass = p.sum(axis=1)
    safe = np.maximum(mass, 1e-9)
    mx, my, mz = p3.sum(axis=(2, 3)), p3.sum(axis=(1, 3)), p3.sum(axis=(1, 2))
    centroid = np.stack([mx @ ax, my @ ax, mz @ ax], axis=1) / safe[:, None]
    sq = ax**2
    exx, eyy, ezz = mx @ sq, my @ sq, mz @ sq
    exy = np.einsum("bij,i,j->b", p3.sum(axis=3), ax, ax)
    exz = np.einsum("bik,i,k->b", p3.sum(axis=2), ax, ax)
    eyz = np.einsum("bjk,j,k->b", p3.sum(axis=1), ax, ax)
    second = (
        np.stack([np.stack([exx, exy, exz], -1), np.stack([exy, eyy, eyz], -1), np.stack([exz, eyz, ezz], -1)], axis=1)
        / safe[:, None, None]
    )
    cov = second - centroid[:, :, None] * centroid[:, None, :]
    return BoneMoments(mass * voxel_ml, centroid, cov, BLUR_VAR_VOXELS * spacing_mm**2)


class SolidMoments:
    """Exact solid moments of each posed bone from its faces (tetrahedra against the bone's rest centroid)."""

    def __init__(self, model: PianoModel) -> None:
        self.faces = model.faces
        self.face_bone = model.vertex_bone[model.faces[:, 0]]
        self.onehot = np.eye(N_BONES)[self.face_bone]  # [F, 20]

    def __call__(self, vertices: np.ndarray) -> BoneMoments:
        """``vertices [B, V, 3]`` mm -> moments with a leading batch axis (mass in ml)."""
        v = np.asarray(vertices, dtype=np.float64)
        a, b, c = (v[:, self.faces[:, k]] for k in range(3))  # [B, F, 3]
        vol = np.einsum("bfi,bfi->bf", a, np.cross(b, c)) / 6.0  # signed volume of (0, a, b, c)
        s = a + b + c
        mass = vol @ self.onehot  # [B, 20]
        safe = np.where(np.abs(mass) > 1e-9, mass, 1e-9)
        centroid = np.einsum("bf,bfi,fk->bki", vol, s / 4.0, self.onehot) / safe[..., None]
        outer = np.einsum("bfi,bfj->bfij", a, a) + np.einsum("bfi,bfj->bfij", b, b) + np.einsum("bfi,bfj->bfij", c, c)
        outer += np.einsum("bfi,bfj->bfij", s, s)
        second = np.einsum("bf,bfij,fk->bkij", vol / 20.0, outer, self.onehot) / safe[..., None, None]
        cov = second - centroid[..., :, None] * centroid[..., None, :]
        return BoneMoments(mass / 1000.0, centroid, cov)


def _align(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The smallest rotation turning direction ``u`` onto direction ``v``."""
    u, v = u / max(np.linalg.norm(u), 1e-9), v / max(np.linalg.norm(v), 1e-9)
    axis = np.cross(u, v)
    s, c = np.linalg.norm(axis), float(u @ v)
    if s < 1e-9:
        return np.eye(3)  # parallel (an antiparallel bone is left for the solver)
    return axis_angle_to_matrix(axis / s * np.arctan2(s, c))


class SegmentationFit:
    """Fits PIANO (right hand, crop frame) to :class:`BoneMoments`; reusable per model.

    Skinning is one bone per vertex, so every bone moves rigidly: its posed solid moments are its rest
    moments (about its own joint) carried by the bone's world rotation ``R_b`` and posed joint ``j_b``. The
    rest moments depend on beta alone; they are linearised about the start's beta (one unit of beta moves
    a vertex by ~0.02 mm, so this is exact to well under a micrometre over the prior's range). Each
    residual evaluation is then a joints-only forward pass and a few small products, not a mesh.
    """

    def __init__(self, model: PianoModel, fitter: Fitter | None = None) -> None:
        self.model = model
        self.fitter = fitter or Fitter(model, 10)
        self.solid = SolidMoments(model)
        self.bone_joint = np.asarray(model.bone_joint)
        parent_joint = np.asarray(model.parents)[self.bone_joint]
        self.parent_bone = np.where(parent_joint >= 0, np.asarray(model.joint_bone)[np.maximum(parent_joint, 0)], -1)
        if np.any(self.parent_bone >= np.arange(N_BONES)):
            raise ValueError("bones are not in tree order")
        rest = self.rest_moments(np.zeros((1, self.fitter.n_shape)))[0]
        self.rest_mass = rest.mass[0]
        self.rest_spread = np.sqrt(np.linalg.eigvalsh(rest.cov[0]))  # [20, 3] ascending, mm

    def rest_moments(self, betas: np.ndarray) -> tuple[BoneMoments, np.ndarray]:
        """Rest-pose moments for ``betas [K, n]`` and the rest joints ``[K, 25, 3]``."""
        k = len(betas)
        out = self.fitter.layer(np.zeros((k, N_BONES, 3)), betas, with_vertices=True)
        return self.solid(out.vertices), out.joints

    def world_rotations(self, theta: np.ndarray) -> np.ndarray:
        """``[B, 20, 3, 3]`` world rotation of each bone (its local rotation composed down the tree)."""
        local = axis_angle_to_matrix(theta)
        world = np.empty_like(local)
        for b in range(N_BONES):
            p = self.parent_bone[b]
            world[:, b] = local[:, b] if p < 0 else world[:, p] @ local[:, b]
        return world

    def weights(self, seg: BoneMoments) -> np.ndarray:
        """Per-bone weight in [0, 1] from how much of the bone the segmentation holds."""
        share = seg.mass / np.maximum(self.rest_mass, 1e-6)
        # A class the SegNet spreads over several bones is wider than any one bone: trust it less.
        spread = np.sqrt(np.maximum(np.linalg.eigvalsh(seg.cov - seg.blur_var_mm2 * np.eye(3)), 0.0))
        excess = np.max(spread / (self.rest_spread + 2.0), axis=1)
        compact = np.clip(1.0 / np.maximum(excess, 1e-9), 0.0, 1.0) ** 2
        return np.where(share >= _MIN_MASS_SHARE, np.minimum(share, 1.0) * compact, 0.0)

    def rigid_start(self, seg: BoneMoments, theta: np.ndarray, beta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(theta with a new global rotation, root position) placing the palm bones on the segmentation's."""
        w = self.weights(seg)[PALM_BONES]
        if np.count_nonzero(w) < 3:
            raise ValueError("fewer than three palm bones segmented")
        local = np.asarray(theta, dtype=np.float64).copy()
        local[0] = 0.0
        out = self.fitter.layer(local[None], np.asarray(beta)[None], with_vertices=True)
        src = self.solid(out.vertices).centroid[0][PALM_BONES] - out.joints[0, 0]
        r, t = kabsch(src, seg.centroid[PALM_BONES], w)
        local[0] = matrix_to_axis_angle(r)
        return local, t

    def ik_start(
        self, seg: BoneMoments, beta: np.ndarray, theta: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """(theta, root) from the segmentation: the palm by Kabsch, then each bone down the tree, from its
        rotation in ``theta`` (default: the rest pose), turned by the smallest rotation that points the
        direction from its joint to its centroid at the segmentation's. Bones the segmentation does not
        hold keep their rotation from ``theta``."""
        beta = np.asarray(beta, dtype=np.float64)
        rest, joints = self.rest_moments(beta[None])
        joints = joints[0]
        offset = rest.centroid[0] - joints[self.bone_joint]
        start = np.zeros((N_BONES, 3)) if theta is None else np.asarray(theta, dtype=np.float64)
        theta, trans = self.rigid_start(seg, start, beta)
        local = axis_angle_to_matrix(start)
        w = self.weights(seg)
        world = np.empty((N_BONES, 3, 3))
        posed = np.empty((N_BONES, 3))  # posed joint of each bone
        world[0], posed[0] = axis_angle_to_matrix(theta[0]), trans
        for b in range(1, N_BONES):
            p = self.parent_bone[b]
            posed[b] = world[p] @ (joints[self.bone_joint[b]] - joints[self.bone_joint[p]]) + posed[p]
            world[b] = world[p] @ local[b]
            if w[b] > 0:
                world[b] = _align(world[b] @ offset[b], seg.centroid[b] - posed[b]) @ world[b]
            theta[b] = matrix_to_axis_angle(world[p].T @ world[b])
        return theta, trans

    def residual(self, seg: BoneMoments, beta0: np.ndarray, covariance: bool = True) -> ParamResidual:
        """The data term: per bone, centroid difference (mm) and covariance difference / its scale (mm)."""
        n = self.fitter.n_shape
        step = 50.0
        betas = np.concatenate([beta0[None], beta0[None] + step * np.eye(n)])
        rest, joints = self.rest_moments(betas)
        offset = rest.centroid - joints[:, self.bone_joint]  # [n+1, 20, 3] about each bone's joint
        d_offset = (offset[1:] - offset[0]) / step
        d_cov = (rest.cov[1:] - rest.cov[0]) / step
        w = self.weights(seg)
        scale = np.sqrt(np.maximum(np.linalg.eigvalsh(seg.cov)[:, -1], 1.0))  # ~ bone length / sqrt(12)
        iu = np.triu_indices(3)
        target_cov = seg.cov - seg.blur_var_mm2 * np.eye(3)
        layer = self.fitter.layer

        def residual(theta: np.ndarray, beta: np.ndarray, trans: np.ndarray) -> np.ndarray:
            db = beta - beta0
            rot = self.world_rotations(theta)
            posed_joints = layer(theta, beta, trans).joints[:, self.bone_joint]
            off = offset[0] + np.einsum("bk,kni->bni", db, d_offset)
            centroid = np.einsum("bnij,bnj->bni", rot, off) + posed_joints
            parts = [((centroid - seg.centroid) * w[:, None]).reshape(len(theta), -1)]
            if covariance:
                cov_rest = rest.cov[0] + np.einsum("bk,knij->bnij", db, d_cov)
                cov = rot @ cov_rest @ np.swapaxes(rot, -1, -2)
                parts.append(((cov - target_cov)[:, :, iu[0], iu[1]] * (w / scale)[:, None]).reshape(len(theta), -1))
            return np.concatenate(parts, axis=1)

        return residual

    def fit(
        self, seg: BoneMoments, theta: np.ndarray, beta: np.ndarray, trans: np.ndarray | None = None, max_iter: int = 30
    ) -> FitResult:
        """Fit from ``theta``/``beta`` (e.g. the encoder's); the start of :meth:`ik_start` unless ``trans`` is given.

        Two stages: centroids alone (smooth, wide basin: every bone is pulled to its own class), then
        centroids and covariances (the bone axes and thickness: twist, flexion, shape).
        """
        beta = np.asarray(beta, dtype=np.float64)
        if trans is None:
            theta, trans = self.ik_start(seg, beta, theta)
        first = self.fitter.fit_parameters(
            self.residual(seg, beta, covariance=False), theta=theta, beta=beta, trans=trans, max_iter=max_iter
        )
        return self.fitter.fit_parameters(
            self.residual(seg, first.beta), theta=first.theta, beta=first.beta, trans=first.trans, max_iter=max_iter
        )
