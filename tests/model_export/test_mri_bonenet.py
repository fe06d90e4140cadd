"""The MRI bone net (seconds): its training samples, a smoke training, the ONNX export and how the pipeline
loads it."""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from model_export.mri import bonenet  # noqa: E402
from model_export.synth import SynthConfig, generate_sample  # noqa: E402
from piano.errors import ModelRuntimeError  # noqa: E402
from piano.mri import pipeline as mri  # noqa: E402


def test_samples_are_deterministic_and_count_the_forearm_as_bone() -> None:
    image, mask = bonenet.make_sample(bonenet.SEED_BASE + 2)
    again, mask2 = bonenet.make_sample(bonenet.SEED_BASE + 2)
    np.testing.assert_array_equal(image, again)
    np.testing.assert_array_equal(mask, mask2)
    assert image.shape == mask.shape == (bonenet.PATCH,) * 3 and image.dtype == np.float32
    assert set(np.unique(mask)) <= {0.0, 1.0}
    # The radius and ulna are in the image (the generator draws them) and in the mask, not in the labels.
    found = False
    for seed in range(bonenet.SEED_BASE, bonenet.SEED_BASE + 6):
        cfg = SynthConfig(grid="training", train_spacing_mm=bonenet.SPACING_MM, train_shape=(bonenet.PATCH,) * 3,
                          train_center_jitter_mm=20.0)  # fmt: skip
        s = generate_sample(seed, cfg)
        _, mask = bonenet.make_sample(seed)
        hand = s.labels > 0
        assert np.all(mask[hand] == 1.0)
        found |= bool(s.forearm_bones) and mask.sum() > hand.sum()
    assert found


def test_smoke_training_exports_a_net_the_pipeline_loads(tmp_path) -> None:
    run = tmp_path / "run"
    args = bonenet.parser().parse_args(
        ["--out", str(run), "--steps", "3", "--batch", "1", "--width", "4", "--workers", "0", "--log-every", "1",
         "--val-every", "3", "--val-samples", "1"]
    )  # fmt: skip
    checkpoint = bonenet.train(args)
    log = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    assert len(log) == 3 and all(np.isfinite(r["loss"]) for r in log)
    val = [json.loads(line) for line in (run / "val.jsonl").read_text().splitlines()]
    assert len(val) == 1 and 0.0 <= val[0]["dice"] <= 1.0
    onnx_path = bonenet.export(checkpoint, tmp_path / "export", command="smoke")
    manifest = json.loads((tmp_path / "export" / "bonenet.json").read_text())
    assert manifest["spacing_mm"] == 2.0 and len(manifest["sha256"]) == 64 and manifest["steps"] == 3
    net = mri.load_bonenet(onnx_path)
    for shape in ((1, 1, 32, 32, 32), (1, 1, 44, 28, 36)):  # any size divisible by 4
        out = net({"volume": np.zeros(shape, np.float32)})["logits"]
        assert out.shape == shape and np.all(np.isfinite(out))
    # The ONNX file computes what the network does.
    state = torch.load(checkpoint, weights_only=False)
    torch_net = bonenet.BoneNet(state["width"])
    torch_net.load_state_dict(state["net"])
    torch_net.eval()
    x = np.random.default_rng(0).random((1, 1, 32, 40, 32), dtype=np.float32)
    with torch.no_grad():
        want = torch_net(torch.from_numpy(x)).numpy()
    np.testing.assert_allclose(net({"volume": x})["logits"], want, atol=1e-4)
    # A net that does not match its manifest is refused.
    (tmp_path / "export" / "bonenet.json").write_text(json.dumps(manifest | {"sha256": "0" * 64}))
    with pytest.raises(ModelRuntimeError, match="sha256"):
        mri.load_bonenet(onnx_path)


def test_fine_tuning_starts_from_the_exported_net_and_keeps_its_norms(tmp_path) -> None:
    run = tmp_path / "run"
    common = ["--batch", "1", "--width", "4", "--workers", "0", "--log-every", "1", "--val-samples", "1"]
    first = bonenet.train(bonenet.parser().parse_args(["--out", str(run), "--steps", "2", "--val-every", "2", *common]))
    onnx_path = bonenet.export(first, tmp_path / "export")
    net = bonenet.BoneNet(4)
    net.init_from_onnx(onnx_path)
    net.train()  # batch norms stay in eval mode: the function is the exported one, batch statistics or not
    assert not any(m.training for m in net.modules() if isinstance(m, torch.nn.BatchNorm3d))
    x = np.random.default_rng(1).random((2, 1, 32, 32, 32), dtype=np.float32)
    with torch.no_grad():
        got = net(torch.from_numpy(x)).numpy()
    np.testing.assert_allclose(got, mri.load_bonenet(onnx_path)({"volume": x})["logits"], atol=1e-4)
    # A fine-tuning run validates the exported net first, then trains on SynthSeg-style contrasts.
    tuned = tmp_path / "tuned"
    args = bonenet.parser().parse_args(
        ["--out", str(tuned), "--steps", "2", "--val-every", "2", "--init", str(onnx_path),
         "--random-contrast-prob", "1.0", *common]
    )  # fmt: skip
    bonenet.train(args)
    val = [json.loads(line) for line in (tuned / "val.jsonl").read_text().splitlines()]
    assert [r["step"] for r in val] == [0, 2]
    assert val[0]["dice"] == pytest.approx(bonenet.validation_log(first)[-1]["dice"], abs=1e-3)


def test_free_contrast_samples_are_deterministic_and_differ_from_the_generators_mix() -> None:
    seed = bonenet.SEED_BASE + 3
    image, _ = bonenet.make_sample(seed)
    free, mask = bonenet.make_sample(seed, random_contrast_prob=1.0)
    again, mask2 = bonenet.make_sample(seed, random_contrast_prob=1.0)
    np.testing.assert_array_equal(free, again)
    np.testing.assert_array_equal(mask, mask2)
    assert mask.sum() > 0 and not np.allclose(image, free)
