"""Evaluate the committed MRI pipeline on held-out synthetic scans: ``python -m model_export.mri.evaluate``.

Two sets, both from seeds never used in training (training items use seeds ``0 .. items-1``, validation
``1_000_003 + i``): *held-out* (training ranges, scanner grids: oblique, anisotropic, int16) from seed
5_000_000 and *shifted* (contrasts, noise, resolutions, poses and shapes outside the training ranges,
:data:`model_export.synth.SHIFTED`) from seed 6_000_000. Every scan goes through the whole pipeline,
:func:`piano.mri.predict` (hand finding, crop, encoder via onnxruntime, decoding), and the predicted bones are
rasterised in the scan's own grid (:func:`piano.mri.label_volume`).

Metrics (:mod:`model_export.metrics`): mean per-joint error (mm), PCK AUC over 0-50 mm, Dice per bone and
mean, symmetric Hausdorff max and HD95 per bone (mm, averaged over bones). Writes
``benchmarks/results/mri_eval.{md,json}`` and the figures next to them, and the headline metrics into
``models/mri/manifest.json``.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from model_export import metrics
from piano import mri
from piano.errors import NoHandFoundError
from piano.fitting import Fitter
from piano.lbs import NumpyPiano
from piano.model import PianoModel
from piano.mri_refine import SegmentationFit

SETS = {"held-out": (5_000_000, False), "shifted": (6_000_000, True)}
PAPER = {"joint_mm": 4.607, "pck_auc": 0.907, "dice": 0.717, "hausdorff_mm": 4.02}
TARGETS = {
    "held-out": {"joint_mm": 2.5, "dice": 0.85, "hd95_mm": 2.5},
    "shifted": {"joint_mm": 4.0, "dice": 0.75},
}


def _sample(seed: int, shifted: bool, cache: Path | None) -> dict:
    """The ground truth and scan of one evaluation sample (cached as .npz: generation takes seconds)."""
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


def evaluate_set(
    name: str, n: int, encoder_path: Path, cache: Path | None, examples: int = 0, segnet_path: Path | None = None
) -> tuple[dict, list[dict], list[dict]]:
    """Run the pipeline on ``n`` scans of set ``name``; returns (summary, per-case rows, example slices)."""
    from piano.volume import Volume

    first, shifted = SETS[name]
    model = PianoModel.load()
    layer = NumpyPiano(model, 10)
    fitter = Fitter(model, 10)
    encoder = mri.load_encoder(encoder_path)
    segnet = mri.load_segnet(segnet_path) if segnet_path else None
    seg_fit = SegmentationFit(model, fitter)
    rows, shown = [], []
    for seed in tqdm(range(first, first + n), desc=name, mininterval=5):
        s = _sample(seed, shifted, cache)
        volume = Volume(s["data"], s["affine"])
        t0 = time.perf_counter()
        try:
            (hand,) = mri.predict(volume, encoder, model, layer=layer, fitter=fitter, segnet=segnet, seg_fit=seg_fit)
        except NoHandFoundError as exc:
            rows.append({"seed": seed, "found": False, "confidence": exc.confidence})
            continue
        seconds = time.perf_counter() - t0
        pred_labels = mri.label_volume(model, hand, volume.shape, volume.affine)
        err = metrics.per_joint_error(hand.joints, s["joints"])
        lab = metrics.label_metrics(pred_labels, s["labels"], affine=volume.affine)
        rows.append(
            {
                "seed": seed, "found": True, "side_true": str(s["side"]), "side_pred": hand.side,
                "confidence": hand.confidence, "joint_errors": err.tolist(), "joint_mm": float(err.mean()),
                "dice": lab["dice"], "mean_dice": lab["mean_dice"], "hd_mm": lab["mean_hausdorff_mm"],
                "hd95_mm": lab["mean_hd95_mm"], "missing_bones": lab["missing_bones"], "seconds": seconds,
                "shape": list(volume.shape), "spacing": volume.spacing.round(3).tolist(),
                "contrast": str(s["contrast"]), "generator_version": str(s.get("generator_version", "?")),
                "refinement": str(hand.extras.get("refinement", "joints")),
            }
        )  # fmt: skip
        if len(shown) < examples:
            k = int(np.argmax(np.bincount(np.nonzero(s["labels"])[2]))) if s["labels"].any() else volume.shape[2] // 2
            shown.append(
                {"seed": seed, "image": np.asarray(s["data"][:, :, k], np.float32), "true": s["labels"][:, :, k],
                 "pred": pred_labels[:, :, k], "spacing": volume.spacing, "dice": lab["mean_dice"]}
            )  # fmt: skip
    return summarise(rows), rows, shown


def calibrate(encoder_path: Path, val_cache: Path) -> dict:
    """fit_rms (mm) of the encoder's skeletons on validation hands (crops from the training distribution),
    and on nibabel's test images (brains, phantoms: no hand), for :data:`piano.mri.FIT_RMS_PLAUSIBLE_MM`."""
    from nibabel.testing import data_path

    from model_export.mri import data
    from model_export.mri.train import Store
    from piano.volume import Volume

    model = PianoModel.load()
    fitter = Fitter(model, 10)
    encoder = mri.load_encoder(encoder_path)
    store = Store(val_cache, 128)
    store.ensure(128, None)
    hands = []
    for i in np.flatnonzero(store.get("present") > 0):
        _, pred = mri._run(encoder, data.dequantise(store.get("crop")[i]), "auto", fitter)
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
        _, pred = mri._run(encoder, crop, "auto", fitter)
        others[name] = pred.fit_rms
    return {
        "val_hands_fit_rms_mm": {p: float(np.percentile(hands, p)) for p in (5, 50, 80, 90, 95, 99.5, 100)},
        "no_hand_images_fit_rms_mm": others,
    }


def calibrate_segmentation(
    encoder_path: Path, segnet_path: Path, val_cache: Path, max_hands: int | None = None
) -> dict:
    """:data:`piano.mri.SEGMENTATION_RMS_MAX_MM` from validation hands: per hand the SegNet fit's residual
    and joint error against the encoder's (both sides tried, as the pipeline does); the threshold is the
    residual below which trusting the segmentation gives the lowest mean joint error."""
    from model_export.mri import data
    from model_export.mri.train import Store
    from model_export.mri.train_seg import item_labels, soft_labels
    from piano.mri_refine import segmentation_moments
    from piano.rotations import matrix_to_axis_angle

    model = PianoModel.load()
    layer, fitter = NumpyPiano(model, 10), Fitter(model, 10)
    seg_fit = SegmentationFit(model, fitter)
    encoder, segnet = mri.load_encoder(encoder_path), mri.load_segnet(segnet_path)
    store = Store(val_cache, 128)
    store.ensure(128, None)
    labels = item_labels(layer, model, store, "world")  # the ceiling does not depend on the frame
    mirror = np.array([-1.0, 1.0, 1.0])
    rows = []
    hands = np.flatnonzero(store.get("present") > 0)[:max_hands]
    for i in tqdm(hands, desc="calibrate segmentation", mininterval=5):
        crop = data.dequantise(store.get("crop")[i])
        theta = matrix_to_axis_angle(store.get("rot")[i].astype(np.float64))
        beta, trans = store.get("beta")[i] * mri.BETA_SCALE, store.get("trans")[i] * mri.TRANS_SCALE_MM
        truth = layer(theta[None], beta[None], trans[None]).joints[0]
        mirrored, pred = mri._run(encoder, crop, "auto", fitter)
        fitted = mri.fit_segmentations(segnet, crop, (False, True), seg_fit, pred.theta)
        fits = [(rms, m, fit.joints) for rms, m, fit in fitted]
        enc = layer(pred.theta[None], pred.beta[None], pred.trans[None]).joints[0] * (mirror if mirrored else 1.0)
        row = {"encoder_mm": float(np.linalg.norm(enc - truth, axis=1).mean()), "rms": float("inf")}
        # The ceiling: the same fit to the true bones, averaged into the SegNet's voxels, both sides tried.
        oracle = []
        for mirrored in (False, True):
            shares = soft_labels(mri.mirror_crop(labels[i]) if mirrored else labels[i], mri.SEG_DOWNSAMPLE)
            moments = segmentation_moments(shares, mri.SPACING_MM * mri.SEG_DOWNSAMPLE)
            fit = seg_fit.fit(moments, np.zeros((20, 3)), np.zeros(10))
            oracle.append((fit.data_rms, mirrored, fit.joints))
        rms, mirrored, joints = min(oracle, key=lambda f: f[0])
        row["oracle_mm"] = float(np.linalg.norm(joints * (mirror if mirrored else 1.0) - truth, axis=1).mean())
        row["oracle_side_ok"] = not mirrored
        if fits:
            rms, mirrored, joints = min(fits, key=lambda f: f[0])
            row.update(
                rms=rms, seg_mm=float(np.linalg.norm(joints * (mirror if mirrored else 1.0) - truth, axis=1).mean())
            )
        rows.append(row)

    def hybrid(limit: float) -> float:
        return float(np.mean([r["seg_mm"] if r["rms"] <= limit else r["encoder_mm"] for r in rows]))

    candidates = [0.0, *sorted({r["rms"] for r in rows if np.isfinite(r["rms"])})]  # 0: trust no segmentation
    best = min(candidates, key=hybrid)
    return {
        "val_hands": len(rows),
        "encoder_only_joint_mm": float(np.mean([r["encoder_mm"] for r in rows])),
        "segmentation_where_fitted_joint_mm": float(np.mean([r["seg_mm"] for r in rows if "seg_mm" in r] or [np.nan])),
        "fitted": sum("seg_mm" in r for r in rows),
        "oracle_segmentation_joint_mm": float(np.mean([r["oracle_mm"] for r in rows])),
        "oracle_side_accuracy": float(np.mean([r["oracle_side_ok"] for r in rows])),
        "segmentation_rms_max_mm": round(best, 2),
        "hybrid_joint_mm": hybrid(best),
        "trusted_at_that_limit": sum(r["rms"] <= best for r in rows),
    }


NO_HAND_FILES = ("example4d.nii.gz", "anatomical.nii", "functional.nii", "reoriented_anat_moved.nii",
                 "resampled_anat_moved.nii", "standard.nii.gz", "example_nifti2.nii.gz")  # fmt: skip


def no_hand_check(encoder_path: Path, segnet_path: Path | None = None) -> dict[str, float | None]:
    """Run the whole pipeline on nibabel's own test images (brains, toy volumes): the confidence each got
    (``None``: a hand was reported, which would be a failure)."""
    from nibabel.testing import data_path

    from piano.volume import Volume

    model = PianoModel.load()
    encoder = mri.load_encoder(encoder_path)
    segnet = mri.load_segnet(segnet_path) if segnet_path else None
    out: dict[str, float | None] = {}
    for name in NO_HAND_FILES:
        img = __import__("nibabel").load(Path(data_path) / name)
        arr = np.asarray(img.dataobj)
        try:
            mri.predict(Volume(arr[..., 0] if arr.ndim == 4 else arr, img.affine), encoder, model, segnet=segnet)
            out[name] = None
        except NoHandFoundError as exc:
            out[name] = exc.confidence
    return out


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
        "dice_per_bone": np.nanmean(dice, axis=0).tolist() if found else [],
        "hausdorff_mm": float(np.nanmean([r["hd_mm"] for r in found])) if found else float("nan"),
        "hd95_mm": float(np.nanmean([r["hd95_mm"] for r in found])) if found else float("nan"),
        "seconds_p50": float(np.median([r["seconds"] for r in found])) if found else float("nan"),
        "generator_versions": sorted({r.get("generator_version", "?") for r in found}),
        "refined_by_segmentation": sum(r.get("refinement") == "segmentation" for r in found),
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
        ax.bar(x + (k - 0.5) * 0.4, summary["dice_per_bone"], width=0.4, label=name)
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
    segnet_manifest: dict | None = None,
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
            f" SegNet `models/mri/segnet.onnx` (sha256 `{segnet_manifest.get('sha256', '?')[:16]}...`), trained with"
            f" `{segnet_manifest.get('training_command', '?')}`; the segmentation refined "
            f"{ho['refined_by_segmentation']} of {ho['found']} held-out and {sh['refined_by_segmentation']} of "
            f"{sh['found']} shifted results (the others kept the encoder's estimate)."
            if segnet_manifest
            else " No SegNet: the encoder's estimate, fitted to its regressed joints."
        ),
        "",
        "| metric | held-out (ours) | shifted (ours) | paper (real MRI) | target held-out / shifted |",
        "|---|---|---|---|---|",
        f"| scans (hand found) | {ho['n']} ({ho['found']}) | {sh['n']} ({sh['found']}) | 200-scan test split | |",
        f"| mean per-joint error (mm) | {_fmt(ho['joint_mm'])} | {_fmt(sh['joint_mm'])} | 4.607 (Table 1, PIANO) |"
        " <= 2.5 / <= 4 |",
        f"| median joint error (mm) | {_fmt(ho['joint_median_mm'])} | {_fmt(sh['joint_median_mm'])} | | |",
        f"| PCK AUC 0-50 mm | {_fmt(ho['pck_auc'], 3)} | {_fmt(sh['pck_auc'], 3)} | 0.907 (Table 1) | |",
        f"| mean Dice (20 bones) | {_fmt(ho['dice'], 3)} | {_fmt(sh['dice'], 3)} | 0.717 (Table 2) |"
        " >= 0.85 / >= 0.75 |",
        f"| Hausdorff max, mean over bones (mm) | {_fmt(ho['hausdorff_mm'])} | {_fmt(sh['hausdorff_mm'])} |"
        " 4.02 (Table 2) | |",
        f"| HD95, mean over bones (mm) | {_fmt(ho['hd95_mm'])} | {_fmt(sh['hd95_mm'])} | | <= 2.5 / |",
        f"| side (left/right) accuracy | {_fmt(ho['side_accuracy'], 3)} | {_fmt(sh['side_accuracy'], 3)} | | |",
        f"| pipeline time per scan, p50 (s) | {_fmt(ho['seconds_p50'])} | {_fmt(sh['seconds_p50'])} | | |",
        "",
        "Definitions: joint error = Euclidean distance of the 25 PIANO joints in world mm (including joints outside "
        "a cut FOV); PCK AUC = area under the fraction-of-joints-within-t curve for t in 0..50 mm, divided by 50; "
        "Dice, Hausdorff and HD95 per bone between the predicted bones rasterised in the scan's own grid and the "
        "generator's labels (surface voxels, mm; `model_export/metrics.py`), averaged over bones, then scans. "
        "The paper's Table 1 reports its metric as 'MSE' in mm; we compare it with our mean joint error.",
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
            for k, v in t.items()
        ),
        "",
    ]
    for fig in figures:
        lines += [f"![{fig}]({fig})", ""]
    path = out / "mri_eval.md"
    path.write_text("\n".join(lines))
    return path


def write_segnet_report(out: Path, result: dict, segnet_path: Path) -> Path:
    """``mri_segnet.md``: what the segmentation refinement gives on validation hands (``--calibrate-segnet``)."""
    manifest_path = segnet_path.with_name("segnet.json")
    manifest = json.loads(manifest_path.read_text()) if manifest_path.exists() else {}
    limit = result["segmentation_rms_max_mm"]
    lines = [
        "# MRI refinement by segmentation: validation hands (synthetic)",
        "",
        f"Command: `python -m model_export.mri.evaluate --calibrate-segnet --segnet {segnet_path}`, "
        f"{dt.date.today().isoformat()}. {result['val_hands']} validation hands (`artifacts/mri/cache_val`, data "
        "seed 1, never trained on), crops as the encoder sees them; joints in mm, mean over the 25 joints and "
        "the hands. SegNet: "
        + (
            f"sha256 `{manifest.get('sha256', '?')[:16]}...`, `{manifest.get('training_command', '?')}`, "
            f"{manifest.get('training_steps', '?')} steps, validation Dice on its 6 mm grid "
            f"{manifest.get('validation_dice_crop_grid', float('nan')):.3f}."
            if manifest
            else "no manifest."
        ),
        "",
        "| estimate | mean joint error (mm) |",
        "|---|---:|",
        f"| encoder, fitted to its regressed joints (first pass) | {result['encoder_only_joint_mm']:.2f} |",
        f"| PIANO fitted to the SegNet's segmentation ({result['fitted']} hands with a palm) |"
        f" {result['segmentation_where_fitted_joint_mm']:.2f} |",
        f"| segmentation where its residual is at most {limit:.2f} mm ({result['trusted_at_that_limit']} hands),"
        f" else the encoder | {result['hybrid_joint_mm']:.2f} |",
        f"| PIANO fitted to the *true* bones on the same 6 mm grid (the ceiling of this refinement) |"
        f" {result['oracle_segmentation_joint_mm']:.2f} (side right: {result['oracle_side_accuracy']:.0%}) |",
        "",
        f"Best residual limit: {limit:.2f} mm"
        + (" (0: the segmentation should not be trusted at all)." if limit == 0 else "."),
        "",
    ]
    path = out / "mri_segnet.md"
    path.write_text("\n".join(lines))
    return path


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
    segnet_default = mri.default_segnet_path()
    parser.add_argument(
        "--segnet",
        default=str(segnet_default) if segnet_default.is_file() else "",
        help="the SegNet (default: the committed one if there is one; '' to evaluate without it)",
    )
    parser.add_argument("--cache", type=Path, default=Path("artifacts/mri/eval_cache"), help="'' for none")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    parser.add_argument("--run-dir", type=Path, default=Path("artifacts/mri/run1"), help="training logs to plot")
    parser.add_argument("--examples", type=int, default=3)
    parser.add_argument("--no-manifest", action="store_true", help="do not write metrics into the manifest")
    parser.add_argument("--prepare", action="store_true", help="only generate the cached scans, then exit")
    parser.add_argument(
        "--calibrate", action="store_true", help="fit_rms of validation hands for piano.mri.FIT_RMS_PLAUSIBLE_MM"
    )
    parser.add_argument("--val-cache", type=Path, default=Path("artifacts/mri/cache_val"))
    parser.add_argument(
        "--calibrate-segnet", action="store_true", help="residual limit for piano.mri.SEGMENTATION_RMS_MAX_MM"
    )
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    cache = args.cache if str(args.cache) else None
    segnet_path = Path(args.segnet) if args.segnet else None
    if args.calibrate:
        result = calibrate(args.encoder, args.val_cache)
        hands = result["val_hands_fit_rms_mm"]
        result["fit_rms_plausible_mm"] = [round(hands[95], 2), round(hands[99.5], 2)]
        print(json.dumps(result, indent=1))
        if not args.no_manifest:
            _add_to_manifest(args.encoder.with_name("manifest.json"), "no_hand_calibration", result)
        return
    if args.calibrate_segnet:
        result = calibrate_segmentation(args.encoder, segnet_path, args.val_cache)
        print(json.dumps(result, indent=1))
        print(write_segnet_report(args.out, result, segnet_path))
        if not args.no_manifest:
            _add_to_manifest(segnet_path.with_name("segnet.json"), "rms_calibration", result)
        return
    if args.prepare:
        for name, (first, shifted) in SETS.items():
            for seed in tqdm(range(first, first + args.n), desc=f"prepare {name}", mininterval=10):
                _sample(seed, shifted, cache)
        return
    results, examples = {}, []
    for name in SETS:
        summary, rows, shown = evaluate_set(
            name, args.n, args.encoder, cache, args.examples if not examples else 0, segnet_path
        )
        results[name] = (summary, rows)
        examples += shown
        print(name, json.dumps({k: v for k, v in summary.items() if k != "dice_per_bone"}))
    figures = _figures(args.out, results, examples, args.run_dir if args.run_dir.exists() else None)
    manifest_path = args.encoder.with_name("manifest.json")
    manifest = json.loads(manifest_path.read_text()) if manifest_path.exists() else {}
    command = f"python -m model_export.mri.evaluate --n {args.n}"
    (args.out / "mri_eval.json").write_text(
        json.dumps({name: {"summary": s, "cases": r} for name, (s, r) in results.items()}, indent=1)
    )
    no_hand = no_hand_check(args.encoder, segnet_path)
    print("no hand:", no_hand)
    segnet_manifest_path = segnet_path.with_name("segnet.json") if segnet_path else None
    segnet_manifest = (
        json.loads(segnet_manifest_path.read_text()) if segnet_manifest_path and segnet_manifest_path.exists() else None
    )
    print(write_report(args.out, results, figures, manifest, command, no_hand, segnet_manifest))
    if manifest and not args.no_manifest:
        manifest["metrics"] = {
            name: {k: round(v, 4) for k, v in s.items() if isinstance(v, float)} | {"n": s["n"], "found": s["found"]}
            for name, (s, _) in results.items()
        }
        manifest["metrics"]["evaluation_command"] = command
        manifest_path.write_text(json.dumps(manifest, indent=2) + "\n")


if __name__ == "__main__":
    main()
