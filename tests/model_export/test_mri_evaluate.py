"""The committed MRI evaluation table is what the committed models give on scans generated afresh."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from model_export.mri import evaluate
from piano.mri import pipeline as mri

TABLE = Path(__file__).resolve().parents[2] / "benchmarks" / "results" / "mri_eval.json"


def test_committed_table_reproduces():
    if not mri.default_encoder_path().is_file() or not mri.default_bonenet_path().is_file():
        pytest.skip("no committed MRI models")
    committed = {row["seed"]: row for row in json.loads(TABLE.read_text())["held-out"]["cases"]}
    # no cache: the scans come from the generator as a fresh clone has it
    seeds = [5_000_004, 5_000_009]
    fine, fingers = mri.default_fine_bonenet_path(), mri.default_finger_pose_path()
    _, rows, _ = evaluate.evaluate_set(
        "held-out",
        0,
        mri.default_encoder_path(),
        None,
        bonenet_path=mri.default_bonenet_path(),
        seeds=seeds,
        fine_bonenet_path=fine if fine.is_file() else None,
        finger_pose_path=fingers if fingers.is_file() else None,
    )
    for row in rows:
        want = committed[row["seed"]]
        assert row["side_pred"] == want["side_pred"] and row["refinement"] == want["refinement"]
        assert row["joint_mm"] == pytest.approx(want["joint_mm"], abs=0.05), row["seed"]
        assert row["mean_dice"] == pytest.approx(want["mean_dice"], abs=0.01), row["seed"]
        assert row["labels_source"] == want["labels_source"], row["seed"]
        # A fit ends a few tenths of a millimetre apart on CPUs with other vector extensions (AVX2 / AVX-512: 0.39 mm
        # at one fingertip of 5000009), the mean within hundredths.
        assert np.allclose(row["joint_errors"], want["joint_errors"], atol=0.5)
        assert row["joint_uncertain"] == want["joint_uncertain"], row["seed"]


def test_summary_compares_joints_on_trusted_and_uncertain_fingers() -> None:
    base = {"found": True, "side_true": "left", "side_pred": "left", "mean_dice": 0.5, "dice": [0.5] * 20,
            "hd_mm": 3.0, "hd95_mm": 2.0, "seconds": 1.0}  # fmt: skip
    rows = [
        base | {"joint_errors": [1.0] * 20 + [9.0] * 5, "joint_uncertain": [False] * 20 + [True] * 5},
        base | {"joint_errors": [3.0] * 25, "joint_uncertain": [False] * 25},
        base | {"joint_errors": [50.0] * 25, "joint_uncertain": None},  # no bone net: not assessed
    ]
    summary = evaluate.summarise(rows)
    assert summary["trusted_joint_share"] == pytest.approx(45 / 50)
    assert summary["trusted_joint_mm"] == pytest.approx((20 * 1.0 + 25 * 3.0) / 45)
    assert summary["uncertain_joint_mm"] == pytest.approx(9.0)
    assert "trusted_joint_share" not in evaluate.summarise([rows[2]])


def test_joint_sigma_calibration_and_its_check() -> None:
    """Sigmas chosen per surface-distance bin make errors drawn with those spreads score z = 1; sigmas twice
    too wide score 0.5."""
    rng = np.random.default_rng(0)
    rows = []
    for i in range(40):
        surface = rng.uniform(0.8, 3.0, size=25)
        spread = np.where(surface < 1.5, 1.0, 4.0)  # per axis
        errors = np.linalg.norm(rng.normal(size=(25, 3)) * spread[:, None], axis=1)
        rows.append({"surface_mm": 1.0 if i < 30 else 9.0, "joint_surface_mm": surface.tolist(),
                     "bones_errors": errors.tolist(), "encoder_errors": (errors + 20).tolist()})  # fmt: skip
    cal = evaluate.joint_sigma_calibration(rows, limit=2.0)
    assert len(cal["joint_sigma_mm"]) == len(cal["joint_sigma_edges_mm"]) + 1 == 4
    assert cal["joint_sigma_mm"][0] == pytest.approx(1.0, abs=0.15) and cal["joint_sigma_mm"][-1] > 3.0
    assert cal["encoder_joint_sigma_mm"] > 10.0  # from the 10 scans not trusted at the limit
    from piano.mri.bones import binned_sigma

    errors = np.concatenate([r["bones_errors"] for r in rows[:30]])
    sigma = np.concatenate([binned_sigma(r["joint_surface_mm"], cal["joint_sigma_edges_mm"], cal["joint_sigma_mm"])
                            for r in rows[:30]])  # fmt: skip
    assert evaluate.sigma_z_rms(errors, sigma) == pytest.approx(1.0, abs=0.1)
    assert evaluate.sigma_z_rms(errors, 2 * sigma) == pytest.approx(0.5, abs=0.05)


def test_independent_set_comes_from_the_evaluation_only_generator(tmp_path):
    if not mri.default_encoder_path().is_file() or not mri.default_bonenet_path().is_file():
        pytest.skip("no committed MRI models")
    from model_export.evalsynth import VERSION, generate_scan

    first, kind = evaluate.SETS["independent"]
    assert kind is None and first not in {f for f, _ in (evaluate.SETS["held-out"], evaluate.SETS["shifted"])}
    seed = 9_000_002
    summary, rows, _ = evaluate.evaluate_set(
        "independent", 0, mri.default_encoder_path(), tmp_path, bonenet_path=mri.default_bonenet_path(), seeds=[seed]
    )
    (row,) = rows
    assert row["found"] and summary["n"] == summary["found"] == 1
    assert row["generator_version"] == f"evalsynth {VERSION}" and row["contrast"] in ("t1", "pd", "t2", "fs")
    assert row["side_true"] == generate_scan(seed).side
    cached = evaluate._sample(seed, None, tmp_path)  # the cache holds the generator's scan under its version
    assert (tmp_path / f"evalsynth-{VERSION}-{seed}.npz").is_file()
    assert np.array_equal(cached["data"], generate_scan(seed).volume.data)


def test_report_adds_the_independent_rows_and_its_targets(tmp_path):
    base = {"found": True, "side_true": "left", "side_pred": "left", "dice": [0.5] * 20, "hd_mm": 3.0,
            "hd95_mm": 2.0, "seconds": 1.0, "generator_version": "g"}  # fmt: skip
    rows = [
        base | {"joint_errors": [2.0] * 25, "joint_mm": 2.0, "mean_dice": 0.8, "contrast": "t1"},
        base | {"joint_errors": [12.0] * 25, "joint_mm": 12.0, "mean_dice": 0.6, "contrast": "fs"},
    ]
    results = {name: (evaluate.summarise(rows), rows) for name in evaluate.SETS}
    text = evaluate.write_report(tmp_path, results, [], {}, "cmd").read_text()
    assert "| metric | independent | target |" in text
    assert "| mean per-joint error (mm) | 7.00 | <= 4 |" in text
    assert "| scans with mean joint error above 10 mm | 1 | |" in text
    assert "fs 12.00 mm / 0.600 (1), t1 2.00 mm / 0.800 (1)" in text
    assert "never used to train or tune any model" in text
    assert "independent joint_mm no, independent dice yes" in text
    del results["independent"]
    text = evaluate.write_report(tmp_path, results, [], {}, "cmd").read_text()
    assert "independent" not in text
