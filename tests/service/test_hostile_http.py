"""Hostile and unusual input over real HTTP, each on a server configured for it: memory admission, crash recovery,
store cap and TTL semantics, identifiers in logs, 16-bit photos, method errors, metrics access."""

from __future__ import annotations

import contextlib
import io
import socket
import threading
import time

import httpx
import pydicom
import pytest

from tests.service import inputs
from tests.service.conftest import start_server
from tests.service.dicom_series import series_datasets, series_zip
from tests.service.storage.test_uploads_http import assert_clean, expect_error, post_file, trickle_head
from tests.service.test_dicom_upload import _right_handed_sample

MiB = 1024 * 1024


def mri_available(server) -> bool:
    return "mri" not in httpx.get(f"{server.url}/readyz", timeout=10).json()["models"]["unavailable"]


@pytest.fixture(scope="module")
def tight_memory(tmp_path_factory):
    srv = start_server(tmp_path_factory.mktemp("memory"), {"PIANO_SERVE_MEMORY_BUDGET_BYTES": str(96 * MiB)})
    yield srv
    srv.stop()


def test_memory_admission_refuses_what_cannot_fit(tight_memory):
    """A 256x256x64 int16 volume needs more than a 96 MiB budget: 413 before it is processed; a hand MRI of a
    fifth of the voxels is still served."""
    with tight_memory.client() as http:
        big = inputs.nifti_bytes(inputs.small_volume((256, 256, 64)))
        expect_error(post_file(http, "/v1/mri", big, "big.nii.gz"), 413, "volume_too_large")
        assert_clean(tight_memory, http)
        if mri_available(tight_memory):
            hand = _right_handed_sample().to_nifti_bytes(compress=True)
            response = post_file(http, "/v1/mri", hand, "hand.nii.gz")
            assert response.status_code == 200, response.text[:300]


def _wait(predicate, timeout_s: float = 60.0, every_s: float = 0.02):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(every_s)
    raise AssertionError("timed out waiting")


def test_a_crash_loses_nothing_silently(tmp_path):
    """kill -9 during an async job, a sync job and an upload; after a restart on the same directories the async
    status URL reports the job as interrupted (GET and DELETE agree), the sync job's half-written result and the
    spooled upload (patient data) are gone."""
    first = start_server(tmp_path)
    if not mri_available(first):
        first.stop()
        pytest.skip("the service has no MRI model")
    hand = _right_handed_sample().to_nifti_bytes(compress=True)
    with first.client() as http:
        accepted = post_file(http, "/v1/mri", hand, "hand.nii.gz", **{"async": "true"})
        assert accepted.status_code == 202
        status_url = accepted.json()["status_url"]
        sync = threading.Thread(target=lambda: _ignore_errors(post_file, http, "/v1/mri", hand, "h.nii.gz"))
        sync.start()
        sock = socket.create_connection(("127.0.0.1", first.port))
        sock.sendall(trickle_head(first) + b"x" * 5000)  # an upload still arriving, from a slow client
        _wait(lambda: len(first.leftover_uploads()) >= 1 and len(list(first.store_dir.iterdir())) >= 2)
        _wait(lambda: http.get(status_url).json().get("status") == "running")
        first.proc.kill()  # kill -9: nothing runs on the way out
        first.proc.wait(10)
        sock.close()
        sync.join(30)
    assert first.leftover_uploads(), "the killed upload should have left its spooled file"
    second = start_server(tmp_path)
    try:
        with second.client() as http:
            polled = http.get(status_url)
            body = expect_error(polled, 500, "job_interrupted")
            assert body["status"] == "failed"
            assert [p.name for p in second.store_dir.iterdir()] == [status_url.rsplit("/", 1)[1]]
            assert second.leftover_uploads() == []
            assert http.delete(status_url).status_code == 204
            assert http.get(status_url).status_code == 404 and http.delete(status_url).status_code == 404
    finally:
        second.stop()


def _ignore_errors(fn, *args):
    with contextlib.suppress(httpx.HTTPError):  # the server is killed while this request runs
        fn(*args)


def _urls(doc: dict) -> list[str]:
    hand = doc["hands"][0]
    return [doc["result_url"], *(hand[k] for k in ("mesh_url", "preview_url", "labels_url", "seg_url") if hand.get(k))]


def test_store_cap_near_or_below_one_result(tmp_path):
    """STORE_MAX_BYTES=300000: every URL of an MRI result answers, also after the mesh and preview are made on
    first GET (they are not cached when they would not fit); a cap below one result answers 507, not 200."""
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    srv = start_server(tmp_path / "a", {"PIANO_SERVE_STORE_MAX_BYTES": "300000"})
    try:
        if not mri_available(srv):
            pytest.skip("the service has no MRI model")
        with srv.client() as http:
            response = post_file(http, "/v1/mri", _right_handed_sample().to_nifti_bytes(compress=True), "h.nii.gz")
            assert response.status_code == 200, response.text[:300]
            for _ in range(2):
                for url in _urls(response.json()):
                    assert http.get(url).status_code == 200, url
    finally:
        srv.stop()
    srv = start_server(tmp_path / "b", {"PIANO_SERVE_STORE_MAX_BYTES": "20000"})
    try:
        with srv.client() as http:
            expect_error(http.post("/v1/layer", json={}), 507, "store_full")
            accepted = http.post("/v1/layer", json={}, params={"async": "true"})
            status_url = accepted.json()["status_url"]
            _wait(lambda: http.get(status_url).status_code != 202)
            expect_error(http.get(status_url), 507, "store_full")
            assert list((tmp_path / "b" / "results").iterdir()) == [tmp_path / "b" / "results" / status_url[12:]]
    finally:
        srv.stop()


def test_ttl_counts_from_the_finished_result(tmp_path):
    """STORE_TTL_S=0.3 with MRI jobs taking longer (0.7 s and more on a fast CPU): sync and async both answer the
    result, which then lives about a TTL; no result id reaches the log."""
    srv = start_server(tmp_path, {"PIANO_SERVE_STORE_TTL_S": "0.3"})
    try:
        if not mri_available(srv):
            pytest.skip("the service has no MRI model")
        hand = _right_handed_sample().to_nifti_bytes(compress=True)
        with srv.client() as http:
            sync = post_file(http, "/v1/mri", hand, "h.nii.gz")
            assert sync.status_code == 200, sync.text[:300]
            assert sync.json()["timings_ms"]["total"] > 300.0  # the job outlived the TTL
            assert http.get(sync.json()["result_url"]).status_code == 200
            accepted = post_file(http, "/v1/mri", hand, "h.nii.gz", **{"async": "true"})
            status_url = accepted.json()["status_url"]
            polled = _wait(lambda: (r := http.get(status_url)).status_code != 202 and r)
            assert polled.status_code == 200, polled.text[:300]
            time.sleep(2.5)
            assert http.get(status_url).status_code == 404  # expired, a TTL after it finished
        ids = [sync.json()["id"], accepted.json()["id"]]
        assert not any(i in srv.log_text() for i in ids)
    finally:
        srv.stop()


def test_no_dicom_identifiers_in_logs(server, tmp_path):
    """A DICOM series through the whole pipeline (SEG included): none of its UIDs, nor the SEG's, in the log."""
    if not mri_available(server):
        pytest.skip("the service has no MRI model")
    datasets = series_datasets(_right_handed_sample())
    path = series_zip(tmp_path / "series.zip", datasets)
    with server.client() as http:
        response = post_file(http, "/v1/mri", path.read_bytes(), "series.zip")
        assert response.status_code == 200, response.text[:300]
        seg = pydicom.dcmread(io.BytesIO(http.get(response.json()["hands"][0]["seg_url"]).content))
    time.sleep(0.3)
    log = server.log_text()
    uids = {seg.SOPInstanceUID, seg.SeriesInstanceUID, datasets[0].StudyInstanceUID, datasets[0].SeriesInstanceUID}
    uids |= {ds.SOPInstanceUID for ds in datasets}
    assert "POST /v1/mri 200" in log
    assert not [uid for uid in uids if uid in log]


def test_a_wrong_method_on_an_api_route_is_405(server):
    """GET on the POST-only routes: 405 with Allow (the viewer's files at / must not turn it into a 404)."""
    with server.client() as http:
        for route in ("/v1/rgb", "/v1/mri", "/v1/layer"):
            response = http.get(route)
            expect_error(response, 405, "method_not_allowed")
            assert response.headers["allow"] == "POST", route
        assert http.delete("/v1/layer").status_code == 405
        assert http.get("/v1/nothing-here").status_code == 404
        assert http.get("/").status_code == 200  # the viewer is still served
