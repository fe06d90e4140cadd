"""Evaluate the committed MRI pipeline on held-out synthetic scans: ``python -m model_export.mri.evaluate``.

Three sets, all from seeds never used in training (training items use seeds ``0 .. items-1``, validation
``1_000_003 + i``): *held-out* (training ranges, scanner grids: oblique, anisotropic, int16) from seed
5_000_000, *shifted* (contrasts, noise, resolutions, poses and shapes outside the training ranges,
:data:`model_export.synth.SHIFTED`) from seed 6_000_000, and *independent*: scans of a second generator
written for evaluation only (:mod:`model_export.evalsynth`; no training or tuning run uses it) from seed
9_000_000. Every scan goes through the whole pipeline,
:func:`piano.mri.predict` (hand finding, crop, encoder via onnxruntime, decoding), and the predicted bones are
rasterised in the scan's own grid (:func:`piano.mri.label_volume`).

Metrics (:mod:`model_export.metrics`): mean per-joint error (mm), PCK AUC over 0-50 mm, Dice per bone and
mean, symmetric Hausdorff max and HD95 per bone (mm, averaged over bones). Writes
``benchmarks/results/mri_eval.{md,json}`` and the figures next to them, and the headline metrics into
``models/mri/manifest.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from model_export import metrics
from model_export.machine import cpu_description
from piano.errors import NoHandFoundError
from piano.fitting import Fitter
from piano.io.labels import rasterize_bones
from piano.lbs import NumpyPiano
from piano.model import FINGER_NAMES, N_JOINTS, PianoModel
from piano.mri import pipeline as mri
from piano.mri.bones import BoneFit

# (first seed, shifted ranges of model_export.synth); None: the evaluation-only generator, model_export.evalsynth
SETS = {"held-out": (5_000_000, False), "shifted": (6_000_000, True), "independent": (9_000_000, None)}
TARGETS = {  # issue 25 ("MRI v2")'s acceptance list
    "held-out": {"joint_mm": 3.0, "dice": 0.80, "hd95_mm": 3.0},
    "shifted": {"joint_mm": 5.0, "dice": 0.65},
    "independent": {"joint_mm": 4.0, "dice": 0.70},
}


def _sample(seed: int, shifted: bool | None, cache: Path | None) -> dict:
    """The ground truth and scan of one evaluation sample (cached as .npz: generation takes seconds)."""
    if shifted is None:
        return _independent_sample(seed, cache)
    path = cache / f"{seed}.npz" if cache else None
    if path is not None and path.exists():
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    from model_export.synth import GENERATOR_VERSION, SynthConfig, generate_sample

    s = generate_sample(seed, SynthConfig(shifted=shifted))
    item = {
        "generator_version": np.array(GENERATOR_VERSION),
        "data": s.volume.data,
        "affine": s.volume.affine,
        "labels": s.labels,
        "joints": s.joints_world,
        "side": np.array(s.side),
        "contrast": np.array(str(s.meta.get("contrast", ""))),
    }
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(path, **item)
    return item


def _independent_sample(seed: int, cache: Path | None) -> dict:
    """:func:`_sample` from the evaluation-only generator (never used in training; cached per its version)."""
    from model_export.evalsynth import VERSION, generate_scan

    path = cache / f"evalsynth-{VERSION}-{seed}.npz" if cache else None
    if path is not None and path.exists():
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    s = generate_scan(seed)
    item = {"generator_version": np.array(s.meta["generator"]), "data": s.volume.data, "affine": s.volume.affine,
            "labels": s.labels, "joints": s.joints_world, "side": np.array(s.side),
            "contrast": np.array(s.meta["contrast"])}  # fmt: skip
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(path, **item)
    return item


def evaluate_set(
    name: str,
    n: int,
    encoder_path: Path,
    cache: Path | None,
    examples: int = 0,
    bonenet_path: Path | None = None,
    seeds: list[int] | None = None,
    boneid_path: Path | None = None,
    fine_bonenet_path: Path | None = None,
    restart_fits: bool = False,
    finger_pose_path: Path | None = None,
) -> tuple[dict, list[dict], list[dict]]:
    """Run the pipeline on the first ``n`` scans of set ``name`` (or on its scans ``seeds``); returns (summary,
    per-case rows, example slices). With ``boneid_path``, the evidence-first pipeline
    (:func:`piano.mri.evidence.predict`: the bone net ``bonenet_path`` and that identity net; no encoder). With
    ``fine_bonenet_path``, the labels come from evidence (:mod:`piano.mri.labels`); each row keeps the Dice of
    the fitted bones rasterised too (``mean_dice_fit``). ``restart_fits``: poor bone fits are fitted again from
    other starts (:data:`piano.mri.pipeline.RESTART_SURFACE_MM`). With ``finger_pose_path``, the bone fit starts from
    the fingers that finger pose net reads (:func:`piano.mri.pipeline.finger_pose_start`)."""
    from piano.io.volume import Volume

    first, shifted = SETS[name]
    model = PianoModel.load()
    layer = NumpyPiano(model, 10)
    fitter = Fitter(model, 10)
    encoder = mri.load_encoder(encoder_path)
    bonenet = mri.load_bonenet(bonenet_path) if bonenet_path else None
    fine_bonenet = mri.load_fine_bonenet(fine_bonenet_path) if fine_bonenet_path and bonenet else None
    finger_pose = mri.load_finger_pose(finger_pose_path) if finger_pose_path and bonenet else None
    bone_fit = BoneFit(model, fitter)
    trust = mri.MriTrust.from_manifests(encoder_path, bonenet_path)  # the limits calibrated for these models
    if restart_fits:
        trust = trust.with_restarts()
    run = _evidence_runner(model, bonenet_path, boneid_path) if boneid_path else None
    rows, shown = [], []
    for seed in tqdm(seeds if seeds is not None else range(first, first + n), desc=name, mininterval=5):
        s = _sample(seed, shifted, cache)
        volume = Volume(s["data"], s["affine"])
        t0 = time.perf_counter()
        try:
            if run is not None:
                (hand,) = run(volume)
            else:
                (hand,) = mri.predict(
                    volume, encoder, model, layer=layer, fitter=fitter, bonenet=bonenet, bone_fit=bone_fit,
                    trust=trust, fine_bonenet=fine_bonenet, finger_pose=finger_pose,
                )  # fmt: skip
        except NoHandFoundError as exc:
            rows.append({"seed": seed, "found": False, "confidence": exc.confidence})
            continue
        seconds = time.perf_counter() - t0
        pred_labels = mri.label_volume(model, hand, volume.shape, volume.affine)
        err = metrics.per_joint_error(hand.joints, s["joints"])
        lab = metrics.label_metrics(pred_labels, s["labels"], affine=volume.affine)
        dice_fit = lab["mean_dice"]  # the labels are the fit rasterised, unless they came from evidence
        if hand.extras.get("labels_source") == "evidence":
            from_fit = rasterize_bones(model, hand.vertices, volume.shape, volume.affine)
            dice_fit = float(np.nanmean(metrics.dice_per_bone(from_fit, s["labels"])))
        rows.append(
            {
                "seed": seed, "found": True, "side_true": str(s["side"]), "side_pred": hand.side,
                "confidence": hand.confidence, "joint_errors": err.tolist(), "joint_mm": float(err.mean()),
                "dice": lab["dice"], "mean_dice": lab["mean_dice"], "hd_mm": lab["mean_hausdorff_mm"],
                "hd95_mm": lab["mean_hd95_mm"], "missing_bones": lab["missing_bones"], "seconds": seconds,
                "labels_source": str(hand.extras.get("labels_source", "piano_fit")), "mean_dice_fit": dice_fit,
                "shape": list(volume.shape), "spacing": volume.spacing.round(3).tolist(),
                "contrast": str(s["contrast"]), "generator_version": str(s.get("generator_version", "?")),
                "refinement": str(hand.extras.get("refinement", "joints")),
                "side_source": str(hand.extras.get("side_source", "encoder")),
                "bone_surface_mm": hand.extras.get("bone_surface_mm"),
                "side_checked": mri.side_was_checked(hand),
                "joint_uncertain": joint_uncertain(model, hand),
                "joint_sigma_mm": np.asarray(hand.extras["joint_sigma_mm"]).tolist()
                if "joint_sigma_mm" in hand.extras else None,
            }
        )  # fmt: skip
        if len(shown) < examples:
            k = int(np.argmax(np.bincount(np.nonzero(s["labels"])[2]))) if s["labels"].any() else volume.shape[2] // 2
            shown.append(
                {"seed": seed, "image": np.asarray(s["data"][:, :, k], np.float32), "true": s["labels"][:, :, k],
                 "pred": pred_labels[:, :, k], "spacing": volume.spacing, "dice": lab["mean_dice"]}
            )  # fmt: skip
    return summarise(rows), rows, shown


def _evidence_runner(model: PianoModel, bonenet_path: Path | None, boneid_path: Path):
    """``volume -> [HandResult]`` of the evidence-first pipeline with these networks and the limits stored in the
    identity net's manifest."""
    from piano.mri import evidence

    if bonenet_path is None:
        raise SystemExit("the evidence-first pipeline needs a bone net (--bonenet)")
    models = evidence.MriModels(
        evidence.load_network(bonenet_path), evidence.load_network(boneid_path),
        evidence.MriLimits.from_manifest(boneid_path.with_suffix(".json")),
    )  # fmt: skip
    fitters = evidence.MriFitters(model)
    return lambda volume: evidence.predict(volume, models, model, fitters=fitters)


def calibrate(encoder_path: Path, val_cache: Path) -> dict:
    """fit_rms (mm) of the encoder's skeletons on validation hands (crops from the training distribution),
    and on nibabel's test images (brains, phantoms: no hand), for :data:`piano.mri.pipeline.FIT_RMS_PLAUSIBLE_MM`."""
    from nibabel.testing import data_path

    from model_export.mri import data
    from model_export.mri.train import Store
    from piano.io.volume import Volume

    model = PianoModel.load()
    fitter = Fitter(model, 10)
    encoder = mri.load_encoder(encoder_path)
    store = Store(val_cache, 128)
    store.ensure(128, None)
    hands = []
    for i in np.flatnonzero(store.get("present") > 0):
        _, pred, _ = mri._run(encoder, data.dequantise(store.get("crop")[i]), "auto", fitter)
        hands.append(pred.fit_rms)
    others = {}
    for name in NO_HAND_FILES:
        img = __import__("nibabel").load(Path(data_path) / name)
        arr = np.asarray(img.dataobj)
        volume = Volume(arr[..., 0] if arr.ndim == 4 else arr, img.affine)
        try:
            crop, _ = mri.encoder_input(volume)
        except NoHandFoundError:
            others[name] = None
            continue
        _, pred, _ = mri._run(encoder, crop, "auto", fitter)
        others[name] = pred.fit_rms
    return {
        "val_hands_fit_rms_mm": {p: float(np.percentile(hands, p)) for p in (5, 50, 80, 90, 95, 99.5, 100)},
        "no_hand_images_fit_rms_mm": others,
    }


TUNING_SEEDS = {False: 8_000_000, True: 8_500_000}  # scans the presence refit also uses; never evaluated
FINGER_OFF_MM = 10.0  # a finger whose joints are farther than this on average is "off" (as in diagnose)


def calibrate_bones(encoder_path: Path, bonenet_path: Path, n: int, cache: Path | None,
                    finger_pose_path: Path | None = None, fine_bonenet_path: Path | None = None) -> dict:  # fmt: skip
    """:data:`piano.mri.pipeline.BONE_SURFACE_MAX_MM` from tuning scans (``n`` normal, ``n // 2`` shifted): per scan the
    bone fit's surface distance and the joint error with and without the refinement; the limit is the
    surface distance up to which trusting the fit gives the lowest mean joint error. With ``fine_bonenet_path``
    the joints are those of the fit refitted to the fine net's evidence (:mod:`piano.mri.finefit`), as the
    pipeline returns them."""
    from piano.io.volume import Volume

    model = PianoModel.load()
    layer, fitter = NumpyPiano(model, 10), Fitter(model, 10)
    encoder, bonenet = mri.load_encoder(encoder_path), mri.load_bonenet(bonenet_path)
    finger_pose = mri.load_finger_pose(finger_pose_path) if finger_pose_path else None
    fine_bonenet = mri.load_fine_bonenet(fine_bonenet_path) if fine_bonenet_path else None
    bone_fit = BoneFit(model, fitter)
    joint_finger = _joint_fingers(model)
    # Every fit trusted, and none checked against the other side (with every fit trusted, the check would
    # take the other side whenever it fits closer): the first side's fit is what the limit is chosen on.
    trust = dataclasses.replace(mri.MriTrust.from_manifests(encoder_path, bonenet_path),
                                bone_surface_max_mm=float("inf"), side_check_surface_mm=float("inf"),
                                side_check_pose_nll=float("inf"))  # fmt: skip
    rows = []
    seeds = [(TUNING_SEEDS[False] + i, False) for i in range(n)]
    seeds += [(TUNING_SEEDS[True] + i, True) for i in range(n // 2)]
    for seed, shifted in tqdm(seeds, desc="calibrate bones", mininterval=5):
        s = _sample(seed, shifted, cache)
        volume = Volume(s["data"], s["affine"])
        try:
            (plain,) = mri.predict(volume, encoder, model, layer=layer, fitter=fitter)
        except NoHandFoundError:
            continue
        (fitted,) = mri.predict(
            volume, encoder, model, layer=layer, fitter=fitter, bonenet=bonenet, bone_fit=bone_fit, trust=trust,
            finger_pose=finger_pose, fine_bonenet=fine_bonenet,
        )  # fmt: skip
        err = metrics.per_joint_error(fitted.joints, s["joints"])
        plain_err = metrics.per_joint_error(plain.joints, s["joints"])
        rows.append(
            {"seed": seed, "surface_mm": fitted.extras["bone_surface_mm"],
             "encoder_mm": float(plain_err.mean()), "encoder_errors": plain_err.tolist(),
             "bones_mm": float(err.mean()), "bones_errors": err.tolist(),
             "joint_surface_mm": joint_surface_of(model, fitted).tolist(),
             "finger_surface_mm": list(fitted.extras["finger_surface_mm"].values()),
             "finger_mm": [float(err[joint_finger == f].mean()) for f in range(1, 6)]}
        )  # fmt: skip

    def mean_error(limit: float) -> float:
        return float(np.mean([r["bones_mm"] if r["surface_mm"] <= limit else r["encoder_mm"] for r in rows]))

    candidates = [0.0, *sorted(r["surface_mm"] for r in rows)]
    best = min(candidates, key=mean_error)
    # The fingers of the fits trusted at that limit: which surface limit tells those off by more than
    # FINGER_OFF_MM from the rest (a finger outside the field of view is uncertain anyway).
    fingers = [(mm, off) for r in rows if r["surface_mm"] <= best
               for mm, off in zip(r["finger_surface_mm"], np.array(r["finger_mm"]) > FINGER_OFF_MM, strict=True)
               if mm is not None]  # fmt: skip
    surface = np.array([mm for mm, _ in fingers])
    off = np.array([o for _, o in fingers], dtype=bool)

    def youden(limit: float) -> float:
        flagged = surface > limit
        return float(flagged[off].mean() - flagged[~off].mean()) if off.any() and (~off).any() else 0.0

    finger_limit = max(sorted(set(surface.tolist())), key=youden) if len(surface) else float("nan")
    return {
        **joint_sigma_calibration(rows, best),
        "scans": len(rows),
        "encoder_joint_mm": mean_error(0.0),
        "bones_everywhere_joint_mm": mean_error(float("inf")),
        "bone_surface_max_mm": round(best, 2),
        "joint_mm_at_that_limit": mean_error(best),
        "trusted_at_that_limit": sum(r["surface_mm"] <= best for r in rows),
        "finger_surface_trust_mm": round(finger_limit, 2),
        "fingers_of_trusted_fits": len(surface),
        "fingers_off": int(off.sum()),
        "fingers_off_flagged": int((surface[off] > finger_limit).sum()),
        "fingers_ok_flagged": int((surface[~off] > finger_limit).sum()),
        "cases": rows,
    }


NO_HAND_FILES = ("example4d.nii.gz", "anatomical.nii", "functional.nii", "reoriented_anat_moved.nii",
                 "resampled_anat_moved.nii", "standard.nii.gz", "example_nifti2.nii.gz")  # fmt: skip


def no_hand_check(encoder_path: Path, bonenet_path: Path | None = None) -> dict[str, float | None]:
    """Run the whole pipeline on nibabel's own test images (brains, toy volumes): the confidence each got
    (``None``: a hand was reported, which would be a failure)."""
    from nibabel.testing import data_path

    from piano.io.volume import Volume

    model = PianoModel.load()
    encoder = mri.load_encoder(encoder_path)
    bonenet = mri.load_bonenet(bonenet_path) if bonenet_path else None
    out: dict[str, float | None] = {}
    for name in NO_HAND_FILES:
        img = __import__("nibabel").load(Path(data_path) / name)
        arr = np.asarray(img.dataobj)
        try:
            mri.predict(Volume(arr[..., 0] if arr.ndim == 4 else arr, img.affine), encoder, model, bonenet=bonenet)
            out[name] = None
        except NoHandFoundError as exc:
            out[name] = exc.confidence
    return out


def joint_uncertain(model: PianoModel, hand) -> list[bool] | None:
    """Per joint, whether it is on a finger the result marks uncertain (``fingers_uncertain``; the carpal joint
    when all five are); ``None`` without a bone net's assessment."""
    uncertain = hand.extras.get("fingers_uncertain")
    if uncertain is None:
        return None
    all_five = len(uncertain) == len(FINGER_NAMES)
    return [bool(FINGER_NAMES[f - 1] in uncertain if f else all_five) for f in _joint_fingers(model)]


def joint_surface_of(model: PianoModel, hand) -> np.ndarray:
    """``[25]`` the surface distance that speaks for each joint of a bone-refined result (its finger's; the
    carpal joint: the whole hand's; a finger outside the field of view: inf), from its extras."""
    per_finger = [np.inf if mm is None else mm for mm in hand.extras["finger_surface_mm"].values()]
    finger = _joint_fingers(model)
    return np.where(finger > 0, np.asarray(per_finger)[np.maximum(finger, 1) - 1], hand.extras["bone_surface_mm"])


def joint_sigma_calibration(rows: list[dict], limit: float, n_bins: int = 4) -> dict:
    """:data:`piano.mri.pipeline.JOINT_SIGMA_EDGES_MM`, :data:`piano.mri.pipeline.JOINT_SIGMA_MM` and
    :data:`piano.mri.pipeline.ENCODER_JOINT_SIGMA_MM` from calibration rows: the joints of the fits trusted at ``limit``
    split into ``n_bins`` equally full bins by their surface distance, each bin's sigma the root mean square
    joint error per axis (``sqrt(mean |e|^2 / 3)``); the encoder's sigma from the joints of the fits not trusted."""
    trusted = [r for r in rows if r["surface_mm"] <= limit]
    surface = np.concatenate([r["joint_surface_mm"] for r in trusted]) if trusted else np.zeros(0)
    errors = np.concatenate([r["bones_errors"] for r in trusted]) if trusted else np.zeros(0)
    finite = surface[np.isfinite(surface)]
    edges = [round(float(q), 2) for q in np.quantile(finite, np.arange(1, n_bins) / n_bins)] if finite.size else []
    edges = sorted(set(edges))
    bins = np.digitize(surface, edges)
    sigma = [round(float(np.sqrt(np.mean(errors[bins == k] ** 2) / 3)), 2) if np.any(bins == k) else float("nan")
             for k in range(len(edges) + 1)]  # fmt: skip
    rest = [r for r in rows if r["surface_mm"] > limit] or rows
    encoder = np.concatenate([r["encoder_errors"] for r in rest]) if rest else np.zeros(1)
    return {"joint_sigma_edges_mm": edges, "joint_sigma_mm": sigma,
            "encoder_joint_sigma_mm": round(float(np.sqrt(np.mean(encoder**2) / 3)), 2),
            "joints_per_sigma_bin": np.bincount(bins, minlength=len(edges) + 1).tolist()}  # fmt: skip


def sigma_z_rms(errors: np.ndarray, sigma: np.ndarray) -> float:
    """Root mean square of each joint's error over its predicted spread (``|e| / (sqrt(3) sigma)``): 1 for
    errors as large as the sigmas say, below 1 for sigmas that are too wide."""
    sigma = np.asarray(sigma, np.float64).reshape(len(errors), -1).mean(axis=1)
    return float(np.sqrt(np.mean((np.asarray(errors) / (np.sqrt(3) * sigma)) ** 2)))


def _joint_fingers(model: PianoModel) -> np.ndarray:
    """``[25]`` :meth:`PianoModel.finger_of_joint` of each joint."""
    return np.array([model.finger_of_joint(j) for j in range(N_JOINTS)])


def summarise(rows: list[dict]) -> dict:
    found = [r for r in rows if r["found"]]
    errors = np.concatenate([r["joint_errors"] for r in found]) if found else np.zeros(0)
    dice = np.array([r["dice"] for r in found], dtype=np.float64) if found else np.zeros((0, 20))
    return {
        "n": len(rows),
        "found": len(found),
        "side_accuracy": float(np.mean([r["side_true"] == r["side_pred"] for r in found])) if found else 0.0,
        "joint_mm": float(errors.mean()) if errors.size else float("nan"),
        "joint_median_mm": float(np.median(errors)) if errors.size else float("nan"),
        "pck_auc": metrics.pck_auc(errors) if errors.size else float("nan"),
        "dice": float(np.nanmean([r["mean_dice"] for r in found])) if found else float("nan"),
        "dice_fit": float(np.nanmean([r.get("mean_dice_fit", r["mean_dice"]) for r in found]))
        if found
        else float("nan"),  # the fitted bones rasterised, whatever the labels came from
        "labels_from_evidence": sum(r.get("labels_source") == "evidence" for r in found),
        "dice_per_bone": np.nanmean(dice, axis=0).tolist() if found else [],
        "hausdorff_mm": float(np.nanmean([r["hd_mm"] for r in found])) if found else float("nan"),
        "hd95_mm": float(np.nanmean([r["hd95_mm"] for r in found])) if found else float("nan"),
        "seconds_p50": float(np.median([r["seconds"] for r in found])) if found else float("nan"),
        "generator_versions": sorted({r.get("generator_version", "?") for r in found}),
        "refined_by_bones": sum(r.get("refinement") == "bones" for r in found),
        "side_from_bone_fit": sum(r.get("side_source") == "bone_fit" for r in found),
        "side_checked": sum(bool(r.get("side_checked")) for r in found),
        **_trust_summary(found),
        **_sigma_summary(found),
    }


def _sigma_summary(found: list[dict]) -> dict:
    """How well ``joint_sigma_mm`` predicts the errors (:func:`sigma_z_rms`; target 0.7-1.4), overall and for
    the bone-refined results."""
    with_sigma = [r for r in found if r.get("joint_sigma_mm") is not None]
    if not with_sigma:
        return {}
    z = {name: sigma_z_rms(np.concatenate([r["joint_errors"] for r in rs]),
                           np.concatenate([r["joint_sigma_mm"] for r in rs]))
         for name, rs in (("sigma_z_rms", with_sigma),
                          ("sigma_z_rms_bones", [r for r in with_sigma if r.get("refinement") == "bones"]))
         if rs}  # fmt: skip
    return z


def _trust_summary(found: list[dict]) -> dict:
    """How the joints of fingers not marked uncertain compare with the rest (scans the bone net assessed)."""
    assessed = [r for r in found if r.get("joint_uncertain") is not None]
    if not assessed:
        return {}
    errors = np.concatenate([r["joint_errors"] for r in assessed])
    uncertain = np.concatenate([r["joint_uncertain"] for r in assessed]).astype(bool)
    return {
        "trusted_joint_share": float(np.mean(~uncertain)),
        "trusted_joint_mm": float(errors[~uncertain].mean()) if (~uncertain).any() else float("nan"),
        "uncertain_joint_mm": float(errors[uncertain].mean()) if uncertain.any() else float("nan"),
    }


def _figures(out: Path, results: dict, examples: list[dict], run_dir: Path | None) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    model = PianoModel.load()
    names = []
    fig, ax = plt.subplots(figsize=(5, 4))
    for name, (summary, rows) in results.items():
        errs = np.concatenate([r["joint_errors"] for r in rows if r["found"]])
        t, pck = metrics.pck_curve(errs)
        ax.plot(t, pck, label=f"{name} (AUC {summary['pck_auc']:.3f})")
    ax.set_xlabel("threshold (mm)")
    ax.set_ylabel("PCK (fraction of joints)")
    ax.set_ylim(0, 1.01)
    ax.grid(alpha=0.3)
    ax.legend()
    ax.set_title("MRI joints, synthetic scans")
    fig.tight_layout()
    fig.savefig(out / "mri_pck.png", dpi=110)
    plt.close(fig)
    names.append("mri_pck.png")

    fig, ax = plt.subplots(figsize=(9, 3.5))
    x = np.arange(20)
    for k, (name, (summary, _)) in enumerate(results.items()):
        width = 0.8 / len(results)
        ax.bar(x + (k - (len(results) - 1) / 2) * width, summary["dice_per_bone"], width=width, label=name)
    ax.set_xticks(x, model.bone_names, rotation=60)
    ax.set_ylabel("Dice")
    ax.set_ylim(0, 1)
    ax.grid(axis="y", alpha=0.3)
    ax.legend()
    ax.set_title("Dice per bone")
    fig.tight_layout()
    fig.savefig(out / "mri_dice_per_bone.png", dpi=110)
    plt.close(fig)
    names.append("mri_dice_per_bone.png")

    if run_dir is not None and (run_dir / "log.jsonl").exists():
        log = [json.loads(line) for line in (run_dir / "log.jsonl").read_text().splitlines() if line.strip()]
        val = [json.loads(line) for line in (run_dir / "val.jsonl").read_text().splitlines() if line.strip()]
        fig, axes = plt.subplots(1, 2, figsize=(10, 3.5))
        steps = [r["step"] for r in log]
        axes[0].plot(steps, [r["total"] for r in log], label="total loss (train)")
        axes[0].set_yscale("log")
        axes[0].set_xlabel("step")
        axes[0].legend()
        axes[1].plot(steps, [r["joint"] for r in log], label="via parameter heads, train batches", alpha=0.6)
        axes[1].plot([r["step"] for r in val], [r["joint_mm"] for r in val], "o-", label="via parameter heads, val")
        if "direct" in log[-1]:
            axes[1].plot(steps, [r.get("direct", np.nan) for r in log], label="regressed joints, train", alpha=0.6)
            axes[1].plot(
                [r["step"] for r in val], [r.get("direct_joint_mm", np.nan) for r in val], "s-",
                label="regressed joints, val (used by the pipeline)",
            )  # fmt: skip
        axes[1].set_yscale("log")
        axes[1].set_xlabel("step")
        axes[1].set_ylabel("mean joint error, mm (encoder crops)")
        axes[1].legend()
        for a in axes:
            a.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(out / "mri_training.png", dpi=110)
        plt.close(fig)
        names.append("mri_training.png")
    elif (out / "mri_training.png").exists():
        # a re-evaluation without the training logs (a fresh clone) keeps the committed models' training curves
        names.append("mri_training.png")

    if examples:
        from matplotlib.colors import ListedColormap

        colours = np.vstack([[0, 0, 0, 0], np.c_[model.bone_colours, np.full(20, 0.55)]])
        cmap = ListedColormap(colours)
        fig, axes = plt.subplots(len(examples), 2, figsize=(8, 3.6 * len(examples)), squeeze=False)
        for row, ex in zip(axes, examples, strict=True):
            aspect = ex["spacing"][0] / ex["spacing"][1]
            for a, key, title in ((row[0], "true", "true labels"), (row[1], "pred", "predicted labels")):
                a.imshow(ex["image"].T, cmap="gray", origin="lower", aspect=aspect)
                a.imshow(ex[key].T, cmap=cmap, vmin=0, vmax=20, origin="lower", aspect=aspect, interpolation="nearest")
                a.set_title(f"seed {ex['seed']}: {title}" + (f" (mean Dice {ex['dice']:.2f})" if key == "pred" else ""))
                a.axis("off")
        fig.tight_layout()
        fig.savefig(out / "mri_examples.png", dpi=90)
        plt.close(fig)
        names.append("mri_examples.png")
    return names


def _fmt(x: float, digits: int = 2) -> str:
    return "n/a" if x is None or not np.isfinite(x) else f"{x:.{digits}f}"


def write_report(
    out: Path,
    results: dict,
    figures: list[str],
    manifest: dict,
    command: str,
    no_hand: dict | None = None,
    bonenet_manifest: dict | None = None,
    fine_manifest: dict | None = None,
) -> Path:
    ho, sh = results["held-out"][0], results["shifted"][0]
    lines = [
        "# MRI pipeline evaluation (synthetic scans)",
        "",
        "**These are synthetic volumes from our own generator (`model_export/synth`, version "
        f"{', '.join(sorted(set(ho['generator_versions']) | set(sh['generator_versions'])))}"
        "), not the paper's 200 real scans:** the numbers show the pipeline"
        " works end to end and how it degrades outside its training ranges; they are not a claim about real MRI.",
        "",
        f"Command: `{command}`. Encoder `models/mri/encoder.onnx` (sha256 `{manifest.get('sha256', '?')[:16]}...`),"
        f" trained with `{manifest.get('training_command', '?')}`."
        + (
            f" Bone net `models/mri/{bonenet_manifest.get('file', 'bonenet.onnx')}` (sha256"
            f" `{bonenet_manifest.get('sha256', '?')[:16]}...`), trained with"
            f" `{bonenet_manifest.get('training_command', '?')}`; the fit to its bones refined "
            f"{ho['refined_by_bones']} of {ho['found']} held-out and {sh['refined_by_bones']} of "
            f"{sh['found']} shifted results (the others kept the encoder's estimate); the side was checked against"
            f" the other side's bone fit for {ho.get('side_checked', 0)} held-out and {sh.get('side_checked', 0)}"
            f" shifted scans (`piano.mri.pipeline.SIDE_CHECK_SURFACE_MM`, `SIDE_CHECK_POSE_NLL`) and taken from it for"
            f" {ho.get('side_from_bone_fit', 0)} and {sh.get('side_from_bone_fit', 0)}."
            if bonenet_manifest
            else " No bone net: the encoder's estimate, fitted to its regressed joints."
        )
        + (
            f" Fine bone net `models/mri/{fine_manifest.get('file', 'bonenet_fine.onnx')}` (sha256"
            f" `{fine_manifest.get('sha256', '?')[:16]}...`), trained with"
            f" `{fine_manifest.get('training_command', '?')}`; the label volume came from its evidence"
            f" (`piano.mri.labels`) for {ho.get('labels_from_evidence', 0)} of {ho['found']} held-out and"
            f" {sh.get('labels_from_evidence', 0)} of {sh['found']} shifted results (the others: the fit rasterised)."
            if fine_manifest
            else ""
        ),
        "",
        "| metric | held-out (ours) | shifted (ours) | paper (real MRI) | target held-out / shifted |",
        "|---|---|---|---|---|",
        f"| scans (hand found) | {ho['n']} ({ho['found']}) | {sh['n']} ({sh['found']}) | 200-scan test split | |",
        f"| mean per-joint error (mm) | {_fmt(ho['joint_mm'])} | {_fmt(sh['joint_mm'])} | 4.607 (Table 1, PIANO) |"
        f" <= {TARGETS['held-out']['joint_mm']:g} / <= {TARGETS['shifted']['joint_mm']:g} |",
        f"| median joint error (mm) | {_fmt(ho['joint_median_mm'])} | {_fmt(sh['joint_median_mm'])} | | |",
        f"| PCK AUC 0-50 mm | {_fmt(ho['pck_auc'], 3)} | {_fmt(sh['pck_auc'], 3)} | 0.907 (Table 1) | |",
        f"| mean Dice (20 bones) | {_fmt(ho['dice'], 3)} | {_fmt(sh['dice'], 3)} | 0.717 (Table 2) |"
        f" >= {TARGETS['held-out']['dice']:g} / >= {TARGETS['shifted']['dice']:g} |",
        f"| ... the fitted bones rasterised instead | {_fmt(ho['dice_fit'], 3)} | {_fmt(sh['dice_fit'], 3)} | | |",
        f"| Hausdorff max, mean over bones (mm) | {_fmt(ho['hausdorff_mm'])} | {_fmt(sh['hausdorff_mm'])} |"
        " 4.02 (Table 2) | |",
        f"| HD95, mean over bones (mm) | {_fmt(ho['hd95_mm'])} | {_fmt(sh['hd95_mm'])} | |"
        f" <= {TARGETS['held-out']['hd95_mm']:g} / |",
        f"| side (left/right) accuracy | {_fmt(ho['side_accuracy'], 3)} | {_fmt(sh['side_accuracy'], 3)} | | |",
        *(
            [
                f"| joints on fingers not marked uncertain: share | {_fmt(ho['trusted_joint_share'], 3)} |"
                f" {_fmt(sh['trusted_joint_share'], 3)} | | |",
                f"| ... their mean joint error (mm) | {_fmt(ho['trusted_joint_mm'])} | {_fmt(sh['trusted_joint_mm'])} |"
                " | |",
                f"| joints on uncertain fingers: mean error (mm) | {_fmt(ho['uncertain_joint_mm'])} |"
                f" {_fmt(sh['uncertain_joint_mm'])} | | |",
            ]
            if "trusted_joint_share" in ho and "trusted_joint_share" in sh
            else []
        ),
        *(
            [
                f"| joint sigma calibration: RMS of error / (sqrt(3) sigma) | {_fmt(ho['sigma_z_rms'])} |"
                f" {_fmt(sh['sigma_z_rms'])} | | 0.7-1.4 / |",
            ]
            if "sigma_z_rms" in ho and "sigma_z_rms" in sh
            else []
        ),
        f"| pipeline time per scan, p50 (s) | {_fmt(ho['seconds_p50'])} | {_fmt(sh['seconds_p50'])} | | |",
        "",
        *independent_section(results),
        "Definitions: joint error = Euclidean distance of the 25 PIANO joints in world mm (including joints outside "
        "a cut FOV); PCK AUC = area under the fraction-of-joints-within-t curve for t in 0..50 mm, divided by 50; "
        "Dice, Hausdorff and HD95 per bone between the returned label volume in the scan's own grid "
        "(`piano.mri.label_volume`: from evidence, `piano.mri.labels`, where `extras.labels_source` says so; else "
        "the fitted bones rasterised, the '... rasterised instead' rows for every scan) and the "
        "generator's labels (surface voxels, mm; `model_export/metrics.py`), averaged over bones, then scans. "
        "The paper's Table 1 reports its metric as 'MSE' in mm; we compare it with our mean joint error. "
        "Uncertain fingers are those a result lists in `fingers_uncertain` (`piano.mri.pipeline.finger_quality`: "
        "outside the field of view, farther than `piano.mri.pipeline.FINGER_SURFACE_TRUST_MM` from the bone net's "
        "boundaries, or all five when the bone fit was not trusted); the carpal joint counts as uncertain when all "
        "five are.",
        "",
        f"Machine: {cpu_description()}. The scans are generated afresh from their seeds (as on a new clone). A fit "
        "that can end in one of several local minima may end in another on a CPU with other vector extensions "
        "(floating-point differences in numpy's and onnxruntime's kernels): per-scan results of such scans, and "
        "the means with them, differ between machines; timings differ too.",
        "",
        *(
            [
                f"No-hand inputs (nibabel's test images, {len(no_hand)} files): "
                f"{sum(v is not None for v in no_hand.values())} reported as no hand; confidences "
                + ", ".join(f"{k} {'HAND' if v is None else f'{v:.2f}'}" for k, v in no_hand.items()),
                "",
            ]
            if no_hand
            else []
        ),
        *(f"Note: {n}" for n in manifest.get("notes", [])),
        "",
        "Targets met: "
        + ", ".join(
            f"{set_name} {k} {'yes' if _meets(results[set_name][0], k, v) else 'no'}"
            for set_name, t in TARGETS.items()
            if set_name in results
            for k, v in t.items()
        ),
        "",
    ]
    for fig in figures:
        lines += [f"![{fig}]({fig})", ""]
    path = out / "mri_eval.md"
    path.write_text("\n".join(lines))
    return path


def independent_section(results: dict) -> list[str]:
    """Markdown lines for the evaluation-only generator's set (``independent``), if it was evaluated."""
    if "independent" not in results:
        return []
    s, rows = results["independent"]
    found = [r for r in rows if r["found"]]
    target = TARGETS["independent"]
    contrasts = sorted({r["contrast"] for r in found})
    by_contrast = ", ".join(
        f"{c} {_fmt(np.mean([r['joint_mm'] for r in found if r['contrast'] == c]))} mm /"
        f" {_fmt(np.nanmean([r['mean_dice'] for r in found if r['contrast'] == c]), 3)}"
        f" ({sum(r['contrast'] == c for r in found)})"
        for c in contrasts
    )
    trust = (
        [f"| joints on fingers not marked uncertain: share / their mean error (mm) |"
         f" {_fmt(s['trusted_joint_share'], 3)} / {_fmt(s['trusted_joint_mm'])} | |"]
        if "trusted_joint_share" in s
        else []
    )  # fmt: skip
    sigma = (
        [f"| joint sigma calibration: RMS of error / (sqrt(3) sigma) | {_fmt(s['sigma_z_rms'])} | 0.7-1.4 |"]
        if "sigma_z_rms" in s
        else []
    )
    return [
        f"Evaluation-only generator (`independent`, {', '.join(s['generator_versions'])}, first seed"
        f" {SETS['independent'][0]}): `model_export/evalsynth`, written apart from the training generator and"
        " **never used to train or tune any model**. Its own pose rule, a soft-tissue envelope defined by the distance"
        " from the bones (2-15 mm), its own tissue classes and T1, PD, T2 and fat-suppressed intensity rules,"
        " with or without forearm, oblique grids of 0.3-0.8 mm in-plane and 0.8-3 mm slices, partial fields of view,"
        " coil sensitivity, Rician noise, both sides.",
        "",
        "| metric | independent | target |",
        "|---|---|---|",
        f"| scans (hand found) | {s['n']} ({s['found']}) | |",
        f"| mean per-joint error (mm) | {_fmt(s['joint_mm'])} | <= {target['joint_mm']:g} |",
        f"| median joint error (mm) | {_fmt(s['joint_median_mm'])} | |",
        f"| scans with mean joint error above 10 mm | {sum(r['joint_mm'] > 10.0 for r in found)} | |",
        f"| PCK AUC 0-50 mm | {_fmt(s['pck_auc'], 3)} | |",
        f"| mean Dice (20 bones) | {_fmt(s['dice'], 3)} | >= {target['dice']:g} |",
        f"| ... the fitted bones rasterised instead | {_fmt(s['dice_fit'], 3)} | |",
        f"| Hausdorff max, mean over bones (mm) | {_fmt(s['hausdorff_mm'])} | |",
        f"| HD95, mean over bones (mm) | {_fmt(s['hd95_mm'])} | |",
        f"| side (left/right) accuracy | {_fmt(s['side_accuracy'], 3)} | |",
        *trust,
        *sigma,
        f"| pipeline time per scan, p50 (s) | {_fmt(s['seconds_p50'])} | |",
        "",
        f"By contrast (mean joint error / mean Dice (scans)): {by_contrast}.",
        "",
    ]


def _add_to_manifest(path: Path, key: str, value: object) -> None:
    """Set ``key`` in the model manifest at ``path`` (if there is one)."""
    if path.exists():
        manifest = json.loads(path.read_text())
        manifest[key] = value
        path.write_text(json.dumps(manifest, indent=2) + "\n")


def _meets(summary: dict, key: str, bound: float) -> bool:
    value = summary[key]
    return bool(np.isfinite(value) and (value >= bound if key == "dice" else value <= bound))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--n", type=int, default=32, help="scans per set")
    parser.add_argument("--encoder", type=Path, default=mri.default_encoder_path())
    bonenet_default = mri.default_bonenet_path()
    parser.add_argument(
        "--bonenet",
        default=str(bonenet_default) if bonenet_default.is_file() else "",
        help="the bone net (default: the committed one if there is one; '' to evaluate without it)",
    )
    fine_default = mri.default_fine_bonenet_path()
    parser.add_argument(
        "--fine-bonenet",
        default=str(fine_default) if fine_default.is_file() else "",
        help="the fine bone net for labels from evidence (default: the committed one if there is one; '' for none)",
    )
    finger_pose_default = mri.default_finger_pose_path()
    parser.add_argument(
        "--finger-pose",
        default=str(finger_pose_default) if finger_pose_default.is_file() else "",
        help="the finger pose net for the bone fit's start (default: the committed one if there is one; '' for none)",
    )
    parser.add_argument(
        "--boneid", type=Path, default=None,
        help="evaluate the evidence-first pipeline (piano.mri.evidence) with this identity net and --bonenet instead",
    )  # fmt: skip
    parser.add_argument("--cache", type=Path, default=Path("artifacts/mri/eval_cache"), help="'' for none")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    parser.add_argument("--run-dir", type=Path, default=Path("artifacts/mri/run1"), help="training logs to plot")
    parser.add_argument("--examples", type=int, default=3)
    parser.add_argument(
        "--sets", nargs="+", choices=list(SETS), default=list(SETS),
        help="evaluate only these sets: prints their summaries (and the independent set's table), writes nothing",
    )  # fmt: skip
    parser.add_argument("--no-manifest", action="store_true", help="do not write metrics into the manifest")
    parser.add_argument("--restart-fits", action="store_true", help="fit poor bone fits again from other starts")
    parser.add_argument("--prepare", action="store_true", help="only generate the cached scans, then exit")
    parser.add_argument(
        "--calibrate",
        action="store_true",
        help="fit_rms of validation hands for piano.mri.pipeline.FIT_RMS_PLAUSIBLE_MM",
    )
    parser.add_argument("--val-cache", type=Path, default=Path("artifacts/mri/cache_val"))
    parser.add_argument(
        "--calibrate-bones", type=int, default=0, metavar="N",
        help="surface limit for piano.mri.pipeline.BONE_SURFACE_MAX_MM from N normal + N/2 shifted tuning scans",
    )  # fmt: skip
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    cache = args.cache if str(args.cache) else None
    bonenet_path = Path(args.bonenet) if args.bonenet else None
    finger_pose_path = Path(args.finger_pose) if args.finger_pose else None
    if args.calibrate:
        result = calibrate(args.encoder, args.val_cache)
        hands = result["val_hands_fit_rms_mm"]
        result["fit_rms_plausible_mm"] = [round(hands[95], 2), round(hands[99.5], 2)]
        print(json.dumps(result, indent=1))
        if not args.no_manifest:
            _add_to_manifest(args.encoder.with_name("manifest.json"), "no_hand_calibration", result)
        return
    if args.calibrate_bones:
        tune_cache = cache.with_name("tune_cache") if cache else None
        fine_path = Path(args.fine_bonenet) if args.fine_bonenet else None
        result = calibrate_bones(args.encoder, bonenet_path, args.calibrate_bones, tune_cache, finger_pose_path,
                                 fine_path)  # fmt: skip
        result["finger_pose"] = finger_pose_path.name if finger_pose_path else None  # the fits it was made with
        result["fine_bonenet"] = fine_path.name if fine_path else None
        print(json.dumps({k: v for k, v in result.items() if k != "cases"}, indent=1))
        if not args.no_manifest:
            _add_to_manifest(bonenet_path.with_suffix(".json"), "surface_calibration", result)
        return
    if args.prepare:
        for name, (first, shifted) in SETS.items():
            for seed in tqdm(range(first, first + args.n), desc=f"prepare {name}", mininterval=10):
                _sample(seed, shifted, cache)
        return
    results, examples = {}, []
    for name in args.sets:
        summary, rows, shown = evaluate_set(
            name, args.n, args.encoder, cache, args.examples if not examples else 0, bonenet_path,
            boneid_path=args.boneid, fine_bonenet_path=Path(args.fine_bonenet) if args.fine_bonenet else None,
            restart_fits=args.restart_fits, finger_pose_path=finger_pose_path,
        )  # fmt: skip
        results[name] = (summary, rows)
        examples += shown
        print(name, json.dumps({k: v for k, v in summary.items() if k != "dice_per_bone"}))
    if set(args.sets) != set(SETS):
        print("\n".join(independent_section(results)))
        return
    figures = _figures(args.out, results, examples, args.run_dir if args.run_dir.exists() else None)
    manifest_path = args.encoder.with_name("manifest.json")
    manifest = json.loads(manifest_path.read_text()) if manifest_path.exists() else {}
    command = f"python -m model_export.mri.evaluate --n {args.n}" + (" --restart-fits" if args.restart_fits else "")
    (args.out / "mri_eval.json").write_text(
        json.dumps({name: {"summary": s, "cases": r} for name, (s, r) in results.items()}, indent=1)
    )
    no_hand = no_hand_check(args.encoder, bonenet_path)
    print("no hand:", no_hand)
    bonenet_manifest_path = bonenet_path.with_suffix(".json") if bonenet_path else None
    bonenet_manifest = (
        json.loads(bonenet_manifest_path.read_text())
        if bonenet_manifest_path and bonenet_manifest_path.exists()
        else None
    )
    fine_path = Path(args.fine_bonenet).with_suffix(".json") if args.fine_bonenet else None
    fine_manifest = json.loads(fine_path.read_text()) if fine_path and fine_path.exists() else None
    print(write_report(args.out, results, figures, manifest, command, no_hand, bonenet_manifest, fine_manifest))
    if manifest and not args.no_manifest:
        manifest["metrics"] = {
            name: {k: round(v, 4) for k, v in s.items() if isinstance(v, float)} | {"n": s["n"], "found": s["found"]}
            for name, (s, _) in results.items()
        }
        manifest["metrics"]["evaluation_command"] = command
        manifest_path.write_text(json.dumps(manifest, indent=2) + "\n")


if __name__ == "__main__":
    main()
