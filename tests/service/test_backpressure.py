"""A full model queue answers 503 with Retry-After at once, and the service recovers when it drains."""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor

from fastapi.testclient import TestClient

from service.app import create_app
from service.config import Settings


def test_queue_full_is_503_with_retry_after(tmp_path):
    settings = Settings(
        store_dir=tmp_path / "results",
        layer_backend="numpy",
        max_queue_size=2,
        max_batch_size=1,  # the held model call takes exactly one request, whatever the timing
        retry_after_s=7,
        mri_model_dir=tmp_path / "none",
        _env_file=None,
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
                assert r.json()["error"] == "queue_full" and r.headers["retry-after"] == "7"
        batcher.infer = real
        assert client.post("/v1/layer", json={}).status_code == 200


def test_busy_service_refuses_uploads_and_deletes_them(tmp_path):
    settings = Settings(
        store_dir=tmp_path / "results",
        tmp_dir=tmp_path / "uploads",
        layer_backend="numpy",
        max_concurrent_jobs=1,
        mri_model_dir=tmp_path / "none",
        _env_file=None,
    )
    with TestClient(create_app(settings)) as client:
        state = client.app.state.service
        for i in range(4 * settings.max_concurrent_jobs):  # the most jobs the service keeps in progress
            state.new_job(f"job{i:020d}", "mri")
        response = client.post("/v1/mri", files={"file": ("a.nii", b"x" * 1000)})
        assert response.status_code == 503 and response.json()["error"] == "queue_full"  # the README's code
        assert response.headers["retry-after"] == str(settings.retry_after_s)
        assert list((tmp_path / "uploads").iterdir()) == []
