"""One error mapping for synchronous and asynchronous jobs: the same failure, the same status and code."""

from __future__ import annotations

import time

from fastapi.testclient import TestClient

from service.app import create_app
from tests.service.conftest import layer_only_settings


def test_closed_batcher_is_503_shutting_down_sync_and_async(tmp_path):
    with TestClient(create_app(layer_only_settings(tmp_path))) as client:
        client.app.state.service.layer.close()  # as at shutdown, with requests still arriving
        sync = client.post("/v1/layer", json={})
        assert sync.status_code == 503 and sync.json()["error"] == "shutting_down"
        assert int(sync.headers["retry-after"]) >= 1
        accepted = client.post("/v1/layer", params={"async": "true"}, json={})
        assert accepted.status_code == 202
        for _ in range(200):
            status = client.get(accepted.json()["status_url"])
            if status.status_code != 202:
                break
            time.sleep(0.02)
        assert status.status_code == 503 and status.json()["error"] == "shutting_down"
        assert status.headers["retry-after"] == sync.headers["retry-after"]
