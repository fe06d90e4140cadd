"""Set-up step: convert MediaPipe Hands' palm detector and landmark model to ONNX.

    python -m model_export.rgb.convert --out artifacts/rgb/ [--body]

The ``.tflite`` files are third-party model files shipped inside the ``mediapipe==0.10.14`` wheel (Apache
2.0); they are not committed. This step takes them from (first match wins) ``--wheel PATH``, an installed
``mediapipe`` package (found without importing it), or a wheel fetched with
``pip download mediapipe==0.10.14 --no-deps`` into ``--cache``. Their sha256 is checked, each is translated
by :mod:`model_export.rgb.tflite_onnx`, and, when ``ai-edge-litert`` is installed, the ONNX model is compared
with the TFLite interpreter on random and structured inputs (conversion fails above the tolerance).
``manifest.json`` next to the ONNX files records sources, checksums and the measured differences. ``--body``
also converts MediaPipe Holistic's pose detector, pose landmark model and hand re-crop model (``BODY_MODELS``,
from the same wheel), for hand proposals from the body.
"""

from __future__ import annotations

import argparse
import datetime as dt
import hashlib
import importlib.util
import json
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np

from model_export.rgb.tflite_onnx import input_output_names, tflite_to_onnx

MEDIAPIPE_VERSION = "0.10.14"
MODELS = {
    "palm_detection_full": (
        "mediapipe/modules/palm_detection/palm_detection_full.tflite",
        "1b14e9422c6ad006cde6581a46c8b90dd573c07ab7f3934b5589e7cea3f89a54",
    ),
    "hand_landmark_full": (
        "mediapipe/modules/hand_landmark/hand_landmark_full.tflite",
        "11c272b891e1a99ab034208e23937a8008388cf11ed2a9d776ed3d01d0ba00e3",
    ),
}
# MediaPipe Holistic's body models, for hand proposals from a person's arm (issue 30): the pose detector, the
# full pose landmark model (only its landmark, presence and world-landmark outputs: the segmentation mask and
# the heatmap are not used, and their decoder is most of the model's work) and the hand re-crop model.
# Converted with ``--body`` (set-up does; piano.rgb.body reads them).
BODY_MODELS = {
    "pose_detection": (
        "mediapipe/modules/pose_detection/pose_detection.tflite",
        "9ba9dd3d42efaaba86b4ff0122b06f29c4122e756b329d89dca1e297fd8f866c",
    ),
    "pose_landmark_full": (
        "mediapipe/modules/pose_landmark/pose_landmark_full.tflite",
        "e9a5c5cb17f736fafd4c2ec1da3b3d331d6edbe8a0d32395855aeb2cdfd64b9f",
    ),
    "hand_recrop": (
        "mediapipe/modules/holistic_landmark/hand_recrop.tflite",
        "67d996ce96f9d36fe17d2693022c6da93168026ab2f028f9e2365398d8ac7d5d",
    ),
}
# The outputs converted where not all (TFLite output names).
OUTPUTS = {"pose_landmark_full": ("Identity", "Identity_1", "Identity_4")}
# Largest |onnx - tflite| allowed, relative to max(1, largest |tflite output|) of that output.
TOLERANCE = 1e-4
MANIFEST = "manifest.json"
# Bumped when the translation changes what set-up builds (2: PRelu as max/min/mul/add, a fifth faster; 3: the
# body models, --body); scripts/setup.sh converts again when the manifest has another version.
CONVERTER_VERSION = 3


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _wheel_files(wheel: Path, models: dict[str, tuple[str, str]] = MODELS) -> dict[str, bytes]:
    with zipfile.ZipFile(wheel) as zf:
        return {name: zf.read(member) for name, (member, _) in models.items()}


def _installed_files(models: dict[str, tuple[str, str]] = MODELS) -> dict[str, bytes] | None:
    spec = importlib.util.find_spec("mediapipe")
    if spec is None or not spec.submodule_search_locations:
        return None
    root = Path(next(iter(spec.submodule_search_locations))).parent
    paths = {name: root / member for name, (member, _) in models.items()}
    if not all(p.is_file() for p in paths.values()):
        return None
    return {name: p.read_bytes() for name, p in paths.items()}


def _downloaded_files(cache: Path, models: dict[str, tuple[str, str]] = MODELS) -> dict[str, bytes]:
    cache.mkdir(parents=True, exist_ok=True)
    wheels = sorted(cache.glob(f"mediapipe-{MEDIAPIPE_VERSION}-*.whl"))
    if not wheels:
        cmd = [sys.executable, "-m", "pip", "download", f"mediapipe=={MEDIAPIPE_VERSION}", "--no-deps",
               "--only-binary=:all:", "-d", str(cache)]  # fmt: skip
        print("fetching the MediaPipe wheel:", " ".join(cmd), flush=True)
        subprocess.run(cmd, check=True)
        wheels = sorted(cache.glob(f"mediapipe-{MEDIAPIPE_VERSION}-*.whl"))
    if not wheels:
        raise SystemExit(f"pip did not leave a mediapipe-{MEDIAPIPE_VERSION} wheel in {cache}")
    return _wheel_files(wheels[-1], models)


def source_models(
    wheel: Path | None, cache: Path, models: dict[str, tuple[str, str]] = MODELS
) -> tuple[dict[str, bytes], str]:
    """The TFLite files of ``models`` (name -> (member of the wheel, sha256)) by model name and a description
    of where they came from; checksums verified."""
    if wheel is not None:
        files, origin = _wheel_files(wheel, models), f"wheel {wheel}"
    else:
        installed = _installed_files(models)
        if installed is not None:
            files, origin = installed, "installed mediapipe package"
        else:
            files = _downloaded_files(cache, models)
            origin = f"mediapipe=={MEDIAPIPE_VERSION} wheel via pip download"
    for name, data in files.items():
        want = models[name][1]
        if _sha256(data) != want:
            raise SystemExit(f"{name}.tflite from {origin} has sha256 {_sha256(data)}, expected {want} "
                             f"(the file of mediapipe=={MEDIAPIPE_VERSION})")  # fmt: skip
    return files, origin


def _fidelity_inputs(shape: tuple[int, ...]) -> list[np.ndarray]:
    """Random noise, smooth gradients and a blocky pattern, all in the models' 0..1 input range."""
    rng = np.random.default_rng(0)
    h, w = shape[1:3]
    yy, xx = np.mgrid[0:h, 0:w] / max(h, w)
    smooth = np.stack([xx, yy, 0.5 + 0.5 * np.sin(6 * xx + 4 * yy)], axis=-1)
    blocks = np.kron(rng.random((h // 16 + 1, w // 16 + 1, 3)), np.ones((16, 16, 1)))[:h, :w]
    return [rng.random(shape, dtype=np.float32), smooth[None].astype(np.float32), blocks[None].astype(np.float32)]


def check_fidelity(tflite_bytes: bytes, onnx_bytes: bytes) -> dict | None:
    """Largest absolute and relative output differences of ONNX vs the TFLite interpreter (None: no interpreter)."""
    try:
        from ai_edge_litert.interpreter import Interpreter
    except ImportError:
        return None
    import onnxruntime as ort

    interpreter = Interpreter(model_content=tflite_bytes, num_threads=1)
    interpreter.allocate_tensors()
    (inp,) = interpreter.get_input_details()
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    session = ort.InferenceSession(onnx_bytes, options, providers=["CPUExecutionProvider"])
    worst: dict[str, dict[str, float]] = {}
    for x in _fidelity_inputs(tuple(int(s) for s in inp["shape"])):
        interpreter.set_tensor(inp["index"], x)
        interpreter.invoke()
        ref = {d["name"]: interpreter.get_tensor(d["index"]) for d in interpreter.get_output_details()}
        got = dict(zip([o.name for o in session.get_outputs()], session.run(None, {inp["name"]: x}), strict=True))
        for name, r in ref.items():
            if name not in got:  # an output left out of the conversion (OUTPUTS)
                continue
            diff = float(np.abs(got[name] - r).max())
            rel = diff / max(1.0, float(np.abs(r).max()))
            entry = worst.setdefault(name, {"max_abs_diff": 0.0, "max_rel_diff": 0.0})
            entry["max_abs_diff"] = max(entry["max_abs_diff"], diff)
            entry["max_rel_diff"] = max(entry["max_rel_diff"], rel)
    return worst


def convert(
    out: Path, wheel: Path | None = None, cache: Path | None = None, *, require_fidelity: bool = False,
    body: bool = False,
) -> dict:  # fmt: skip
    """Convert the hand models (and with ``body`` the :data:`BODY_MODELS`) into ``out`` and write the manifest;
    returns the manifest."""
    cache = cache or Path.home() / ".cache" / "piano" / "mediapipe"
    models = {**MODELS, **BODY_MODELS} if body else MODELS
    files, origin = source_models(wheel, cache, models)
    out.mkdir(parents=True, exist_ok=True)
    manifest: dict = {
        "source": origin,
        "mediapipe_version": MEDIAPIPE_VERSION,
        "converter": "model_export.rgb.tflite_onnx",
        "converter_version": CONVERTER_VERSION,
        "created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "tolerance_rel": TOLERANCE,
        "models": {},
    }
    for name, data in files.items():
        model = tflite_to_onnx(data, graph_name=name, outputs=OUTPUTS.get(name))
        onnx_bytes = model.SerializeToString()
        fidelity = check_fidelity(data, onnx_bytes)
        if fidelity is None and require_fidelity:
            raise SystemExit("--require-fidelity: ai-edge-litert is not installed, cannot compare with TFLite")
        if fidelity is not None:
            bad = {k: v for k, v in fidelity.items() if v["max_rel_diff"] > TOLERANCE}
            if bad:
                raise SystemExit(f"{name}: ONNX differs from TFLite beyond {TOLERANCE}: {bad}")
        target = out / f"{name}.onnx"
        target.write_bytes(onnx_bytes)
        inputs, outputs = input_output_names(data)
        manifest["models"][name] = {
            "file": target.name,
            "sha256": _sha256(onnx_bytes),
            "tflite": models[name][0],
            "tflite_sha256": models[name][1],
            "inputs": inputs,
            "outputs": [o for o in outputs if o in OUTPUTS.get(name, outputs)],
            "fidelity_vs_tflite": fidelity if fidelity is not None else "not checked (ai-edge-litert not installed)",
        }
        print(f"{name}: {target} ({len(onnx_bytes) / 1e6:.1f} MB), fidelity {fidelity}", flush=True)
    (out / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("artifacts/rgb"), help="output folder (default artifacts/rgb)")
    parser.add_argument("--wheel", type=Path, help="a mediapipe-0.10.14 wheel to take the .tflite files from")
    parser.add_argument("--cache", type=Path, help="where to download the wheel (default ~/.cache/piano/mediapipe)")
    parser.add_argument("--require-fidelity", action="store_true", help="fail unless the TFLite comparison ran")
    parser.add_argument("--body", action="store_true", help="also the body models (pose detector, pose landmarks, "
                        "hand re-crop: BODY_MODELS)")  # fmt: skip
    args = parser.parse_args(argv)
    convert(args.out, args.wheel, args.cache, require_fidelity=args.require_fidelity, body=args.body)


if __name__ == "__main__":
    main()
