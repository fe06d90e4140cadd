"""The service under saturation: MRI scans and photos at once over real HTTP, worker processes vs in-process.

Two servers run one after the other (``python -m service.main`` on 127.0.0.1, batching on, one onnxruntime and
one BLAS thread per model as ``scripts/serve.sh`` runs it): *workers*, this checkout (pipelines in worker
processes behind per-route admission), and *in-process*, the design before it (pipelines as threads of the API
process; ``--baseline-ref``, extracted with ``git archive`` into a temporary directory, same models). Against
each, in this order:

1. one client sending MRI scans one after another, then 4 clients doing the same (scans/min each);
2. mixed load: 16 scans and 16 photos sent at the same moment by 32 clients, then 64 + 64. A client refused
   with 503 waits what ``Retry-After`` says and sends again (at most ``--max-attempts`` times), as a client
   should; every answer's status is recorded.

While the mixed loads run, a separate process (so that the load generator's own work does not show up as
server latency) opens a new connection and sends ``GET /healthz`` every 50 ms, like a Kubernetes probe.
The scan is ``benchmarks/bench_mri.py``'s synthetic 384x384x128 int16 T1 hand (.nii.gz, about 25 MB), the
photo ``photo3.jpg`` of the shared samples at about one megapixel (``benchmarks/bench_rgb_service.py``).

Usage::

    python benchmarks/bench_saturation.py [--baseline-ref d3bd5d5] [--out benchmarks/results/saturation.md]
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import datetime as dt
import http.client
import json
import multiprocessing
import os
import signal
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
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_mri import SEED, scan_bytes  # noqa: E402
from bench_rgb_service import PHOTO, one_megapixel_jpeg  # noqa: E402

from model_export.machine import cpu_description  # noqa: E402

BOUNDARY = "piano-bench-boundary"
# (name, source tree (None: the baseline ref), server environment). The shipped default runs MRI workers at
# niceness 5; "nice 0" gives them the same CPU weight as the in-process design's threads, for a like-for-like
# MRI comparison on a machine where other jobs compete.
DESIGNS = [
    ("workers", ROOT, {}),
    ("workers, MRI nice 0", ROOT, {"PIANO_SERVE_MRI_WORKER_NICE": "0"}),
    ("in-process", None, {}),
]


# -- servers -----------------------------------------------------------------------------------------------------


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@dataclass
class Server:
    name: str
    root: Path
    url: str
    proc: subprocess.Popen
    log: Path

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5)


def start_server(name: str, root: Path, base: Path, extra_env: dict[str, str] | None = None) -> Server:
    port = free_port()
    base.mkdir(parents=True, exist_ok=True)
    env = {
        **os.environ,
        "PYTHONPATH": str(root),
        "OMP_NUM_THREADS": "1",
        "OPENBLAS_NUM_THREADS": "1",
        "PIANO_SERVE_STORE_DIR": str(base / "results"),
        "PIANO_SERVE_TMP_DIR": str(base / "uploads"),
        "PIANO_SERVE_LAYER_ONNX": str(ROOT / "artifacts" / "piano_layer.onnx"),
        "PIANO_SERVE_MRI_MODEL_DIR": str(root / "models" / "mri"),
        "PIANO_SERVE_RGB_MODEL_DIR": str(root / "models" / "rgb"),
        "PIANO_SERVE_RGB_DETECTOR_DIR": str(ROOT / "artifacts" / "rgb"),
        "PIANO_SERVE_BATCHING": "true",
        "PIANO_SERVE_LOG_LEVEL": "info",  # the access log: what the server answered, as it saw it
        **(extra_env or {}),
    }
    log = base / "server.log"
    proc = subprocess.Popen(
        [sys.executable, "-m", "service.main", "--host", "127.0.0.1", "--port", str(port)],
        cwd=base,
        env=env,
        stdout=log.open("wb"),
        stderr=subprocess.STDOUT,
    )
    server = Server(name, root, f"http://127.0.0.1:{port}", proc, log)
    deadline = time.monotonic() + 300
    try:
        while time.monotonic() < deadline:
            if proc.poll() is not None:
                raise RuntimeError(f"{name} server exited:\n{log.read_text()[-3000:]}")
            try:
                if httpx.get(f"{server.url}/healthz", timeout=1).status_code == 200:
                    return server
            except httpx.HTTPError:
                pass
            time.sleep(0.3)
        raise RuntimeError(f"{name} server did not start")
    except BaseException:
        server.stop()
        raise


def baseline_tree(ref: str, into: Path) -> Path:
    """The baseline design's source (``git archive`` of ``ref``) in ``into``."""
    into.mkdir(parents=True, exist_ok=True)
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", ref], check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive, check=True)
    return into


# -- the healthz prober (its own process) ----------------------------------------------------------------------


def probe_loop(port: int, every_s: float, stop, out) -> None:
    latencies: list[float] = []
    failures = 0
    parent = os.getppid()
    while not stop.is_set() and os.getppid() == parent:  # ends with the benchmark, however that ends
        start = time.perf_counter()
        try:
            conn = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
            conn.request("GET", "/healthz")
            response = conn.getresponse()
            response.read()
            conn.close()
            if response.status == 200:
                latencies.append((time.perf_counter() - start) * 1000.0)
            else:
                failures += 1
        except OSError:
            failures += 1
        time.sleep(max(0.0, every_s - (time.perf_counter() - start)))
    out.send((latencies, failures))


class Prober:
    def __init__(self, port: int, every_s: float = 0.05) -> None:
        ctx = multiprocessing.get_context("spawn")
        self._stop = ctx.Event()
        self._recv, send = ctx.Pipe(duplex=False)
        self._proc = ctx.Process(target=probe_loop, args=(port, every_s, self._stop, send), daemon=True)
        self._proc.start()

    def finish(self) -> tuple[np.ndarray, int]:
        self._stop.set()
        latencies, failures = self._recv.recv()
        self._proc.join(10)
        return np.asarray(latencies), failures


# -- clients -----------------------------------------------------------------------------------------------------


def multipart(filename: str, data: bytes, content_type: str) -> bytes:
    head = (
        f'--{BOUNDARY}\r\nContent-Disposition: form-data; name="file"; filename="{filename}"\r\n'
        f"Content-Type: {content_type}\r\n\r\n"
    ).encode()
    return head + data + f"\r\n--{BOUNDARY}--\r\n".encode()


@dataclass
class Request:
    kind: str
    start: float
    attempts: list[tuple[int | str, float, str | None]] = field(default_factory=list)  # status, s, Retry-After
    end: float | None = None

    @property
    def served(self) -> bool:
        return bool(self.attempts) and self.attempts[-1][0] == 200


async def send(client: httpx.AsyncClient, url: str, body: bytes, kind: str, max_attempts: int) -> Request:
    request = Request(kind, time.perf_counter())
    headers = {"Content-Type": f"multipart/form-data; boundary={BOUNDARY}"}
    for _ in range(max_attempts):
        t = time.perf_counter()
        try:
            response = await client.post(url, content=body, headers=headers)
            status: int | str = response.status_code
            retry = response.headers.get("retry-after")
        except httpx.HTTPError as exc:
            status, retry = type(exc).__name__, None
        request.attempts.append((status, time.perf_counter() - t, retry))
        if status != 503 or retry is None:
            break
        await asyncio.sleep(float(retry))
    request.end = time.perf_counter()
    return request


async def sequential(url: str, body: bytes, clients: int, per_client: int) -> tuple[float, list[Request]]:
    """``clients`` clients each sending ``per_client`` scans back to back; (seconds, requests)."""
    async with httpx.AsyncClient(timeout=600, limits=httpx.Limits(keepalive_expiry=2.0)) as client:
        start = time.perf_counter()

        async def one() -> list[Request]:
            return [await send(client, f"{url}/v1/mri", body, "mri", 1) for _ in range(per_client)]

        done = await asyncio.gather(*(one() for _ in range(clients)))
        return time.perf_counter() - start, [r for rs in done for r in rs]


async def burst(url: str, scan: bytes, photo: bytes, n: int, max_attempts: int) -> tuple[float, list[Request]]:
    # Pooled connections expire before the server's 5 s keep-alive timeout: a client reusing one at the moment
    # the server closes it would see a broken connection that says nothing about the service.
    limits = httpx.Limits(max_connections=None, max_keepalive_connections=None, keepalive_expiry=2.0)
    async with httpx.AsyncClient(timeout=900, limits=limits) as client:
        start = time.perf_counter()
        tasks = [send(client, f"{url}/v1/mri", scan, "mri", max_attempts) for _ in range(n)]
        tasks += [send(client, f"{url}/v1/rgb", photo, "rgb", max_attempts) for _ in range(n)]
        requests = await asyncio.gather(*tasks)
        return time.perf_counter() - start, list(requests)


# -- one design --------------------------------------------------------------------------------------------------


@dataclass
class DesignResult:
    name: str
    rate_1: float = 0.0
    rate_4: float = 0.0
    cores: dict[int, float] = field(default_factory=dict)  # CPU seconds of the server's processes per second
    bursts: dict[int, dict] = field(default_factory=dict)


def summarise_burst(seconds: float, requests: list[Request], health: np.ndarray, probe_failures: int) -> dict:
    attempts = [a for r in requests for a in r.attempts]
    statuses: dict[str, int] = {}
    for status, _, _ in attempts:
        statuses[str(status)] = statuses.get(str(status), 0) + 1
    bad = [a for a in attempts if not (a[0] == 200 or (a[0] == 503 and a[2] is not None))]
    photo_ok = np.asarray([a[1] for r in requests if r.kind == "rgb" for a in r.attempts if a[0] == 200])
    photo_e2e = np.asarray([r.end - r.start for r in requests if r.kind == "rgb" and r.served])
    scans = [r for r in requests if r.kind == "mri" and r.served]
    scan_e2e = np.asarray([r.end - r.start for r in scans])
    last_scan = max((r.end for r in scans), default=None)
    first = min(r.start for r in requests)

    def pct(values: np.ndarray, q: float) -> float:
        return float(np.percentile(values, q)) if len(values) else float("nan")

    return {
        "seconds": seconds,
        "statuses": statuses,
        "bad": len(bad),
        "served": {k: sum(1 for r in requests if r.kind == k and r.served) for k in ("mri", "rgb")},
        "asked": {k: sum(1 for r in requests if r.kind == k) for k in ("mri", "rgb")},
        "photo_p50": pct(photo_ok, 50),
        "photo_max": float(photo_ok.max()) if len(photo_ok) else float("nan"),
        "photo_e2e_p50": pct(photo_e2e, 50),
        "photo_e2e_max": float(photo_e2e.max()) if len(photo_e2e) else float("nan"),
        "scan_e2e_p50": pct(scan_e2e, 50),
        "scan_e2e_max": float(scan_e2e.max()) if len(scan_e2e) else float("nan"),
        "scans_per_min": 60.0 * len(scans) / (last_scan - first) if last_scan else 0.0,
        "health_n": len(health),
        "health_p50": pct(health, 50),
        "health_p99": pct(health, 99),
        "health_max": float(health.max()) if len(health) else float("nan"),
        "probe_failures": probe_failures,
    }


def tree_cpu_seconds(pid: int) -> float:
    """CPU time (user + system) used so far by ``pid`` and its live descendants (the server and its workers):
    over wall time, how many cores the design got while other jobs competed for them."""
    tick = os.sysconf("SC_CLK_TCK")
    stats: dict[int, tuple[int, float]] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            stats[int(entry.name)] = (int(fields[1]), (int(fields[11]) + int(fields[12])) / tick)
    tree, frontier = {pid}, [pid]
    while frontier:
        parent = frontier.pop()
        children = [p for p, (ppid, _) in stats.items() if ppid == parent and p not in tree]
        tree.update(children)
        frontier += children
    return sum(stats[p][1] for p in tree if p in stats)


def server_statuses(server: Server) -> dict[str, int]:
    """Answers to the POSTs so far by status, from the server's access log."""
    counts: dict[str, int] = {}
    for line in server.log.read_text(errors="replace").splitlines():
        parts = line.split()
        if len(parts) >= 4 and parts[-4] == "POST":  # "... POST /v1/mri 503 12.3ms"
            counts[parts[-2]] = counts.get(parts[-2], 0) + 1
    return counts


def run_design(server: Server, scan: bytes, photo: bytes, args) -> DesignResult:
    result = DesignResult(server.name)
    port = int(server.url.rsplit(":", 1)[1])
    asyncio.run(sequential(server.url, scan, 1, 1))  # warm-up: first calls of every model
    asyncio.run(burst(server.url, scan, photo, 1, 1))
    for clients in (1, 4):
        cpu = tree_cpu_seconds(server.proc.pid)
        seconds, requests = asyncio.run(sequential(server.url, scan, clients, args.scans_per_client))
        cores = (tree_cpu_seconds(server.proc.pid) - cpu) / seconds
        ok = sum(r.served for r in requests)
        rate = 60.0 * ok / seconds
        print(f"{server.name}: {clients} client(s) {ok}/{len(requests)} scans in {seconds:.1f} s = {rate:.1f}/min")
        result.cores[clients] = cores
        if clients == 1:
            result.rate_1 = rate
        else:
            result.rate_4 = rate
    for n in args.bursts:
        before = server_statuses(server)
        cpu = tree_cpu_seconds(server.proc.pid)
        prober = Prober(port)
        time.sleep(0.3)
        seconds, requests = asyncio.run(burst(server.url, scan, photo, n, args.max_attempts))
        health, failures = prober.finish()
        result.bursts[n] = summarise_burst(seconds, requests, health, failures)
        result.bursts[n]["cores"] = (tree_cpu_seconds(server.proc.pid) - cpu) / seconds
        after = server_statuses(server)
        result.bursts[n]["server_statuses"] = {k: after.get(k, 0) - before.get(k, 0) for k in after}
        print(f"{server.name}: burst {n}+{n}: {result.bursts[n]}")
    return result


# -- report ------------------------------------------------------------------------------------------------------


def load_average() -> str:
    return "/".join(f"{x:.1f}" for x in os.getloadavg())


def other_processes() -> str:
    """The busiest other processes (name, nice, %CPU since start) at the start of the run."""
    out = subprocess.run(
        ["ps", "-eo", "pid,ni,pcpu,args", "--sort=-pcpu"], capture_output=True, text=True, check=False
    ).stdout.splitlines()[1:]
    rows = []
    for line in out:
        pid, ni, pcpu, command = line.split(None, 3)
        words = command.split()
        # The module or script, never paths or arguments (they may name files or data).
        name = words[words.index("-m") + 1] if "-m" in words[:-1] else Path(words[min(1, len(words) - 1)]).name
        if int(pid) != os.getpid() and float(pcpu) >= 5.0:
            rows.append(f"{name} (nice {ni}, {pcpu}% CPU)")
    return ", ".join(rows[:5]) or "nothing over 5% CPU"


def fmt(x: float, digits: int = 2) -> str:
    return "n/a" if x != x else f"{x:.{digits}f}"


def report(results: list[DesignResult], args, meta: dict) -> str:
    names = [r.name for r in results]
    lines = [
        "# The service under saturation: MRI scans and photos at once",
        "",
        f"Measured {meta['date']} by `python benchmarks/bench_saturation.py` on {meta['cpu']}, "
        f"{os.cpu_count()} cores. Also running: {meta['others']}; load average {meta['load_before']} before, "
        f"{meta['load_after']} after. Designs, one after the other: *workers* = this checkout (MRI and photo "
        f"pipelines in worker processes: {meta['workers']}; per-route queues; MRI workers at niceness 5, the "
        "default), "
        + (
            "*workers, MRI nice 0* = the same with MRI workers at the niceness of everything else (the "
            "like-for-like MRI comparison while other jobs compete for the CPU), "
            if "workers, MRI nice 0" in names
            else ""
        )
        + f"*in-process* = `{args.baseline_ref}` (pipelines in threads of the API process). Batching on, "
        "onnxruntime and BLAS one thread per model.",
        "",
        "Inputs: the 384x384x128 int16 synthetic T1 hand of `bench_mri.py` as .nii.gz "
        f"({meta['scan_mb']:.1f} MB), the one-megapixel `photo3.jpg` of `bench_rgb_service.py` "
        f"({meta['photo_kb']:.0f} KiB). A burst sends N scans and N photos at the same moment from 2N clients; "
        f"a client refused with 503 waits its `Retry-After` and sends again (at most {args.max_attempts} "
        "attempts). `/healthz` is probed every 50 ms from a separate process, a new connection each time.",
        "",
        "## MRI throughput (scans/min)",
        "",
        "| clients | " + " | ".join(names) + " |",
        "|---|" + "---:|" * len(names),
        f"| 1 (x{args.scans_per_client} scans) | " + " | ".join(fmt(r.rate_1, 1) for r in results) + " |",
        f"| 4 (x{args.scans_per_client} scans each) | " + " | ".join(fmt(r.rate_4, 1) for r in results) + " |",
        "| 4 clients / 1 client | " + " | ".join(fmt(r.rate_4 / r.rate_1) + "x" for r in results) + " |",
        "| cores the server got (CPU s / s): 1 client, 4 clients | "
        + " | ".join(f"{fmt(r.cores[1])}, {fmt(r.cores[4])}" for r in results)
        + " |",
        "| scans per CPU-minute: 1 client, 4 clients | "
        + " | ".join(f"{fmt(r.rate_1 / r.cores[1], 1)}, {fmt(r.rate_4 / r.cores[4], 1)}" for r in results)
        + " |",
        "",
    ]
    rows = [
        ("statuses of all attempts", lambda b: ", ".join(f"{k}: {v}" for k, v in sorted(b["statuses"].items()))),
        ("attempts neither 200 nor 503 + Retry-After", lambda b: str(b["bad"])),
        (
            "the server's answers to them (its log)",
            lambda b: ", ".join(f"{k}: {v}" for k, v in sorted(b["server_statuses"].items())),
        ),
        (
            "scans / photos served",
            lambda b: f"{b['served']['mri']}/{b['asked']['mri']}, {b['served']['rgb']}/{b['asked']['rgb']}",
        ),
        ("burst done in (s)", lambda b: fmt(b["seconds"], 1)),
        (
            "/healthz p50 / p99 / max (ms)",
            lambda b: (
                f"{fmt(b['health_p50'], 1)} / {fmt(b['health_p99'], 1)} / "
                f"{fmt(b['health_max'], 1)} ({b['health_n']} probes, {b['probe_failures']} failed)"
            ),
        ),
        ("photo, answered 200: p50 / max (s)", lambda b: f"{fmt(b['photo_p50'])} / {fmt(b['photo_max'])}"),
        ("photo incl. retries: p50 / max (s)", lambda b: f"{fmt(b['photo_e2e_p50'])} / {fmt(b['photo_e2e_max'])}"),
        ("scan incl. retries: p50 / max (s)", lambda b: f"{fmt(b['scan_e2e_p50'], 1)} / {fmt(b['scan_e2e_max'], 1)}"),
        ("scans/min during the burst", lambda b: fmt(b["scans_per_min"], 1)),
        ("cores the server got (CPU s / s)", lambda b: fmt(b["cores"])),
    ]
    for n in args.bursts:
        lines += [
            f"## Burst: {n} scans + {n} photos",
            "",
            "| | " + " | ".join(names) + " |",
            "|---|" + "---|" * len(names),
        ]
        lines += [f"| {label} | " + " | ".join(get(r.bursts[n]) for r in results) + " |" for label, get in rows]
        lines.append("")
    lines += targets(results, args)
    return "\n".join(lines) + "\n"


def targets(results: list[DesignResult], args) -> list[str]:
    new = results[0]
    out = [f"## Targets ({new.name} design)", ""]
    bursts = new.bursts.values()
    checks = [
        ("every attempt 200 or 503 with Retry-After", all(b["bad"] == 0 for b in bursts)),
        ("/healthz p99 < 50 ms and max < 200 ms", all(b["health_p99"] < 50 and b["health_max"] < 200 for b in bursts)),
        (
            "photos p50 <= 2 s and max <= 10 s (answers 200)",
            all(b["photo_p50"] <= 2 and b["photo_max"] <= 10 for b in bursts),
        ),
        (f"MRI 4 clients >= 1.6x one client ({fmt(new.rate_4 / new.rate_1)}x)", new.rate_4 >= 1.6 * new.rate_1),
    ]
    out += [f"- {label}: {'met' if ok else 'NOT met'}" for label, ok in checks]
    out += ["", "## Reading (computed from the numbers above)", ""]
    for r in results:
        out.append(
            f"- *{r.name}*: its processes got {fmt(r.cores[1])} cores with one client and {fmt(r.cores[4])} with "
            f"4, so 4 clients ran {fmt(r.rate_4 / r.rate_1)}x the one-client rate; per CPU-minute it made "
            f"{fmt(r.rate_1 / r.cores[1], 1)} and {fmt(r.rate_4 / r.cores[4], 1)} scans "
            f"({fmt((r.rate_4 / r.cores[4]) / (r.rate_1 / r.cores[1]))}x). The 1.6x target needs a second core "
            "for the second scan: where the server gets less than 1.6 cores, no design can reach it."
        )
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--baseline-ref", default="d3bd5d5", help="git ref of the in-process design")
    parser.add_argument("--bursts", type=int, nargs="+", default=[16, 64])
    parser.add_argument("--scans-per-client", type=int, default=4)
    parser.add_argument("--max-attempts", type=int, default=40)
    parser.add_argument(
        "--designs", nargs="+", choices=[d[0] for d in DESIGNS], default=["workers", "in-process"], help="to run"
    )
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "saturation.md")
    args = parser.parse_args()
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(1))  # stop the servers (finally:) when stopped
    os.environ.setdefault("PIANO_MODEL", str(ROOT.parent / "shared" / "piano_model" / "PIANO_RIGHT_dict.pkl"))

    cache = Path(tempfile.gettempdir()) / "piano-bench"
    scan = multipart("hand.nii.gz", scan_bytes(cache, SEED), "application/gzip")
    photo_jpeg, _ = one_megapixel_jpeg(PHOTO)
    photo = multipart("photo.jpg", photo_jpeg, "image/jpeg")
    meta = {
        "date": dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "cpu": cpu_description(),
        "others": other_processes(),
        "load_before": load_average(),
        "scan_mb": len(scan) / 1e6,
        "photo_kb": len(photo_jpeg) / 1024,
    }
    results = []
    with tempfile.TemporaryDirectory(prefix="piano-saturation-") as tmp:
        for name, root, env in DESIGNS:
            if name not in args.designs:
                continue
            if root is None:
                root = baseline_tree(args.baseline_ref, Path(tmp) / "baseline")
            server = start_server(name, root, Path(tmp) / name.replace(" ", "_"), env)
            try:
                if name == "workers":
                    routes = httpx.get(f"{server.url}/readyz", timeout=10).json()["routes"]
                    meta["workers"] = f"{routes['mri']['workers']} MRI + {routes['rgb']['workers']} photo"
                results.append(run_design(server, scan, photo, args))
            finally:
                server.stop()
    meta["load_after"] = load_average()
    args.out.with_suffix(".json").write_text(
        json.dumps({"meta": meta, "results": [dataclasses.asdict(r) for r in results]}, indent=1)
    )
    args.out.write_text(report(results, args, meta))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
