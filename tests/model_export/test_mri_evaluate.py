"""The committed MRI evaluation table is what the committed models give on scans generated afresh."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from model_export.mri import evaluate
from piano import mri

TABLE = Path(__file__).resolve().parents[2] / "benchmarks" / "results" / "mri_eval.json"


def test_committed_table_reproduces():
    if not mri.default_encoder_path().is_file() or not mri.default_bonenet_path().is_file():
        pytest.skip("no committed MRI models")
    committed = {row["seed"]: row for row in json.loads(TABLE.read_text())["held-out"]["cases"]}
    # no cache: the scans come from the generator as a fresh clone has it
    seeds = [5_000_004, 5_000_009]
    _, rows, _ = evaluate.evaluate_set(
        "held-out", 0, mri.default_encoder_path(), None, bonenet_path=mri.default_bonenet_path(), seeds=seeds
    )
    for row in rows:
        want = committed[row["seed"]]
        assert row["side_pred"] == want["side_pred"] and row["refinement"] == want["refinement"]
        assert row["joint_mm"] == pytest.approx(want["joint_mm"], abs=0.05), row["seed"]
        assert row["mean_dice"] == pytest.approx(want["mean_dice"], abs=0.01), row["seed"]
        assert np.allclose(row["joint_errors"], want["joint_errors"], atol=0.2)
