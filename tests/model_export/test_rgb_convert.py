"""The TFLite -> ONNX conversion of the MediaPipe hand models (set-up step)."""

from __future__ import annotations

import hashlib
import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from model_export.rgb import convert

ROOT = Path(__file__).resolve().parents[2]
ARTIFACTS = ROOT / "artifacts" / "rgb"
CACHE = Path.home() / ".cache" / "piano" / "mediapipe"


def _have_converted() -> bool:
    return all((ARTIFACTS / f"{name}.onnx").is_file() for name in convert.MODELS)


def _tflite_files() -> dict[str, bytes] | None:
    """The original .tflite files when available offline (installed mediapipe or the set-up's cached wheel)."""
    wheels = sorted(CACHE.glob(f"mediapipe-{convert.MEDIAPIPE_VERSION}-*.whl"))
    if wheels:
        return convert.source_models(wheels[-1], CACHE)[0]
    if importlib.util.find_spec("mediapipe") is not None:
        return convert.source_models(None, CACHE)[0]
    return None


needs_converted = pytest.mark.skipif(
    not _have_converted(), reason="set-up has not built artifacts/rgb/ (python -m model_export.rgb.convert)"
)


@needs_converted
def test_manifest_matches_files():
    manifest = json.loads((ARTIFACTS / convert.MANIFEST).read_text())
    assert manifest["mediapipe_version"] == convert.MEDIAPIPE_VERSION
    assert manifest["converter_version"] == convert.CONVERTER_VERSION  # else set-up converts again
    setup = (ROOT / "scripts" / "setup.sh").read_text()
    assert f'"converter_version": {convert.CONVERTER_VERSION},' in setup
    for name, entry in manifest["models"].items():
        data = (ARTIFACTS / entry["file"]).read_bytes()
        assert hashlib.sha256(data).hexdigest() == entry["sha256"], name
        assert entry["tflite_sha256"] == {**convert.MODELS, **convert.BODY_MODELS}[name][1]


@needs_converted
def test_onnx_matches_tflite():
    pytest.importorskip("ai_edge_litert", reason="ai-edge-litert (train extra) is needed to run the TFLite originals")
    files = _tflite_files()
    if files is None:
        pytest.skip("the mediapipe wheel is neither installed nor cached in ~/.cache/piano/mediapipe")
    for name, tflite_bytes in files.items():
        worst = convert.check_fidelity(tflite_bytes, (ARTIFACTS / f"{name}.onnx").read_bytes())
        assert worst is not None
        for output, diff in worst.items():
            assert diff["max_rel_diff"] < convert.TOLERANCE, (name, output, diff)


@needs_converted
def test_batched_inference_matches_single():
    from piano.runtime import OnnxModel

    rng = np.random.default_rng(0)
    for name, size in (("palm_detection_full", 192), ("hand_landmark_full", 224)):
        session = OnnxModel(ARTIFACTS / f"{name}.onnx", intra_threads=1)
        x = rng.random((3, size, size, 3), dtype=np.float32)
        batched = session({"input_1": x})
        for k in range(3):
            single = session({"input_1": x[k : k + 1]})
            for out, value in single.items():
                assert np.allclose(batched[out][k], value[0], atol=1e-4), (name, out)


def test_body_models_match_tflite(tmp_path):
    """MediaPipe Holistic's pose detector (sparse float16 weights, depth-to-space), full pose landmark model
    (landmark, presence and world outputs) and hand re-crop model (strided slices) convert, and match the
    TFLite interpreter within the tolerance of the hand models."""
    pytest.importorskip("ai_edge_litert", reason="ai-edge-litert (train extra) is needed to run the TFLite originals")
    wheels = sorted(CACHE.glob(f"mediapipe-{convert.MEDIAPIPE_VERSION}-*.whl"))
    if not wheels and importlib.util.find_spec("mediapipe") is None:
        pytest.skip("the mediapipe wheel is neither installed nor cached in ~/.cache/piano/mediapipe")
    manifest = convert.convert(tmp_path, wheels[-1] if wheels else None, CACHE, require_fidelity=True, body=True)
    for name in convert.BODY_MODELS:
        entry = manifest["models"][name]
        assert (tmp_path / entry["file"]).is_file()
        assert entry["fidelity_vs_tflite"], name
        for output, diff in entry["fidelity_vs_tflite"].items():
            assert diff["max_rel_diff"] < convert.TOLERANCE, (name, output, diff)
    assert list(manifest["models"]["pose_landmark_full"]["fidelity_vs_tflite"]) == list(
        convert.OUTPUTS["pose_landmark_full"]
    )
    from piano.runtime import OnnxModel

    # the dynamic batch axis holds for them too: two crops at once give what each gives alone
    rng = np.random.default_rng(1)
    for name, size in (("pose_detection", 224), ("pose_landmark_full", 256), ("hand_recrop", 256)):
        session = OnnxModel(tmp_path / f"{name}.onnx", intra_threads=1)
        x = rng.random((2, size, size, 3), dtype=np.float32)
        batched = session({"input_1": x})
        for k in range(2):
            for out, value in session({"input_1": x[k : k + 1]}).items():
                assert np.allclose(batched[out][k], value[0], atol=1e-4, rtol=1e-4), (name, out)


def test_wrong_checksum_rejected(tmp_path):
    import zipfile

    wheel = tmp_path / f"mediapipe-{convert.MEDIAPIPE_VERSION}-fake.whl"
    with zipfile.ZipFile(wheel, "w") as zf:
        for member, _ in convert.MODELS.values():
            zf.writestr(member, b"not a model")
    with pytest.raises(SystemExit, match="sha256"):
        convert.source_models(wheel, tmp_path)
