"""Service benchmark over real HTTP: the PIANO layer path with dynamic batching on vs off.

For each mode the real server (``python -m service.main``) runs in a subprocess on 127.0.0.1; a separate
asyncio client process-side load generator keeps N keep-alive connections busy with ``POST /v1/layer``
requests (one random hand each) for a fixed time and records every latency. At the highest concurrency a
prober sends ``GET /healthz`` every 20 ms on its own connection, to show the event loop stays responsive
while the service is saturated. Mean batch sizes come from the server's own ``/metrics``.

Usage::

    python benchmarks/bench_service.py [--seconds 8] [--clients 1 4 16] [--out benchmarks/results/service.md]

Bounded in time (modes x concurrencies x (warm-up + seconds)) and single-threaded onnxruntime, as the
machine is shared.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import re
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


VARIANTS = {
    "full": "/v1/layer",  # the whole hand JSON, measurements included
    "lean": "/v1/layer?measurements=false",  # the same without the ~3 ms of clinical measurements per hand
}


@dataclass
class RunResult:
    variant: str
    mode: str
    clients: int
    requests: int
    errors: int
    seconds: float
    latencies_ms: np.ndarray
    health_ms: np.ndarray | None
    mean_batch: float
    server_ms: np.ndarray  # median (inference, encode, total) reported by the server in timings_ms
    round_rps: list[float] = field(default_factory=list)

    @property
    def rps(self) -> float:
        return self.requests / self.seconds

    def pct(self, q: float, values: np.ndarray | None = None) -> float:
        values = self.latencies_ms if values is None else values
        return float(np.percentile(values, q)) if values is not None and len(values) else float("nan")


# -- minimal keep-alive HTTP/1.1 client (cheap enough not to be the bottleneck) ----------------------------------


class Connection:
    def __init__(self, host: str, port: int) -> None:
        self.host, self.port = host, port
        self.reader: asyncio.StreamReader | None = None
        self.writer: asyncio.StreamWriter | None = None

    async def open(self) -> None:
        self.reader, self.writer = await asyncio.open_connection(self.host, self.port)
        sock = self.writer.get_extra_info("socket")
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    async def request(self, method: str, path: str, body: bytes = b"") -> tuple[int, bytes]:
        assert self.reader is not None and self.writer is not None
        head = f"{method} {path} HTTP/1.1\r\nHost: {self.host}\r\nContent-Length: {len(body)}\r\n"
        if body:
            head += "Content-Type: application/json\r\n"
        self.writer.write(head.encode() + b"\r\n" + body)
        status_line = await self.reader.readline()
        status = int(status_line.split()[1])
        length = 0
        while True:
            line = await self.reader.readline()
            if line in (b"\r\n", b""):
                break
            name, _, value = line.partition(b":")
            if name.strip().lower() == b"content-length":
                length = int(value)
        data = await self.reader.readexactly(length) if length else b""
        return status, data

    async def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


def hand_bodies(n: int, seed: int = 0) -> list[bytes]:
    rng = np.random.default_rng(seed)
    return [
        json.dumps(
            {
                "theta": (rng.normal(size=(20, 3)) * 0.2).round(5).tolist(),
                "beta": (rng.normal(size=10) * 150).round(3).tolist(),
                "translation_mm": (rng.normal(size=3) * 30).round(3).tolist(),
                "side": "left" if i % 2 else "right",
            }
        ).encode()
        for i in range(n)
    ]


async def load(
    port: int, clients: int, seconds: float, warmup: float, probe: bool, path: str = "/v1/layer"
) -> tuple[list, int, int, list, list]:
    bodies = hand_bodies(64)
    latencies: list[float] = []
    health: list[float] = []
    server_ms: list[tuple[float, float, float]] = []  # (inference, encode, total) from sampled responses
    counts = {"ok": 0, "err": 0}
    start_measure = time.perf_counter() + warmup
    stop = start_measure + seconds

    async def client(index: int) -> None:
        conn = Connection("127.0.0.1", port)
        await conn.open()
        i = index
        try:
            while (now := time.perf_counter()) < stop:
                status, data = await conn.request("POST", path, bodies[i % len(bodies)])
                i += clients
                done = time.perf_counter()
                if now >= start_measure:
                    if status == 200:
                        counts["ok"] += 1
                        latencies.append((done - now) * 1000.0)
                        if counts["ok"] % 10 == 0:
                            t = json.loads(data)["timings_ms"]
                            server_ms.append((t["inference"], t["encode"], t["total"]))
                    else:
                        counts["err"] += 1
        finally:
            await conn.close()

    async def prober() -> None:
        conn = Connection("127.0.0.1", port)
        await conn.open()
        try:
            while (now := time.perf_counter()) < stop:
                status, _ = await conn.request("GET", "/healthz")
                if now >= start_measure and status == 200:
                    health.append((time.perf_counter() - now) * 1000.0)
                await asyncio.sleep(0.02)
        finally:
            await conn.close()

    tasks = [client(i) for i in range(clients)] + ([prober()] if probe else [])
    await asyncio.gather(*tasks)
    return latencies, counts["ok"], counts["err"], health, server_ms


def batch_stats(port: int, model: str = "piano_layer") -> tuple[float, float]:
    """(sum, count) of one model's batch-size histogram from /metrics (default: the PIANO layer's)."""
    import urllib.request

    text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=10).read().decode()
    total = re.search(rf'piano_batch_size_sum\{{model="{model}"\}} ([0-9.e+]+)', text)
    count = re.search(rf'piano_batch_size_count\{{model="{model}"\}} ([0-9.e+]+)', text)
    return (float(total.group(1)) if total else 0.0), (float(count.group(1)) if count else 0.0)


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def start_server(workdir: Path, batching: bool, args: argparse.Namespace) -> tuple[subprocess.Popen, int]:
    import urllib.request

    port = free_port()
    env = {
        **os.environ,
        "PYTHONPATH": str(ROOT),
        "OMP_NUM_THREADS": "1",
        "PIANO_SERVE_BATCHING": "true" if batching else "false",
        "PIANO_SERVE_MAX_BATCH_SIZE": str(args.max_batch_size),
        "PIANO_SERVE_MAX_QUEUE_DELAY_MS": str(args.max_queue_delay_ms),
        "PIANO_SERVE_MAX_QUEUE_SIZE": "1024",
        "PIANO_SERVE_LAYER_BACKEND": "onnx",
        "PIANO_SERVE_LAYER_ONNX": str(Path(args.layer_onnx).resolve()),
        "PIANO_SERVE_ONNX_THREADS": str(getattr(args, "onnx_threads", 1)),
        "PIANO_SERVE_STORE_DIR": str(workdir / "results"),
        "PIANO_SERVE_STORE_MAX_BYTES": str(256 * 1024 * 1024),
        "PIANO_SERVE_LOG_LEVEL": "warning",
        "PIANO_SERVE_MRI_MODEL_DIR": str(workdir / "none"),
    }
    proc = subprocess.Popen(
        [sys.executable, "-m", "service.main", "--port", str(port)],
        cwd=workdir,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=(workdir / "server.log").open("wb"),
    )
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise SystemExit(f"server exited: {(workdir / 'server.log').read_text()}")
        try:
            ready = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{port}/readyz", timeout=2).read())
            if ready.get("ready"):
                return proc, port
        except OSError:
            time.sleep(0.2)
    proc.kill()
    raise SystemExit("server did not become ready")


def measure(port: int, variant: str, mode: str, clients: int, args: argparse.Namespace) -> RunResult:
    before = batch_stats(port)
    probe = clients == max(args.clients)
    latencies, ok, err, health, server_ms = asyncio.run(
        load(port, clients, args.seconds, args.warmup, probe, VARIANTS[variant])
    )
    after = batch_stats(port)
    batches = after[1] - before[1]
    return RunResult(
        variant=variant,
        mode=mode,
        clients=clients,
        requests=ok,
        errors=err,
        seconds=args.seconds,
        latencies_ms=np.array(latencies),
        health_ms=np.array(health) if probe else None,
        mean_batch=(after[0] - before[0]) / batches if batches else float("nan"),
        server_ms=np.median(np.array(server_ms), axis=0) if server_ms else np.full(3, np.nan),
    )


def pooled(rounds: list[RunResult]) -> RunResult:
    """Several rounds of one configuration as one result: all requests, latencies and probes together."""
    first = rounds[0]
    health = [r.health_ms for r in rounds if r.health_ms is not None]
    return RunResult(
        variant=first.variant,
        mode=first.mode,
        clients=first.clients,
        requests=sum(r.requests for r in rounds),
        errors=sum(r.errors for r in rounds),
        seconds=sum(r.seconds for r in rounds),
        latencies_ms=np.concatenate([r.latencies_ms for r in rounds]),
        health_ms=np.concatenate(health) if health else None,
        mean_batch=float(np.nanmean([r.mean_batch for r in rounds])),
        server_ms=np.nanmedian([r.server_ms for r in rounds], axis=0),
        round_rps=[r.rps for r in rounds],
    )


def run_all(args: argparse.Namespace) -> list[RunResult]:
    """Both servers up at once; rounds alternate between them so background load hits both alike."""
    results = []
    with tempfile.TemporaryDirectory(prefix="piano-bench-") as tmp:
        servers = {}
        try:
            for mode in args.modes:
                workdir = Path(tmp) / mode
                workdir.mkdir()
                servers[mode] = start_server(workdir, mode == "on", args)
            for variant in args.variants:
                for clients in args.clients:
                    rounds: dict[str, list[RunResult]] = {mode: [] for mode in args.modes}
                    for _ in range(args.rounds):
                        for mode in args.modes:
                            rounds[mode].append(measure(servers[mode][1], variant, mode, clients, args))
                    for mode in args.modes:
                        result = pooled(rounds[mode])
                        print(
                            f"{variant} batching {mode:3s} clients {clients:2d}: {result.rps:7.1f} req/s "
                            f"(rounds {', '.join(f'{x:.0f}' for x in result.round_rps)})"
                            f"  p50 {result.pct(50):6.2f} ms  p99 {result.pct(99):6.2f} ms"
                            f"  mean batch {result.mean_batch:5.2f}  errors {result.errors}"
                            + (
                                f"  healthz p99 {result.pct(99, result.health_ms):.2f} ms"
                                if result.health_ms is not None
                                else ""
                            ),
                            flush=True,
                        )
                        results.append(result)
        finally:
            for proc, _ in servers.values():
                proc.terminate()
                proc.wait(15)
    return results


def markdown(
    results: list[RunResult], args: argparse.Namespace, load_before: str, load_after: str, costs: dict[int, float]
) -> str:
    top = max(args.clients)
    cost_text = ", ".join(f"{ms:.2f} ms at batch {b} ({ms / b:.3f} ms/hand)" for b, ms in costs.items())
    lines = [
        "# Service benchmark: PIANO layer path over HTTP, dynamic batching on vs off",
        "",
        f"Measured {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())} by `python benchmarks/bench_service.py "
        f"--seconds {args.seconds:g} --rounds {args.rounds}` on this project's development machine "
        f"({platform.machine()}, "
        f"{os.cpu_count()} CPU cores, shared with other jobs: load average {load_before} before, {load_after} "
        "after; numbers vary from run to run).",
        "",
        "Each request: `POST /v1/layer` with one random hand (θ, β, translation, side). The server runs the PIANO",
        "layer (onnxruntime, 1 thread) through the dynamic batcher, places and mirrors the hand, writes the result",
        "to the store and answers the hand JSON; *full* also computes the clinical measurements (bone lengths, joint",
        "angles, bone volumes: about 3 ms of numpy per hand), *lean* skips them (`?measurements=false`). Clients are",
        "keep-alive HTTP/1.1 connections from one asyncio process on the same machine, each sending its next request",
        f"as soon as the last is answered, in {args.rounds} rounds of {args.seconds:g} s (after {args.warmup:g} s "
        "warm-up each) that alternate between the two servers, both running, so that background load falls on",
        "both alike; req/s is over all rounds (each round's in brackets), latencies pooled. Batching on:",
        f"max_batch_size {args.max_batch_size}, max_queue_delay {args.max_queue_delay_ms:g} ms; off: every request",
        f"its own model call (batch size 1). At {top} clients a prober sends `GET /healthz` every 20 ms.",
        "The server columns are medians of `timings_ms` in every 10th response: *inference* is submit-to-result",
        "through the batcher (queueing included), *total* the server's whole handling after the body was parsed.",
        "",
        f"The layer alone on onnxruntime (1 thread, measured in the same run): {cost_text}.",
        "",
        "| variant | batching | clients | requests | req/s | p50 ms | p99 ms | mean batch | server: inference / "
        "encode / total ms | errors | /healthz p99 ms |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in results:
        health = f"{r.pct(99, r.health_ms):.1f}" if r.health_ms is not None and len(r.health_ms) else ""
        rounds = "/".join(f"{x:.0f}" for x in r.round_rps)
        lines.append(
            f"| {r.variant} | {r.mode} | {r.clients} | {r.requests} | {r.rps:.1f} ({rounds}) | {r.pct(50):.2f} | "
            f"{r.pct(99):.2f} | {r.mean_batch:.2f} | {r.server_ms[0]:.2f} / {r.server_ms[1]:.2f} / "
            f"{r.server_ms[2]:.2f} | {r.errors} | {health} |"
        )
    by = {(r.variant, r.mode, r.clients): r for r in results}
    lines.append("")
    for variant in args.variants:
        on, off = by.get((variant, "on", top)), by.get((variant, "off", top))
        if on and off:
            ratio = on.rps / off.rps
            health_p99 = max(on.pct(99, on.health_ms), off.pct(99, off.health_ms))
            lines.append(
                f"- *{variant}*: at {top} clients batching gives **{ratio:.2f}x** the throughput of batch-size-1 "
                f"serving (target ≥ 2x: {'met' if ratio >= 2 else 'not met'}); /healthz p99 while saturated "
                f"{health_p99:.1f} ms (target < 50 ms: {'met' if health_p99 < 50 else 'not met'})."
            )
    return "\n".join(lines) + "\n"


def model_costs(path: str, sizes=(1, 4, 16, 32), repeats: int = 50) -> dict[int, float]:
    """ms per onnxruntime call of the layer alone (1 thread) at each batch size, measured here."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = options.inter_op_num_threads = 1
    session = ort.InferenceSession(path, options, providers=["CPUExecutionProvider"])
    names = {i.name for i in session.get_inputs()}
    rng = np.random.default_rng(0)
    costs = {}
    for b in sizes:
        feed = {
            "pose": (rng.normal(size=(b, 20, 3)) * 0.2).astype(np.float32),
            "beta": rng.normal(size=(b, 10)).astype(np.float32),
        }
        if "trans" in names:
            feed["trans"] = np.zeros((b, 3), np.float32)
        for _ in range(5):
            session.run(None, feed)
        start = time.perf_counter()
        for _ in range(repeats):
            session.run(None, feed)
        costs[b] = (time.perf_counter() - start) / repeats * 1000.0
    return costs


def load_average() -> str:
    try:
        return "/".join(f"{x:.1f}" for x in os.getloadavg())
    except OSError:
        return "?"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seconds", type=float, default=4.0, help="per round")
    parser.add_argument("--rounds", type=int, default=3, help="alternating rounds per configuration")
    parser.add_argument("--warmup", type=float, default=1.5)
    parser.add_argument("--clients", type=int, nargs="+", default=[1, 4, 16])
    parser.add_argument("--max-batch-size", type=int, default=32)
    parser.add_argument("--max-queue-delay-ms", type=float, default=0.0)
    parser.add_argument("--layer-onnx", default=str(ROOT / "artifacts" / "piano_layer.onnx"))
    parser.add_argument("--modes", nargs="+", choices=["on", "off"], default=["on", "off"])
    parser.add_argument("--variants", nargs="+", choices=list(VARIANTS), default=["lean", "full"])
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "service.md"))
    args = parser.parse_args(argv)
    if not Path(args.layer_onnx).is_file():
        parser.error(f"{args.layer_onnx} not found: run `piano export-layer --out {args.layer_onnx}` first")
    results = []
    load_before = load_average()
    costs = model_costs(args.layer_onnx)
    results = run_all(args)
    text = markdown(results, args, load_before, load_average(), costs)
    if args.out != "-":
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
