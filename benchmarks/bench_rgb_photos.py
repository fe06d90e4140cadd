"""Photos through ``POST /v1/rgb`` of this checkout and of a baseline checkout, in the same run.

Both services (``python -m service.main``, one per checkout, each importing its own code) run side by side on
127.0.0.1 with the same PIANO layer ONNX, each with the detector models its own converter built
(``--baseline-detector``: the baseline's ``python -m model_export.rgb.convert --out DIR``; default: this
checkout's ``artifacts/rgb`` for both). Every photo is sent to both, one request at a time, in alternating
order over several rounds, so that background load on the shared machine falls on both alike. Per photo:
the hands each service found and its median latency; over all photos: the p50 of the per-photo medians and
its ratio to the baseline's.

Usage::

    python benchmarks/bench_rgb_photos.py --baseline ../base-checkout PHOTO_OR_FOLDER... [--rounds 3]
        [--baseline-detector DIR] [--out benchmarks/results/rgb_photos.md]

The baseline is any older checkout of this repository (e.g. ``git worktree add ../base d3bd5d5``); it needs
no set-up of its own. Photos are read from disk and never copied into the repository.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np
from bench_service import free_port, load_average

from model_export.machine import cpu_description, git_revision

ROOT = Path(__file__).resolve().parents[1]
SUFFIXES = (".jpg", ".jpeg", ".png")


@dataclass
class Served:
    """One running service and what it answered per photo."""

    name: str
    checkout: Path
    proc: subprocess.Popen
    port: int
    seconds: dict[str, list[float]] = field(default_factory=dict)
    hands: dict[str, int] = field(default_factory=dict)


def start(name: str, checkout: Path, workdir: Path, detector: Path) -> Served:
    """The service of ``checkout`` with the detector models in ``detector``, on a free port, once ready."""
    port = free_port()
    workdir.mkdir(parents=True, exist_ok=True)
    env = {
        **os.environ,
        "PYTHONPATH": str(checkout),
        "OMP_NUM_THREADS": "1",
        "PIANO_SERVE_LAYER_BACKEND": "onnx",
        "PIANO_SERVE_LAYER_ONNX": str(ROOT / "artifacts" / "piano_layer.onnx"),
        "PIANO_SERVE_RGB_DETECTOR_DIR": str(detector),
        "PIANO_SERVE_STORE_DIR": str(workdir / "results"),
        "PIANO_SERVE_LOG_LEVEL": "warning",
        "PIANO_SERVE_MRI_MODEL_DIR": str(workdir / "none"),
    }
    log = (workdir / "server.log").open("wb")
    proc = subprocess.Popen([sys.executable, "-m", "service.main", "--port", str(port)], cwd=checkout, env=env,
                            stdout=subprocess.DEVNULL, stderr=log)  # fmt: skip
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise SystemExit(f"{name} service exited: {(workdir / 'server.log').read_text()[-2000:]}")
        try:
            ready = _readiness(port)
            # the MRI route has no models here (not needed): only the photo route must be ready
            if ready.get("ready") or ready.get("routes", {}).get("rgb", {}).get("ready"):
                return Served(name, checkout, proc, port)
        except OSError:
            pass
        time.sleep(0.3)
    proc.kill()
    raise SystemExit(f"{name} service did not become ready")


def _readiness(port: int) -> dict:
    try:
        return json.loads(urllib.request.urlopen(f"http://127.0.0.1:{port}/readyz", timeout=2).read())
    except urllib.error.HTTPError as exc:  # 503 while a route is not ready, with the same body
        return json.loads(exc.read())


def photos_of(paths: list[Path]) -> list[Path]:
    """The photo files named, folders expanded (sorted)."""
    out: list[Path] = []
    for p in paths:
        out += sorted(q for q in p.iterdir() if q.suffix.lower() in SUFFIXES) if p.is_dir() else [p]
    return out


def post(client: httpx.Client, served: Served, photo: Path, data: bytes) -> None:
    kind = "image/png" if photo.suffix.lower() == ".png" else "image/jpeg"
    t0 = time.perf_counter()
    response = client.post(f"http://127.0.0.1:{served.port}/v1/rgb", files={"file": (photo.name, data, kind)})
    served.seconds.setdefault(photo.name, []).append(time.perf_counter() - t0)
    if response.status_code == 200:
        served.hands[photo.name] = len(response.json()["hands"])
    elif response.status_code == 422 and response.json().get("error") == "no_hand_detected":
        served.hands[photo.name] = 0
    else:
        raise SystemExit(f"{served.name}: {photo.name} -> {response.status_code} {response.text[:300]}")


def revision(checkout: Path) -> str:
    """The checkout's commit (short), ``+dirty`` with uncommitted changes to its tracked files."""
    rev = git_revision(checkout, untracked=False)
    return rev if rev.startswith("unknown") else rev[:7] + rev[40:]


def table(photos: list[Path], base: Served, new: Served, rounds: int, load: tuple[str, str],
          revisions: tuple[str, str] = ("unknown", "unknown")) -> str:  # fmt: skip
    def medians(s: Served) -> np.ndarray:
        return np.array([np.median(s.seconds[p.name]) for p in photos])

    mb, mn = medians(base), medians(new)
    same = np.array([mn[k] / mb[k] for k, p in enumerate(photos) if base.hands[p.name] == new.hands[p.name]])
    p50b, p50n = float(np.median(mb)), float(np.median(mn))
    lines = [
        "# Photos through POST /v1/rgb: this checkout against a baseline, same run",
        "",
        f"Baseline: {revisions[0]}, with the detector models its own converter builds; new: {revisions[1]}. "
        "Command: `python benchmarks/bench_rgb_photos.py --baseline BASE --baseline-detector BASE_DETECTOR PHOTOS "
        f"--rounds {rounds}`.",
        "",
        f"Measured {dt.date.today().isoformat()} on {cpu_description()} ({os.cpu_count()} cores, shared), "
        f"load average {load[0]} before, {load[1]} after; {len(photos)} photos, {rounds} rounds each, one "
        "request at a time, the two services alternating. Latency: client-side, median of the rounds.",
        "",
        "| photo | size px | hands (baseline) | hands (new) | baseline ms | new ms | new / baseline |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    from PIL import Image

    for k, p in enumerate(photos):
        with Image.open(p) as img:
            size = f"{img.width}x{img.height}"
        lines.append(f"| {p.name} | {size} | {base.hands[p.name]} | {new.hands[p.name]} | "
                     f"{1000 * mb[k]:.0f} | {1000 * mn[k]:.0f} | {mn[k] / mb[k]:.2f} |")  # fmt: skip
    lines += [
        "",
        f"Hands found: baseline {sum(base.hands.values())}, new {sum(new.hands.values())}; photos with a hand: "
        f"baseline {sum(v > 0 for v in base.hands.values())}, new {sum(v > 0 for v in new.hands.values())}.",
        "",
        f"p50 per photo: baseline {1000 * p50b:.0f} ms, new {1000 * p50n:.0f} ms, ratio {p50n / p50b:.2f} "
        "(the budget: at most 1.5).",
        "",
        f"Per photo, new over baseline: median {np.median(mn / mb):.2f}; on the photos where both found the same "
        f"number of hands: median {np.median(same):.2f}, largest {np.max(same):.2f}."
        if len(same)
        else "",
        "",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("photos", type=Path, nargs="+", help="photo files or folders of photos")
    parser.add_argument("--baseline", type=Path, required=True, help="a checkout of the baseline commit")
    parser.add_argument("--baseline-detector", type=Path, help="the detector models of the baseline's converter")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--out", type=Path, help="write the table here (markdown)")
    args = parser.parse_args(argv)
    photos = photos_of(args.photos)
    load_before = load_average()
    with tempfile.TemporaryDirectory() as tmp:
        ours = ROOT / "artifacts" / "rgb"
        base = start("baseline", args.baseline.resolve(), Path(tmp) / "base", args.baseline_detector or ours)
        new = start("new", ROOT, Path(tmp) / "new", ours)
        try:
            with httpx.Client(timeout=120) as client:
                data = {p.name: p.read_bytes() for p in photos}
                for p in photos[:1]:  # warm-up: first-call costs (session start, caches) off the record
                    post(client, base, p, data[p.name])
                    post(client, new, p, data[p.name])
                base.seconds.clear()
                new.seconds.clear()
                for r in range(args.rounds):
                    for p in photos:
                        for s in (base, new) if r % 2 == 0 else (new, base):
                            post(client, s, p, data[p.name])
        finally:
            for s in (base, new):
                s.proc.terminate()
                s.proc.wait(timeout=30)
    revisions = (revision(args.baseline.resolve()), revision(ROOT))
    text = table(photos, base, new, args.rounds, (load_before, load_average()), revisions)
    print(text)
    if args.out:
        args.out.write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
