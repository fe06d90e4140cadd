"""The bone identity net (seconds): its synthesised bone maps and their points, a smoke training, the ONNX
export and how the evidence pipeline loads it."""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from model_export.mri import boneid  # noqa: E402
from piano.mri import evidence as mri_evidence  # noqa: E402
from piano.mri.geometry import FOREARM_CLASS, N_CLASSES, N_FEATURES, POINT_THRESHOLD, VIEW_VOXELS  # noqa: E402


def test_synthesised_maps_are_deterministic_views_with_every_kind_of_bone() -> None:
    x, y = boneid.synthesize(boneid.SEED_BASE + 1)
    x2, y2 = boneid.synthesize(boneid.SEED_BASE + 1)
    np.testing.assert_array_equal(x, x2)
    np.testing.assert_array_equal(y, y2)
    n = VIEW_VOXELS // 2
    assert x.shape == (2, n, n, n) and x.dtype == np.float32 and y.shape == (n, n, n)
    assert x.min() >= 0.0 and x.max() <= 1.0 and np.all(x[1] >= x[0])  # mean and maximum of each block
    seen = set()
    for seed in range(boneid.SEED_BASE, boneid.SEED_BASE + 4):
        _, y = boneid.synthesize(seed)
        seen |= set(np.unique(y).tolist())
        assert len(set(np.unique(y).tolist()) & set(range(1, 21))) >= 15  # most bones in every view
    assert FOREARM_CLASS in seen and seen <= set(range(N_CLASSES))


def test_block_labels_take_the_most_frequent_bone() -> None:
    labels = np.zeros((4, 4, 2), np.uint8)
    labels[0, 0, 0] = 5
    labels[0:2, 1, :] = 7  # 4 of block (0, 0, 0)'s voxels: 7 wins over 5
    labels[2, 2, 0] = FOREARM_CLASS
    out = boneid.block_labels(labels)
    assert out.shape == (2, 2, 1)
    assert out[0, 0, 0] == 7 and out[1, 1, 0] == FOREARM_CLASS and out[0, 1, 0] == 0


def test_a_sample_is_the_maps_points_with_their_bones() -> None:
    points, classes = boneid.sample(boneid.SEED_BASE + 2)
    assert points.dtype == np.float32 and points.shape == (len(classes), N_FEATURES) and classes.dtype == np.int64
    assert points[:, 4].min() > POINT_THRESHOLD and np.all(points[:, 4] >= points[:, 3])  # maximum >= mean
    assert set(np.unique(classes).tolist()) <= set(range(N_CLASSES)) and (classes > 0).mean() > 0.1


def test_smoke_training_exports_a_net_the_pipeline_loads(tmp_path) -> None:
    run = tmp_path / "run"
    boneid.main(
        ["--out", str(run), "--steps", "2", "--batch", "2", "--points", "64", "--width", "16", "--depth", "1",
         "--val-every", "2", "--val-samples", "1", "--export", str(tmp_path / "export")]
    )  # fmt: skip
    record = json.loads((run / "log.jsonl").read_text().splitlines()[-1])
    assert record["step"] == 2 and 0.0 <= record["bone_accuracy"] <= record["finger_accuracy"] <= 1.0
    manifest = json.loads((tmp_path / "export" / "boneid.json").read_text())
    assert manifest["spacing_mm"] == 4.0 and manifest["steps"] == 2 and len(manifest["sha256"]) == 64
    onnx_net = mri_evidence.load_network(tmp_path / "export" / "boneid.onnx")
    x = np.random.default_rng(0).random((3, 100, N_FEATURES), dtype=np.float32)  # any batch, any number of points
    got = onnx_net({"points": x})["logits"]
    assert got.shape == (3, 100, N_CLASSES)
    state = torch.load(run / "last.pt", weights_only=False)
    torch_net = boneid.BoneIdNet(state["width"], state["depth"])
    torch_net.load_state_dict(state["net"])
    torch_net.eval()
    with torch.no_grad():
        np.testing.assert_allclose(got, torch_net(torch.from_numpy(x)).numpy(), atol=1e-4)
