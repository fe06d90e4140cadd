"""The RGB path through the service over real HTTP: latency of one photo, and batching under concurrency.

The real server (``python -m service.main``, started by :func:`bench_service.start_server`) runs on
127.0.0.1 with the set-up detector and the committed regressor, once with dynamic batching on and once off.
The photo is ``photo3.jpg`` of the shared samples (one right hand) resized to about one megapixel and
re-encoded as JPEG (quality 90), sent as the multipart field ``file`` to ``POST /v1/rgb``:

1. one client, requests one after the other: client-side latency (p50/p90/min) and the server's own
   ``timings_ms`` (decode, inference = detection + lift + fit, labels = label PNG + overlay, encode, total);
2. several clients at once: photos/s, latency percentiles, and the mean batch sizes of the detector and
   regressor models from the server's ``/metrics``.

Usage::

    python benchmarks/bench_rgb_service.py [--requests 40] [--clients 4] [--seconds 10]
        [--out benchmarks/results/rgb_service.md]

The machine is shared: the 1-minute load average before and after is recorded, and both servers are
measured in alternating rounds so that background load falls on both alike.
"""

from __future__ import annotations

import argparse
import asyncio
import datetime as dt
import io
import os
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np
from bench_service import ROOT, batch_stats, load_average, start_server
from PIL import Image

from model_export.machine import cpu_description

PHOTO = ROOT.parent / "shared" / "hand_photos" / "photo3.jpg"
MODELS = ("rgb_palm", "rgb_landmarks", "rgb_lift")
SERVER_KEYS = ("decode", "inference", "labels", "encode", "total")  # the server's timings_ms, in order
TARGET_P50_MS = 100.0


def one_megapixel_jpeg(path: Path) -> tuple[bytes, tuple[int, int]]:
    """``path`` scaled to about 1 MP (aspect kept) as a quality-90 JPEG, and its size."""
    image = Image.open(path).convert("RGB")
    scale = (1e6 / (image.width * image.height)) ** 0.5
    image = image.resize((round(image.width * scale), round(image.height * scale)), Image.LANCZOS)
    buffer = io.BytesIO()
    image.save(buffer, "JPEG", quality=90)
    return buffer.getvalue(), image.size


def mean_batches(before: dict[str, tuple[float, float]], after: dict[str, tuple[float, float]]) -> dict[str, float]:
    """Mean batch size of each model between two :func:`bench_service.batch_stats` readings."""
    out = {}
    for model in MODELS:
        n = after[model][1] - before[model][1]
        out[model] = (after[model][0] - before[model][0]) / n if n else float("nan")
    return out


@dataclass
class Round:
    latencies_ms: list[float] = field(default_factory=list)
    server_ms: list[dict[str, float]] = field(default_factory=list)
    errors: int = 0
    seconds: float = 0.0
    batches: dict[str, float] = field(default_factory=dict)


async def post_photos(port: int, photo: bytes, clients: int, *, requests: int | None, seconds: float | None,
                      warmup: int) -> Round:  # fmt: skip
    """``clients`` concurrent clients; each stops after ``requests`` of its own or after ``seconds``."""
    result = Round()
    files = {"file": ("photo.jpg", photo, "image/jpeg")}
    async with httpx.AsyncClient(base_url=f"http://127.0.0.1:{port}", timeout=60.0) as client:
        for _ in range(warmup):
            (await client.post("/v1/rgb", files=files)).raise_for_status()
        start = time.perf_counter()
        stop = start + seconds if seconds is not None else float("inf")

        async def worker() -> None:
            done = 0
            while time.perf_counter() < stop and (requests is None or done < requests):
                t = time.perf_counter()
                response = await client.post("/v1/rgb", files=files)
                if response.status_code == 200:
                    result.latencies_ms.append((time.perf_counter() - t) * 1000.0)
                    result.server_ms.append(response.json()["timings_ms"])
                else:
                    result.errors += 1
                done += 1

        await asyncio.gather(*(worker() for _ in range(clients)))
        result.seconds = time.perf_counter() - start
    return result


def measure(port: int, photo: bytes, clients: int, **kwargs) -> Round:
    before = {m: batch_stats(port, m) for m in MODELS}
    result = asyncio.run(post_photos(port, photo, clients, **kwargs))
    result.batches = mean_batches(before, {m: batch_stats(port, m) for m in MODELS})
    return result


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def server_medians(rounds: list[Round]) -> dict[str, float]:
    rows = [t for r in rounds for t in r.server_ms]
    return {k: float(np.median([t[k] for t in rows if k in t])) for k in SERVER_KEYS if any(k in t for t in rows)}


def model_ms(path: Path, batch: int, repeats: int = 30) -> float:
    """Median ms of one onnxruntime call (1 thread) of the model at ``path`` on a random batch."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = options.inter_op_num_threads = 1
    session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    inp = session.get_inputs()[0]
    shape = [batch] + [d if isinstance(d, int) else 1 for d in inp.shape[1:]]
    feed = {inp.name: np.random.default_rng(0).random(shape, dtype=np.float32)}
    times = []
    for i in range(repeats + 3):
        t = time.perf_counter()
        session.run(None, feed)
        if i >= 3:
            times.append((time.perf_counter() - t) * 1000.0)
    return float(np.median(times))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--photo", type=Path, default=PHOTO)
    parser.add_argument("--requests", type=int, default=40, help="sequential requests per round")
    parser.add_argument("--clients", type=int, default=4)
    parser.add_argument("--seconds", type=float, default=10.0, help="per concurrent round")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--max-batch-size", type=int, default=32)
    parser.add_argument("--onnx-threads", type=int, default=1, help="the server's ONNX_THREADS (1: the default)")
    parser.add_argument("--max-queue-delay-ms", type=float, default=0.0, help="the service default")
    parser.add_argument("--layer-onnx", default=str(ROOT / "artifacts" / "piano_layer.onnx"))
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "rgb_service.md"))
    args = parser.parse_args(argv)
    photo, size = one_megapixel_jpeg(args.photo)
    detector = ROOT / "artifacts" / "rgb"
    costs = {
        name: {b: model_ms(detector / f"{name}.onnx", b) for b in (1, 4)}
        for name in ("palm_detection_full", "hand_landmark_full")
    }
    started = dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
    load_before = load_average()
    seq: dict[str, list[Round]] = {"on": [], "off": []}
    conc: dict[str, list[Round]] = {"on": [], "off": []}
    with tempfile.TemporaryDirectory(prefix="piano-bench-rgb-") as tmp:
        servers = {}
        try:
            for mode in ("on", "off"):
                workdir = Path(tmp) / mode
                workdir.mkdir()
                servers[mode] = start_server(workdir, mode == "on", args)
            for _ in range(args.rounds):
                for mode, (_, port) in servers.items():
                    seq[mode].append(measure(port, photo, 1, requests=args.requests, seconds=None, warmup=3))
                    conc[mode].append(measure(port, photo, args.clients, requests=None, seconds=args.seconds,
                                              warmup=1))  # fmt: skip
                    r = conc[mode][-1]
                    print(f"batching {mode}: 1 client p50 {pct(seq[mode][-1].latencies_ms, 50):.1f} ms; "
                          f"{args.clients} clients {len(r.latencies_ms) / r.seconds:.2f} photos/s, "
                          f"batches {r.batches}", flush=True)  # fmt: skip
        finally:
            for proc, _ in servers.values():
                proc.terminate()
                proc.wait(15)
    text = report(args, photo, size, started, load_before, load_average(), seq, conc, costs)
    if args.out != "-":
        Path(args.out).write_text(text)
    print(text)
    return 0


def report(args, photo: bytes, size, started: str, load_before: str, load_after: str, seq, conc, costs) -> str:
    lines = [
        "# RGB path through the service: one photo's latency, and batching under concurrency",
        "",
        f"Measured {started} by `python benchmarks/bench_rgb_service.py` on this project's development machine "
        f"({cpu_description()}, {os.cpu_count()} CPU cores, shared with other jobs: load average {load_before} "
        f"before, {load_after} after). onnxruntime intra-op threads per model: {args.onnx_threads} (the server's "
        f"ONNX_THREADS); numpy on one thread. The photo: `{args.photo.name}` of the "
        f"shared samples resized to {size[0]}x{size[1]} ({size[0] * size[1] / 1e6:.2f} MP, one right hand), "
        f"JPEG quality 90, {len(photo) / 1024:.0f} KiB, sent as the multipart field `file` over real HTTP to "
        f"`POST /v1/rgb`. Batching on: max_batch_size {args.max_batch_size}, max_queue_delay "
        f"{args.max_queue_delay_ms:g} ms; off: every model call on its own. {args.rounds} alternating rounds per "
        "server; the server's columns are medians of its `timings_ms`.",
        "",
        f"## One client (target: p50 under {TARGET_P50_MS:g} ms for a 1-megapixel photo with one hand)",
        "",
        "| batching | requests | p50 ms | p90 ms | min ms | server: decode / inference / labels + overlay / "
        "encode / total ms | errors |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for mode, rounds in seq.items():
        lat = [x for r in rounds for x in r.latencies_ms]
        s = server_medians(rounds)
        server = " / ".join(
            f"{s.get(k, float('nan')):.1f}" for k in ("decode", "inference", "labels", "encode", "total")
        )
        lines.append(f"| {mode} | {len(lat)} | {pct(lat, 50):.1f} | {pct(lat, 90):.1f} | {min(lat):.1f} | {server} | "
                     f"{sum(r.errors for r in rounds)} |")  # fmt: skip
    lines += [
        "",
        f"## {args.clients} concurrent clients, {args.seconds:g} s per round",
        "",
        "| batching | photos | photos/s | p50 ms | p99 ms | mean batch: palm / landmarks / lift | errors |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    rates = {}
    for mode, rounds in conc.items():
        lat = [x for r in rounds for x in r.latencies_ms]
        rates[mode] = len(lat) / sum(r.seconds for r in rounds)
        batches = " / ".join(f"{np.nanmean([r.batches[m] for r in rounds]):.2f}" for m in MODELS)
        lines.append(f"| {mode} | {len(lat)} | {rates[mode]:.2f} | {pct(lat, 50):.1f} | {pct(lat, 99):.1f} | "
                     f"{batches} | {sum(r.errors for r in rounds)} |")  # fmt: skip
    p50 = {mode: pct([x for r in rounds for x in r.latencies_ms], 50) for mode, rounds in seq.items()}
    lines += [
        "",
        f"- One client, batching on (the default): p50 {p50['on']:.1f} ms (target < {TARGET_P50_MS:g} ms: "
        f"{'met' if p50['on'] < TARGET_P50_MS else 'NOT met'}).",
        f"- {args.clients} clients: {rates['on']:.2f} photos/s with batching, {rates['off']:.2f} without "
        f"({rates['on'] / rates['off']:.2f}x).",
        "- The detector's models alone (onnxruntime, 1 thread, measured in the same run), ms per call at batch 1 "
        "and 4: " + "; ".join(f"{n} {c[1]:.1f} / {c[4]:.1f}" for n, c in costs.items()) + " (per image about the "
        "same in a batch as alone: on this CPU batching these convolutional models saves no compute). A photo "
        "spends most of its time outside the models (decoding, crops, fitting, rendering, encoding), so "
        "concurrent requests seldom reach a model at the same moment: the mean batch sizes above stay near 1, "
        "and throughput is bound by the CPU time per photo whether batching is on or off.",
        "",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
