"""Quality and speed of the RGB pipeline; writes benchmarks/results/rgb_quality.md.

Run (after set-up built artifacts/rgb/):
``PIANO_MODEL=../shared/piano_model/PIANO_RIGHT_dict.pkl OMP_NUM_THREADS=1 .venv/bin/python benchmarks/rgb_quality.py``
(``--synthetic N``, ``--repeats N``, ``--photos DIR``).

1. Sample photos (and their mirror images): every hand the detector finds is fitted; reported per hand are
   the mean distance between the fit's projected keypoints and the detected keypoints (pixels, and scaled
   to a 256 px hand box: the keypoints' bounding square), the largest joint-angle excess over the anatomical
   limits, and whether every bone length lies inside the range of PIANO hands under the beta prior
   (0.1 to 99.9 percentile of bone lengths for beta_k ~ N(0, sigma_k^2), the fit's beta prior).
2. Synthetic hands (:mod:`model_export.rgb.synth_keypoints`): random shapes and poses in front of a camera,
   with detector-like noise on the 2D and metric keypoints; the regressor plus refinement (the pipeline
   after detection) recovers beta, theta and the placement. Joint errors: root-aligned (the hand's pose and
   shape, what a monocular photo determines), and in the camera (which adds the depth error from the
   size/distance ambiguity). Beta errors in units of the prior's sigma.
3. Speed: ``piano.rgb.predict`` (detection, lift, fit, label image, overlay) on a 1-megapixel photo with one
   hand, onnxruntime and numpy on one thread; wall-clock p50/p90 after warm-up. The machine is shared with
   other jobs: the 1-minute load average is recorded.
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import platform
import statistics
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from PIL import Image, ImageOps

from model_export.machine import cpu_description
from model_export.rgb.synth_keypoints import HandSampler
from piano.anatomy import limit_excess, theta_to_angles
from piano.errors import NoHandFoundError
from piano.fitting import Fitter
from piano.lbs import NumpyPiano
from piano.model import PianoModel
from piano.rgb import pipeline as rgb
from piano.rgb.detect import detect_hands
from piano.rgb.fit import (
    DetectorNoise,
    fit_keypoints,
    joint_sigma_mm,
    keypoint_residual,
    reprojection_error_px,
)
from piano.rgb.lift import lift

ROOT = Path(__file__).resolve().parents[1]
TARGET_REPROJ_PX_AT_256 = 6.0
TARGET_JOINT_MM = 3.0
TARGET_SPEED_MS = 100.0


def bone_length_ranges(model: PianoModel, sigma: np.ndarray, n: int = 5000, seed: int = 0) -> tuple[np.ndarray, ...]:
    """(low, high) per bone length of rest hands with beta_k ~ N(0, sigma_k^2): 0.1 and 99.9 percentiles."""
    layer = NumpyPiano(model, 10)
    beta = np.random.default_rng(seed).normal(0.0, sigma, size=(n, 10))
    joints = layer(np.zeros((n, 20, 3)), beta, with_vertices=False).joints
    lengths = np.linalg.norm(joints[:, 1:] - joints[:, model.parents[1:]], axis=-1)
    return np.percentile(lengths, 0.1, axis=0), np.percentile(lengths, 99.9, axis=0)


def bone_lengths(model: PianoModel, layer: NumpyPiano, beta: np.ndarray) -> np.ndarray:
    joints = layer(np.zeros((1, 20, 3)), beta[None], with_vertices=False).joints[0]
    return np.linalg.norm(joints[1:] - joints[model.parents[1:]], axis=-1)


def photo_rows(photos: list[Path], models, model, ctx, ranges, out_dir: Path) -> list[dict]:
    layer = NumpyPiano(model, 10)
    rows = []
    for path in photos:
        raw = Image.open(path)
        exif = raw.getexif()
        image = ImageOps.exif_transpose(raw).convert("RGB")
        for mirrored in (False, True):
            img = ImageOps.mirror(image) if mirrored else image
            arr = np.asarray(img)
            name = path.stem + (" (mirrored)" if mirrored else "")
            try:
                hands = rgb.predict(arr, models, model, exif=exif, context=ctx)
            except NoHandFoundError:
                rows.append({"photo": name, "hand": "none detected"})
                continue
            Image.fromarray(rgb.draw_overlay(arr, hands, model, ctx)).save(
                out_dir / f"overlay_{path.stem}{'_mirrored' if mirrored else ''}.png"
            )
            for k, h in enumerate(hands):
                lengths = bone_lengths(model, layer, h.beta)
                inside = bool(np.all((lengths >= ranges[0]) & (lengths <= ranges[1])))
                rows.append(
                    {
                        "photo": name,
                        "hand": f"{k + 1}: {h.side} ({h.confidence:.2f})",
                        "box": h.extras["hand_box_px"],
                        "px": h.extras["reprojection_error_px"],
                        "px256": h.extras["reprojection_error_px_at_256"],
                        "limit": h.extras["anatomy"]["joint_limit_excess_deg_max"],
                        "beta": h.extras["anatomy"]["beta_over_sigma_max"],
                        "bones_ok": inside,
                        "depth": float(h.joints[0, 2]),
                        "focal": h.extras["camera"]["focal_source"],
                    }
                )
    return rows


def detector_consistency(photos: list[Path], models) -> list[dict]:
    """How far the detector's keypoints move between a photo and its mirror image, per hand found in both.

    The mirror image shows the network another input of the same hand (a left hand instead of a right one),
    so half the squared difference estimates the noise of one detection, less whatever error the two share:
    a lower bound on the detector's noise, to set against :class:`DetectorNoise`. Per hand: RMS of the 2D
    difference over the hand box (pixels mapped back), of the 3D difference per camera axis after the best
    scale (mm, x mirrored back), and the ratio of the two estimates' sizes.
    """
    rows = []
    for path in photos:
        image = ImageOps.exif_transpose(Image.open(path)).convert("RGB")
        width = image.size[0]
        plain = detect_hands(np.asarray(image), models.palm, models.landmarks, refine_roi=False)  # as rgb.predict
        mirror = detect_hands(np.asarray(ImageOps.mirror(image)), models.palm, models.landmarks, refine_roi=False)
        for hand in plain:
            px, world = hand.keypoints_px, hand.world_m * 1000.0
            box = float((px.max(0) - px.min(0)).max())
            back = [(np.c_[width - 1 - m.keypoints_px[:, 0], m.keypoints_px[:, 1]], m.world_m * 1000.0) for m in mirror]
            matches = [(q, w * np.array([-1.0, 1.0, 1.0])) for q, w in back
                       if np.linalg.norm(q.mean(0) - px.mean(0)) < 0.3 * box]  # fmt: skip
            if not matches:
                continue
            px2, world2 = matches[0]
            a, b = world - world.mean(0), world2 - world2.mean(0)
            scale = float(np.linalg.norm(b) / np.linalg.norm(a))
            rows.append({
                "photo": path.stem, "box": box, "d2": float(np.sqrt(np.mean((px2 - px) ** 2)) / box),
                "d3": np.sqrt(np.mean((b - a * scale) ** 2, axis=0)), "scale": scale,
            })  # fmt: skip
    return rows


def measured_noise(consistency: list[dict]) -> DetectorNoise | None:
    """The :func:`detector_consistency` lower bounds as a noise model (x and y pooled across the image)."""
    if not consistency:
        return None
    d3 = np.sqrt(np.mean([r["d3"] ** 2 for r in consistency], axis=0) / 2)
    return DetectorNoise(
        sigma_2d=float(np.sqrt(np.mean([r["d2"] ** 2 for r in consistency]) / 2)),
        sigma_xy=float(np.sqrt(np.mean(d3[:2] ** 2))),
        sigma_z=float(d3[2]),
        sigma_scale=float(np.sqrt(np.mean([np.log(r["scale"]) ** 2 for r in consistency]) / 2)),
    )


def procrustes_error(pred: np.ndarray, true: np.ndarray) -> float:
    """Mean joint distance after the best rotation + translation (no scale)."""
    a, b = pred - pred.mean(0), true - true.mean(0)
    u, _, vt = np.linalg.svd(a.T @ b)
    d = np.sign(np.linalg.det(u @ vt))
    r = u @ np.diag([1.0, 1.0, d]) @ vt
    return float(np.linalg.norm(a @ r - b, axis=1).mean())


def root_aligned_error(pred: np.ndarray, true: np.ndarray) -> float:
    """Mean joint distance (mm) with both hands' root joints (carpal) put at the origin."""
    return float(np.linalg.norm((pred - pred[0]) - (true - true[0]), axis=1).mean())


def synthetic(models, model, ctx, n: int, seed: int, bound: int) -> dict:
    """The pipeline after detection on ``n`` synthetic hands; the posterior-mean bound on the first ``bound``."""
    kmap = models.keypoint_map
    sampler = HandSampler(model, kmap, DetectorNoise())
    hands = sampler.sample(np.random.default_rng(seed), n, scene=True)
    camera = hands.camera
    init = lift(hands.world_noisy, hands.keypoints_px, camera, models.lift, ctx.fitter.frames)
    layer = ctx.fitter.layer
    sigma = ctx.fitter.beta_sigma
    keys = ("root", "pa", "cam", "init_root", "px256", "limit", "from_truth", "data_only", "bound_map", "bound")
    m: dict[str, list[float]] = {k: [] for k in keys}
    beta_err = []
    fits, z, sigmas = [], [], []
    t0 = time.perf_counter()
    for k in range(n):
        fit = fit_keypoints(ctx.fitter, kmap, camera, hands.keypoints_px[k], hands.world_noisy[k],
                            init.theta[k], init.beta[k], ctx.noise)  # fmt: skip
        fits.append(fit)
        true = hands.joints[k]
        joint_sigma = joint_sigma_mm(ctx.fitter, kmap, camera, hands.keypoints_px[k], hands.world_noisy[k], fit,
                                     ctx.noise)  # fmt: skip
        z.append((fit.joints - true) / joint_sigma)
        sigmas.append(joint_sigma)
        m["root"].append(root_aligned_error(fit.joints, true))
        m["pa"].append(procrustes_error(fit.joints, true))
        m["cam"].append(float(np.linalg.norm(fit.joints - true, axis=1).mean()))
        j0 = layer(init.theta[k][None], init.beta[k][None], with_vertices=False).joints[0]
        m["init_root"].append(root_aligned_error(j0, true))
        px = hands.keypoints_px[k]
        box = float((px.max(0) - px.min(0)).max())
        m["px256"].append(float(reprojection_error_px(kmap, camera, fit.joints, px).mean() * 256 / box))
        beta_err.append(np.abs(fit.beta - hands.beta[k]) / sigma)
        m["limit"].append(
            float(np.degrees(limit_excess(theta_to_angles(ctx.fitter.frames, fit.theta), ctx.fitter.limits).max()))
        )
    seconds = time.perf_counter() - t0
    beta_err = np.array(beta_err)
    z = np.abs(np.array(z))  # [n, 25, 3] errors over the fit's sigma
    # The same fit started at the true hand: whether the regressor's start decides where the fit ends.
    # And what the noisy keypoints alone pin down: started at the truth, without the pose prior (joint limits and
    # the beta prior only), so near the truth the maximum-likelihood hand.
    free = Fitter(model, priors=replace(ctx.fitter.priors, pose_weight=0.0))
    for k in range(n):
        args = (kmap, camera, hands.keypoints_px[k], hands.world_noisy[k], hands.theta[k], hands.beta[k], ctx.noise)
        true = hands.joints[k]
        m["from_truth"].append(root_aligned_error(fit_keypoints(ctx.fitter, *args, max_iter=30).joints, true))
        m["data_only"].append(root_aligned_error(fit_keypoints(free, *args, max_iter=30).joints, true))
    rng = np.random.default_rng(seed + 1)
    for k in range(min(bound, n)):
        residual = keypoint_residual(kmap, camera, hands.keypoints_px[k], hands.world_noisy[k], ctx.noise)
        mean = posterior_mean_joints(ctx.fitter, residual, fits[k], rng)
        m["bound"].append(root_aligned_error(mean, hands.joints[k]))
        m["bound_map"].append(m["root"][k])
    return {
        "n": n,
        "root_mm_mean": float(np.mean(m["root"])),
        "root_mm_median": float(np.median(m["root"])),
        "pa_mm_mean": float(np.mean(m["pa"])),
        "cam_mm_mean": float(np.mean(m["cam"])),
        "cam_mm_median": float(np.median(m["cam"])),
        "init_root_mm_mean": float(np.mean(m["init_root"])),
        "from_truth_root_mm_mean": float(np.mean(m["from_truth"])),
        "data_only_root_mm_mean": float(np.mean(m["data_only"])),
        "bound_n": len(m["bound"]),
        "bound_root_mm_mean": float(np.mean(m["bound"])) if m["bound"] else float("nan"),
        "bound_fit_root_mm_mean": float(np.mean(m["bound_map"])) if m["bound"] else float("nan"),
        "px256_mean": float(np.mean(m["px256"])),
        "beta_err_sigma_mean": beta_err.mean(axis=0),
        "beta_within_sigma": float((beta_err <= 1.0).mean()),
        "beta0_within_sigma": float((beta_err[:, 0] <= 1.0).mean()),
        "limit_deg_max": float(np.max(m["limit"])),
        "z_rms": np.sqrt(np.mean(z**2, axis=(0, 1))),
        "within_95": np.mean(z <= 1.96, axis=(0, 1)),
        "sigma_median": np.median(np.concatenate(sigmas), axis=0),
        "fit_ms_mean": seconds / n * 1000,
    }


def posterior_mean_joints(fitter: Fitter, residual, fit, rng: np.random.Generator, chains: int = 64,
                          steps: int = 400, burn: int = 150) -> np.ndarray:  # fmt: skip
    """Posterior mean of the root-relative joints ``[25, 3]`` under the fit's own model, by Metropolis sampling.

    The fit's whole residual (whitened data term and priors) is the negative log posterior; random-walk
    Metropolis chains start at the fit (the maximum a posteriori hand) with proposals shaped by the inverse
    Gauss-Newton Hessian there (scaled for a ~30% acceptance). The mean of the root-relative joints over the
    samples minimises the expected squared joint error: no estimator using the same model does better on
    average, which is what makes it a bound.
    """
    problem = fitter.objective(fitter.posed(residual), theta=fit.theta, beta=fit.beta, trans=fit.trans)
    x0 = problem.x0
    jac = problem.jacobian()
    cov = np.linalg.inv(jac.T @ jac + 1e-6 * np.eye(x0.size))
    chol = np.linalg.cholesky(cov) * (2.38 / np.sqrt(x0.size) * 0.8)
    x = np.repeat(x0[None], chains, axis=0)
    logp = -0.5 * (problem.residuals(x) ** 2).sum(axis=1)
    kept = []
    for step in range(steps):
        proposal = x + rng.normal(size=x.shape) @ chol.T
        logp_new = -0.5 * (problem.residuals(proposal) ** 2).sum(axis=1)
        accept = np.log(rng.random(chains)) < logp_new - logp
        x[accept], logp[accept] = proposal[accept], logp_new[accept]
        if step >= burn and step % 4 == 0:
            kept.append(x.copy())
    theta, beta, trans, _ = problem.unpack(np.concatenate(kept))
    joints = fitter.layer(theta, beta, trans, with_vertices=False).joints
    return (joints - joints[:, :1]).mean(axis=0)


def _timed(fn, repeats: int) -> tuple[list[float], list[float]]:
    """(wall ms, process CPU ms) per call, each sorted."""
    wall, cpu = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        fn()
        wall.append((time.perf_counter() - t) * 1000)
        cpu.append((time.process_time() - c) * 1000)
    return sorted(wall), sorted(cpu)


def _lift_fit_error(models, model, ctx, noise: DetectorNoise, n: int, seed: int, fit_noise: DetectorNoise) -> float:
    """Root-aligned mean joint error (mm) of lift + fit (whitened by ``fit_noise``) on ``n`` synthetic hands
    under ``noise``."""
    hands = HandSampler(model, models.keypoint_map, noise).sample(np.random.default_rng(seed), n, scene=True)
    init = lift(hands.world_noisy, hands.keypoints_px, hands.camera, models.lift, ctx.fitter.frames)
    err = []
    for k in range(n):
        fit = fit_keypoints(ctx.fitter, models.keypoint_map, hands.camera, hands.keypoints_px[k],
                            hands.world_noisy[k], init.theta[k], init.beta[k], fit_noise)  # fmt: skip
        err.append(root_aligned_error(fit.joints, hands.joints[k]))
    return float(np.mean(err))


def noise_sensitivity(models, model, ctx, n: int, seed: int, factors=(0.75, 0.5)) -> dict[float, float]:
    """Root-aligned error with every term of the benchmark's noise scaled by each factor (same hands), the fit
    knowing the detector's noise."""
    scaled = [ctx.noise.scaled(f) for f in factors]
    return {f: _lift_fit_error(models, model, ctx, nz, n, seed, nz) for f, nz in zip(factors, scaled, strict=True)}


# Which detector error costs what: the benchmark's noise with one kind of error removed at a time.
ABLATIONS = {
    "no 2D keypoint noise": {"sigma_2d": 0.0},
    "no per-keypoint metric noise": {"sigma_xy": 0.0, "sigma_z": 0.0},
    "no metric scale error": {"sigma_scale": 0.0},
    "no noise at all": {"sigma_2d": 0.0, "sigma_xy": 0.0, "sigma_z": 0.0, "sigma_scale": 0.0},
}


def noise_ablation(models, model, ctx, n: int, seed: int) -> dict[str, float]:
    """Root-aligned error with each kind of detector error of :data:`ABLATIONS` removed (same hands); the fit
    still assumes the benchmark's noise."""
    return {
        name: _lift_fit_error(models, model, ctx, replace(ctx.noise, **zeroed), n, seed, ctx.noise)
        for name, zeroed in ABLATIONS.items()
    }


def speed(models, model, ctx, photo: Path, repeats: int) -> dict:
    image = ImageOps.exif_transpose(Image.open(photo)).convert("RGB")
    w, h = image.size
    s = (1_000_000 / (w * h)) ** 0.5
    image = image.resize((round(w * s), round(h * s)), Image.Resampling.LANCZOS)
    arr = np.asarray(image)
    hands = rgb.predict(arr, models, model, context=ctx)
    for _ in range(2):
        rgb.predict(arr, models, model, context=ctx)
    stages = {
        "full": lambda: rgb.predict(arr, models, model, context=ctx),
        "no_render": lambda: rgb.predict(arr, models, model, context=ctx, render=False),
        "detect": lambda: rgb.detect_hands(arr, models.palm, models.landmarks),
    }
    out = {"size": f"{arr.shape[1]}x{arr.shape[0]}", "hands": len(hands), "repeats": repeats}
    for name, fn in stages.items():
        wall, cpu = _timed(fn, repeats)
        out[name] = {
            "p50": statistics.median(wall),
            "p90": wall[int(0.9 * (len(wall) - 1))],
            "min": wall[0],
            "cpu_p50": statistics.median(cpu),
        }
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--photos", type=Path, default=ROOT.parent / "shared" / "hand_photos")
    parser.add_argument("--artifacts", type=Path, default=ROOT / "artifacts" / "rgb")
    parser.add_argument("--synthetic", type=int, default=300)
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--seed", type=int, default=12345)
    parser.add_argument("--bound", type=int, default=100, help="synthetic hands given the posterior-mean bound")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "rgb_quality.md")
    args = parser.parse_args()
    load = os.getloadavg()[0]
    model = PianoModel.load()
    models = rgb.load_models(args.artifacts, intra_threads=1)
    ctx = rgb.RgbContext(model)
    ranges = bone_length_ranges(model, ctx.fitter.beta_sigma)
    photos = sorted(p for p in args.photos.iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png"))
    overlay_dir = args.artifacts / "bench_overlays"
    overlay_dir.mkdir(parents=True, exist_ok=True)
    rows = photo_rows(photos, models, model, ctx, ranges, overlay_dir)
    consistency = detector_consistency(photos, models)
    syn = synthetic(models, model, ctx, args.synthetic, args.seed, args.bound)
    sensitivity = noise_sensitivity(models, model, ctx, args.synthetic, args.seed)
    ablation = noise_ablation(models, model, ctx, args.synthetic, args.seed)
    measured = measured_noise(consistency)
    measured_err = None
    if measured:  # the synthetic hands again, with the noise the photos show at least
        measured_err = _lift_fit_error(models, model, ctx, measured, args.synthetic, args.seed, measured)
    sp = speed(models, model, ctx, photos[-1], args.repeats)

    fitted = [r for r in rows if "px" in r]
    lines = [
        "# RGB path: quality and speed",
        "",
        f"Measured {dt.date.today().isoformat()} with `benchmarks/rgb_quality.py` on "
        f"{cpu_description()} "
        f"({os.cpu_count()} cores, CPython {platform.python_version()}, numpy {np.__version__}); onnxruntime and numpy "
        f"on one thread. 1-minute load average at the start: {load:.1f} (other jobs share the machine). Detector: "
        "MediaPipe Hands 0.10.14 palm_detection_full + hand_landmark_full converted to ONNX; regressor "
        "`models/rgb/keypoint_lift.onnx`; keypoint map `models/rgb/keypoint_map.json`.",
        "",
        "## Sample photos (target: every detected hand within 6 px mean at a 256 px hand box, anatomy inside limits)",
        "",
        "Reprojection: mean distance between the fit's projected keypoints and the detector's 21 keypoints. "
        "Joint limits: largest excess of a fitted anatomical angle over its range (0 = inside). Bones: every bone "
        "length inside the PIANO range under the beta prior. Depth: the carpal joint's distance (mm) with the focal "
        "length shown. Overlays are written to artifacts/rgb/bench_overlays/ (not committed).",
        "",
        "| photo | hand: side (presence) | hand box px | reproj. px | reproj. px at 256 | joint-limit excess deg "
        "| max abs beta/sigma | bones in range | depth mm | focal length |",
        "|---|---|---:|---:|---:|---:|---:|---|---:|---|",
    ]  # fmt: skip
    for r in rows:
        if "px" not in r:
            lines.append(f"| {r['photo']} | {r['hand']} | | | | | | | | |")
            continue
        lines.append(
            f"| {r['photo']} | {r['hand']} | {r['box']:.0f} | {r['px']:.2f} | {r['px256']:.2f} | {r['limit']:.2f} | "
            f"{r['beta']:.2f} | {'yes' if r['bones_ok'] else 'NO'} | {r['depth']:.0f} | {r['focal']} |"
        )
    if fitted:
        worst = max(r["px256"] for r in fitted)
        ok = all(r["px256"] <= TARGET_REPROJ_PX_AT_256 and r["limit"] <= 1.0 and r["bones_ok"] for r in fitted)
        lines += ["", f"{len(fitted)} fitted hands; worst reprojection at 256 px: {worst:.2f} px; "
                      f"target met: {'yes' if ok else 'NO'}."]  # fmt: skip
    nz = DetectorNoise()
    lines += [
        "",
        "## The detector's noise on the sample photos (a lower bound)",
        "",
        "Each hand found in a photo and in its mirror image: how far the two detections differ (2D: RMS over the "
        "hand box, pixels mapped back; 3D: RMS per camera axis after the best scale, x mirrored back; the ratio of "
        "their sizes). Half the squared difference estimates one detection's noise, without the errors both "
        "share, so these are lower bounds for the noise model below.",
        "",
        "| photo | hand box px | 2D difference, % of box | 3D difference x / y / depth mm | size ratio |",
        "|---|---:|---:|---:|---:|",
        *[f"| {r['photo']} | {r['box']:.0f} | {r['d2'] * 100:.2f} | {' / '.join(f'{v:.1f}' for v in r['d3'])} | "
          f"{r['scale']:.3f} |" for r in consistency],
    ]  # fmt: skip
    if measured:
        lines += [
            "",
            f"One detection's noise, at least: 2D {measured.sigma_2d * 100:.2f}% of the box, 3D "
            f"{measured.sigma_xy:.1f} mm across (x and y pooled) / {measured.sigma_z:.1f} mm in depth, size "
            f"{measured.sigma_scale * 100:.1f}%; the noise model: {nz.sigma_2d * 100:g}%, {nz.sigma_xy:g} / "
            f"{nz.sigma_z:g} mm, {nz.sigma_scale * 100:g}%. The synthetic hands below with this measured noise "
            f"instead (the fit whitened by it): {measured_err:.2f} mm root-aligned.",
        ]  # fmt: skip
    b = syn["beta_err_sigma_mean"]
    lines += [
        "",
        f"## Synthetic hands (target: joints within {TARGET_JOINT_MM:g} mm mean, beta within the prior's spread)",
        "",
        f"{syn['n']} random right hands (beta uniform in +-(500, 300, 200, ...), poses inside the joint limits, "
        "palm or back towards the camera tilted up to 60 degrees), 250-650 mm from the camera of a 1000x750 photo "
        f"(28 mm equiv.). Noise: 2D keypoints sigma {nz.sigma_2d * 100:g}% of the hand box (about "
        f"{nz.sigma_2d * 256:.1f} px at 256 px), metric keypoints sigma {nz.sigma_xy:g} mm (x, y) / "
        f"{nz.sigma_z:g} mm (depth) per keypoint and a "
        f"per-hand scale error of {nz.sigma_scale * 100:g}%. Beta errors in units of the fit's prior sigma per "
        f"component ({', '.join(f'{v:.0f}' for v in ctx.fitter.beta_sigma)}: the spread of the uniform shapes).",
        "",
        "The fit (`piano.rgb.fit`) is the maximum a posteriori hand: residuals whitened by this noise model "
        "(the detector's scale error profiled out), the pose prior `piano.anatomy.PosePrior` and a beta prior with "
        "the shapes' spread; the regressor's estimate is where it starts.",
        "",
        "| metric | value |",
        "|---|---:|",
        f"| joints, root-aligned, mean (mm) | {syn['root_mm_mean']:.2f} |",
        f"| joints, root-aligned, median (mm) | {syn['root_mm_median']:.2f} |",
        f"| joints, rigidly aligned (rotation + translation), mean (mm) | {syn['pa_mm_mean']:.2f} |",
        f"| joints in the camera, mean (mm) | {syn['cam_mm_mean']:.2f} |",
        f"| joints in the camera, median (mm) | {syn['cam_mm_median']:.2f} |",
        f"| regressor alone (before refinement), root-aligned, mean (mm) | {syn['init_root_mm_mean']:.2f} |",
        f"| the fit started at the true hand instead of the regressor's estimate, root-aligned, mean (mm) "
        f"| {syn['from_truth_root_mm_mean']:.2f} |",
        f"| keypoints alone: the fit started at the true hand without the pose prior, root-aligned, mean "
        f"(mm) | {syn['data_only_root_mm_mean']:.2f} |",
        f"| bound: posterior mean of the fit's model (Metropolis sampling), first {syn['bound_n']} hands, "
        f"root-aligned, mean (mm) | {syn['bound_root_mm_mean']:.2f} |",
        f"| the fit on the same {syn['bound_n']} hands, root-aligned, mean (mm) "
        f"| {syn['bound_fit_root_mm_mean']:.2f} |",
        f"| reprojection at 256 px (px) | {syn['px256_mean']:.2f} |",
        f"| mean abs beta error / sigma, per component | {', '.join(f'{v:.2f}' for v in b)} |",
        f"| beta components within 1 sigma (all / beta0) | {syn['beta_within_sigma'] * 100:.0f}% / "
        f"{syn['beta0_within_sigma'] * 100:.0f}% |",
        f"| largest joint-limit excess (deg) | {syn['limit_deg_max']:.2f} |",
        f"| joint sigma (`joint_sigma_mm`), median, camera x / y / depth (mm) | "
        f"{' / '.join(f'{v:.1f}' for v in syn['sigma_median'])} |",
        f"| errors over sigma, root mean square, x / y / depth (1 = calibrated) | "
        f"{' / '.join(f'{v:.2f}' for v in syn['z_rms'])} |",
        f"| errors within 1.96 sigma, x / y / depth (95% = calibrated) | "
        f"{' / '.join(f'{v * 100:.1f}%' for v in syn['within_95'])} |",
        f"| lift + fit + sigma time per hand (ms) | {syn['fit_ms_mean']:.1f} |",
        "",
        f"Joints within {TARGET_JOINT_MM:g} mm: root-aligned {syn['root_mm_mean']:.2f} mm "
        f"({'met' if syn['root_mm_mean'] <= TARGET_JOINT_MM else 'NOT met'}), "
        f"rigidly aligned {syn['pa_mm_mean']:.2f} mm "
        f"({'met' if syn['pa_mm_mean'] <= TARGET_JOINT_MM else 'NOT met'}). Beta within the prior's spread (mean error "
        f"below one sigma in every component): {'met' if np.all(b < 1.0) else 'NOT met'}.",
        "",
        f"What the noise allows: the posterior mean of the fit's model minimises the expected squared joint error, "
        f"so no estimator that uses these priors and this noise model does better on average; on the first "
        f"{syn['bound_n']} hands it is {syn['bound_root_mm_mean']:.2f} mm root-aligned against the fit's "
        f"{syn['bound_fit_root_mm_mean']:.2f} mm. (The fit's priors approximate the generator's: Gaussian shapes of "
        "the same spread for the uniform ones, the hand's curl profiled instead of integrated, soft joint limits, no "
        "prior on the view.) Without the pose prior the keypoints alone give "
        f"{syn['data_only_root_mm_mean']:.2f} mm.",
        "",
        "With less detector noise (every noise term above scaled, same seed, the fit whitened by the scaled noise), "
        "root-aligned mean: "
        + ", ".join([f"x1: {syn['root_mm_mean']:.2f} mm"] + [f"x{f:g}: {e:.2f} mm" for f, e in sensitivity.items()])
        + ".",
        "",
        "One kind of detector error removed at a time (same hands, the fit still assuming the full noise), "
        "root-aligned mean: "
        + ", ".join(f"{name}: {e:.2f} mm" for name, e in ablation.items())
        + ". Without noise the remaining error is the priors': a fit that assumes noisy keypoints trusts them less "
        "than it could.",
        "",
        f"## Speed (target: p50 under {TARGET_SPEED_MS:g} ms for a 1-megapixel photo with one hand)",
        "",
        f"`piano.rgb.predict` on {photos[-1].name} resized to {sp['size']} ({sp['hands']} hand), {sp['repeats']} calls "
        "each after warm-up. Wall-clock times depend on what else runs on the 2 cores (see the load average); the "
        "process CPU time of the same calls (all work is on one thread) is what the call costs on an idle core.",
        "",
        "| stage | wall p50 ms | wall p90 ms | wall min ms | CPU p50 ms |",
        "|---|---:|---:|---:|---:|",
        *[
            f"| {label} | {sp[key]['p50']:.1f} | {sp[key]['p90']:.1f} | {sp[key]['min']:.1f} | "
            f"{sp[key]['cpu_p50']:.1f} |"
            for key, label in (
                ("full", "whole pipeline (detection, lift, fit, label image, overlay)"),
                ("no_render", "without label image and overlay"),
                ("detect", "detection only (palm + landmarks)"),
            )
        ],
        "",
    ]  # fmt: skip
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
