"""Fixtures for the service tests: the real server in a subprocess (uvicorn, real socket on 127.0.0.1)."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest

ROOT = Path(__file__).resolve().parents[2]

# Limits small enough that the tests exercise them quickly.
TEST_LIMITS = {
    "PIANO_SERVE_MAX_UPLOAD_BYTES": str(64 * 1024 * 1024),
    "PIANO_SERVE_MAX_DECOMPRESSED_BYTES": str(96 * 1024 * 1024),
    "PIANO_SERVE_MAX_VOXELS": str(512 * 512 * 256),
    "PIANO_SERVE_MAX_IMAGE_PIXELS": str(4_000_000),
    "PIANO_SERVE_UPLOAD_IDLE_TIMEOUT_S": "1.0",
    "PIANO_SERVE_UPLOAD_TIMEOUT_S": "4.0",
    "PIANO_SERVE_MAX_PARTS": "8",
    "PIANO_SERVE_MAX_PART_HEADERS": "16",
}


def read_until_closed(sock: socket.socket, timeout_s: float) -> bytes:
    """Everything the server sends on ``sock`` until it closes the connection (or ``timeout_s`` of silence)."""
    sock.settimeout(timeout_s)
    data = b""
    try:
        while chunk := sock.recv(65536):
            data += chunk
    except (TimeoutError, ConnectionResetError):
        pass
    return data


def layer_only_settings(tmp_path: Path, **overrides):
    """Settings of an in-process service with the numpy layer and no MRI models (pipelines as threads): the
    routes, admission and error mapping without any network's cost."""
    from service.config import Settings

    base = {"store_dir": tmp_path / "results", "layer_backend": "numpy", "mri_model_dir": tmp_path / "none",
            "pipeline_mode": "thread", "_env_file": None}  # fmt: skip
    return Settings(**(base | overrides))


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@dataclass
class Server:
    """A running ``piano-serve`` subprocess."""

    url: str
    port: int
    proc: subprocess.Popen
    log_path: Path
    store_dir: Path
    upload_dir: Path

    def client(self, **kwargs) -> httpx.Client:
        return httpx.Client(base_url=self.url, timeout=30.0, **kwargs)

    def log_text(self) -> str:
        return self.log_path.read_text(errors="replace")

    def leftover_uploads(self) -> list[str]:
        return sorted(p.name for p in self.upload_dir.iterdir()) if self.upload_dir.exists() else []

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)


def start_server(base: Path, env_extra: dict[str, str] | None = None, timeout_s: float = 90.0) -> Server:
    """Start ``python -m service.main`` on a free port with its store under ``base``; wait for /readyz."""
    port = free_port()
    store_dir, upload_dir = base / "results", base / "uploads"
    env = {
        **os.environ,
        "PIANO_SERVE_STORE_DIR": str(store_dir),
        "PIANO_SERVE_TMP_DIR": str(upload_dir),
        "PIANO_SERVE_WORKER_THREADS": "2",
        "PIANO_SERVE_LAYER_ONNX": str(ROOT / "artifacts" / "piano_layer.onnx"),
        "PIANO_SERVE_MRI_MODEL_DIR": str(ROOT / "models" / "mri"),
        "PIANO_SERVE_RGB_MODEL_DIR": str(ROOT / "models" / "rgb"),
        "PIANO_SERVE_RGB_DETECTOR_DIR": str(ROOT / "artifacts" / "rgb"),
        "OMP_NUM_THREADS": "1",
        **TEST_LIMITS,
        **(env_extra or {}),
    }
    log_path = base / "server.log"
    log = log_path.open("wb")
    proc = subprocess.Popen(
        [sys.executable, "-m", "service.main", "--host", "127.0.0.1", "--port", str(port)],
        cwd=base,  # not the checkout: relative paths in settings must not matter, .env there is not read
        env={**env, "PYTHONPATH": str(ROOT)},
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    server = Server(f"http://127.0.0.1:{port}", port, proc, log_path, store_dir, upload_dir)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"piano-serve exited with {proc.returncode}:\n{server.log_text()}")
        try:
            if httpx.get(f"{server.url}/healthz", timeout=1.0).status_code == 200:
                # /healthz answers as soon as start-up (model loading) has finished.
                return server
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    server.stop()
    raise RuntimeError(f"piano-serve did not start within {timeout_s} s:\n{server.log_text()}")


@pytest.fixture(scope="session")
def server(tmp_path_factory) -> Server:
    """The service as users run it, shared by the end-to-end tests."""
    srv = start_server(tmp_path_factory.mktemp("serve"))
    yield srv
    srv.stop()


@pytest.fixture()
def http(server) -> httpx.Client:
    with server.client() as client:
        yield client


@pytest.fixture(scope="session")
def readiness(server) -> dict:
    return httpx.get(f"{server.url}/readyz", timeout=10).json()
