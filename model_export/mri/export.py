"""Export a trained MRI encoder to ONNX (learned weights only) with its manifest.

``python -m model_export.mri.export CKPT --out models/mri`` writes ``encoder.onnx`` (input ``volume
[B,1,G,G,G]`` float32; outputs ``rot6d [B,20,6]``, ``beta [B,10]``, ``trans [B,3]``, ``logits [B,2]``) and
``manifest.json`` (sha256, training command, generator version, grid, date; metrics are added by
:mod:`model_export.mri.evaluate`). The graph holds the convolution and linear weights only: nothing from the
PIANO model file (the layer runs in :mod:`piano.lbs` at inference).
"""

from __future__ import annotations

import argparse
import datetime as dt
import hashlib
import json
from pathlib import Path

import numpy as np
import torch

from model_export.mri.net import OUTPUT_NAMES, MriEncoder
from piano.mri import pipeline as mri

ONNX_NAME = "encoder.onnx"
MANIFEST_NAME = "manifest.json"


def load_checkpoint(path: Path) -> tuple[MriEncoder, dict]:
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    args = ckpt.get("args", {})
    net = MriEncoder(mri.GRID, int(args.get("width", 16)), int(args.get("hidden", 256)), args.get("joints_head", "fc"))
    net.load_state_dict(ckpt["net"])  # the heatmap lattice is a buffer: restored with the weights
    net.eval()
    return net, ckpt


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def export(checkpoint: Path, out_dir: Path, *, command: str = "") -> Path:
    """Write ``encoder.onnx`` + ``manifest.json`` into ``out_dir``; checks onnxruntime against torch."""
    import onnxruntime as ort

    net, ckpt = load_checkpoint(checkpoint)
    out_dir.mkdir(parents=True, exist_ok=True)
    onnx_path = out_dir / ONNX_NAME
    g = mri.GRID
    dummy = torch.randn(2, 1, g, g, g)
    torch.onnx.export(
        net,
        (dummy,),
        str(onnx_path),
        input_names=["volume"],
        output_names=list(OUTPUT_NAMES),
        dynamic_axes={"volume": {0: "batch"}, **{n: {0: "batch"} for n in OUTPUT_NAMES}},
        opset_version=17,
        dynamo=False,
    )
    session = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    got = session.run(None, {"volume": dummy.numpy()})
    with torch.no_grad():
        want = [t.numpy() for t in net(dummy)]
    worst = max(float(np.abs(a - b).max()) for a, b in zip(got, want, strict=True))
    if worst > 1e-3:
        raise RuntimeError(f"ONNX and torch outputs differ by {worst}")
    args = ckpt.get("args", {})
    from model_export.synth.config import GENERATOR_VERSION

    manifest_path = out_dir / MANIFEST_NAME
    old = json.loads(manifest_path.read_text()) if manifest_path.exists() else {}
    manifest = {
        "name": "piano-mri-encoder",
        "file": ONNX_NAME,
        "sha256": sha256(onnx_path),
        "bytes": onnx_path.stat().st_size,
        "inputs": {"volume": ["batch", 1, g, g, g]},
        "outputs": {
            "rot6d": ["batch", 20, 6],
            "beta": ["batch", 10],
            "trans": ["batch", 3],
            "logits": ["batch", 2],
            "joints": ["batch", 25, 3],
        },
        "grid": {"shape": g, "spacing_mm": mri.SPACING_MM},
        "view": mri.VIEW,
        "scales": {"beta": mri.BETA_SCALE, "trans_mm": mri.TRANS_SCALE_MM},
        "training_command": command or old.get("training_command", ""),
        "training_args": args,
        "training_steps": ckpt.get("step"),
        "generator_version": GENERATOR_VERSION,
        "date": dt.datetime.now(dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "onnx_vs_torch_max_abs": worst,
        "metrics": old.get("metrics", {}),
        "notes": old.get("notes", []),
    }
    manifest_path.write_text(json.dumps(manifest, indent=2) + "\n")
    return onnx_path


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("--out", type=Path, default=Path("models/mri"))
    parser.add_argument("--command", default="", help="the training command to record")
    args = parser.parse_args(argv)
    print(export(args.checkpoint, args.out, command=args.command))


if __name__ == "__main__":
    main()
