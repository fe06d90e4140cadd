"""The layer behind /v1/layer: exported ONNX (with and without a trans input) and the numpy layer agree."""

from __future__ import annotations

import numpy as np
import pytest
from fastapi.testclient import TestClient

from piano.lbs import NumpyPiano
from service.app import create_app
from service.config import Settings
from tests.service.test_layer_route import random_hands


@pytest.fixture(scope="module")
def exported(tmp_path_factory, model):
    pytest.importorskip("torch", reason="exporting the layer needs torch (train extra)")
    from piano.export import export_layer

    out = tmp_path_factory.mktemp("layer")
    return {
        "plain": export_layer(model, out / "layer.onnx", n_shape=10),
        "trans": export_layer(model, out / "layer_trans.onnx", n_shape=10, with_trans=True),
    }


@pytest.mark.parametrize("variant", ["numpy", "plain", "trans"])
def test_backends_reproduce_the_layer(tmp_path, model, exported, variant):
    settings = Settings(
        store_dir=tmp_path / "results",
        layer_backend="numpy" if variant == "numpy" else "onnx",
        layer_onnx=exported.get(variant, tmp_path / "none.onnx"),
        mri_model_dir=tmp_path / "none",
        _env_file=None,
    )
    hands = random_hands(6, seed=11)
    # The rest pose and rows too short for float32 (an ONNX graph dividing by the angle must not give NaN).
    hands[0]["theta"] = [[0.0, 0.0, 0.0]] * 20
    hands[1]["theta"][3] = [1e-39, 0.0, -1e-300]
    with TestClient(create_app(settings)) as client:
        doc = client.post("/v1/layer", json={"hands": hands}, params={"measurements": "false"}).json()
        info = client.get("/readyz").json()["models"]["piano_layer"]
    assert info["backend"] == ("numpy" if variant == "numpy" else "onnxruntime")
    reference = NumpyPiano(model, 10)
    for given, hand in zip(hands, doc["hands"], strict=True):
        out = reference(
            np.array(given["theta"])[None], np.array(given["beta"])[None], np.array(given["translation_mm"])[None]
        )
        sign = np.array([-1.0, 1.0, 1.0]) if given["side"] == "left" else np.ones(3)
        joints = np.array([j["position_mm"] for j in hand["joints"]])
        assert np.abs(joints - out.joints[0] * sign).max() < 2e-3
