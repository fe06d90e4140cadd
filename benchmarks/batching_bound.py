"""How far dynamic batching raises throughput for the PIANO layer in a Python HTTP server with almost nothing else.

`bench_service.py` measures the real service; this measures a lean reference for it. The server here is a raw ASGI app
under the same uvicorn (httptools, uvloop) with nothing but the layer: parse the hand's JSON, run the PIANO
layer on onnxruntime (one thread), answer the 25 joints. No FastAPI, validation, placing, measurements or
store. *single* runs the layer once per request (batch-size-1 serving); *batch* runs it once per event-loop
turn on every request that arrived in it (a batcher with no thread hand-off and no queue delay). The same
client as `bench_service.py` (keep-alive HTTP/1.1, one asyncio process) drives it, alternating the two
servers round by round.

Run: ``PIANO_MODEL=... .venv/bin/python benchmarks/batching_bound.py`` (``--seconds``, ``--rounds``); needs
the set-up's ``artifacts/piano_layer.onnx``. Writes ``benchmarks/results/batching_bound.md``.
"""

from __future__ import annotations

import argparse
import asyncio
import datetime as dt
import json
import os
import platform
import subprocess
import sys
import time
import urllib.request
from functools import cache
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_service import free_port, load, load_average

ROOT = Path(__file__).resolve().parents[1]
CLIENTS = (1, 4, 16)


@cache
def _session():
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = options.inter_op_num_threads = 1
    return ort.InferenceSession(os.environ["BOUND_LAYER_ONNX"], options, providers=["CPUExecutionProvider"])


def _joints(pose: np.ndarray, beta: np.ndarray) -> np.ndarray:
    return _session().run(["joints"], {"pose": pose, "beta": beta})[0]


class _Batcher:
    """Runs the layer once per event-loop turn on every hand submitted during it."""

    def __init__(self) -> None:
        self.pending: list[tuple[np.ndarray, np.ndarray, asyncio.Future]] = []

    def submit(self, pose: np.ndarray, beta: np.ndarray) -> asyncio.Future:
        loop = asyncio.get_running_loop()
        if not self.pending:
            loop.call_soon(self._flush)
        future = loop.create_future()
        self.pending.append((pose, beta, future))
        return future

    def _flush(self) -> None:
        items, self.pending = self.pending, []
        joints = _joints(np.stack([p for p, _, _ in items]), np.stack([b for _, b, _ in items]))
        for (_, _, future), j in zip(items, joints, strict=True):
            future.set_result(j)


_batcher = _Batcher()


async def app(scope, receive, send) -> None:
    """``POST`` a hand ``{"theta", "beta"}`` (any path): ``{"joints", "timings_ms"}``; ``GET /healthz``: ``{}``."""
    if scope["type"] != "http":
        return
    body = b""
    while True:
        message = await receive()
        body += message.get("body", b"")
        if not message.get("more_body"):
            break
    out = b"{}"
    if scope["method"] == "POST":
        hand = json.loads(body)
        pose, beta = np.asarray(hand["theta"], np.float32), np.asarray(hand["beta"], np.float32)
        if os.environ["BOUND_MODE"] == "single":
            joints = _joints(pose[None], beta[None])[0]
        else:
            joints = await _batcher.submit(pose, beta)
        timings = {"inference": 0.0, "encode": 0.0, "total": 0.0}  # the client samples these fields
        out = json.dumps({"joints": joints.round(3).tolist(), "timings_ms": timings}).encode()
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(out)).encode())]
    await send({"type": "http.response.start", "status": 200, "headers": headers})
    await send({"type": "http.response.body", "body": out})


def _start(mode: str, layer: Path) -> tuple[subprocess.Popen, int]:
    port = free_port()
    env = {**os.environ, "BOUND_MODE": mode, "BOUND_LAYER_ONNX": str(layer), "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "uvicorn", "batching_bound:app", "--app-dir", str(Path(__file__).parent),
           "--port", str(port), "--loop", "uvloop", "--http", "httptools", "--no-access-log",
           "--log-level", "warning"]  # fmt: skip
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        try:
            urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=1)
            return proc, port
        except OSError:
            time.sleep(0.1)
    proc.kill()
    raise SystemExit("the bound server did not start")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seconds", type=float, default=4.0)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--layer-onnx", type=Path, default=ROOT / "artifacts" / "piano_layer.onnx")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "batching_bound.md")
    args = parser.parse_args(argv)
    if not args.layer_onnx.is_file():
        raise SystemExit(f"{args.layer_onnx} is missing: run scripts/setup.sh first")
    before = load_average()
    rps: dict[tuple[str, int], list[float]] = {}
    for _ in range(args.rounds):
        for mode in ("single", "batch"):
            proc, port = _start(mode, args.layer_onnx.resolve())
            try:
                for clients in CLIENTS:
                    _, ok, errors, _, _ = asyncio.run(load(port, clients, args.seconds, 1.0, False))
                    if errors:
                        raise SystemExit(f"{errors} failed requests ({mode}, {clients} clients)")
                    rps.setdefault((mode, clients), []).append(ok / args.seconds)
            finally:
                proc.terminate()
                proc.wait()
    rows = []
    for clients in CLIENTS:
        single, batch = (float(np.mean(rps[(m, clients)])) for m in ("single", "batch"))
        rounds = {m: "/".join(f"{x:.0f}" for x in rps[(m, clients)]) for m in ("single", "batch")}
        rows.append(f"| {clients} | {single:.0f} ({rounds['single']}) | {batch:.0f} ({rounds['batch']}) | "
                    f"{batch / single:.2f}x |")  # fmt: skip
    per_request_ms = 1000.0 / float(np.mean(rps[("single", CLIENTS[-1])]))
    text = "\n".join([
        "# Dynamic batching with almost nothing else: the PIANO layer behind a bare ASGI server",
        "",
        f"Measured {dt.datetime.now(dt.UTC):%Y-%m-%d %H:%M} UTC by `python benchmarks/batching_bound.py --seconds "
        f"{args.seconds:g} --rounds {args.rounds}` on {platform.machine()}, {os.cpu_count()} CPU cores (load "
        f"average {before} before, {load_average()} after). See the script's docstring for what runs.",
        "",
        "| clients | single: req/s (rounds) | batch: req/s (rounds) | batch / single |",
        "|---:|---:|---:|---:|",
        *rows,
        "",
        f"Without batching a request costs this server {per_request_ms:.2f} ms at {CLIENTS[-1]} clients, of which",
        "the layer's call at batch size 1 is about 0.2 ms (`service.md`); the rest is what a Python HTTP server",
        "costs before any application code (httptools parsing, the ASGI hand-offs, JSON in and out). Batching",
        "can remove only the model's share, and its own hand-offs cost something, so even here it stays short",
        "of doubling the throughput. The real service adds about 1.5 ms of work per request that batching does",
        "not touch (validation, placing and mirroring, the result store), hence its 1.0-1.1x in `service.md`.",
        "",
    ])  # fmt: skip
    args.out.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
