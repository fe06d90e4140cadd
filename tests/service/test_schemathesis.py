"""Property-based fuzzing of every operation in the OpenAPI schema (schemathesis), bounded in examples.

schemathesis' own pytest integration does not work with this pytest version (it reads a private attribute
pytest 9 removed), so the operations are enumerated here and each runs under hypothesis' ``@given`` with the
operation's case strategy.
"""

from __future__ import annotations

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings

UNAVAILABLE = {"model_unavailable", "dicom_unavailable", "queue_full", "busy"}

OPERATIONS = [
    ("POST", "/v1/layer"),
    ("POST", "/v1/mri"),
    ("POST", "/v1/rgb"),
    ("GET", "/v1/results/{result_id}"),
    ("DELETE", "/v1/results/{result_id}"),
    ("POST", "/v1/results/{result_id}/refit"),
    ("GET", "/v1/results/{result_id}/mesh.glb"),
    ("GET", "/v1/results/{result_id}/mesh.obj"),
    ("GET", "/v1/results/{result_id}/bones.stl.zip"),
    ("GET", "/v1/results/{result_id}/preview.png"),
    ("GET", "/v1/results/{result_id}/labels.nii.gz"),
    ("GET", "/v1/results/{result_id}/labels.png"),
    ("GET", "/v1/results/{result_id}/labels.seg.nrrd"),
    ("GET", "/v1/results/{result_id}/seg.dcm"),
    ("GET", "/v1/results/{result_id}/sr.dcm"),
    ("GET", "/v1/results/{result_id}/overlay.png"),
    ("GET", "/v1/results/{result_id}/volume.nii.gz"),
    ("GET", "/v1/label-table.{fmt}"),
    ("GET", "/healthz"),
    ("GET", "/readyz"),
    ("GET", "/metrics"),
]


@pytest.fixture(scope="module")
def api_schema(server):
    return schemathesis.openapi.from_url(f"{server.url}/openapi.json")


def test_every_operation_is_fuzzed(api_schema):
    listed = {(op.ok().method.upper(), op.ok().path) for op in api_schema.get_all_operations()}
    assert listed == set(OPERATIONS)


@pytest.mark.parametrize(("method", "path"), OPERATIONS, ids=[f"{m} {p}" for m, p in OPERATIONS])
def test_operation_conforms_and_never_fails(api_schema, method, path):
    """No 5xx other than the documented 503s, responses match the schema, errors have the JSON shape."""
    operation = api_schema[path][method]
    # An upload's bytes are "schema-valid" whatever they are (format: binary); the file must still decode.
    excluded = [schemathesis.checks.positive_data_acceptance] if path in ("/v1/mri", "/v1/rgb") else []
    # 503 is the documented answer of a pipeline whose model is not installed, or of a full queue; any other
    # 5xx fails below.
    excluded.append(schemathesis.checks.not_a_server_error)

    @given(case=operation.as_strategy())
    @settings(max_examples=10, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)
    def run(case):
        response = case.call_and_validate(timeout=30, excluded_checks=excluded)
        if response.status_code >= 400:
            body = response.json()
            assert "error" in body and "detail" in body, body
        if response.status_code >= 500:
            assert response.status_code == 503 and body["error"] in UNAVAILABLE, (response.status_code, body)

    run()
