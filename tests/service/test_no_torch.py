"""The service runtime never imports torch (nor model_export)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

PROGRAM = """
import sys
import service.app, service.main, service.runtime.jobs, service.runtime.pipelines, service.decode, service.preview
app = service.app.create_app(service.config.Settings(store_dir=sys.argv[1], _env_file=None))
from fastapi.testclient import TestClient
with TestClient(app) as client:
    assert client.get("/healthz").status_code == 200
    assert client.post("/v1/layer", json={}).status_code == 200
bad = sorted(m for m in sys.modules if m.split(".")[0] in ("torch", "model_export", "torchvision"))
print("IMPORTED:", bad)
sys.exit(1 if bad else 0)
"""


def test_service_runs_without_torch(tmp_path):
    result = subprocess.run(
        [sys.executable, "-c", PROGRAM, str(tmp_path / "results")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert "IMPORTED: []" in result.stdout
