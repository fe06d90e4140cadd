"""The MRI finger net (seconds): its training samples, its start from the bone net, a smoke training, the ONNX
export and how the pipeline reads it."""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from model_export.mri import bonenet, fingernet  # noqa: E402
from piano.errors import ModelRuntimeError  # noqa: E402
from piano.io.volume import Volume  # noqa: E402
from piano.mri import pipeline as mri  # noqa: E402
from piano.mri.bones import N_PARTS  # noqa: E402

BONENET = mri.default_encoder_path().with_name("bonenet.onnx")  # the finger net's start


def test_samples_are_deterministic_with_classes_where_the_bone_net_has_bone() -> None:
    seed = fingernet.SEED_BASE + 3
    image, prior, classes = fingernet.make_sample(seed)
    again, prior2, classes2 = fingernet.make_sample(seed)
    for a, b in ((image, again), (prior, prior2), (classes, classes2)):
        np.testing.assert_array_equal(a, b)
    n = bonenet.PATCH
    assert image.shape == classes.shape == (n, n, n) and prior.shape == (N_PARTS, n, n, n)
    _, mask = bonenet.make_sample(seed)  # the same scan: the bone net's bone is the hand and forearm classes
    np.testing.assert_array_equal(classes > 0, mask > 0)
    assert set(np.unique(classes)) <= set(range(len(fingernet.CLASSES)))
    # The prior is the estimate, blurred: near the truth (its likeliest part is the true one for most hand
    # voxels) but not the truth itself.
    hand = (classes >= 1) & (classes <= N_PARTS)
    assert np.mean(prior.argmax(axis=0)[hand] == classes[hand] - 1) > 0.5
    assert prior.min() >= 0.0 and prior.max() <= 1.0 and len(np.unique(prior)) > 10


def test_the_net_starts_as_the_bone_net_with_the_estimates_nearest_parts() -> None:
    net = fingernet.FingerNet()
    net.init_from_bonenet(BONENET)
    net.eval()
    image, prior, _ = fingernet.make_sample(fingernet.SEED_BASE)
    with torch.no_grad():
        logits = net(torch.from_numpy(image[None, None]), torch.from_numpy(prior[None]))
    bone = 1.0 - torch.softmax(logits, dim=1)[0, 0].numpy()
    want = mri.load_bonenet(BONENET)({"volume": image[None, None]})["logits"][0, 0]
    np.testing.assert_allclose(bone, 1.0 / (1.0 + np.exp(-want)), atol=0.02)  # the forearm class starts low
    # Which part: the blurred prior's likeliest, wherever the prior reaches.
    p = torch.softmax(logits, dim=1)[0, 1:7].numpy()
    reached = prior.max(axis=0) > 0.05
    np.testing.assert_array_equal(p.argmax(axis=0)[reached], prior.argmax(axis=0)[reached])


def test_smoke_training_exports_a_net_the_pipeline_reads_parts_from(tmp_path, model) -> None:
    run = tmp_path / "run"
    args = fingernet.parser().parse_args(
        ["--out", str(run), "--steps", "3", "--batch", "1", "--width", "4", "--workers", "0", "--log-every", "1",
         "--val-every", "3", "--val-samples", "1"]
    )  # fmt: skip
    checkpoint = fingernet.train(args)
    log = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    assert len(log) == 3 and all(np.isfinite(r["loss"]) for r in log)
    val = [json.loads(line) for line in (run / "val.jsonl").read_text().splitlines()]
    assert [v["step"] for v in val] == [0, 3]
    assert all(0.0 <= v[k] <= 1.0 for v in val for k in ("dice_parts", "dice_bone", "part_accuracy"))
    onnx_path = fingernet.export(checkpoint, tmp_path / "export", command="smoke")
    manifest = json.loads((tmp_path / "export" / "fingernet.json").read_text())
    assert manifest["classes"][1:7] == ["carpus", "thumb", "index", "middle", "ring", "little"]
    net = mri.load_bonenet(onnx_path)
    x = np.random.default_rng(0).random((1, 1, 32, 40, 28), dtype=np.float32)
    p = (np.random.default_rng(1).random((1, N_PARTS, 32, 40, 28)) > 0.9).astype(np.float32)
    state = torch.load(checkpoint, weights_only=False)
    torch_net = fingernet.FingerNet(state["width"])
    torch_net.load_state_dict(state["net"])
    torch_net.eval()
    with torch.no_grad():
        want = torch_net(torch.from_numpy(x), torch.from_numpy(p)).numpy()
    np.testing.assert_allclose(net({"volume": x, "prior": p})["logits"], want, atol=1e-4)
    # The pipeline's bone map takes the parts from it.
    scan = Volume(np.zeros((40, 40, 40), np.int16), np.diag([2.0, 2.0, 2.0, 1.0]))
    verts = np.random.default_rng(2).uniform(20, 60, (3345, 3))
    bones = mri.bone_map(net, scan, verts, model)
    assert bones.parts is not None and bones.parts.shape == bones.prob.shape
    assert bones.parts.min() >= 0 and bones.parts.max() < N_PARTS
    (tmp_path / "export" / "fingernet.json").write_text(json.dumps(manifest | {"sha256": "0" * 64}))
    with pytest.raises(ModelRuntimeError, match="sha256"):
        mri.load_bonenet(onnx_path)


def test_a_frozen_trunk_stays_the_bone_nets_while_the_part_context_learns(tmp_path) -> None:
    args = fingernet.parser().parse_args(
        ["--init", str(BONENET), "--freeze-trunk", "--out", str(tmp_path), "--steps", "2", "--batch", "1",
         "--workers", "0", "--val-every", "2", "--val-samples", "1"]
    )  # fmt: skip
    state = torch.load(fingernet.train(args), weights_only=False)
    start = fingernet.FingerNet()
    start.init_from_bonenet(BONENET)
    trained = fingernet.FingerNet()
    trained.load_state_dict(state["net"])
    for a, b in zip(start.convs(), trained.convs(), strict=True):
        torch.testing.assert_close(a.weight, b.weight)
    assert not torch.equal(start.context.out.weight, trained.context.out.weight)
