"""Jobs: what a pipeline job returns, and that a failed synchronous job leaves no result record behind."""

from __future__ import annotations

import typing

import pytest
from fastapi.testclient import TestClient

from service import results
from service.app import create_app
from service.config import Settings
from service.runtime import jobs
from tests.service.conftest import layer_only_settings


def test_failed_synchronous_layer_request_leaves_no_result(tmp_path, monkeypatch):
    settings = layer_only_settings(tmp_path)

    def broken(model, hand):
        raise RuntimeError("measurement failed")

    with TestClient(create_app(settings), raise_server_exceptions=False) as client:
        monkeypatch.setattr(results, "measurements_of", broken)
        response = client.post("/v1/layer", json={})
        assert response.status_code == 500 and response.json()["error"] == "internal_error"
        assert [p for p in (tmp_path / "results").iterdir() if p.is_dir()] == []


def test_mri_job_returns_its_outcome_and_removes_the_input(tmp_path):
    from model_export.synth.generator import generate_sample
    from service.state import ServiceState

    state = ServiceState(Settings(store_dir=tmp_path / "results", pipeline_mode="thread", _env_file=None))
    state.start()
    try:
        if "mri" in state.load_errors:
            pytest.skip(f"MRI pipeline unavailable: {state.load_errors['mri']}")
        scan = tmp_path / "scan.nii.gz"
        scan.write_bytes(generate_sample(20240).volume.to_nifti_bytes())
        stages: list[str] = []
        outcome = jobs.compute_mri(state, "r" * 22, scan, "auto", None, lambda stage, _: stages.append(stage))
        assert isinstance(outcome, typing.get_type_hints(jobs.compute_mri)["return"])
        assert outcome.doc["kind"] == "mri" and len(outcome.doc["hands"]) == 1
        assert {"hand0.npz", "hand0_labels.nii.gz", "hand0_slice.npz"} <= set(outcome.blobs)
        assert not scan.exists() and stages[0] == "decoding"
    finally:
        state.close()
