"""The one-command MRI training recipe: stages in order, finished ones skipped on a re-run."""

from __future__ import annotations

import json
import sys

import pytest

from model_export.mri import pipeline
from piano.mri import pipeline as mri


def test_dry_run_lists_every_stage_in_order_and_runs_nothing(tmp_path, capsys) -> None:
    state = tmp_path / "state.json"
    pipeline.main(["--state", str(state), "--dry-run"])
    lines = capsys.readouterr().out.splitlines()
    assert [line.split(":")[0] for line in lines] == [f"[todo] {name}" for name, _, _ in pipeline.STAGES]
    assert "python -m model_export.mri.train --out artifacts/mri/run --steps 5000" in lines[0]
    assert not state.exists()


def test_a_stopped_run_goes_on_from_the_failed_stage(tmp_path, monkeypatch, capsys) -> None:
    log = tmp_path / "log.txt"
    flag = tmp_path / "fail"
    flag.touch()
    script = (
        "import pathlib, sys; name = sys.argv[1]; "
        f"pathlib.Path({str(log)!r}).open('a').write(name + '\\n'); "
        f"sys.exit(1 if name == 'b' and pathlib.Path({str(flag)!r}).exists() else 0)"
    )
    monkeypatch.setattr(pipeline, "STAGES", (("a", "unused", "a"), ("b", "unused", "b"), ("c", "unused", "c")))
    monkeypatch.setattr(pipeline, "stage_command", lambda module, arguments: [sys.executable, "-c", script, arguments])
    state = tmp_path / "state.json"
    with pytest.raises(SystemExit, match="stage b failed"):
        pipeline.main(["--state", str(state)])
    assert json.loads(state.read_text())["done"] == ["a"]
    flag.unlink()
    pipeline.main(["--state", str(state)])
    assert log.read_text().split() == ["a", "b", "b", "c"]  # a is not run again
    assert json.loads(state.read_text())["done"] == ["a", "b", "c"]


def test_calibration_differences_name_the_constants_to_update(tmp_path) -> None:
    calibration = {"bone_surface_max_mm": 1.5, "finger_surface_trust_mm": mri.FINGER_SURFACE_TRUST_MM}
    (tmp_path / "bonenet.json").write_text(json.dumps({"surface_calibration": calibration}))
    lo, hi = mri.FIT_RMS_PLAUSIBLE_MM
    (tmp_path / "manifest.json").write_text(json.dumps({"no_hand_calibration": {"fit_rms_plausible_mm": [lo, hi]}}))
    assert pipeline.calibration_differences(tmp_path) == [
        f"piano.mri.pipeline.BONE_SURFACE_MAX_MM = 1.5 (now {mri.BONE_SURFACE_MAX_MM})"
    ]
    calibration["finger_surface_trust_mm"] = 3.0
    (tmp_path / "bonenet.json").write_text(json.dumps({"surface_calibration": calibration}))
    assert pipeline.calibration_differences(tmp_path)[1] == (
        f"piano.mri.pipeline.FINGER_SURFACE_TRUST_MM = 3.0 (now {mri.FINGER_SURFACE_TRUST_MM})"
    )
