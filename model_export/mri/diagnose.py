"""Where an MRI fit goes wrong, finger by finger: ``python -m model_export.mri.diagnose SEED [SEED ...]``.

For synthetic scans (seeds as in :mod:`model_export.mri.evaluate`: held-out from 5_000_000, ``--shifted``
from 6_000_000) this runs the whole pipeline (:func:`piano.mri.predict`) and prints, per finger (its
metacarpal included):

* ``err`` / ``max``: mean and largest error of the finger's joints (mm);
* ``fov``: the share of the finger's true vertices inside the scan's field of view;
* ``recall``: the share of the finger's bone voxels (its true bones rasterised on the 2 mm bone map around
  them, inside the FOV) that the bone net marks as bone (probability > 0.5);
* ``true`` / ``fitted``: mean absolute distance (mm) of the finger's true and fitted vertices to the bone
  mask's boundary (:meth:`piano.mri.bones.BoneMap.signed_distance`).

How to read it: a finger outside the FOV has nothing to fit; a low recall means the bone net does not show
it (evidence); a true distance well below the fitted one means the mask does show the right finger and the
fit did not get there (search and optimisation); a fitted distance below the true one means the fit's
objective prefers the wrong pose. On the committed models (2026-12-21): the worst held-out scans (5000003,
5000012, 5000017) are of the search kind: whole fingers 10-50 mm off, in the FOV, recall 0.77-0.95, true
vertices 1.1-1.4 mm from the boundary and the fitted ones 1.6-2.2 mm; 5000014's thumb (19 mm off) is of the
objective kind (1.99 true, 1.90 fitted). Shifted scans add evidence failures: recall 0.45-0.6 on 6000005.

Each finger more than 10 mm off is sorted into one of those kinds (:attr:`FingerReport.kind`), and the
command ends with the counts. On the committed models, 24 held-out scans: 19 of 120 fingers off, 14 search,
4 evidence, 1 objective; 24 shifted (23 with a hand found): 43 of 115 off, 30 evidence, 9 search,
3 objective, 1 FOV.

``--starts`` asks where the bone fit's start must come from. For the encoder's estimate of the *true* side
(``mri.predict`` with ``side`` given and no bone net) it prints how the estimate is off (:func:`start_errors`:
the rotation and offset of its palm, :data:`piano.mri.pipeline.PALM_JOINTS`, and the articulation left once the
palm is aligned), then the bone fit (:class:`piano.mri.bones.BoneFit`, on the bone map the pipeline makes around
that estimate) from four starts (:func:`oracle_starts`): the estimate; the truth; the true palm (global
rotation, translation and shape) with the estimate's finger angles; the truth with the estimate's shape. Each
with its joint error and ``bone_surface_mm``, which tells whether the fit's own quality measure would pick the
better end.
"""

from __future__ import annotations

import argparse
from collections import Counter
from dataclasses import dataclass

import numpy as np

from model_export.metrics import per_joint_error
from piano.io.labels import rasterize_bones
from piano.io.volume import Volume
from piano.model import FINGER_NAMES, N_BONES, PianoModel
from piano.mri.bones import BoneMap
from piano.mri.pipeline import PALM_JOINTS
from piano.rotations import kabsch, matrix_to_axis_angle


def finger_bones(model: PianoModel) -> dict[str, tuple[int, ...]]:
    """The bones (official ids) of each finger, its metacarpal included, by :data:`FINGER_NAMES`."""
    return {
        name: tuple(b for b in range(1, N_BONES) if model.finger_of_bone(b) == finger)
        for finger, name in enumerate(FINGER_NAMES, start=1)
    }


# How :attr:`FingerReport.kind` sorts a finger: off when its joints are more than OFF_MM off on average.
OFF_MM = 10.0
MIN_FOV = 0.8
MIN_RECALL = 0.7
SEARCH_MARGIN_MM = 0.1


@dataclass(frozen=True)
class FingerReport:
    """One finger of one fit (see the module docstring for the fields)."""

    finger: str
    err_mm: float
    max_mm: float
    fov: float
    recall: float
    true_mm: float
    fitted_mm: float

    @property
    def kind(self) -> str:
        """``"ok"`` (mean joint error within :data:`OFF_MM`), else why the finger is off: ``"fov"`` (less than
        :data:`MIN_FOV` of it in the scan), ``"evidence"`` (bone net recall below :data:`MIN_RECALL`),
        ``"search"`` (the true bones lie nearer the mask boundary than the fitted ones, by
        :data:`SEARCH_MARGIN_MM`) or ``"objective"`` (they do not)."""
        if self.err_mm <= OFF_MM:
            return "ok"
        if self.fov < MIN_FOV:
            return "fov"
        if self.recall < MIN_RECALL:
            return "evidence"
        return "search" if self.true_mm < self.fitted_mm - SEARCH_MARGIN_MM else "objective"

    def line(self) -> str:
        return (
            f"{self.finger:7s} err {self.err_mm:6.2f} max {self.max_mm:6.2f}  fov {self.fov:.2f}  "
            f"recall {self.recall:.2f}  boundary distance: true {self.true_mm:5.2f} fitted {self.fitted_mm:5.2f}"
            f"  {self.kind}"
        )


def finger_reports(
    model: PianoModel, volume: Volume, true_joints: np.ndarray, true_vertices: np.ndarray, joints: np.ndarray,
    vertices: np.ndarray, bones: BoneMap,
) -> list[FingerReport]:  # fmt: skip
    """Per finger: how far the fit (``joints [25, 3]``, ``vertices [3345, 3]``, world mm) is from the truth
    (``true_*``) and what the bone map ``bones`` of ``volume`` shows of it."""
    joint_bone = np.asarray(model.joint_bone)
    vertex_bone = np.asarray(model.vertex_bone)
    sdf = bones.signed_distance()
    err = per_joint_error(joints, true_joints)
    true_labels = rasterize_bones(model, true_vertices, bones.prob.shape, bones.affine)
    mask = bones.mask
    out = []
    for name, ids in finger_bones(model).items():
        on = np.isin(vertex_bone, ids)
        index = volume.world_to_voxel(true_vertices[on])
        in_fov = np.all((index >= -0.5) & (index <= np.array(volume.shape) - 0.5), axis=1)
        visible = np.isin(true_labels, np.array(ids) + 1) & bones.fov
        recall = float(mask[visible].mean()) if visible.any() else float("nan")
        finger_err = err[np.isin(joint_bone, ids)]
        out.append(
            FingerReport(
                name,
                float(finger_err.mean()),
                float(finger_err.max()),
                float(in_fov.mean()),
                recall,
                float(np.abs(bones.sample(sdf, true_vertices[on])).mean()),
                float(np.abs(bones.sample(sdf, vertices[on])).mean()),
            )
        )
    return out


@dataclass(frozen=True)
class StartErrors:
    """How an estimate's joints are off the truth's: ``joint_mm`` (mean), ``palm_rotation_deg`` and
    ``palm_offset_mm`` (the rigid motion that best lays its :data:`PALM_JOINTS` on the truth's: angle, and the
    distance of their centroids), ``articulation_mm`` (mean joint error once that motion is applied)."""

    joint_mm: float
    palm_rotation_deg: float
    palm_offset_mm: float
    articulation_mm: float


def start_errors(joints: np.ndarray, true_joints: np.ndarray) -> StartErrors:
    """:class:`StartErrors` of ``joints [25, 3]`` against ``true_joints [25, 3]`` (the same frame, mm)."""
    joints, true_joints = np.asarray(joints, np.float64), np.asarray(true_joints, np.float64)
    r, t = kabsch(joints[PALM_JOINTS], true_joints[PALM_JOINTS])
    angle = float(np.degrees(np.linalg.norm(matrix_to_axis_angle(r))))
    offset = float(np.linalg.norm(joints[PALM_JOINTS].mean(axis=0) - true_joints[PALM_JOINTS].mean(axis=0)))
    aligned = joints @ r.T + t
    return StartErrors(float(per_joint_error(joints, true_joints).mean()), angle, offset,
                       float(per_joint_error(aligned, true_joints).mean()))  # fmt: skip


def oracle_starts(
    estimate: tuple[np.ndarray, np.ndarray, np.ndarray], truth: tuple[np.ndarray, np.ndarray, np.ndarray],
    frames: np.ndarray,
) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:  # fmt: skip
    """The bone fit's starts ``(theta [20, 3], beta, trans)`` that :func:`main`'s ``--starts`` compares, from the
    encoder's ``estimate`` and the generator's ``truth`` (both in the fit's layer frame, ``beta`` as long):
    ``"estimate"``, ``"truth"``, ``"true palm"`` (the truth's global rotation, translation and shape, the
    estimate's finger angles) and ``"true, estimated shape"``."""
    from piano.anatomy import angles_to_theta, theta_to_angles

    theta, beta, trans = (np.asarray(a, np.float64) for a in estimate)
    true_theta, true_beta, true_trans = (np.asarray(a, np.float64) for a in truth)
    palm = angles_to_theta(frames, theta_to_angles(frames, theta), true_theta[0])
    return {
        "estimate": (theta, beta, trans),
        "truth": (true_theta, true_beta, true_trans),
        "true palm": (palm, true_beta, true_trans),
        "true, estimated shape": (true_theta, beta, true_trans),
    }


def _true_parameters(sample, n_shape: int) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """A synthetic sample's pose in the fit's layer frame (the world, x negated for a left hand), or None when
    its layer-to-world transform is more than that mirror and a shift."""
    from piano.mri.bones import layer_sign

    sign = layer_sign(sample.side == "left")
    m = np.asarray(sample.world_from_layer, np.float64)
    if not np.allclose(np.diag(sign) @ m[:3, :3], np.eye(3), atol=1e-6):
        return None
    beta = np.zeros(n_shape)
    beta[: min(n_shape, len(sample.beta))] = np.asarray(sample.beta)[:n_shape]
    return np.asarray(sample.theta, np.float64), beta, np.asarray(sample.trans) + sign * m[:3, 3]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("seeds", type=int, nargs="+")
    parser.add_argument("--shifted", action="store_true", help="generate with the shifted ranges")
    parser.add_argument("--starts", action="store_true", help="also fit from the truth and from mixed starts")
    args = parser.parse_args(argv)

    from model_export.synth import SynthConfig, generate_sample
    from piano.errors import NoHandFoundError
    from piano.fitting import Fitter
    from piano.lbs import NumpyPiano
    from piano.mri import pipeline as mri
    from piano.mri.bones import BoneFit

    model = PianoModel.load()
    layer, fitter = NumpyPiano(model, 10), Fitter(model, 10)
    encoder, bonenet = mri.load_encoder(), mri.load_bonenet()
    bone_fit = BoneFit(model, fitter)
    kinds: Counter[str] = Counter()
    starts: dict[str, list[float]] = {}
    for seed in args.seeds:
        s = generate_sample(seed, SynthConfig(shifted=args.shifted))
        try:
            (hand,) = mri.predict(
                s.volume, encoder, model, layer=layer, fitter=fitter, bonenet=bonenet, bone_fit=bone_fit
            )
        except NoHandFoundError as exc:
            print(f"seed {seed}: {exc}")
            continue
        bones = mri.bone_map(bonenet, s.volume, s.vertices_world, model)
        err = per_joint_error(hand.joints, s.joints_world).mean()
        print(
            f"seed {seed}: joint error {err:.2f} mm, side {hand.side} (true {s.side}), refinement "
            f"{hand.extras.get('refinement')}, bone surface {hand.extras.get('bone_surface_mm', float('nan')):.2f} mm"
        )
        reports = finger_reports(model, s.volume, s.joints_world, s.vertices_world, hand.joints, hand.vertices, bones)
        for report in reports:
            print("  " + report.line())
            kinds[report.kind] += 1
        if args.starts:
            for name, (err, surface) in _fits_from_starts(s, model, layer, encoder, bonenet, bone_fit).items():
                starts.setdefault(name, []).append(err)
                print(f"  from {name}: joint error {err:6.2f} mm, bone surface {surface:.2f} mm")
    print("fingers:", ", ".join(f"{kind} {count}" for kind, count in sorted(kinds.items())))
    for name, errs in starts.items():
        print(f"from {name}: mean joint error {np.mean(errs):.2f} mm, median {np.median(errs):.2f} ({len(errs)} scans)")


def _fits_from_starts(sample, model: PianoModel, layer, encoder, bonenet, bone_fit) -> dict[str, tuple[float, float]]:
    """``--starts`` for one sample: prints the encoder estimate's :class:`StartErrors`, returns per start of
    :func:`oracle_starts` the bone fit's mean joint error and bone surface (mm)."""
    from piano.mri import pipeline as mri
    from piano.mri.bones import layer_sign

    truth = _true_parameters(sample, bone_fit.fitter.n_shape)
    if truth is None:
        print("  starts: the sample's layer frame is rotated; skipped")
        return {}
    (est,) = mri.predict(sample.volume, encoder, model, side=sample.side, layer=layer, fitter=bone_fit.fitter)
    e = start_errors(est.joints, sample.joints_world)
    print(f"  estimate (true side): {e.joint_mm:.2f} mm; palm {e.palm_rotation_deg:.1f} deg, "
          f"{e.palm_offset_mm:.1f} mm off; articulation {e.articulation_mm:.2f} mm")  # fmt: skip
    mirrored = sample.side == "left"
    bones = mri.bone_map(bonenet, sample.volume, np.asarray(est.vertices), model)
    estimate = (np.asarray(est.theta), np.asarray(est.beta), np.asarray(est.translation_mm))
    out = {}
    for name, (theta, beta, trans) in oracle_starts(estimate, truth, bone_fit.fitter.frames).items():
        fitted = bone_fit.fit(bones, theta, beta, trans, mirrored)
        joints = layer(fitted.fit.theta[None], fitted.fit.beta[None], fitted.fit.trans[None]).joints[0]
        out[name] = (float(per_joint_error(joints * layer_sign(mirrored), sample.joints_world).mean()),
                     fitted.surface_mm)  # fmt: skip
    return out


if __name__ == "__main__":
    main()
