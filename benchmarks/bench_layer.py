"""Speed of the PIANO layer: hands/s and latency at batch 1, 8, 64, 256; writes benchmarks/results/layer.md.

Run: ``PIANO_MODEL=../shared/piano_model/PIANO_RIGHT_dict.pkl .venv/bin/python benchmarks/bench_layer.py``
(``--rounds N``, ``--torch-threads N``, ``--out PATH``). Compares, in one run:

* the reference: the official layer's algorithm restated in torch (``benchmarks/reference_layer.py``);
* :class:`piano.layer.PianoLayer` (torch, no grad);
* the ONNX export (:mod:`piano.export`, built afresh into a temporary folder) on onnxruntime CPU with 1 and
  2 intra-op threads;
* :class:`piano.lbs.NumpyPiano` (float32, BLAS single-threaded).

The machine is shared, so the implementations and batch sizes take turns within each round: every round times
each (implementation, batch) for about ``--seconds``, and the table shows medians over rounds of the per-call
median (wall clock) and of the process CPU time per call. The load average during the run is in the table.
"""

from __future__ import annotations

import os

# Single-threaded BLAS for the numpy forward (read when numpy loads); torch and onnxruntime are set explicitly.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import collections
import datetime as dt
import json
import platform
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "benchmarks")]

from reference_layer import ReferenceLayer  # noqa: E402

from piano.export import export_layer  # noqa: E402
from piano.layer import PianoLayer  # noqa: E402
from piano.lbs import NumpyPiano  # noqa: E402
from piano.model import PianoModel, find_model_file, safe_load_pickle  # noqa: E402
from piano.runtime import LAYER_CHUNK, OnnxModel  # noqa: E402

BATCHES = (1, 8, 64, 256)


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def session(path: Path, threads: int, profile: bool = False) -> ort.InferenceSession:
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.enable_profiling = profile
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def time_calls(fn: Callable[[], object], seconds: float) -> tuple[float, float]:
    """Median wall and process-CPU seconds per call over calls filling about ``seconds`` (after a warm-up)."""
    t0 = time.perf_counter()
    fn()
    first = time.perf_counter() - t0
    n = max(3, min(2000, int(seconds / max(first, 1e-6))))
    wall, cpu = [], []
    for _ in range(n):
        c0, w0 = time.process_time(), time.perf_counter()
        fn()
        wall.append(time.perf_counter() - w0)
        cpu.append(time.process_time() - c0)
    return statistics.median(wall), statistics.median(cpu)


def ort_profile(path: Path, feed: dict[str, np.ndarray], calls: int = 50) -> tuple[dict[str, float], float]:
    """Share of onnxruntime kernel time per op type (1 thread) and the summed kernel time per call (ms).

    Each node's time is its median over the calls (the first calls allocate and are slower).
    """
    sess = session(path, 1, profile=True)
    for _ in range(calls):
        sess.run(None, feed)
    trace = Path(sess.end_profiling())
    events = json.loads(trace.read_text())
    trace.unlink()
    per_node: dict[tuple[str, str], list[float]] = collections.defaultdict(list)
    for e in events:
        if e.get("cat") == "Node" and e["name"].endswith("_kernel_time"):
            per_node[(e["args"]["op_name"], e["name"])].append(e["dur"])
    per_op: dict[str, float] = collections.defaultdict(float)
    for (op, _), durations in per_node.items():
        per_op[op] += statistics.median(durations)
    total = sum(per_op.values())
    return {op: t / total for op, t in sorted(per_op.items(), key=lambda kv: -kv[1])}, total / 1e3


def optimized_node_count(path: Path, folder: Path) -> int:
    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED
    options.optimized_model_filepath = str(folder / "optimized.onnx")
    ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    return len(onnx.load(str(folder / "optimized.onnx")).graph.node)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=7, help="rounds of turns (median over rounds)")
    parser.add_argument("--seconds", type=float, default=0.25, help="time per (implementation, batch) per round")
    parser.add_argument("--torch-threads", type=int, default=1, help="torch intra-op threads (reference and ours)")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "layer.md")
    args = parser.parse_args()
    torch.set_num_threads(args.torch_threads)

    loads = [os.getloadavg()[0]]
    model = PianoModel.load()
    raw = safe_load_pickle(find_model_file().read_bytes())
    reference = ReferenceLayer(raw, 10).eval()
    layer = PianoLayer(model, 10).eval()
    numpy_layer = NumpyPiano(model, 10, dtype=np.float32)
    folder = Path(tempfile.mkdtemp(prefix="bench_layer_"))
    onnx_path = export_layer(model, folder / "piano_layer.onnx")
    n_nodes = len(onnx.load(str(onnx_path)).graph.node)
    n_optimized = optimized_node_count(onnx_path, folder)
    sessions = {1: session(onnx_path, 1), 2: session(onnx_path, 2)}
    chunked = OnnxModel(onnx_path, intra_threads=1, chunk=LAYER_CHUNK)  # what the service and library run

    rng = np.random.default_rng(0)
    inputs = {
        b: {
            "pose": rng.normal(scale=0.5, size=(b, 20, 3)).astype(np.float32),
            "beta": rng.uniform(-300, 300, size=(b, 10)).astype(np.float32),
        }
        for b in BATCHES
    }
    tensors = {b: {k: torch.from_numpy(v) for k, v in feed.items()} for b, feed in inputs.items()}

    def torch_call(module: torch.nn.Module, b: int) -> Callable[[], object]:
        def call() -> object:
            with torch.no_grad():
                return module(tensors[b]["pose"], tensors[b]["beta"])

        return call

    impls: dict[str, Callable[[int], Callable[[], object]]] = {
        f"reference (torch, {args.torch_threads} thread{'s' * (args.torch_threads > 1)})": lambda b: torch_call(
            reference, b
        ),
        f"PianoLayer (torch, {args.torch_threads} thread{'s' * (args.torch_threads > 1)})": lambda b: torch_call(
            layer, b
        ),
        "ONNX, onnxruntime 1 thread": lambda b: lambda: sessions[1].run(None, inputs[b]),
        "ONNX, onnxruntime 2 threads": lambda b: lambda: sessions[2].run(None, inputs[b]),
        "NumpyPiano (float32, 1 thread)": lambda b: lambda: numpy_layer(inputs[b]["pose"], inputs[b]["beta"]),
        f"ONNX, piano.runtime.OnnxModel (chunks of {LAYER_CHUNK}), 1 thread": lambda b: lambda: chunked(inputs[b]),
    }

    # Agreement with the reference (mm), batch 8.
    with torch.no_grad():
        ref_v, ref_j = (t.numpy() for t in reference(tensors[8]["pose"], tensors[8]["beta"]))
    outputs = {
        "PianoLayer": tuple(t.numpy() for t in torch_call(layer, 8)()),
        "ONNX": tuple(sessions[1].run(["vertices", "joints"], inputs[8])),
        "NumpyPiano": tuple(numpy_layer(inputs[8]["pose"], inputs[8]["beta"])),
    }
    agreement = {
        name: max(float(np.abs(v - ref_v).max()), float(np.abs(j - ref_j).max())) for name, (v, j) in outputs.items()
    }

    samples: dict[tuple[str, int], list[tuple[float, float]]] = collections.defaultdict(list)
    for r in range(args.rounds):
        for name, make in impls.items():
            for b in BATCHES:
                samples[(name, b)].append(time_calls(make(b), args.seconds))
        loads.append(os.getloadavg()[0])
        print(f"round {r + 1}/{args.rounds} done, load {loads[-1]:.1f}", file=sys.stderr)

    profiles = {b: ort_profile(onnx_path, inputs[b]) for b in (1, 256)}

    def stat(name: str, b: int) -> tuple[float, float]:
        wall = statistics.median(s[0] for s in samples[(name, b)])
        cpu = statistics.median(s[1] for s in samples[(name, b)])
        return wall, cpu

    names = list(impls)
    ref_name, torch_name, ort1, ort2, ort_chunked = names[0], names[1], names[2], names[3], names[5]
    rows = []
    for name in names:
        for b in BATCHES:
            wall, cpu = stat(name, b)
            speedup = stat(ref_name, b)[0] / wall
            cells = [name, str(b), f"{wall * 1e3:.3f}", f"{cpu * 1e3:.3f}", f"{b / wall:,.0f}", f"{b / cpu:,.0f}"]
            rows.append("| " + " | ".join([*cells, f"{speedup:.1f}x"]) + " |")

    def best_ort(b: int, which: int) -> float:  # which: 0 wall, 1 CPU; the best onnxruntime configuration
        return min(stat(ort1, b)[which], stat(ort2, b)[which], stat(ort_chunked, b)[which])

    best_b1, best_b1_cpu = best_ort(1, 0), best_ort(1, 1)
    best_256, best_256_cpu = 256 / best_ort(256, 0), 256 / best_ort(256, 1)
    ratio_64 = stat(ref_name, 64)[0] / stat(torch_name, 64)[0]
    ratio_64_cpu = stat(ref_name, 64)[1] / stat(torch_name, 64)[1]
    ref_peak = max(b / stat(ref_name, b)[0] for b in BATCHES)

    def verdict(ok: bool) -> str:
        return "met" if ok else "NOT met"

    today = dt.date.today().isoformat()
    lines = [
        "# PIANO layer speed",
        "",
        f"Measured {today} with `benchmarks/bench_layer.py` on {cpu_name()} ({os.cpu_count()} cores, "
        f"CPython {platform.python_version()}, torch {torch.__version__}, onnxruntime {ort.__version__}, "
        f"numpy {np.__version__}). Shared machine: 1-minute load average during the run "
        f"{min(loads):.1f}..{max(loads):.1f} (median {statistics.median(loads):.1f}) on {os.cpu_count()} cores, "
        "so wall-clock times include waiting for a core; CPU ms is the process CPU time per call.",
        f"Each of {args.rounds} rounds times every implementation and batch in turn (~{args.seconds:.2f} s each); "
        "values are medians over rounds of the per-call median. Inputs: random poses (0.5 rad per axis) and "
        "shapes (beta uniform in +-300), float32.",
        "",
        "## Targets",
        "",
        "Wall clock (what a caller sees on this shared machine), then by CPU time (the work per call):",
        "",
        f"- onnxruntime layer at batch 1 under 0.2 ms: {best_b1 * 1e3:.3f} ms ({verdict(best_b1 < 0.2e-3)}); "
        f"by CPU time {best_b1_cpu * 1e3:.3f} ms ({verdict(best_b1_cpu < 0.2e-3)})",
        f"- onnxruntime layer at batch 256 over 50,000 hands/s: {best_256:,.0f} hands/s "
        f"({verdict(best_256 > 50_000)}); by CPU time {best_256_cpu:,.0f} hands/s ({verdict(best_256_cpu > 50_000)})",
        f"- torch layer at least 10x the reference at batch 64: {ratio_64:.1f}x ({verdict(ratio_64 >= 10)}); "
        f"by CPU time {ratio_64_cpu:.1f}x ({verdict(ratio_64_cpu >= 10)})",
        f"- (reference peak here: {ref_peak:,.0f} hands/s)",
        "",
        "## Latency and throughput",
        "",
        "| implementation | batch | wall ms/call | CPU ms/call | hands/s | hands/s by CPU time | vs reference |",
        "|---|---:|---:|---:|---:|---:|---:|",
        *rows,
        "",
        "Agreement with the reference at batch 8 (max abs difference over vertices and joints, mm): "
        + ", ".join(f"{k} {v:.1e}" for k, v in agreement.items())
        + ".",
        "",
        "## ONNX graph",
        "",
        f"{n_nodes} nodes as exported ({n_optimized} after onnxruntime's graph optimisations), opset 20, "
        f"{onnx_path.stat().st_size / 1024:.0f} KiB. onnxruntime profile (1 thread), share of kernel time per op "
        "type (profiling adds overhead to every node, so the shares matter here, not the times):",
        "",
        "| batch | kernel ms/call | " + " | ".join(f"top {i}" for i in range(1, 6)) + " |",
        "|---:|---:|" + "---|" * 5,
    ]
    for b, (shares, per_call) in profiles.items():
        top = [f"{op} {share:.0%}" for op, share in list(shares.items())[:5]]
        lines.append(f"| {b} | {per_call:.3f} | " + " | ".join(top) + " |")
    lines += [
        "",
        "At batch 1 the run is a sum of ~100 small kernels; at batch 256 most time goes to the per-bone "
        "products (MatMul) and to two memory-bound passes over the [3, B, 3345] result (Concat of the bone "
        "pieces, then the Transpose to [B, 3345, 3]).",
    ]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines) + "\n", encoding="utf-8")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
