"""The request head over a real socket: bounded in size even when a line never ends, and in time."""

from __future__ import annotations

import json
import socket
import threading
import time

import httpx
import pytest

from tests.service.conftest import read_until_closed, start_server

HEAD_TIMEOUT_S = 1.5


@pytest.fixture(scope="module")
def guarded(tmp_path_factory):
    srv = start_server(tmp_path_factory.mktemp("head"), {"PIANO_SERVE_REQUEST_HEAD_TIMEOUT_S": str(HEAD_TIMEOUT_S)})
    yield srv
    srv.stop()


class _Prober:
    """Times ``GET /healthz`` every 20 ms while a test runs."""

    def __init__(self, url: str) -> None:
        self.url = url
        self.latencies: list[float] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        with httpx.Client(timeout=10.0) as client:
            while not self._stop.is_set():
                start = time.monotonic()
                assert client.get(f"{self.url}/healthz").status_code == 200
                self.latencies.append(time.monotonic() - start)
                self._stop.wait(0.02)

    def __enter__(self) -> _Prober:
        self._thread.start()
        deadline = time.monotonic() + 10
        while not self.latencies and time.monotonic() < deadline:
            time.sleep(0.01)
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(15)


def test_a_header_line_that_never_ends_is_refused_at_the_limit(guarded):
    start = time.monotonic()
    sent = 0
    with _Prober(guarded.url) as prober, socket.create_connection(("127.0.0.1", guarded.port), timeout=10) as sock:
        sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Big: ")
        block = b"a" * 65536
        try:
            for _ in range(256):  # up to 16 MiB without a line end
                sock.sendall(block)
                sent += len(block)
        except OSError:  # refused and closed: the rest is not read
            pass
        data = read_until_closed(sock, 10.0)
        elapsed = time.monotonic() - start
    assert data.startswith(b"HTTP/1.1 431"), data[:200]
    body = json.loads(data.split(b"\r\n\r\n", 1)[1])
    assert body["error"] == "request_header_too_large" and "65536" in body["detail"]
    assert elapsed < 5.0
    assert len(prober.latencies) >= 1 and max(prober.latencies) < 1.0
    assert httpx.get(f"{guarded.url}/healthz").status_code == 200


def test_a_head_sent_too_slowly_is_answered_408(guarded):
    start = time.monotonic()
    with socket.create_connection(("127.0.0.1", guarded.port), timeout=10) as sock:
        sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
        try:
            for i in range(20):  # a header line every 0.4 s: each arrives in time, the head never ends
                time.sleep(0.4)
                sock.sendall(f"X-Slow-{i}: y\r\n".encode())
        except OSError:
            pass
        data = read_until_closed(sock, 10.0)
    elapsed = time.monotonic() - start
    assert data.startswith(b"HTTP/1.1 408"), data[:200]
    assert json.loads(data.split(b"\r\n\r\n", 1)[1])["error"] == "request_timeout"
    assert elapsed < HEAD_TIMEOUT_S + 3.0


def test_a_silent_connection_is_closed(guarded):
    start = time.monotonic()
    with socket.create_connection(("127.0.0.1", guarded.port), timeout=10) as sock:
        data = read_until_closed(sock, HEAD_TIMEOUT_S + 5.0)
    assert data == b"" and time.monotonic() - start < HEAD_TIMEOUT_S + 3.0


def test_the_head_timeout_ends_with_the_head(guarded):
    """A body taking longer than the head timeout (each piece within the idle timeout) is still served, and the
    kept-alive connection takes a second request."""
    body = json.dumps({"side": "left"}).encode()
    pieces = [body[:4], body[4:8], body[8:]]
    head = (
        f"POST /v1/layer HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: {len(body)}\r\n\r\n"
    ).encode()
    with socket.create_connection(("127.0.0.1", guarded.port), timeout=10) as sock:
        sock.sendall(head)
        for piece in pieces:
            time.sleep(0.6)  # 1.8 s in all, longer than the head timeout
            sock.sendall(piece)
        sock.settimeout(10)
        first = sock.recv(65536)
        assert first.startswith(b"HTTP/1.1 200"), first[:200]
        sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n")
        second = read_until_closed(sock, 10.0)
    assert second.split(b"\r\n", 1)[0].endswith(b"200 OK"), second[:200]
