"""Smoke training of the MRI encoder (seconds): cache -> train -> ONNX export -> the piano pipeline runs it."""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from model_export.mri import data, train  # noqa: E402
from model_export.mri.generate import synth_config  # noqa: E402
from piano.errors import NoHandFoundError  # noqa: E402
from piano.io.volume import Volume  # noqa: E402
from piano.layer import PianoLayer  # noqa: E402
from piano.lbs import NumpyPiano  # noqa: E402
from piano.model import PianoModel  # noqa: E402
from piano.mri import pipeline as mri  # noqa: E402
from piano.rotations import matrix_to_axis_angle  # noqa: E402


def test_items_are_deterministic_and_targets_match_the_generator() -> None:
    from model_export.synth import generate_sample

    cfg = synth_config()
    a, b = data.make_item(3, 0, cfg), data.make_item(3, 0, cfg)
    np.testing.assert_array_equal(a.crop, b.crop)
    np.testing.assert_array_equal(a.rot, b.rot)
    assert a.crop.shape == (mri.GRID,) * 3
    # Targets reproduce the generator's joints in the crop frame (mirrored for left hands).
    layer = NumpyPiano(PianoModel.load(), 10)
    for seed in (11, 12, 13):
        s = generate_sample(seed, cfg)
        rot, beta, trans, mirrored = data.crop_targets(s, s.volume.affine)
        joints = layer(matrix_to_axis_angle(rot)[None], beta[None], trans[None]).joints[0]
        centre = (s.volume.affine @ np.r_[[(mri.GRID - 1) / 2] * 3, 1])[:3]
        want = (s.joints_world - centre) * (np.array([-1.0, 1, 1]) if mirrored else 1.0)
        np.testing.assert_allclose(joints, want, atol=1e-6)
    negative = data.make_item(data.NEGATIVE_EVERY - 1, 0, cfg)
    assert negative.present == 0.0


def test_smoke_training_exports_a_working_encoder(tmp_path) -> None:
    cfg = synth_config()
    cache = tmp_path / "cache"
    cache.mkdir()
    items = [data.make_item(i, 0, cfg) for i in range(12)]
    data.write_shard(data.shard_path(cache, 0), items)
    # Batches show each crop in its principal-axes view, with the targets turned into the same frame.
    store = train.Store(cache, 12)
    store.ensure(12, None)
    idx = np.flatnonzero(store.get("present") > 0)[:3]
    x, target = train.make_batch(store, idx, np.random.default_rng(0), 0.0, augment_data=False)
    layer = PianoLayer(PianoModel.load(), 10)
    train.add_geometry(layer, target)
    for row, i in enumerate(idx):
        view, q = mri.canonical_crop(data.dequantise(store.get("crop")[i]))
        np.testing.assert_allclose(x[row, 0].numpy(), view, atol=0.5 / 127.5 + 1e-6)
        theta = matrix_to_axis_angle(store.get("rot")[i].astype(np.float64))
        beta, trans = store.get("beta")[i] * mri.BETA_SCALE, store.get("trans")[i] * mri.TRANS_SCALE_MM
        joints = NumpyPiano(layer.model, 10)(theta[None], beta[None], trans[None]).joints[0]
        np.testing.assert_allclose(target["joints"][row].numpy(), joints @ q.T, atol=0.01)
    out = tmp_path / "run"
    args = train.parser().parse_args(
        ["--out", str(out), "--cache", str(cache), "--val-cache", str(cache), "--items", "12", "--val-items", "12",
         "--steps", "6", "--batch", "3", "--log-every", "2", "--val-every", "3", "--no-generate", "--threads", "1",
         "--width", "4", "--hidden", "16"]
    )  # fmt: skip
    final = train.train(args)
    log = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    assert len(log) == 3 and all(np.isfinite(r["total"]) for r in log)
    val = [json.loads(line) for line in (out / "val.jsonl").read_text().splitlines()]
    assert len(val) == 2 and np.isfinite(val[-1]["joint_mm"])
    # Same seed, same data: the same weights (reproducible training).
    args.out = str(tmp_path / "run2")
    again = train.train(args)
    w1, w2 = torch.load(final)["net"], torch.load(again)["net"]
    assert all(torch.equal(w1[k], w2[k]) for k in w1)

    from model_export.mri.export import export

    onnx_path = export(final, tmp_path / "export", command="smoke")
    manifest = json.loads((tmp_path / "export" / "manifest.json").read_text())
    assert manifest["training_command"] == "smoke" and len(manifest["sha256"]) == 64
    encoder = mri.load_encoder(onnx_path)
    from model_export.synth import SynthConfig, generate_sample

    s = generate_sample(21, SynthConfig(shifted=True))  # coarse scanner grid: fast
    model = PianoModel.load()
    try:
        hands = mri.predict(Volume(s.volume.data, s.volume.affine), encoder, model)
    except NoHandFoundError as exc:  # an untrained encoder may well say so, with a confidence
        assert exc.confidence is not None
    else:
        assert hands[0].joints.shape == (25, 3) and np.all(np.isfinite(hands[0].joints))
