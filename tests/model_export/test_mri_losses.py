"""The training losses' matrix forward equals the PIANO layer; augmentations keep targets exact."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from model_export.mri.losses import encoder_losses, pose_from_matrices  # noqa: E402
from piano.layer import PianoLayer  # noqa: E402
from piano.model import PianoModel, load_demo_poses  # noqa: E402
from piano.mri import pipeline as mri  # noqa: E402
from piano.rotations import axis_angle_to_matrix, matrix_to_rot6d  # noqa: E402


@pytest.fixture(scope="module")
def layer() -> PianoLayer:
    return PianoLayer(PianoModel.load(), 10).double()


def test_matrix_forward_matches_layer(layer: PianoLayer) -> None:
    rng = np.random.default_rng(0)
    pose = torch.tensor(load_demo_poses()[:4], dtype=torch.float64)
    pose[:, 0] = torch.tensor(rng.normal(0, 1, (4, 3)))
    beta = torch.tensor(rng.normal(0, 200, (4, 10)))
    trans = torch.tensor(rng.normal(0, 50, (4, 3)))
    want = layer(pose, beta, trans)
    joints, vertices = pose_from_matrices(layer, axis_angle_to_matrix(pose), beta, trans)
    assert torch.allclose(joints, want.joints, atol=1e-8)
    assert torch.allclose(vertices, want.vertices, atol=1e-8)


def test_losses_are_zero_at_the_target_and_have_gradients(layer: PianoLayer) -> None:
    layer = layer.float()
    rng = np.random.default_rng(1)
    rot = axis_angle_to_matrix(torch.tensor(rng.normal(0, 0.3, (3, 20, 3)), dtype=torch.float32))
    beta = torch.tensor(rng.normal(0, 0.5, (3, 10)), dtype=torch.float32)
    trans = torch.tensor(rng.normal(0, 0.3, (3, 3)), dtype=torch.float32)
    joints, vertices = pose_from_matrices(layer, rot, beta * mri.BETA_SCALE, trans * mri.TRANS_SCALE_MM)
    target = {"rot": rot, "beta": beta, "trans": trans, "joints": joints, "vertices": vertices,
              "present": torch.ones(3), "right": torch.ones(3), "pose_mask": torch.ones(3)}  # fmt: skip
    logits = torch.full((3, 2), 20.0)
    exact = encoder_losses(layer, (matrix_to_rot6d(rot), beta, trans, logits), target)
    for k in ("rot", "beta", "trans", "joint", "vertex"):
        assert float(exact[k]) < 1e-3, k
    off = (matrix_to_rot6d(rot) + 0.1).requires_grad_(True)
    wrong = encoder_losses(layer, (off, beta, trans, logits), target)
    assert float(wrong["joint"].detach()) > 1.0
    wrong["total"].backward()
    assert off.grad is not None and torch.isfinite(off.grad).all() and off.grad.abs().sum() > 0
