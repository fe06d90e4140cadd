"""Benchmark and accuracy table for :func:`piano.io.labels.rasterize_bones`; writes benchmarks/results/labels.md.

Run: ``PIANO_MODEL=../shared/piano_model/PIANO_RIGHT_dict.pkl .venv/bin/python benchmarks/bench_labels.py``
(``--repeats N``; ``--out PATH``). Timings are wall-clock medians over repeats after one warm-up call, over the
10 official demo poses (each with a random shape), on grids centred on the hand.
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import platform
import statistics
import time
from pathlib import Path

import numpy as np
import trimesh

from piano.io.labels import rasterize_bones
from piano.io.volume import Volume
from piano.lbs import NumpyPiano
from piano.model import PianoModel, load_demo_poses
from piano.rotations import axis_angle_to_matrix

ROOT = Path(__file__).resolve().parents[1]


def centred_grid(vertices: np.ndarray, shape, spacing, rotation: np.ndarray | None = None) -> np.ndarray:
    """Affine of a grid of ``shape`` and ``spacing`` (axes rotated by ``rotation``) centred on the hand."""
    lin = (np.eye(3) if rotation is None else rotation) @ np.diag(spacing)
    centre = (vertices.min(axis=0) + vertices.max(axis=0)) / 2
    affine = np.eye(4)
    affine[:3, :3] = lin
    affine[:3, 3] = centre - lin @ ((np.array(shape) - 1) / 2)
    return affine


def fitting_grid(vertices: np.ndarray, spacing, rotation: np.ndarray | None = None, margin: float = 3.0):
    lin = (np.eye(3) if rotation is None else rotation) @ np.diag(spacing)
    centre = (vertices.min(axis=0) + vertices.max(axis=0)) / 2
    local = (vertices - centre) @ np.linalg.inv(lin).T
    half = np.ceil(np.abs(local).max(axis=0) + margin / np.asarray(spacing)).astype(int)
    shape = tuple(int(s) for s in 2 * half + 1)
    affine = np.eye(4)
    affine[:3, :3] = lin
    affine[:3, 3] = centre - lin @ half
    return shape, affine


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def timed(fn, repeats: int) -> list[float]:
    fn()  # warm-up (per-model topology tables are cached on first use)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=5, help="timed calls per pose and grid")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "labels.md")
    args = parser.parse_args()

    load_before = os.getloadavg()[0]
    model = PianoModel.load()
    poses = load_demo_poses()
    rng = np.random.default_rng(0)
    betas = rng.normal(0.0, 1.0, (len(poses), 10))
    hands = NumpyPiano(model, n_shape=10)(poses, betas).vertices
    oblique = axis_angle_to_matrix(np.array([0.35, -0.6, 0.25]))

    grids = [
        ("512x512x128, 0.4x0.4x1.2 mm, axis-aligned", (512, 512, 128), (0.4, 0.4, 1.2), None),
        ("512x512x128, 0.4x0.4x1.2 mm, oblique", (512, 512, 128), (0.4, 0.4, 1.2), oblique),
        ("384x384x128, 0.5x0.5x1.0 mm, axis-aligned", (384, 384, 128), (0.5, 0.5, 1.0), None),
        ("512x512x512, 0.25 mm isotropic, oblique", (512, 512, 512), (0.25, 0.25, 0.25), oblique),
    ]
    timing_rows = []
    for name, shape, spacing, rot in grids:
        per_pose = []
        for verts in hands:
            affine = centred_grid(verts, shape, spacing, rot)
            per_pose += timed(lambda v=verts, a=affine, s=shape: rasterize_bones(model, v, s, a), args.repeats)
        ms = np.array(per_pose) * 1000
        timing_rows.append((name, statistics.median(ms), float(np.percentile(ms, 90)), float(ms.max())))
        print(f"{name}: median {timing_rows[-1][1]:.1f} ms")

    # NIfTI output of one 512x512x128 label volume (what a request pays after rasterising).
    affine = centred_grid(hands[0], (512, 512, 128), (0.4, 0.4, 1.2))
    labels = rasterize_bones(model, hands[0], (512, 512, 128), affine)
    nifti_ms = statistics.median(timed(lambda: Volume(labels, affine).to_nifti_bytes(), 3)) * 1000
    nifti_size = len(Volume(labels, affine).to_nifti_bytes())

    # Accuracy: voxel volume vs mesh volume per bone, 0.5 mm voxels, every demo pose, axis-aligned and oblique.
    acc_rows = []
    worst_alone = np.zeros(20)
    worst_together = np.zeros(20)
    overlap_mm3 = []
    for rot, label in ((None, "axis-aligned 0.5 mm"), (oblique, "oblique 0.45x0.6x0.5 mm")):
        spacing = (0.5, 0.5, 0.5) if rot is None else (0.45, 0.6, 0.5)
        errs_alone, errs_together = [], []
        for verts in hands:
            shape, aff = fitting_grid(verts, spacing, rot)
            voxel_mm3 = abs(np.linalg.det(aff[:3, :3]))
            mesh = np.array([abs(trimesh.Trimesh(verts, model.bone_faces(b), process=False).volume) for b in range(20)])
            together = np.bincount(rasterize_bones(model, verts, shape, aff).ravel(), minlength=21)[1:] * voxel_mm3
            alone = (
                np.array([np.count_nonzero(rasterize_bones(model, verts, shape, aff, bones=[b])) for b in range(20)])
                * voxel_mm3
            )
            overlap_mm3.append(float((alone - together).sum()))
            errs_alone.append((alone - mesh) / mesh * 100)
            errs_together.append((together - mesh) / mesh * 100)
        errs_alone, errs_together = np.array(errs_alone), np.array(errs_together)
        worst_alone = np.maximum(worst_alone, np.abs(errs_alone).max(axis=0))
        worst_together = np.maximum(worst_together, np.abs(errs_together).max(axis=0))
        acc_rows.append((label, np.abs(errs_alone).mean(), np.abs(errs_alone).max(), np.abs(errs_together).max()))

    lines = [
        "# Label volumes: rasterize_bones",
        "",
        f"Measured {dt.date.today().isoformat()} with `benchmarks/bench_labels.py` on {cpu_name()}"
        f" ({os.cpu_count()} cores, {platform.python_implementation()} {platform.python_version()},"
        f" numpy {np.__version__}). Single-threaded code (numpy only). 10 official demo poses, each with a random"
        f" shape (beta ~ N(0, 1)); {args.repeats} timed calls per pose after one warm-up; grids centred on the hand."
        f" 1-minute load average when the run started: {load_before:.1f} (other jobs share the machine).",
        "",
        "## Speed (target: 512x512x128 around a hand under 1 s)",
        "",
        "| grid | median ms | p90 ms | max ms |",
        "|---|---:|---:|---:|",
    ]
    lines += [f"| {n} | {m:.1f} | {p:.1f} | {x:.1f} |" for n, m, p, x in timing_rows]
    lines += [
        "",
        f"Writing that 512x512x128 label volume as `.nii.gz` (`Volume.to_nifti_bytes`): {nifti_ms:.0f} ms,"
        f" {nifti_size / 1024:.0f} KiB.",
        "",
        "## Accuracy (target: each bone's voxel volume within 3% of its mesh volume at 0.5 mm voxels)",
        "",
        "Voxel volume = voxel count x voxel volume; mesh volume = trimesh's signed volume of the bone's closed"
        ' surface. "alone": the bone rasterised by itself; "in the label volume": all bones, where a later bone'
        " wins where posed bones interpenetrate.",
        "",
        "| grid | mean abs error, alone | max abs error, alone | max abs error, in the label volume |",
        "|---|---:|---:|---:|",
    ]
    lines += [f"| {n} | {a:.2f}% | {b:.2f}% | {c:.2f}% |" for n, a, b, c in acc_rows]
    lines += [
        "",
        f"Interpenetration of posed bones (volume labelled by a later bone), per hand: median"
        f" {statistics.median(overlap_mm3):.0f} mm³, max {max(overlap_mm3):.0f} mm³.",
        "",
        "Worst error per bone over all poses and both grids:",
        "",
        "| bone | alone | in the label volume |",
        "|---|---:|---:|",
    ]
    lines += [f"| {model.bone_names[b]} | {worst_alone[b]:.2f}% | {worst_together[b]:.2f}% |" for b in range(20)]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines) + "\n", encoding="utf-8")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
