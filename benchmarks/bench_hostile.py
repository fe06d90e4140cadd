"""Hostile clients against a running service: each attack alongside a ``/healthz`` prober and a normal MRI upload.

The real server (``python -m service.main``, shipped limits) runs in a subprocess on 127.0.0.1. Each scenario
starts a prober (``GET /healthz`` every 20 ms on a kept-alive connection), a normal MRI upload (a synthetic hand,
as a hospital would send) and then the attack:

* *header flood*: 4 connections each sending one header line of 120 MiB that never ends;
* *8 gzip bombs*: 8 ``.nii.gz`` uploads at once, each under 1.1 MB, declaring 512^3 voxels (int16 and float64)
  that inflate to 256 MiB / 1 GiB of zeros;
* *zip bombs*: 4 zips at once of 300 entries of 1 MiB zeros each (300 KiB compressed);
* *20 slow clients*: 20 connections each sending one header line a second and never ending the head.

Every hostile request must be refused with its documented 4xx within a few seconds, the MRI upload must still
answer 200, ``/healthz`` p99 stay under 50 ms and the server's peak RSS (sampled every 10 ms from /proc) under
``--max-rss-gib`` (default 3). A baseline row runs the MRI upload and the prober alone.

Usage::

    python benchmarks/bench_hostile.py [--max-rss-gib 3] [--out benchmarks/results/hostile.md]
"""

from __future__ import annotations

import argparse
import contextlib
import http.client
import json
import os
import socket
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from urllib.request import urlopen

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.service.conftest import read_until_closed  # noqa: E402  (the checkout's tests, after the path)

GiB = 1024**3
HEALTHZ_P99_MS = 50.0


@dataclass
class Outcome:
    """One hostile request: what it got back and when."""

    status: int | None
    code: str | None
    seconds: float


@dataclass
class Scenario:
    name: str
    expected: dict[int, set[str]]  # status -> the documented codes for this attack
    refuse_within_s: float
    outcomes: list[Outcome] = field(default_factory=list)
    health_ms: list[float] = field(default_factory=list)
    peak_rss: int = 0
    mri_status: int | None = None
    mri_seconds: float = float("nan")

    def refused_as_documented(self) -> bool:
        return bool(self.outcomes) and all(
            o.status in self.expected and o.code in self.expected[o.status] and o.seconds <= self.refuse_within_s
            for o in self.outcomes
        )

    def health_p(self, q: float) -> float:
        return float(np.percentile(self.health_ms, q)) if self.health_ms else float("nan")

    def passed(self, max_rss: int) -> bool:
        hostile_ok = self.refused_as_documented() or not self.expected
        return hostile_ok and self.mri_status == 200 and self.health_p(99) < HEALTHZ_P99_MS and self.peak_rss <= max_rss


# -- the server ---------------------------------------------------------------------------------------------------


def start_server(workdir: Path):
    """The service as the tests start it (tests.service.conftest), but with every limit at its shipped default."""
    from service.config import Settings
    from tests.service.conftest import TEST_LIMITS
    from tests.service.conftest import start_server as start_test_server

    shipped = {name: str(Settings.model_fields[name[len("PIANO_SERVE_") :].lower()].default) for name in TEST_LIMITS}
    server = start_test_server(workdir, {**shipped, "PIANO_SERVE_LOG_LEVEL": "warning"}, timeout_s=120.0)
    ready = json.loads(urlopen(f"{server.url}/readyz", timeout=10).read())
    if "mri" in ready["models"]["unavailable"]:
        server.stop()
        raise SystemExit(f"the service has no MRI model: {ready['models']['unavailable']['mri']}")
    return server


def rss_bytes(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    return 0


class Watch:
    """Samples the server's RSS every 10 ms and probes ``/healthz`` every 20 ms while a scenario runs."""

    def __init__(self, pid: int, port: int, scenario: Scenario) -> None:
        self.pid, self.port, self.scenario = pid, port, scenario
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._rss, daemon=True), threading.Thread(target=self._probe)]

    def _rss(self) -> None:
        while not self._stop.is_set():
            self.scenario.peak_rss = max(self.scenario.peak_rss, rss_bytes(self.pid))
            self._stop.wait(0.01)

    def _probe(self) -> None:
        conn = http.client.HTTPConnection("127.0.0.1", self.port, timeout=30)
        while not self._stop.is_set():
            start = time.perf_counter()
            conn.request("GET", "/healthz")
            response = conn.getresponse()
            response.read()
            if response.status == 200:
                self.scenario.health_ms.append((time.perf_counter() - start) * 1e3)
            self._stop.wait(0.02)
        conn.close()

    def __enter__(self) -> Watch:
        for thread in self._threads:
            thread.start()
        time.sleep(0.3)  # a few samples before the attack starts
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        for thread in self._threads:
            thread.join(30)


# -- clients ----------------------------------------------------------------------------------------------------


def multipart(data: bytes, filename: str) -> tuple[bytes, str]:
    boundary = "hostileBoundary7"
    head = (
        f'--{boundary}\r\nContent-Disposition: form-data; name="file"; filename="{filename}"\r\n'
        "Content-Type: application/octet-stream\r\n\r\n"
    ).encode()
    return head + data + f"\r\n--{boundary}--\r\n".encode(), f"multipart/form-data; boundary={boundary}"


def post_upload(port: int, data: bytes, filename: str, timeout_s: float = 300.0) -> Outcome:
    body, content_type = multipart(data, filename)
    start = time.monotonic()
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=timeout_s)
    try:
        conn.request("POST", "/v1/mri", body=body, headers={"Content-Type": content_type})
        response = conn.getresponse()
        payload = response.read()
    finally:
        conn.close()
    code = None
    if response.status != 200:
        code = json.loads(payload).get("error")
    return Outcome(response.status, code, time.monotonic() - start)


def parse_raw_answer(data: bytes, start: float) -> Outcome:
    if not data.startswith(b"HTTP/1.1 "):
        return Outcome(None, None, time.monotonic() - start)
    status = int(data[9:12])
    code = None
    if b"\r\n\r\n" in data:
        with contextlib.suppress(ValueError):
            code = json.loads(data.split(b"\r\n\r\n", 1)[1]).get("error")
    return Outcome(status, code, time.monotonic() - start)


def header_flood(port: int, mib: int = 120) -> Outcome:
    start = time.monotonic()
    with socket.create_connection(("127.0.0.1", port), timeout=30) as sock:
        sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Big: ")
        block = b"a" * 65536
        try:
            for _ in range(mib * 16):
                sock.sendall(block)
        except OSError:  # refused: the server closed the connection
            pass
        return parse_raw_answer(read_until_closed(sock, 30.0), start)


def slow_client(port: int, lines: int = 30) -> Outcome:
    """A header line a second, listening in between: the answer is timed when it arrives."""
    start = time.monotonic()
    with socket.create_connection(("127.0.0.1", port), timeout=30) as sock:
        sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
        for i in range(lines):
            sock.settimeout(1.0)
            try:
                first = sock.recv(65536)
            except TimeoutError:
                sock.sendall(f"X-Slow-{i}: still-coming\r\n".encode())
                continue
            except ConnectionResetError:
                first = b""
            seconds = time.monotonic() - start  # when the answer (or the close) arrived
            outcome = parse_raw_answer(first + read_until_closed(sock, 10.0), start)
            outcome.seconds = seconds
            return outcome
        return parse_raw_answer(read_until_closed(sock, 30.0), start)


def run_scenario(
    scenario: Scenario, pid: int, port: int, mri: bytes, attacks: list[Callable[[], Outcome]], delay_s: float = 0.2
) -> Scenario:
    with Watch(pid, port, scenario):

        def upload() -> None:
            outcome = post_upload(port, mri, "hand.nii.gz")
            scenario.mri_status, scenario.mri_seconds = outcome.status, outcome.seconds

        normal = threading.Thread(target=upload)
        normal.start()
        time.sleep(delay_s)  # the MRI job is under way when the attack starts
        threads = []
        for attack in attacks:

            def run(attack=attack) -> None:
                scenario.outcomes.append(attack())

            threads.append(threading.Thread(target=run))
        for thread in threads:
            thread.start()
        for thread in [*threads, normal]:
            thread.join(600)
    return scenario


# -- inputs -----------------------------------------------------------------------------------------------------


def hand_mri() -> bytes:
    from model_export.synth import SynthConfig, generate_sample

    return generate_sample(5, SynthConfig(grid="scanner", scanner_shape=(128, 128, 40))).volume.to_nifti_bytes(
        compress=True
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--max-rss-gib", type=float, default=3.0, help="peak RSS bound of the server (GiB)")
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "hostile.md"))
    args = parser.parse_args(argv)
    max_rss = int(args.max_rss_gib * GiB)

    from model_export.machine import cpu_description
    from tests.service import inputs

    mri = hand_mri()
    bombs = [inputs.gzip_bomb_nifti((512, 512, 512), np.int16, mib=256)] * 4  # the whole 256 MiB int16 volume
    bombs += [inputs.gzip_bomb_nifti((512, 512, 512), np.float64, mib=1024)] * 4  # the whole 1 GiB float64 one
    zips = [inputs.zip_of_small_zero_entries(300)] * 4
    sizes = sorted({len(b) for b in bombs} | {len(z) for z in zips})
    load_before = "/".join(f"{x:.1f}" for x in os.getloadavg())
    too_large = {413: {"decompressed_too_large", "volume_too_large", "too_many_voxels"}}
    plan: list[tuple[Scenario, Callable[[int], list[Callable[[], Outcome]]]]] = [
        (Scenario("baseline: MRI upload alone", {}, 0.0), lambda port: []),
        (
            Scenario("header flood: 4 x 120 MiB header line", {431: {"request_header_too_large"}}, 3.0),
            lambda port: [lambda: header_flood(port)] * 4,
        ),
        (
            Scenario("8 gzip bombs at once (512^3 int16 / float64)", too_large, 5.0),
            lambda port: [lambda b=b: post_upload(port, b, "bomb.nii.gz") for b in bombs],
        ),
        (
            Scenario("4 zip bombs at once (300 x 1 MiB entries)", too_large, 5.0),
            lambda port: [lambda z=z: post_upload(port, z, "bomb.zip") for z in zips],
        ),
        (
            Scenario("20 slow clients (a header line a second)", {408: {"request_timeout"}}, 6.0),
            lambda port: [lambda: slow_client(port)] * 20,
        ),
    ]
    with tempfile.TemporaryDirectory(prefix="bench-hostile-") as tmp:
        server = start_server(Path(tmp))
        try:
            pid, port = server.proc.pid, server.port
            idle_rss = rss_bytes(pid)
            scenarios = [run_scenario(scenario, pid, port, mri, attacks(port)) for scenario, attacks in plan]
            alive = server.proc.poll() is None
        finally:
            server.stop()
    load_after = "/".join(f"{x:.1f}" for x in os.getloadavg())
    report = markdown(scenarios, args, max_rss, idle_rss, sizes, alive, cpu_description(), load_before, load_after)
    Path(args.out).write_text(report)
    print(report)
    return 0 if alive and all(s.passed(max_rss) for s in scenarios) else 1


def markdown(
    scenarios: list[Scenario],
    args: argparse.Namespace,
    max_rss: int,
    idle_rss: int,
    sizes: list[int],
    alive: bool,
    cpu: str,
    load_before: str,
    load_after: str,
) -> str:
    when = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    lines = [
        "# Hostile clients against the running service",
        "",
        f"Measured {when} by `python benchmarks/bench_hostile.py --max-rss-gib {args.max_rss_gib:g}` on {cpu} "
        f"({os.cpu_count()} CPU cores, shared with other jobs: load average {load_before} before, "
        f"{load_after} after).",
        "",
        "The service runs with its shipped limits (`REQUEST_HEAD_TIMEOUT_S` 5, `MAX_REQUEST_HEAD_BYTES` 64 KiB, "
        "`MAX_COMPRESSION_RATIO` 200, `MEMORY_BUDGET_BYTES` 2 GiB, `MAX_VOXELS` 512^3, 1 onnxruntime thread). "
        "In each scenario a prober sends `GET /healthz` every 20 ms on a kept-alive connection and a normal MRI "
        "upload (a synthetic hand, 128 x 128 x 40, .nii.gz) starts 0.2 s before the attack; the server's RSS is "
        f"sampled every 10 ms (idle after start-up: {idle_rss / 2**20:.0f} MiB). Attack files: "
        + ", ".join(f"{s / 2**20:.2f} MiB" for s in sizes)
        + ". *refused* counts hostile requests answered with their documented code within the time given; "
        f"a row passes when all are, the MRI upload answers 200, `/healthz` p99 < {HEALTHZ_P99_MS:g} ms and "
        f"peak RSS <= {max_rss / GiB:g} GiB.",
        "",
        "| scenario | hostile requests | refused as documented (codes) | slowest refusal s | MRI upload | "
        "/healthz p50 / p99 / max ms | peak RSS MiB | pass |",
        "|---|---:|---|---:|---|---:|---:|---|",
    ]
    for s in scenarios:
        codes = sorted({f"{o.status} {o.code}" for o in s.outcomes})
        refused = sum(
            o.status in s.expected and o.code in s.expected[o.status] and o.seconds <= s.refuse_within_s
            for o in s.outcomes
        )
        slowest = max((o.seconds for o in s.outcomes), default=float("nan"))
        hostile = (
            f"{refused}/{len(s.outcomes)} within {s.refuse_within_s:g} s ({', '.join(codes)})" if s.outcomes else "-"
        )
        lines.append(
            f"| {s.name} | {len(s.outcomes)} | {hostile} | {slowest:.2f} | {s.mri_status} in {s.mri_seconds:.1f} s | "
            f"{s.health_p(50):.1f} / {s.health_p(99):.1f} / {max(s.health_ms, default=float('nan')):.1f} | "
            f"{s.peak_rss / 2**20:.0f} | {'yes' if s.passed(max_rss) else 'NO'} |"
        )
    lines += ["", f"The server was {'still' if alive else 'NOT'} running after the last scenario.", ""]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
