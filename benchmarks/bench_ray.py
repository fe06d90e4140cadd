"""Scaling-out benchmark: single process vs Ray Serve on one and on two Ray nodes, on this machine, in one run.

Paths: ``POST /v1/layer`` (JSON beta/theta, one random hand per request) and ``POST /v1/rgb`` with a real photo
(multipart), when the photo pipeline is available (else the table says why not).
For each mode the service is started fresh, warmed up, then loaded by N keep-alive connections for a fixed
time (a light asyncio HTTP/1.1 client in this process, so the client costs little CPU); every latency is
recorded. A 1-client run of the layer path gives the latency a request pays for the extra hops.

Modes (each with the same settings, local result store, one onnxruntime thread per model):
- ``single``: ``python -m service.main`` (uvicorn, the in-process dynamic batcher).
- ``ray-1``: a Ray head (``--num-cpus 1``), one ingress + one replica per model, through the head's proxy.
- ``ray-2``: head + a second node (``--num-cpus 1`` each), one ingress + one replica per model on each node,
  clients split between the two nodes' proxies (as a load balancer in front of them would).

Usage::

    python benchmarks/bench_ray.py [--seconds 8] [--clients 16] [--modes single ray-1 ray-2]
                                   [--out benchmarks/results/ray.md]

Bounded: about (warm-up + seconds) per path and mode plus 30-60 s to start each Ray cluster.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.service.ray_cluster import LocalRayCluster, free_port, kill_tree, process_tree  # noqa: E402

PHOTO = ROOT.parent / "shared" / "hand_photos" / "photo1.jpg"
BOUNDARY = "pianobenchboundary7d1f"


# -- a small keep-alive HTTP/1.1 client ---------------------------------------------------------------------------


class Connection:
    def __init__(self, port: int) -> None:
        self.port = port
        self.reader: asyncio.StreamReader | None = None
        self.writer: asyncio.StreamWriter | None = None

    async def open(self) -> None:
        self.reader, self.writer = await asyncio.open_connection("127.0.0.1", self.port)
        self.writer.get_extra_info("socket").setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    async def request(self, path: str, body: bytes, content_type: str) -> int:
        assert self.reader is not None and self.writer is not None
        self.writer.write(
            f"POST {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: {content_type}\r\n"
            f"Content-Length: {len(body)}\r\n\r\n".encode()
            + body
        )
        status = int((await self.reader.readline()).split()[1])
        length, chunked, closing = 0, False, False
        while True:
            line = await self.reader.readline()
            if line in (b"\r\n", b""):
                break
            name, _, value = line.partition(b":")
            name = name.strip().lower()
            if name == b"content-length":
                length = int(value)
            elif name == b"transfer-encoding" and b"chunked" in value.lower():
                chunked = True
            elif name == b"connection" and b"close" in value.lower():
                closing = True
        if chunked:
            while True:
                size = int((await self.reader.readline()).split(b";")[0], 16)
                await self.reader.readexactly(size + 2)
                if size == 0:
                    break
        elif length:
            await self.reader.readexactly(length)
        if closing:
            await self.close()
            await self.open()
        return status

    async def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


@dataclass
class Workload:
    name: str
    path: str
    bodies: list[bytes]
    content_type: str


def layer_workload(n: int = 256, seed: int = 0) -> Workload:
    rng = np.random.default_rng(seed)
    bodies = [
        json.dumps(
            {
                "theta": (rng.normal(size=(20, 3)) * 0.2).round(5).tolist(),
                "beta": (rng.normal(size=10) * 0.8).round(4).tolist(),
                "translation_mm": (rng.normal(size=3) * 30).round(3).tolist(),
                "side": "left" if i % 2 else "right",
            }
        ).encode()
        for i in range(n)
    ]
    return Workload("layer", "/v1/layer", bodies, "application/json")


def photo_workload(photo: Path = PHOTO) -> Workload:
    data = photo.read_bytes()
    body = (
        f'--{BOUNDARY}\r\nContent-Disposition: form-data; name="file"; filename="{photo.name}"\r\n'
        f"Content-Type: image/jpeg\r\n\r\n".encode()
        + data
        + f"\r\n--{BOUNDARY}--\r\n".encode()
    )
    return Workload("photo", "/v1/rgb", [body], f"multipart/form-data; boundary={BOUNDARY}")


@dataclass
class Run:
    mode: str
    workload: str
    clients: int
    seconds: float
    latencies_ms: list[float] = field(default_factory=list)
    statuses: dict[int, int] = field(default_factory=dict)
    transport_errors: int = 0
    load_avg: float = 0.0

    @property
    def ok(self) -> int:
        return self.statuses.get(200, 0)

    @property
    def rps(self) -> float:
        return self.ok / self.seconds

    def pct(self, q: float) -> float:
        return float(np.percentile(self.latencies_ms, q)) if self.latencies_ms else float("nan")


async def drive(ports: list[int], work: Workload, clients: int, seconds: float, warmup: float, run: Run) -> None:
    connections = [Connection(ports[i % len(ports)]) for i in range(clients)]
    for connection in connections:
        await connection.open()
    start = time.monotonic()
    measure_from, stop_at = start + warmup, start + warmup + seconds

    async def loop(k: int, connection: Connection) -> None:
        i = k
        while time.monotonic() < stop_at:
            body = work.bodies[i % len(work.bodies)]
            i += clients
            sent = time.monotonic()
            try:
                status = await connection.request(work.path, body, work.content_type)
            except (OSError, asyncio.IncompleteReadError, ValueError, IndexError):
                if sent >= measure_from:
                    run.transport_errors += 1
                await connection.close()
                await connection.open()
                continue
            if sent >= measure_from:
                run.statuses[status] = run.statuses.get(status, 0) + 1
                if status == 200:
                    run.latencies_ms.append((time.monotonic() - sent) * 1000.0)

    await asyncio.gather(*(loop(k, c) for k, c in enumerate(connections)))
    for connection in connections:
        await connection.close()


def measure(mode: str, ports: list[int], work: Workload, clients: int, seconds: float, warmup: float) -> Run:
    run = Run(mode, work.name, clients, seconds, load_avg=os.getloadavg()[0])
    asyncio.run(drive(ports, work, clients, seconds, warmup, run))
    print(
        f"  {mode:7s} {work.name:6s} {clients:2d} clients: {run.rps:7.1f} req/s  p50 {run.pct(50):7.1f} ms  "
        f"p99 {run.pct(99):7.1f} ms  statuses {run.statuses} transport errors {run.transport_errors}",
        flush=True,
    )
    return run


def photo_available(port: int, work: Workload) -> str | None:
    """None if a photo request succeeds; else why not (the route's error)."""
    response = httpx.post(
        f"http://127.0.0.1:{port}{work.path}",
        content=work.bodies[0],
        headers={"Content-Type": work.content_type},
        timeout=120,
    )
    if response.status_code == 200:
        return None
    return f"{response.status_code} {response.text[:200]}"


# -- the three ways of running the service ----------------------------------------------------------------------


def base_settings(base: Path) -> dict[str, str]:
    return {
        "store_dir": str(base / "results"),
        "tmp_dir": str(base / "uploads"),
        "layer_onnx": str(ROOT / "artifacts" / "piano_layer.onnx"),
        "mri_model_dir": str(ROOT / "models" / "mri"),
        "rgb_model_dir": str(ROOT / "models" / "rgb"),
        "rgb_detector_dir": str(ROOT / "artifacts" / "rgb"),
        "onnx_threads": "1",
    }


class SingleProcess:
    def __init__(self, base: Path) -> None:
        self.port = free_port()
        env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
        env.update({f"PIANO_SERVE_{k.upper()}": v for k, v in base_settings(base).items()})
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "service.main", "--port", str(self.port), "--log-level", "warning"],
            cwd=base,
            env=env,
            stdout=(base / "single.log").open("wb"),
            stderr=subprocess.STDOUT,
        )
        deadline = time.monotonic() + 120
        while True:
            try:
                if httpx.get(f"http://127.0.0.1:{self.port}/readyz", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError((base / "single.log").read_text()[-3000:])
            time.sleep(0.5)
        self.ports = [self.port]

    def stop(self) -> None:
        kill_tree(process_tree(self.proc.pid))
        self.proc.wait(10)


class RayMode:
    def __init__(self, base: Path, nodes: int) -> None:
        self.cluster = LocalRayCluster(env={"PIANO_MODEL": os.environ["PIANO_MODEL"]})
        try:
            head = self.cluster.start_head(num_cpus=1)
            workers = [self.cluster.add_node(num_cpus=1) for _ in range(nodes - 1)]
            settings = base_settings(base)

            def deployment(name: str, cpus: float, **options) -> dict:
                return {
                    "name": name,
                    "num_replicas": nodes,
                    "max_replicas_per_node": 1,
                    "max_ongoing_requests": 64,
                    "ray_actor_options": {"num_cpus": cpus},
                    **options,
                }

            deployments = [
                deployment("PianoIngress", 0.5),
                deployment("model_piano_layer", 0.2, user_config={"max_batch_size": 32, "batch_wait_timeout_s": 0.002}),
            ]
            from service.config import Settings
            from service.scale.ray_app import deployment_name, discover_models

            for name in discover_models(Settings(**settings)):
                if name != "piano_layer":
                    deployments.append(deployment(deployment_name(name), 0.1))
            config = {
                "proxy_location": "EveryNode",
                "http_options": {"host": "127.0.0.1", "port": head.proxy_port},
                "applications": [
                    {
                        "name": "piano",
                        "route_prefix": "/",
                        "import_path": "service.scale.ray_app:build",
                        "args": {"models": "auto", "settings": settings},
                        "deployments": deployments,
                    }
                ],
            }
            self.cluster.deploy(self.cluster.write_config(config), head.proxy_port)
            self.ports = [head.proxy_port] + [w.proxy_port for w in workers]
            self.cluster.wait_ready([f"http://127.0.0.1:{p}" for p in self.ports], 300)
        except BaseException:
            self.cluster.shutdown()
            raise

    def stop(self) -> None:
        self.cluster.shutdown()


# -- the report -------------------------------------------------------------------------------------------------


MODE_TEXT = {
    "single": "single process (uvicorn + in-process batcher)",
    "ray-1": "Ray Serve, 1 node (1 CPU): 1 ingress + 1 replica per model",
    "ray-2": "Ray Serve, 2 nodes (1 CPU each): 2 ingress + 2 replicas per model",
}


def report(runs: list[Run], photo_note: dict[str, str], args, started: str, backend: str) -> str:
    lines = [
        "# Scaling out: single process vs Ray Serve (1 and 2 nodes)",
        "",
        f"Measured {started} by `benchmarks/bench_ray.py` (Ray {ray_version()}), one run, all modes on the same "
        f"machine one after the other: {platform.machine()}, {os.cpu_count()} cores shared with other jobs "
        "(the 1-minute load average when each measurement started is in the table). "
        f"{args.clients} keep-alive clients for {args.seconds:g} s after {args.warmup:g} s of warm-up; "
        f"requests/s counts 200 responses; latency percentiles are of those. PIANO layer backend: {backend}. "
        "Result store: local disk (per replica under Ray).",
        "",
        "| path | mode | clients | requests/s | p50 ms | p99 ms | non-200 | load avg |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for run in runs:
        bad = sum(n for s, n in run.statuses.items() if s != 200) + run.transport_errors
        lines.append(
            f"| {run.workload} | {MODE_TEXT[run.mode]} | {run.clients} | {run.rps:.1f} | {run.pct(50):.1f} | "
            f"{run.pct(99):.1f} | {bad} | {run.load_avg:.1f} |"
        )
    for mode, note in photo_note.items():
        lines.append(f"| photo | {MODE_TEXT[mode]} | – | not measured: {note} | | | | |")
    lines.append("")
    return "\n".join(lines)


def ray_version() -> str:
    import ray

    return ray.__version__


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seconds", type=float, default=8.0)
    parser.add_argument("--warmup", type=float, default=2.0)
    parser.add_argument("--clients", type=int, default=16)
    parser.add_argument("--photo-seconds", type=float, default=10.0)
    parser.add_argument("--modes", nargs="+", default=["single", "ray-1", "ray-2"], choices=list(MODE_TEXT))
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "ray.md")
    args = parser.parse_args()
    os.environ.setdefault("PIANO_MODEL", str(ROOT.parent / "shared" / "piano_model" / "PIANO_RIGHT_dict.pkl"))
    started = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    layer, photo = layer_workload(), photo_workload()
    runs: list[Run] = []
    photo_note: dict[str, str] = {}
    backend = "onnxruntime" if (ROOT / "artifacts" / "piano_layer.onnx").is_file() else "numpy"
    for mode in args.modes:
        print(f"{mode}: starting", flush=True)
        with tempfile.TemporaryDirectory(prefix="bench-ray-") as tmp:
            t0 = time.monotonic()
            service = SingleProcess(Path(tmp)) if mode == "single" else RayMode(Path(tmp), int(mode[-1]))
            print(f"  up in {time.monotonic() - t0:.0f} s", flush=True)
            try:
                runs.append(measure(mode, service.ports[:1], layer, 1, args.seconds / 2, 1.0))
                runs.append(measure(mode, service.ports, layer, args.clients, args.seconds, args.warmup))
                why = photo_available(service.ports[0], photo)
                if why is None:
                    runs.append(measure(mode, service.ports, photo, args.clients, args.photo_seconds, args.warmup))
                else:
                    photo_note[mode] = why
                    print(f"  photo path unavailable: {why}", flush=True)
            finally:
                service.stop()
    text = report(runs, photo_note, args, started, backend)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    if args.out.exists() and "<!-- analysis -->" in args.out.read_text():
        # Keep the hand-written analysis below the marker; replace the measured table above it.
        analysis = args.out.read_text().split("<!-- analysis -->", 1)[1]
        text += "\n<!-- analysis -->" + analysis
    args.out.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
