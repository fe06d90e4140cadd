"""Worker processes under the real server: a worker killed with SIGKILL mid-job is replaced, its job answers the
retryable ``worker_lost`` (503 + Retry-After), the next request is served, and no upload or result is left."""

from __future__ import annotations

import os
import signal
import threading
import time
from pathlib import Path

import httpx
import pytest

from tests.service.conftest import start_server


def children_named(parent: int, name: str) -> list[int]:
    """Pids of ``parent``'s children whose process name (``/proc/PID/comm``) is ``name``."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            status = (entry / "status").read_text()
            comm = (entry / "comm").read_text().strip()
        except OSError:
            continue
        fields = dict(line.split(":", 1) for line in status.splitlines() if ":" in line)
        alive = not fields.get("State", "").strip().startswith("Z")  # a killed worker not reaped yet
        if int(fields.get("PPid", "0")) == parent and comm == name and alive:
            found.append(int(entry.name))
    return found


@pytest.fixture(scope="module")
def one_worker_server(tmp_path_factory):
    if not Path("/proc/self/comm").exists():
        pytest.skip("needs Linux /proc to find the worker process")
    srv = start_server(
        tmp_path_factory.mktemp("workers"), {"PIANO_SERVE_MRI_WORKERS": "1", "PIANO_SERVE_RGB_WORKERS": "1"}
    )
    ready = httpx.get(f"{srv.url}/readyz", timeout=10).json()
    if not ready["routes"]["mri"]["ready"]:
        srv.stop()
        pytest.skip(f"MRI route unavailable: {ready['routes']['mri']['reason']}")
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def scan(tmp_path_factory) -> bytes:
    from model_export.synth.generator import generate_sample

    return generate_sample(20240).volume.to_nifti_bytes()


def mri_worker(server, other_than: int | None = None) -> int:
    """The MRI worker's pid (waiting for one other than ``other_than``: its replacement)."""
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        pids = [pid for pid in children_named(server.proc.pid, "piano-mri-0") if pid != other_than]
        if pids:
            return pids[0]
        time.sleep(0.1)
    raise AssertionError("no piano-mri-0 worker process")


def wait_until_running(server) -> None:
    """Until the MRI route holds a job in its worker (plus a moment, so the kill lands mid-pipeline)."""
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        if httpx.get(f"{server.url}/readyz", timeout=5).json()["routes"]["mri"]["in_flight"] == 1:
            time.sleep(0.3)
            return
        time.sleep(0.02)
    raise AssertionError("the MRI job never started")


def result_dirs(server) -> list[str]:
    return sorted(p.name for p in server.store_dir.iterdir() if p.is_dir())


def test_killed_worker_sync_job_answers_worker_lost(one_worker_server, scan):
    server = one_worker_server
    before = mri_worker(server)
    answer: dict = {}

    def post() -> None:
        answer["r"] = httpx.post(f"{server.url}/v1/mri", files={"file": ("hand.nii.gz", scan)}, timeout=120)

    thread = threading.Thread(target=post)
    thread.start()
    wait_until_running(server)
    os.kill(before, signal.SIGKILL)
    thread.join(60)
    assert not thread.is_alive(), "the request hung after its worker died"
    response = answer["r"]
    assert response.status_code == 503, response.text
    assert response.json()["error"] == "worker_lost"
    assert int(response.headers["retry-after"]) >= 1
    assert server.leftover_uploads() == []
    assert result_dirs(server) == []  # the failed synchronous job's result record went with it

    assert mri_worker(server, other_than=before) != before  # replaced
    served = httpx.post(f"{server.url}/v1/mri", files={"file": ("hand.nii.gz", scan)}, timeout=120)
    assert served.status_code == 200, served.text
    assert result_dirs(server) == [served.json()["id"]]
    assert server.leftover_uploads() == []


def test_killed_worker_async_job_reports_worker_lost(one_worker_server, scan):
    server = one_worker_server
    pid = mri_worker(server)
    accepted = httpx.post(f"{server.url}/v1/mri", params={"async": "true"}, files={"file": ("h.nii.gz", scan)})
    assert accepted.status_code == 202
    wait_until_running(server)
    os.kill(pid, signal.SIGKILL)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        status = httpx.get(f"{server.url}{accepted.json()['status_url']}", timeout=5)
        if status.status_code != 202:
            break
        time.sleep(0.1)
    assert status.status_code == 503 and status.json()["error"] == "worker_lost"
    assert int(status.headers["retry-after"]) >= 1
    assert server.leftover_uploads() == []
    assert mri_worker(server, other_than=pid) != pid  # replaced again, and counted
    assert 'piano_route_workers{route="mri"} 1.0' in httpx.get(f"{server.url}/metrics").text
