"""Refit latency over real HTTP: a person drags one joint, the service fits the hand again (``POST
/v1/results/{id}/refit``), for a photo and for an MRI scan.

The real server (``python -m service.main`` on 127.0.0.1, the committed models, pipelines in worker processes as
``scripts/serve.sh`` runs them) gets one photo (``photo3.jpg`` at about one megapixel, as
``bench_rgb_service.py``) and one scan (``bench_mri.py``'s 384x384x128 synthetic hand), then ``--refits``
corrections of each, one after the other: a fingertip or knuckle chosen at random moved 5-15 mm in a random
direction. Recorded: client-side latency (p50/p90/max), the server's own refit time (``timings_ms.refit``), and
how far the dragged joint ends from where it was dropped.

Usage::

    python benchmarks/bench_refit.py [--refits 20] [--out benchmarks/results/refit.md]
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_mri import scan_bytes  # noqa: E402
from bench_rgb_service import PHOTO, one_megapixel_jpeg  # noqa: E402
from bench_service import free_port, load_average  # noqa: E402

from model_export.machine import cpu_description  # noqa: E402

TARGETS_P50_S = {"rgb": 1.0, "mri": 3.0}
DRAGGED = ("dis1_end", "dis2_end", "dis3_end", "dis4_end", "dis5_end", "pro2", "pro3", "int4", "dis5")


def start(workdir: Path) -> tuple[subprocess.Popen, str]:
    port = free_port()
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
           "PIANO_SERVE_STORE_DIR": str(workdir / "results"), "PIANO_SERVE_LOG_LEVEL": "warning"}  # fmt: skip
    log = (workdir / "server.log").open("wb")
    proc = subprocess.Popen([sys.executable, "-m", "service.main", "--port", str(port)], cwd=workdir, env=env,
                            stdout=subprocess.DEVNULL, stderr=log)  # fmt: skip
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise SystemExit(f"server exited: {(workdir / 'server.log').read_text()[-2000:]}")
        try:
            if httpx.get(f"{url}/readyz", timeout=2).status_code == 200:
                return proc, url
        except httpx.HTTPError:
            pass
        time.sleep(1)
    proc.kill()
    raise SystemExit("server did not become ready")


def refits(client: httpx.Client, doc: dict, n: int, rng: np.random.Generator) -> dict:
    """``n`` corrections of hand 0 of ``doc``, each from the source result."""
    joints = {j["name"]: np.array(j["position_mm"]) for j in doc["hands"][0]["joints"]}
    latency, server, miss = [], [], []
    for _ in range(n):
        name = str(rng.choice(DRAGGED))
        offset = rng.normal(size=3)
        target = joints[name] + offset / np.linalg.norm(offset) * rng.uniform(5.0, 15.0)
        t0 = time.perf_counter()
        answer = client.post(f"/v1/results/{doc['id']}/refit", json={"joints": {name: target.tolist()}})
        latency.append(time.perf_counter() - t0)
        answer.raise_for_status()
        new = answer.json()
        server.append(new["timings_ms"].get("refit", float("nan")) / 1000.0)
        got = next(j["position_mm"] for j in new["hands"][0]["joints"] if j["name"] == name)
        miss.append(float(np.linalg.norm(np.array(got) - target)))
    return {"latency": np.array(latency), "server": np.array(server), "miss": np.array(miss)}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--refits", type=int, default=20)
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "refit.md")
    args = parser.parse_args(argv)
    rng = np.random.default_rng(0)
    load_before = load_average()
    with tempfile.TemporaryDirectory() as tmp:
        workdir = Path(tmp)
        proc, url = start(workdir)
        try:
            with httpx.Client(base_url=url, timeout=600.0) as client:
                photo, size = one_megapixel_jpeg(PHOTO)
                scan = scan_bytes(workdir / "cache")
                sources = {
                    "rgb": client.post("/v1/rgb", files={"file": ("photo.jpg", photo, "image/jpeg")}),
                    "mri": client.post("/v1/mri", files={"file": ("scan.nii.gz", scan, "application/gzip")}),
                }
                for kind, response in sources.items():
                    response.raise_for_status()
                    print(kind, "source", response.json()["id"])
                measured = {kind: refits(client, r.json(), args.refits, rng) for kind, r in sources.items()}
        finally:
            proc.terminate()
            proc.wait(timeout=60)
    load_after = load_average()
    lines = [
        "# Refit latency: a dragged joint, fitted again over HTTP",
        "",
        f"Measured {dt.datetime.now(dt.UTC):%Y-%m-%d %H:%M} UTC by `python benchmarks/bench_refit.py --refits"
        f" {args.refits}` on {cpu_description()}; load average {load_before} before, {load_after} after. The"
        f" server as `scripts/serve.sh` runs it (pipelines in worker processes); one client, one refit at a time,"
        f" each from the source result: a joint among {', '.join(DRAGGED)} moved 5-15 mm in a random direction."
        f" Photo: `photo3.jpg` at {size[0]}x{size[1]} px; scan: the 384x384x128 synthetic hand of `bench_mri.py`.",
        "",
        "| | photo | MRI |",
        "|---|---:|---:|",
    ]
    for label, key, fn in (("client latency p50 (s)", "latency", np.median),
                           ("client latency p90 (s)", "latency", lambda a: np.percentile(a, 90)),
                           ("client latency max (s)", "latency", np.max),
                           ("server refit time p50 (s)", "server", np.median),
                           ("dragged joint to drop, median (mm)", "miss", np.median),
                           ("dragged joint to drop, max (mm)", "miss", np.max)):  # fmt: skip
        lines.append(f"| {label} | {fn(measured['rgb'][key]):.2f} | {fn(measured['mri'][key]):.2f} |")
    met = {k: float(np.median(measured[k]["latency"])) <= v for k, v in TARGETS_P50_S.items()}
    lines += [
        "",
        f"Targets (p50): photo <= {TARGETS_P50_S['rgb']:g} s: {'met' if met['rgb'] else 'NOT met'}; MRI <="
        f" {TARGETS_P50_S['mri']:g} s: {'met' if met['mri'] else 'NOT met'}.",
        "",
    ]
    args.out.write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
