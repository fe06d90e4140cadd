"""The finger pose net (seconds): its examples from a real scan through the committed bone net, a smoke
training, and the ONNX export the pipeline reads."""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from model_export.mri import fingerpose as training  # noqa: E402
from piano.mri import fingerpose as fp  # noqa: E402
from piano.mri import pipeline as mri  # noqa: E402


@pytest.fixture(scope="module")
def examples() -> dict[str, np.ndarray]:
    return training.make_examples(training.SEED_BASE + 1, mri.load_bonenet(intra_threads=1), estimates=1)


def test_examples_show_each_fingers_bone_where_its_target_says(examples) -> None:
    """The crops and the targets share a frame: the bone net's bone lies between each finger's base and its
    first predicted joint (the proximal phalanx, the thumb's metacarpal)."""
    assert examples["volume"].shape == (5, *fp.CROP_SHAPE) and examples["volume"].dtype == np.uint8
    assert examples["target"].shape == (5, 3, 3)
    np.testing.assert_array_equal(examples["finger"], np.arange(5))
    prob = examples["volume"].astype(np.float32) / 255
    shaft = examples["target"][:, 0] / 2  # halfway along the first bone, in each finger's frame (mm)
    idx = np.rint((shaft - fp.CROP_LO_MM) / fp.CROP_MM).astype(int)
    near = [prob[f, i - 1 : i + 2, j - 1 : j + 2, k - 1 : k + 2].max() for f, (i, j, k) in enumerate(idx)]
    assert np.mean(np.array(near) > 0.5) >= 0.8, near
    # The targets are real joints: the bones' lengths are a hand's (10-80 mm).
    chain = np.concatenate([np.zeros((5, 1, 3)), examples["target"]], axis=1)  # base joint, then the three
    steps = np.linalg.norm(np.diff(chain, axis=1), axis=2)
    assert np.all((steps > 10) & (steps < 80)), steps


def test_smoke_training_exports_a_net_the_pipeline_reads(tmp_path) -> None:
    cache = tmp_path / "cache"
    training.build_cache(cache, [training.VAL_SEED], workers=1, prefix="val")
    training.build_cache(cache, [training.SEED_BASE], workers=1)
    ckpt = training.train(cache, epochs=1.0, lr=1e-3, batch=4, resume=False, threads=1)
    path = training.export(ckpt, tmp_path / "models")
    net = mri.load_finger_pose(path)  # checks the sha256 of the manifest written beside it
    crops = {"volume": np.random.default_rng(0).random((5, 1, *fp.CROP_SHAPE), dtype=np.float32),
             "finger": np.eye(5, dtype=np.float32)}  # fmt: skip
    out = net(crops)["joints"]
    torch_net = training.FingerPoseNet()
    torch_net.load_state_dict(torch.load(ckpt, weights_only=False)["net"])
    torch_net.eval()
    with torch.no_grad():
        want = torch_net(torch.from_numpy(crops["volume"]), torch.from_numpy(crops["finger"])).numpy()
    np.testing.assert_allclose(out, want, atol=1e-3)
    # Started from the exported net (batch norms folded), the torch net is that net, in training mode too.
    folded = training.FingerPoseNet()
    folded.init_from_onnx(path)
    folded.train()
    with torch.no_grad():
        again = folded(torch.from_numpy(crops["volume"]), torch.from_numpy(crops["finger"])).numpy()
    np.testing.assert_allclose(again, out, atol=1e-3)
    # Every answer is inside the crop (an expectation over its heatmap).
    hi = fp.CROP_LO_MM + fp.CROP_MM * np.array(fp.CROP_SHAPE)
    assert np.all((out >= fp.CROP_LO_MM) & (out <= hi))
    # A warm restart: the first run's weights, a fresh schedule, its own folder; the manifest counts both runs.
    warm = training.train(cache, epochs=2.0, lr=1e-3, batch=4, resume=False, threads=1, out=tmp_path / "warm",
                          init=ckpt)  # fmt: skip
    first, second = torch.load(ckpt, weights_only=False), torch.load(warm, weights_only=False)
    assert warm.parent == tmp_path / "warm" and (tmp_path / "warm" / "val.jsonl").exists()
    n = sum(len(np.load(p)["finger"]) for p in cache.glob("shard_*.npz"))
    assert first["step"] == int(1.0 * n / 4) and second["step"] == int(2.0 * n / 4)
    assert second["earlier_steps"] == first["step"]
    training.export(warm, tmp_path / "models")
    manifest = json.loads((tmp_path / "models" / training.MANIFEST_NAME).read_text())
    assert manifest["training"]["steps"] == second["step"]
    assert manifest["training"]["steps_before_this_run"] == first["step"]
    # A warm restart from the exported net: its validation at the start is the exported net's last one.
    exported = tmp_path / "models" / "fingerpose.onnx"
    again = training.train(cache, epochs=1.0, lr=1e-4, batch=4, resume=False, threads=1, out=tmp_path / "from_onnx",
                           init=exported, clip_grad=1.0)  # fmt: skip
    start = json.loads((tmp_path / "from_onnx" / "val.jsonl").read_text().splitlines()[0])
    assert start["step"] == 0 and start["mean_mm"] == pytest.approx(manifest["validation"]["mean_mm"], abs=0.01)
    state = torch.load(again, weights_only=False)
    assert state["frozen_norm"] and state["earlier_steps"] == second["step"] + first["step"]
    assert state["started_from"]["sha256"] == manifest["sha256"]
