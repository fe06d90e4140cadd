"""Optional Bearer API keys and the CORS allow-list, on a server configured with both."""

from __future__ import annotations

import httpx
import pytest

from tests.service.conftest import free_port, start_server

KEY = "test-key-0123456789"
ORIGIN = "https://viewer.example.org"


@pytest.fixture(scope="module")
def secured(tmp_path_factory):
    srv = start_server(
        tmp_path_factory.mktemp("secured"),
        {"PIANO_SERVE_API_KEYS": f"other-key, {KEY}", "PIANO_SERVE_CORS_ORIGINS": ORIGIN},
    )
    yield srv
    srv.stop()


def test_api_keys(secured):
    with httpx.Client(base_url=secured.url, timeout=30) as http:
        for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": f"Basic {KEY}"}):
            response = http.post("/v1/layer", json={}, headers=headers)
            assert response.status_code == 401, headers
            assert response.json()["error"] == "unauthorized"
            assert response.headers["www-authenticate"] == "Bearer"
        assert http.get("/v1/results/AAAAAAAAAAAAAAAAAAAAAA").status_code == 401
        ok = http.post("/v1/layer", json={}, headers={"Authorization": f"Bearer {KEY}"})
        assert ok.status_code == 200
        url = ok.json()["hands"][0]["mesh_url"]
        assert http.get(url).status_code == 401
        assert http.get(url, headers={"Authorization": "Bearer other-key"}).status_code == 200
        # Health and readiness stay open for probes; metrics (route names, volumes, latencies) need a key.
        assert http.get("/healthz").status_code == 200 and http.get("/readyz").status_code == 200
        assert http.get("/metrics").status_code == 401
        scraped = http.get("/metrics", headers={"Authorization": f"Bearer {KEY}"})
        assert scraped.status_code == 200 and "piano_http_requests" in scraped.text


def test_metrics_on_their_own_port(tmp_path):
    """METRICS_PORT: metrics there without a key (for a scraper on a private network), not on the API port."""
    metrics_port = free_port()
    srv = start_server(tmp_path, {"PIANO_SERVE_API_KEYS": KEY, "PIANO_SERVE_METRICS_PORT": str(metrics_port)})
    try:
        with httpx.Client(base_url=srv.url, timeout=30) as http:
            assert http.post("/v1/layer", json={}, headers={"Authorization": f"Bearer {KEY}"}).status_code == 200
            hidden = http.get("/metrics", headers={"Authorization": f"Bearer {KEY}"})
            assert hidden.status_code == 404 and hidden.json()["error"] == "not_found"
        scraped = httpx.get(f"http://127.0.0.1:{metrics_port}/metrics", timeout=10)
        assert scraped.status_code == 200
        assert 'piano_http_requests_total{method="POST",route="/v1/layer",status="200"} 1.0' in scraped.text
    finally:
        srv.stop()


def test_cors_allow_list(secured):
    with httpx.Client(base_url=secured.url, timeout=30) as http:
        preflight = {
            "Origin": ORIGIN,
            "Access-Control-Request-Method": "POST",
            "Access-Control-Request-Headers": "authorization,content-type",
        }
        allowed = http.options("/v1/layer", headers=preflight)
        assert allowed.status_code == 200
        assert allowed.headers["access-control-allow-origin"] == ORIGIN
        assert "authorization" in allowed.headers["access-control-allow-headers"].lower()
        denied = http.options("/v1/layer", headers={**preflight, "Origin": "https://evil.example.com"})
        assert "access-control-allow-origin" not in denied.headers
        simple = http.get("/healthz", headers={"Origin": ORIGIN})
        assert simple.headers["access-control-allow-origin"] == ORIGIN
        other = http.get("/healthz", headers={"Origin": "https://evil.example.com"})
        assert "access-control-allow-origin" not in other.headers


def test_no_cors_headers_by_default(server):
    response = httpx.get(f"{server.url}/healthz", headers={"Origin": ORIGIN})
    assert "access-control-allow-origin" not in response.headers
