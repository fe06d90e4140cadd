"""Benchmark of the whole MRI inference for a 384x384x128 int16 scan; writes benchmarks/results/mri_bench.md.

Run: ``PIANO_MODEL=../shared/piano_model/PIANO_RIGHT_dict.pkl .venv/bin/python benchmarks/bench_mri.py``
(``--repeats N``, ``--threads T`` for onnxruntime). The scan is a synthetic T1 hand from
``model_export.synth`` with a fixed 384x384x128 matrix (generated once, cached under artifacts/), stored as a
gzipped NIfTI, so every repeat does what a request does: decode the NIfTI bytes, find the hand, crop and
resample, run the encoder (onnxruntime, both mirror images), the layer, the second centred pass, the
refinement on the bone net's mask (when one is committed; started from the finger pose net's joints when
that is committed, as the service runs it), the refit to the fine bone net's evidence and the labels from it
(when a fine bone net is committed: :mod:`piano.mri.finefit`, :mod:`piano.mri.labels`), the label volume in the
input grid and the GLB.
Wall-clock p50/p90 over repeats after one warm-up; peak memory is the process's maximum resident set size
(``ru_maxrss``: python, onnxruntime, the model and all buffers).

A second scan of the same size (:data:`CHECKED_SEED`) is one whose first bone fit is poor, so its side is
checked by a second bone fit (``piano.mri.pipeline.SIDE_CHECK_SURFACE_MM``, ``SIDE_CHECK_POSE_NLL``; the encoder
names the wrong side for it): the slow path (8 of the 40 scans of this size with seeds 7000001-40 take it, 94 of the
240 tuning scans).
Its total is measured in the same interleaved loop.
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import resource
import statistics
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")  # as scripts/serve.sh and the Docker image run the service
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np

from model_export.machine import cpu_description
from piano.fitting import Fitter
from piano.io.mesh import bones_to_glb
from piano.io.volume import Volume
from piano.lbs import NumpyPiano
from piano.model import PianoModel
from piano.mri import pipeline as mri

ROOT = Path(__file__).resolve().parents[1]
SHAPE = (384, 384, 128)
SEED = 7_000_000
CHECKED_SEED = 7_000_033


def scan_bytes(cache: Path, seed: int = SEED) -> bytes:
    """A benchmark scan as .nii.gz bytes (generated on first use)."""
    path = cache / f"bench_scan_{seed}.nii.gz"
    if not path.exists():
        from model_export.synth import SynthConfig, generate_sample

        s = generate_sample(seed, SynthConfig(scanner_shape=SHAPE, fov_cut_prob=0.0))
        cache.mkdir(parents=True, exist_ok=True)
        path.write_bytes(Volume(s.volume.data, s.volume.affine).to_nifti_bytes())
    return path.read_bytes()


def run_once(raw: bytes, encoder, bonenet, model: PianoModel, layer: NumpyPiano, fitter: Fitter,
             fine_bonenet=None, finger_pose=None) -> dict[str, float]:  # fmt: skip
    times = {}
    t0 = time.perf_counter()
    volume = Volume.from_nifti(raw)
    t1 = time.perf_counter()
    (hand,) = mri.predict(volume, encoder, model, layer=layer, fitter=fitter, bonenet=bonenet,
                          fine_bonenet=fine_bonenet, finger_pose=finger_pose)  # fmt: skip
    t2 = time.perf_counter()
    labels = mri.label_volume(model, hand, volume.shape, volume.affine)
    t3 = time.perf_counter()
    glb = bones_to_glb(model, hand.vertices, hand.joints)
    t4 = time.perf_counter()
    assert labels.shape == SHAPE and len(glb) > 1000
    times.update(decode=t1 - t0, predict=t2 - t1, labels=t3 - t2, glb=t4 - t3, total=t4 - t0)
    times["checked"] = mri.side_was_checked(hand)
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--threads", type=int, default=0, help="onnxruntime intra-op threads (0: its default)")
    parser.add_argument("--cache", type=Path, default=ROOT / "artifacts" / "mri")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "mri_bench.md")
    args = parser.parse_args()
    raw, raw_checked = scan_bytes(args.cache), scan_bytes(args.cache, CHECKED_SEED)
    model = PianoModel.load()
    layer = NumpyPiano(model, 10)
    encoder = mri.load_encoder(intra_threads=args.threads)
    bonenet = mri.load_bonenet(intra_threads=args.threads) if mri.default_bonenet_path().is_file() else None
    fine = finger_pose = None  # the service loads each when it is committed
    if bonenet is not None and mri.default_fine_bonenet_path().is_file():
        fine = mri.load_fine_bonenet(intra_threads=args.threads)
    if bonenet is not None and mri.default_finger_pose_path().is_file():
        finger_pose = mri.load_finger_pose(intra_threads=args.threads)
    fitter = Fitter(model, 10)
    run_once(raw, encoder, bonenet, model, layer, fitter, fine, finger_pose)  # warm-up
    # Interleaved with and without the bone refinement and the labels from evidence, so all see the same load.
    rounds = [
        (
            run_once(raw, encoder, bonenet, model, layer, fitter, fine, finger_pose),
            run_once(raw, encoder, None, model, layer, fitter),
            run_once(raw_checked, encoder, bonenet, model, layer, fitter, fine, finger_pose)
            if bonenet is not None
            else None,
            run_once(raw, encoder, bonenet, model, layer, fitter, None, finger_pose) if fine is not None else None,
        )
        for _ in range(args.repeats)
    ]
    runs, plain = [a for a, _, _, _ in rounds], [b for _, b, _, _ in rounds]
    checked = [c for _, _, c, _ in rounds if c is not None]
    fit_labels = [d for _, _, _, d in rounds if d is not None]
    assert not any(r["checked"] for r in runs) and all(c["checked"] for c in checked), "scans no longer as described"
    peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    keys = ["decode", "predict", "labels", "glb", "total"]
    p50 = {k: statistics.median(r[k] for r in runs) for k in keys}
    p90 = {k: float(np.percentile([r[k] for r in runs], 90)) for k in keys}
    plain_p50 = statistics.median(r["total"] for r in plain)
    load = os.getloadavg()
    lines = [
        "# MRI inference benchmark",
        "",
        f"Scan: synthetic T1 hand, {SHAPE[0]}x{SHAPE[1]}x{SHAPE[2]} int16 (.nii.gz, {len(raw) / 1e6:.1f} MB), "
        f"seed {SEED}. {args.repeats} repeats after a warm-up; onnxruntime threads: "
        f"{args.threads or 'default'}. Machine: {cpu_description()}, {os.cpu_count()} cores, shared with other "
        f"jobs (load average at the end {load[0]:.1f}). {dt.date.today().isoformat()}.",
        "",
        "| step | p50 (s) | p90 (s) |",
        "|---|---|---|",
        *[f"| {k} | {p50[k]:.3f} | {p90[k]:.3f} |" for k in keys],
        "",
        f"Peak resident memory of the whole process: {peak_mib:.0f} MiB (target < 2048). "
        f"Target p50 total < 2 s: {'met' if p50['total'] < 2 else 'not met'}."
        + (
            f" Without the bone refinement (same run, interleaved): total p50 {plain_p50:.3f} s. A scan whose side"
            f" is checked by a second bone fit (seed {CHECKED_SEED}, same size; 8 of 40 scans of this size and 94"
            f" of 240 tuning scans take this path): total p50 {statistics.median(c['total'] for c in checked):.3f} s,"
            f" p90 {float(np.percentile([c['total'] for c in checked], 90)):.3f} s."
            if bonenet is not None
            else ""
        )
        + (
            f" With the label volume rasterised from the fit instead of labelled evidence (no fine bone net; same"
            f" run, interleaved): total p50 {statistics.median(d['total'] for d in fit_labels):.3f} s."
            if fit_labels
            else ""
        ),
        "",
        "`predict` = find the hand, crop/resample, the principal-axes views of the crop and its mirror image, "
        "the encoder on both, PIANO fitted to "
        "both regressed skeletons (side), re-crop around the estimate, encoder on its principal-axes view, fit, "
        + (
            "the bone net on the scan resampled to 2 mm around the estimate, "
            + ("the finger pose net's joints as the bone fit's start, " if finger_pose is not None else "")
            + "PIANO fitted onto the bone mask (finger search, 4 rounds of Levenberg-Marquardt), fitted again from "
            "there with the pose prior (4 rounds, no search), layer"
            + (
                ", the fine bone net on 1 mm grids over the fitted bones, PIANO refitted to its evidence (two "
                "passes), the labels from that evidence."
                if fine
                else "."
            )
            if bonenet is not None
            else "layer (no bone net committed)."
        )
        + " `labels` = the 20 bones rasterised in the "
        "384x384x128 input grid. `decode` = gunzip (ISA-L, as the service) + NIfTI parse.",
        "",
    ]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
