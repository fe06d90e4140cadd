"""Smoke training of the MRI SegNet (seconds): labels from the cache, train, ONNX export, the pipeline runs it."""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from model_export.mri import data, train_seg  # noqa: E402
from model_export.mri.generate import synth_config  # noqa: E402
from piano import mri  # noqa: E402
from piano.errors import ModelRuntimeError  # noqa: E402
from piano.labels import rasterize_bones  # noqa: E402
from piano.lbs import NumpyPiano  # noqa: E402
from piano.rotations import matrix_to_axis_angle  # noqa: E402


def test_soft_labels_keep_every_bone_volume_and_centroid() -> None:
    rng = np.random.default_rng(1)
    labels = np.zeros((mri.GRID,) * 3, np.uint8)
    labels[20:23, 30:31, 40:45] = 4  # 1 voxel thin: no coarse voxel centre would be inside
    labels[rng.random(labels.shape) < 0.01] = 9
    share = train_seg.soft_labels(labels, 2)
    assert share.shape == (21, 32, 32, 32)
    np.testing.assert_allclose(share.sum(axis=0), 1.0, atol=1e-6)
    fine = np.array([(labels == k).sum() for k in range(21)])
    np.testing.assert_allclose(share.sum(axis=(1, 2, 3)) * 8, fine, rtol=1e-6)
    # The centroid moves by at most half a fine voxel per axis (each fine voxel goes to its block's centre).
    idx = np.argwhere(labels == 4).mean(axis=0)
    coarse = (np.argwhere(share[4] > 0) * 2 + 0.5) * share[4][share[4] > 0][:, None]
    np.testing.assert_allclose(coarse.sum(axis=0) / share[4].sum(), idx, atol=0.5)


def test_smoke_training_exports_a_segnet_the_pipeline_loads(tmp_path, model) -> None:
    cfg = synth_config()
    cache = tmp_path / "cache"
    cache.mkdir()
    items = [data.make_item(i, 0, cfg) for i in range(8)]
    data.write_shard(data.shard_path(cache, 0), items)
    store = train_seg.Store(cache, 8)
    store.ensure(8, None)
    # Labels are the items' bones: rasterised from their own targets, on the crop's grid in either frame.
    layer = NumpyPiano(model, 10)
    k = int(np.flatnonzero(store.get("present") > 0)[0])
    theta = matrix_to_axis_angle(store.get("rot")[k].astype(float))
    beta, trans = store.get("beta")[k] * mri.BETA_SCALE, store.get("trans")[k] * mri.TRANS_SCALE_MM
    out = layer(theta[None], beta[None], trans[None])
    grid, at_centre = (mri.GRID,) * 3, mri.crop_affine(np.zeros(3))
    world = train_seg.item_labels(layer, model, store, "world")
    np.testing.assert_array_equal(world[k], rasterize_bones(model, out.vertices[0], grid, at_centre))
    labels = train_seg.item_labels(layer, model, store, "principal")
    view, q = store.principal(k)
    cached = data.dequantise(data.quantise(items[k].crop))
    np.testing.assert_allclose(view, mri.canonical_crop(cached)[0], atol=0.5 / 127.5 + 1e-6)
    np.testing.assert_array_equal(labels[k], rasterize_bones(model, out.vertices[0] @ q.T, grid, at_centre))
    run = tmp_path / "run"
    args = train_seg.parser().parse_args(
        ["--out", str(run), "--cache", str(cache), "--val-cache", str(cache), "--items", "8", "--val-items", "8",
         "--steps", "4", "--batch", "2", "--width", "4", "--log-every", "2", "--val-every", "2"]
    )  # fmt: skip
    final = train_seg.train(args)
    log = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    assert len(log) == 2 and all(np.isfinite(r["loss"]) for r in log)
    onnx_path = train_seg.export(final, tmp_path / "export", command="smoke")
    manifest = json.loads((tmp_path / "export" / "segnet.json").read_text())
    assert manifest["grid"]["downsample"] == mri.SEG_DOWNSAMPLE and len(manifest["sha256"]) == 64
    segnet = mri.load_segnet(onnx_path)
    prob = mri.segment(segnet, np.stack([items[0].crop]))
    g = mri.GRID // mri.SEG_DOWNSAMPLE
    assert prob.shape == (1, 21, g, g, g)
    np.testing.assert_allclose(prob.sum(axis=1), 1.0, atol=1e-4)
    # A SegNet that does not match its manifest is refused, and so is one trained on other views of the crop.
    assert manifest["view"] == mri.VIEW
    for key, value, message in (("sha256", "0" * 64, "sha256"), ("view", None, "trained on world_axes crops")):
        changed = dict(manifest)
        if value is None:
            del changed[key]
        else:
            changed[key] = value
        (tmp_path / "export" / "segnet.json").write_text(json.dumps(changed))
        with pytest.raises(ModelRuntimeError, match=message):
            mri.load_segnet(onnx_path)
