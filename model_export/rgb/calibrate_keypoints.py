"""Calibrate the PIANO-joint -> detector-keypoint map (:mod:`piano.rgb.keypoint_map`) on real photos.

    python -m model_export.rgb.calibrate_keypoints --photos ../shared/hand_photos --out models/rgb/keypoint_map.json

Data: the detector's metric ("world") keypoints of every hand found in the photos and in lightly augmented
copies (mirrored, rotated +-12 degrees, scaled 0.8): the copies do not add hands, they average the
detector's jitter. Left hands are mirrored to right hands.

Alternating least squares, a few rounds:

1. with the current map, fit PIANO (pose, beta) to each hand's centred metric keypoints (:class:`Fitter`);
2. with those joints fixed, solve the map's scalars linearly (keypoints are affine in them), with a ridge
   ``lambda * (s - s_default)`` that keeps poorly determined scalars near the anatomical defaults.

The photos themselves are not stored; the JSON records their file names, counts and residuals.
"""

from __future__ import annotations

import argparse
import datetime as dt
import math
import sys
from pathlib import Path

import numpy as np
from PIL import Image, ImageOps

from piano.anatomy import angles_to_theta
from piano.fitting import Fitter, Priors
from piano.model import PianoModel
from piano.rgb.detect import detect_hands
from piano.rgb.keypoint_map import DEFAULT_PARAMS, PARAM_NAMES, KeypointMap, param_design
from piano.rgb.lift import palm_frame
from piano.rotations import axis_angle_to_matrix, matrix_to_axis_angle
from piano.runtime import OnnxModel

RIDGE = 2000.0  # mm^2 per unit of a scalar: a scalar moves off its default only when ~50 keypoints agree


def _augmented(image: Image.Image) -> list[tuple[Image.Image, bool]]:
    """(image, mirrored) variants."""
    out = [(image, False), (ImageOps.mirror(image), True)]
    for angle in (-12, 12):
        out.append((image.rotate(angle, resample=Image.Resampling.BILINEAR, expand=True), False))
    w, h = image.size
    out.append((image.resize((int(w * 0.8), int(h * 0.8)), Image.Resampling.BILINEAR), False))
    return out


def collect_world_keypoints(photos: list[Path], artifacts: Path) -> tuple[list[np.ndarray], list[str]]:
    """Right-hand metric keypoints ``[21, 3]`` mm of every detection in the photos and their variants."""
    palm = OnnxModel(artifacts / "palm_detection_full.onnx", intra_threads=1)
    landmarks = OnnxModel(artifacts / "hand_landmark_full.onnx", intra_threads=1)
    hands, names = [], []
    for path in photos:
        image = ImageOps.exif_transpose(Image.open(path)).convert("RGB")
        for variant, _mirrored in _augmented(image):
            for hand in detect_hands(np.asarray(variant), palm, landmarks, refine_roi=False):
                world = hand.world_m * 1000.0
                if hand.side == "left":  # mirrored copies hold left hands: back to right hands
                    world = world * np.array([-1.0, 1.0, 1.0])
                hands.append(world)
                names.append(path.name)
    return hands, names


def _initial_theta(fitter: Fitter, target: np.ndarray, kmap: KeypointMap) -> np.ndarray:
    """Rest pose turned so that its palm frame matches the target's."""
    rest = fitter.layer(np.zeros((1, 20, 3)), None, np.zeros((1, 3)), with_vertices=False).joints[0]
    r = palm_frame(target) @ palm_frame(kmap(rest)).T
    return angles_to_theta(fitter.frames, np.zeros((19, 3)), matrix_to_axis_angle(r))


def _starts(theta: np.ndarray, n: int = 4, spread: float = 0.5) -> list[np.ndarray]:
    """``theta`` and ``n`` copies with the global rotation perturbed (fixed seed: reproducible)."""
    rng = np.random.default_rng(0)
    out = [theta]
    for _ in range(n):
        t = theta.copy()
        t[0] = matrix_to_axis_angle(axis_angle_to_matrix(theta[0]) @ axis_angle_to_matrix(rng.normal(size=3) * spread))
        out.append(t)
    return out


def fit_hands(fitter: Fitter, kmap: KeypointMap, hands: list[np.ndarray]) -> tuple[list[np.ndarray], float]:
    """Fit PIANO to each hand's centred keypoints; (joints per hand, RMS residual mm)."""
    joints, sq, count = [], 0.0, 0
    for target in hands:
        centred = target - target.mean(axis=0)

        def residual(j: np.ndarray, _v: np.ndarray | None, centred=centred) -> np.ndarray:
            pts = kmap(j)
            return (pts - pts.mean(axis=1, keepdims=True) - centred).reshape(len(j), -1)

        # several starts: from a single start the fitter's trust region sometimes collapses early
        starts = _starts(_initial_theta(fitter, target, kmap))
        res = min((fitter.fit(residual, theta=t, max_iter=80) for t in starts), key=lambda r: r.data_rms)
        joints.append(res.joints)
        r = residual(res.joints[None], None)
        sq += float((r**2).sum())
        count += r.size // 3
    return joints, math.sqrt(sq / max(count, 1))


def solve_params(joints: list[np.ndarray], hands: list[np.ndarray], ridge: float = RIDGE) -> dict[str, float]:
    """Least-squares scalars of the map given fitted joints (keypoints centred per hand)."""
    rows, rhs = [], []
    for j, target in zip(joints, hands, strict=True):
        base, design = param_design(j)  # [21, 3], [21, 3, P]
        base_c = base - base.mean(axis=0)
        design_c = design - design.mean(axis=0)
        rows.append(design_c.reshape(-1, len(PARAM_NAMES)))
        rhs.append((target - target.mean(axis=0) - base_c).reshape(-1))
    a, b = np.concatenate(rows), np.concatenate(rhs)
    s0 = np.array([DEFAULT_PARAMS[k] for k in PARAM_NAMES])
    lhs = a.T @ a + ridge * np.eye(len(s0))
    s = np.linalg.solve(lhs, a.T @ b + ridge * s0)
    return {k: float(v) for k, v in zip(PARAM_NAMES, s, strict=True)}


def calibrate(photos: list[Path], artifacts: Path, model: PianoModel, rounds: int = 6) -> KeypointMap:
    hands, names = collect_world_keypoints(photos, artifacts)
    if not hands:
        raise SystemExit("no hands found in the calibration photos")
    fitter = Fitter(model, 10, Priors())
    kmap = KeypointMap.default()
    history = []
    for k in range(rounds):
        joints, rms = fit_hands(fitter, kmap, hands)
        params = solve_params(joints, hands)
        kmap = KeypointMap.from_params(params)
        _, rms_after = fit_hands(fitter, kmap, hands) if k == rounds - 1 else (None, float("nan"))
        history.append({"round": k + 1, "rms_mm_before_solve": round(rms, 3)})
        shown = ", ".join(f"{n}: {v:.3f}" for n, v in params.items())
        print(f"round {k + 1}: fit RMS {rms:.2f} mm -> {shown}")
    history[-1]["rms_mm_final"] = round(rms_after, 3)
    info = {
        "source": "model_export.rgb.calibrate_keypoints",
        "command": "python -m model_export.rgb.calibrate_keypoints " + " ".join(sys.argv[1:]),
        "date": dt.date.today().isoformat(),
        "detector": "MediaPipe Hands 0.10.14 world landmarks (palm_detection_full, hand_landmark_full)",
        "photos": sorted(set(names)),
        "n_detections": len(hands),
        "ridge_mm2": RIDGE,
        "rounds": history,
    }
    return KeypointMap.from_params(kmap.params, info)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--photos", type=Path, required=True, help="folder of .jpg/.png hand photos")
    parser.add_argument("--artifacts", type=Path, default=Path("artifacts/rgb"), help="converted detector models")
    parser.add_argument("--model", type=Path, default=None, help="PIANO model file (default: $PIANO_MODEL)")
    parser.add_argument("--out", type=Path, default=Path("models/rgb/keypoint_map.json"))
    args = parser.parse_args(argv)
    photos = sorted(p for p in args.photos.iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png"))
    kmap = calibrate(photos, args.artifacts, PianoModel.load(args.model))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    kmap.save(args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
