"""service.scale.ray_app without a cluster: batching helpers, the handle-backed model, settings and the shipped config.

The application across real Ray nodes is tests/service/test_ray_multinode.py.
"""

from __future__ import annotations

import asyncio
import os
from pathlib import Path

import numpy as np
import pytest
import yaml

if os.environ.get("CI"):  # CI installs the scale extra: a missing Ray is a failure there, not a skip
    import ray
else:
    ray = pytest.importorskip("ray", reason="needs the scale extra (ray[serve])")

from ray.exceptions import ActorDiedError
from ray.serve.exceptions import BackPressureError
from ray.serve.schema import ServeDeploySchema

from piano.errors import InvalidInputError
from service.config import Settings
from service.errors import ServiceError
from service.runtime.batcher import QueueFullError
from service.scale import ray_app

ROOT = Path(__file__).resolve().parents[3]


def doubling(inputs):
    return {"y": inputs["x"] * 2, "n": np.full((inputs["x"].shape[0],), inputs["x"].shape[0])}


def test_run_grouped_batches_same_signature_and_slices_back():
    calls = []

    def infer(inputs):
        calls.append({k: v.shape for k, v in inputs.items()})
        return doubling(inputs)

    requests = [
        {"x": np.ones((2, 3), np.float32)},
        {"x": np.full((1, 3), 5, np.float32)},
        {"x": np.ones((1, 4), np.float32)},  # another shape: its own model call
        {"x": np.full((3, 3), 7, np.float32)},
    ]
    results = ray_app.run_grouped(infer, requests)
    assert sorted(c["x"] for c in calls) == [(1, 4), (6, 3)]
    for request, result in zip(requests, results, strict=True):
        np.testing.assert_array_equal(result["y"], request["x"] * 2)
    assert [int(r["n"][0]) for r in results] == [6, 6, 1, 6]  # rows of the model call each request was in
    assert ray_app._batch_rows(requests) == 7


def test_rows_of_refuses_inputs_without_a_common_batch():
    assert ray_app.rows_of({"a": np.zeros((3, 2)), "b": np.zeros((3,))}) == 3
    with pytest.raises(InvalidInputError):
        ray_app.rows_of({"a": np.zeros((3, 2)), "b": np.zeros((2,))})
    with pytest.raises(InvalidInputError):
        ray_app.rows_of({"a": np.zeros((0, 2))})


class FakeResponse:
    def __init__(self, outcome):
        self.outcome = outcome

    def __await__(self):
        yield from asyncio.sleep(0).__await__()
        if isinstance(self.outcome, BaseException):
            raise self.outcome
        return self.outcome

    def result(self, timeout_s=None):
        if isinstance(self.outcome, BaseException):
            raise self.outcome
        return self.outcome


class FakeHandle:
    """Answers with the queued outcomes in order (exceptions are raised)."""

    def __init__(self, *outcomes):
        self.outcomes = list(outcomes)
        self.calls = 0

    def remote(self, inputs):
        self.calls += 1
        return FakeResponse(self.outcomes.pop(0))


def reply(node="n1"):
    return {"outputs": {"y": np.arange(3)}, "node": node}


def remote(handle, **kw):
    options = {"max_batch_size": 8, "max_in_flight": 4, "retry_after_s": 2, **kw}
    return ray_app.RemoteModel(handle, "piano_layer", **options)


def test_remote_model_blocking_and_async_calls():
    seen = []
    model = remote(FakeHandle(reply("a"), reply("b")), on_reply=seen.append)
    np.testing.assert_array_equal(model({"x": np.zeros(3)})["y"], np.arange(3))

    async def via_submit():
        nodes = set()
        token = ray_app._model_nodes.set(nodes)
        try:
            out = await asyncio.wrap_future(model.submit({"x": np.zeros(3)}))
        finally:
            ray_app._model_nodes.reset(token)
        return out, nodes

    out, nodes = asyncio.run(via_submit())
    np.testing.assert_array_equal(out["y"], np.arange(3))
    assert nodes == {"b"} and seen == ["a", "b"] and model.queue_depth == 0


def test_remote_model_retries_a_lost_replica_then_gives_503():
    lost = ActorDiedError()
    handle = FakeHandle(lost, reply())
    model = remote(handle)
    assert "y" in model({"x": np.zeros(3)})
    assert handle.calls == 2  # the lost call went to another replica
    model = remote(FakeHandle(*[lost] * (ray_app.RETRIES_ON_REPLICA_LOSS + 1)))
    with pytest.raises(ServiceError) as info:
        model({"x": np.zeros(3)})
    assert info.value.status == 503 and info.value.headers["Retry-After"] == "2"


def test_remote_model_backpressure_and_in_flight_bound_are_queue_full():
    with pytest.raises(QueueFullError):
        remote(FakeHandle(BackPressureError(num_queued_requests=9, max_queued_requests=8)))({"x": np.zeros(3)})
    model = remote(FakeHandle(), max_in_flight=1)
    model._enter()  # one call in flight
    with pytest.raises(QueueFullError):
        model({"x": np.zeros(3)})
    model._leave()
    model.close()
    with pytest.raises(ServiceError):
        model({"x": np.zeros(3)})


def test_model_errors_pass_through_unchanged():
    with pytest.raises(InvalidInputError):
        remote(FakeHandle(InvalidInputError("bad")))({"x": np.zeros(3)})


def test_resolve_settings_makes_paths_absolute(tmp_path):
    resolved = ray_app.resolve_settings({"layer_onnx": "artifacts/x.onnx", "store_dir": str(tmp_path)}, root=Path("/r"))
    assert resolved["layer_onnx"] == "/r/artifacts/x.onnx"
    assert resolved["store_dir"] == str(tmp_path)
    # defaults are absolute too (the service's own checkout): replicas do not run in the checkout
    assert Path(resolved["mri_model_dir"]).is_absolute()
    assert resolved["mri_model_dir"] == str(Settings().mri_model_dir)
    assert Settings(**resolved).layer_onnx == Path("/r/artifacts/x.onnx")


def test_discover_models_finds_what_exists(tmp_path):
    settings = Settings(
        _env_file=None,
        mri_model_dir=tmp_path / "mri",
        rgb_model_dir=tmp_path / "rgb",
        rgb_detector_dir=tmp_path / "det",
    )
    assert ray_app.discover_models(settings) == {"piano_layer": None}
    (tmp_path / "mri").mkdir()
    (tmp_path / "mri" / "encoder.onnx").write_bytes(b"x")
    assert ray_app.discover_models(settings)["mri_encoder"] == str(tmp_path / "mri" / "encoder.onnx")
    assert "mri_bonenet" not in ray_app.discover_models(settings)
    (tmp_path / "mri" / "bonenet.onnx").write_bytes(b"x")  # the bone net gets its own deployment too
    assert ray_app.discover_models(settings)["mri_bonenet"] == str(tmp_path / "mri" / "bonenet.onnx")
    (tmp_path / "mri" / "bonenet_fine.onnx").write_bytes(b"x")  # and the fine bone net the labels come from
    assert ray_app.discover_models(settings)["mri_bonenet_fine"] == str(tmp_path / "mri" / "bonenet_fine.onnx")
    (tmp_path / "mri" / "fingerpose.onnx").write_bytes(b"x")  # and the finger pose net the bone fit starts from
    assert ray_app.discover_models(settings)["mri_finger_pose"] == str(tmp_path / "mri" / "fingerpose.onnx")


def test_shipped_serve_config_is_valid_and_names_real_deployments():
    config = yaml.safe_load((ROOT / "deploy" / "ray" / "serve_config.yaml").read_text())
    schema = ServeDeploySchema.model_validate(config)
    (application,) = schema.applications
    assert application.import_path == "service.scale.ray_app:build"
    built = ray_app.build(application.args)
    names = {built._bound_deployment.name}
    names |= {h._bound_deployment.name for h in built._bound_deployment.init_args[1].values()}
    configured = {d.name for d in application.deployments}
    assert configured <= names, configured - names  # Serve rejects entries for deployments the app lacks
    assert {"PianoIngress", "model_piano_layer"} <= configured


def test_earlier_import_path_still_builds_the_application():
    from ray.serve._private.utils import import_attr

    # Serve configs written before the move name service.ray_app:build; they must keep deploying.
    assert import_attr("service.ray_app.build") is ray_app.build
    assert import_attr("service.scale.ray_app.build") is ray_app.build


def test_job_progress_is_published_for_other_replicas(tmp_path):
    import json

    from service import results
    from service.storage.store import new_result_id

    settings = Settings(_env_file=None, store_dir=tmp_path / "results", tmp_dir=tmp_path / "tmp")
    state = ray_app.RayServiceState(settings, handles={}, paths={})
    try:
        assert not state.shared_status  # a local store is not shared: nothing to publish
        state.shared_status = True
        rid = new_result_id()
        job = state.new_job(rid, "mri")
        state.store.create(rid)
        job.update("decoding", 0.05)
        doc = json.loads(state.store.get(rid, results.ERROR_JSON))
        assert doc["http_status"] == 202 and doc["stage"] == "decoding" and doc["status"] == "running"
        assert doc["status_url"] == f"/v1/results/{rid}"
        job.update("decoding", 0.06)  # same stage within STATUS_EVERY_S: not rewritten
        assert json.loads(state.store.get(rid, results.ERROR_JSON))["progress"] == 0.05
        job.update("inference", 0.3)
        assert json.loads(state.store.get(rid, results.ERROR_JSON))["stage"] == "inference"
        assert state.job(rid) is job
        state.end_job(rid)
    finally:
        state.close()


def test_importing_the_ray_app_does_not_import_torch():
    import subprocess
    import sys

    program = "import sys, service.scale.ray_app; print(sorted(m for m in sys.modules if m.split('.')[0] == 'torch'))"
    out = subprocess.run([sys.executable, "-c", program], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


def test_kuberay_manifest_carries_a_valid_serve_config():
    manifest = yaml.safe_load((ROOT / "deploy" / "ray" / "rayservice.yaml").read_text())
    assert manifest["kind"] == "RayService"
    assert manifest["spec"]["rayClusterConfig"]["rayVersion"] == ray.__version__  # the pinned Ray
    schema = ServeDeploySchema.model_validate(yaml.safe_load(manifest["spec"]["serveConfigV2"]))
    (application,) = schema.applications
    assert Settings(_env_file=None, **application.args["settings"]).store_backend == "s3"
    built = ray_app.build(application.args)
    names = {h._bound_deployment.name for h in built._bound_deployment.init_args[1].values()}
    assert {d.name for d in application.deployments} <= names | {"PianoIngress"}


def test_remote_model_submit_from_a_plain_thread():
    model = remote(FakeHandle(reply("c")))
    np.testing.assert_array_equal(model.submit({"x": np.zeros(3)}).result(timeout=10)["y"], np.arange(3))
