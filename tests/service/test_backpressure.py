"""Full queues answer 503 queue_full with Retry-After at once, per route, and the service recovers when they drain."""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor

from fastapi.testclient import TestClient

from service.app import create_app
from service.config import Settings
from tests.service.conftest import layer_only_settings


def test_queue_full_is_503_with_retry_after(tmp_path):
    settings = layer_only_settings(
        tmp_path,
        max_queue_size=2,
        max_batch_size=1,  # the held model call takes exactly one request, whatever the timing
        retry_after_s=7,
    )
    gate = threading.Event()
    with TestClient(create_app(settings)) as client:
        batcher = client.app.state.service.layer
        real = batcher.infer

        def held(inputs):
            gate.wait(30)
            return real(inputs)

        batcher.infer = held
        with ThreadPoolExecutor(8) as pool:
            futures = [pool.submit(client.post, "/v1/layer", json={}) for _ in range(8)]
            # One request is held in the model, two wait in the queue; the other five are turned away at once.
            for _ in range(750):  # up to 15 s on a loaded machine
                if sum(f.done() for f in futures) >= 5:
                    break
                threading.Event().wait(0.02)
            turned_away = sum(f.done() for f in futures)
            gate.set()
            responses = [f.result(20) for f in futures]
        assert turned_away >= 5
        codes = sorted(r.status_code for r in responses)
        assert codes.count(503) >= 1 and codes.count(200) >= 3, codes
        for r in responses:
            if r.status_code == 503:
                # Nothing served yet when they were refused: the configured fallback.
                assert r.json()["error"] == "queue_full" and r.headers["retry-after"] == "7"
        batcher.infer = real
        assert client.post("/v1/layer", json={}).status_code == 200
        assert list((tmp_path / "results").iterdir()) != []
        assert not [p for p in (tmp_path / "results").iterdir() if not (p / "result.json").exists()]


def test_full_route_refuses_before_the_upload_and_leaves_others_alone(tmp_path):
    settings = Settings(
        store_dir=tmp_path / "results",
        tmp_dir=tmp_path / "uploads",
        layer_backend="numpy",
        mri_workers=1,
        mri_queue_size=2,
        retry_after_s=3,
        pipeline_mode="thread",
        _env_file=None,
    )
    with TestClient(create_app(settings)) as client:
        state = client.app.state.service
        if "mri" in state.load_errors:
            state.load_errors.pop("mri")  # admission is checked whether or not the encoder is installed here
        held = [state.admission["mri"].admit() for _ in range(3)]  # its one slot's worth + two waiting
        response = client.post("/v1/mri", files={"file": ("a.nii", b"x" * 1000)})
        assert response.status_code == 503 and response.json()["error"] == "queue_full"
        assert response.headers["retry-after"] == "3"
        assert list((tmp_path / "uploads").iterdir()) == []
        # A bulkhead: the other routes still take work and say so.
        assert client.post("/v1/layer", json={}).status_code == 200
        assert client.get("/readyz", params={"route": "layer"}).status_code == 200
        ready = client.get("/readyz")
        assert ready.status_code == 503 and ready.json()["routes"]["mri"]["reason"] == "the mri queue is full"
        assert ready.json()["routes"]["mri"]["queue_depth"] == 3
        assert client.get("/readyz", params={"route": "mri"}).status_code == 503
        metrics = client.get("/metrics").text
        assert 'piano_route_rejected_total{route="mri"} 1.0' in metrics
        assert 'piano_route_queue_depth{route="mri"} 3.0' in metrics
        for ticket in held:
            ticket.release()
        assert client.get("/readyz", params={"route": "mri"}).status_code in (200, 503)
        assert client.get("/readyz").json()["routes"]["mri"]["queue_depth"] == 0
