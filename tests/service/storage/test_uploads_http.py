"""Bad input over real HTTP: each a clear 4xx JSON error, no 500, no hang, no temp file left, still serving."""

from __future__ import annotations

import socket
import time

import numpy as np
import pytest

from piano.io.volume import Volume
from tests.service import inputs
from tests.service.conftest import read_until_closed
from tests.service.dicom_series import encode, series_datasets

PATIENT = "Doe^Janet"


def assert_clean(server, http) -> None:
    """No spooled upload left behind, and the service still answers."""
    deadline = time.monotonic() + 5
    while server.leftover_uploads() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert server.leftover_uploads() == []
    assert http.get("/healthz").status_code == 200


def post_file(http, route: str, data: bytes, filename: str = "upload.bin", **params):
    return http.post(route, files={"file": (filename, data, "application/octet-stream")}, params=params)


def expect_error(response, status: int, code: str | None = None) -> dict:
    assert response.status_code == status, (response.status_code, response.text)
    body = response.json()
    assert set(body) >= {"error", "detail"} and isinstance(body["detail"], str | list)
    if code is not None:
        assert body["error"] == code, body
    return body


def two_series_zip() -> bytes:
    volume = Volume(inputs.small_volume((12, 10, 4)), np.diag([1.0, 1.0, 2.0, 1.0]))
    entries = {}
    for s in range(2):
        for k, ds in enumerate(series_datasets(volume, series_number=s + 1, patient_name=PATIENT)):
            entries[f"S{s}/IM{k:03d}"] = encode(ds)
    return inputs.zip_with(entries)


MRI_CASES = [
    ("empty", lambda: b"", 400, "empty_file"),
    ("truncated-gz", lambda: inputs.nifti_bytes(inputs.small_volume())[:-50], 400, "truncated_input"),
    ("wrong-magic", lambda: b"MZ\x90\x00" + bytes(1000), 415, "unsupported_format"),
    ("photo", lambda: inputs.png_image(), 415, "unsupported_format"),
    ("2d", lambda: inputs.nifti_bytes(np.zeros((32, 32), np.int16)), 422, "not_3d"),
    ("4d", lambda: inputs.nifti_bytes(np.zeros((8, 8, 8, 4), np.int16)), 422, "not_3d"),
    ("nan", lambda: inputs.nifti_bytes(np.full((8, 8, 8), np.nan, np.float32)), 422, "non_finite_voxels"),
    ("inf", lambda: inputs.nifti_bytes(np.full((8, 8, 8), np.inf, np.float32)), 422, "non_finite_voxels"),
    (
        "absurd-dims",
        lambda: inputs.with_dims(inputs.nifti_bytes(inputs.small_volume(), compress=False), (32767, 32767, 32767)),
        413,
        "too_many_voxels",
    ),
    ("gzip-bomb", lambda: inputs.gzip_bomb_nifti(), 413, "too_many_voxels"),
    (
        "zero-pixdim",
        lambda: inputs.with_pixdim(inputs.nifti_bytes(inputs.small_volume(), compress=False), (1, 1, 0), sform=False),
        400,
        "bad_header",
    ),
    ("zip-dotdot", lambda: inputs.zip_with({"../../evil.dcm": b"x"}), 400, "unsafe_zip_entry"),
    ("zip-absolute", lambda: inputs.zip_with({"/tmp/evil.dcm": b"x"}), 400, "unsafe_zip_entry"),
    ("zip-symlink", lambda: inputs.zip_with({"a.dcm": b"x"}, symlink="b.dcm"), 400, "unsafe_zip_entry"),
    ("zip-bomb", lambda: inputs.zip_bomb(200), 413, "decompressed_too_large"),
    ("zip-no-dicom", lambda: inputs.zip_with({"notes.txt": b"hello"}), None, None),
    ("dicom-two-series", two_series_zip, 422, "multiple_series"),
]


@pytest.mark.parametrize(("name", "make", "status", "code"), MRI_CASES, ids=[c[0] for c in MRI_CASES])
def test_bad_mri_uploads(server, http, name, make, status, code):
    response = post_file(http, "/v1/mri", make(), filename=f"{PATIENT}.nii.gz")
    if status is None:  # any clear 4xx
        assert 400 <= response.status_code < 500, response.text
        expect_error(response, response.status_code)
    else:
        expect_error(response, status, code)
    assert_clean(server, http)


def test_valid_volume_without_trained_encoder_or_with_it(server, http, readiness):
    """A good NIfTI: a result when the MRI encoder is installed, else a clear 503 (never a made-up hand)."""
    response = post_file(http, "/v1/mri", inputs.nifti_bytes(inputs.small_volume((40, 40, 20))))
    if "mri" in readiness["models"]["unavailable"]:
        expect_error(response, 503, "model_unavailable")
    else:
        # Random noise holds no hand.
        assert response.status_code in (200, 422), response.text
    assert_clean(server, http)


def test_photo_decoding_limits(server, http):
    expect_error(post_file(http, "/v1/rgb", inputs.png_bomb(), "bomb.png"), 413, "image_too_large")
    expect_error(post_file(http, "/v1/rgb", b"", "empty.jpg"), 400, "empty_file")
    expect_error(post_file(http, "/v1/rgb", inputs.png_image()[:50], "cut.png"), 400, "truncated_input")
    expect_error(post_file(http, "/v1/rgb", inputs.nifti_bytes(inputs.small_volume())), 415, "unsupported_format")
    assert_clean(server, http)


def test_photo_without_a_hand(server, http, readiness):
    response = post_file(http, "/v1/rgb", inputs.png_image(320, 240, (90, 140, 200)), "sky.png")
    if "rgb" in readiness["models"]["unavailable"] or "rgb_detector" not in readiness["models"]:
        expect_error(response, 503, "model_unavailable")
    else:
        expect_error(response, 422, "no_hand_detected")
    assert_clean(server, http)


def test_bad_side(server, http):
    expect_error(post_file(http, "/v1/mri", b"x", side="middle"), 422)
    response = http.post("/v1/mri", files={"file": ("a.nii", b"x")}, data={"side": "middle"})
    expect_error(response, 422, "bad_side")
    assert_clean(server, http)


def test_multipart_structure_limits(server, http):
    body, ctype = inputs.multipart([(f"f{i}", None, b"v") for i in range(5000)] + [("file", "a.nii", b"x")])
    expect_error(http.post("/v1/mri", content=body, headers={"content-type": ctype}), 400, "too_many_parts")
    boundary = "B0undary"
    endless = (
        f'--{boundary}\r\nContent-Disposition: form-data; name="file"; filename="a.nii"\r\n'.encode()
        + b"X-Filler: yes\r\n" * 20000
        + b"\r\nx\r\n"
        + f"--{boundary}--\r\n".encode()
    )
    response = http.post(
        "/v1/mri", content=endless, headers={"content-type": f"multipart/form-data; boundary={boundary}"}
    )
    expect_error(response, 400, "too_many_headers")
    long_header = (
        f'--{boundary}\r\nContent-Disposition: form-data; name="file"; filename="{"a" * 20000}"\r\n\r\nx\r\n'
        f"--{boundary}--\r\n"
    ).encode()
    response = http.post(
        "/v1/mri", content=long_header, headers={"content-type": f"multipart/form-data; boundary={boundary}"}
    )
    expect_error(response, 400, "header_too_large")
    unterminated = f'--{boundary}\r\nContent-Disposition: form-data; name="file"\r\n\r\nabc'.encode()
    response = http.post(
        "/v1/mri", content=unterminated, headers={"content-type": f"multipart/form-data; boundary={boundary}"}
    )
    expect_error(response, 400, "invalid_multipart")
    no_file, ctype = inputs.multipart([("side", None, b"left")])
    expect_error(http.post("/v1/mri", content=no_file, headers={"content-type": ctype}), 422, "missing_file")
    expect_error(http.post("/v1/mri", content=b"raw", headers={"content-type": "application/octet-stream"}), 415)
    assert_clean(server, http)


def test_upload_size_limit_while_streaming(server, http):
    limit = 64 * 1024 * 1024

    def chunks():
        block = bytes(1024 * 1024)
        yield b'--B\r\nContent-Disposition: form-data; name="file"; filename="big.nii"\r\n\r\n'
        for _ in range(limit // len(block) + 4):
            yield block

    # No Content-Length (chunked): the limit must hold on the bytes received.
    response = http.post("/v1/mri", content=chunks(), headers={"content-type": "multipart/form-data; boundary=B"})
    expect_error(response, 413, "payload_too_large")
    # A declared Content-Length over the limit is refused before any body is read.
    head = trickle_head(server, length=limit + 1)
    data, elapsed = raw_request(server, head, [], gap_s=0.0)
    assert data.startswith(b"HTTP/1.1 413") and b'"payload_too_large"' in data and elapsed < 5
    assert_clean(server, http)


def raw_request(
    server, head: bytes, pieces: list[bytes], gap_s: float, read_timeout: float = 15.0
) -> tuple[bytes, float]:
    """Send ``head`` then ``pieces`` with ``gap_s`` between them; return what the server answered and when."""
    start = time.monotonic()
    with socket.create_connection(("127.0.0.1", server.port), timeout=read_timeout) as sock:
        sock.sendall(head)
        for piece in pieces:
            time.sleep(gap_s)
            try:
                sock.sendall(piece)
            except OSError:  # the server may have answered and closed already
                break
        data = read_until_closed(sock, read_timeout)
    return data, time.monotonic() - start


def trickle_head(server, length: int = 100_000) -> bytes:
    return (
        f"POST /v1/mri HTTP/1.1\r\nHost: 127.0.0.1:{server.port}\r\n"
        f"Content-Type: multipart/form-data; boundary=B\r\nContent-Length: {length}\r\nConnection: close\r\n\r\n"
        '--B\r\nContent-Disposition: form-data; name="file"; filename="slow.nii"\r\n\r\n'
    ).encode()


def test_trickling_upload_times_out(server, http):
    # Idle gap longer than the idle timeout (1 s in the test settings).
    data, elapsed = raw_request(server, trickle_head(server), [b"abc", b"def"], gap_s=2.5)
    assert data.startswith(b"HTTP/1.1 408"), data[:200]
    assert b'"upload_timeout"' in data
    assert elapsed < 10
    # Bytes arriving often enough, but the whole body taking longer than the upload timeout (4 s).
    data, elapsed = raw_request(server, trickle_head(server), [b"x"] * 40, gap_s=0.4)
    assert data.startswith(b"HTTP/1.1 408"), data[:200]
    assert elapsed < 12
    assert_clean(server, http)


def test_async_failure_is_reported_at_the_status_url(server, http):
    response = http.post("/v1/mri", params={"async": "true"}, files={"file": ("x.nii", b"")})
    assert response.status_code == 202
    url = response.json()["status_url"]
    deadline = time.monotonic() + 10
    while (polled := http.get(url)).status_code == 202 and time.monotonic() < deadline:
        time.sleep(0.05)
    body = expect_error(polled, 400, "empty_file")
    assert body["status"] == "failed"
    assert_clean(server, http)


def one_series_zip() -> bytes:
    volume = Volume(inputs.small_volume((12, 10, 4)), np.diag([1.0, 1.0, 2.0, 1.0]))
    return inputs.zip_with(
        {f"S0/IM{k:03d}": encode(ds) for k, ds in enumerate(series_datasets(volume, patient_name=PATIENT))}
    )


def test_no_patient_data_in_logs(server, http):
    post_file(http, "/v1/mri", two_series_zip(), filename=f"{PATIENT}_MRI.zip")
    post_file(http, "/v1/mri", one_series_zip(), filename=f"{PATIENT}_series.zip")
    post_file(http, "/v1/mri", inputs.nifti_bytes(inputs.small_volume()), filename=f"{PATIENT}.nii.gz")
    time.sleep(0.2)
    log = server.log_text()
    assert "POST /v1/mri" in log  # the access log is on
    assert "Doe" not in log and "Janet" not in log


def test_endless_http_header_lines(server, http):
    """Header lines without end in the request head itself: 431 JSON and the connection closed, quickly."""
    head = f"POST /v1/mri HTTP/1.1\r\nHost: 127.0.0.1:{server.port}\r\n".encode()
    data, elapsed = raw_request(server, head, [b"X-Filler-Header: yes\r\n" * 500] * 400, gap_s=0.0)
    assert data.startswith(b"HTTP/1.1 431"), data[:200]
    assert b'"request_header_too_large"' in data and elapsed < 15
    long_url = f"GET /v1/results/{'a' * 100_000} HTTP/1.1\r\nHost: x\r\n\r\n".encode()
    data, _ = raw_request(server, long_url, [], gap_s=0.0)
    assert data.startswith(b"HTTP/1.1 431"), data[:200]
    assert_clean(server, http)


def test_json_body_limits(server, http):
    """Non-upload bodies: bounded in size (declared or streamed) and in time."""
    big = b'{"beta": [' + b"0," * 600_000 + b"0]}"
    expect_error(
        http.post("/v1/layer", content=big, headers={"content-type": "application/json"}), 413, "payload_too_large"
    )

    def chunks():
        yield b'{"beta": ['
        for _ in range(400):
            yield b"0," * 2000

    response = http.post("/v1/layer", content=chunks(), headers={"content-type": "application/json"})
    expect_error(response, 413, "payload_too_large")
    head = (
        f"POST /v1/layer HTTP/1.1\r\nHost: 127.0.0.1:{server.port}\r\nContent-Type: application/json\r\n"
        "Content-Length: 5000\r\nConnection: close\r\n\r\n{"
    ).encode()
    data, elapsed = raw_request(server, head, [b'"beta"'], gap_s=2.5)
    assert data.startswith(b"HTTP/1.1 408") and b'"request_timeout"' in data, data[:200]
    assert elapsed < 10
    assert http.get("/healthz").status_code == 200
