"""The evaluation-only MRI generator: determinism, ground truth, sides, contrasts, scan plans, independence."""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest

from piano.model import ModelNotFoundError, find_model_file

try:
    find_model_file()
except ModelNotFoundError:
    pytest.skip("PIANO model file not available (set PIANO_MODEL)", allow_module_level=True)

from model_export.evalsynth import contrast, envelope, generate_scan, pose, scanner
from model_export.evalsynth.generate import _context
from model_export.evalsynth.grid import box_grid
from piano.io.labels import rasterize_bones

PACKAGE = Path(__file__).resolve().parents[2] / "model_export"
# Seeds of the "independent" set whose scans are small (fast to generate): a right hand, a left hand with a forearm.
RIGHT_SEED, LEFT_SEED = 9_000_002, 9_000_055


@pytest.fixture(scope="module")
def right():
    return generate_scan(RIGHT_SEED)


@pytest.fixture(scope="module")
def left():
    return generate_scan(LEFT_SEED)


def test_a_seed_gives_the_same_scan(right, left):
    again = generate_scan(RIGHT_SEED)
    assert np.array_equal(again.volume.data, right.volume.data)
    assert np.array_equal(again.volume.affine, right.volume.affine)
    assert np.array_equal(again.labels, right.labels)
    assert np.array_equal(again.joints_world, right.joints_world)
    assert again.meta == right.meta
    assert not np.allclose(left.theta, right.theta)


def test_scan_is_int16_with_labels_of_the_rasterised_truth(right, left):
    model, layer, _ = _context(None)
    for s in (right, left):
        assert s.volume.data.dtype == np.int16 and s.labels.dtype == np.uint8
        assert s.labels.shape == s.volume.shape
        truth = rasterize_bones(model, s.vertices_world, s.volume.shape, s.volume.affine)
        assert np.array_equal(s.labels, truth)
        assert set(np.unique(s.labels)) <= set(range(21)) and (s.labels > 0).sum() > 1000
        # the ground truth is the layer's output for (theta, beta), placed by world_from_layer
        out = layer(s.theta[None], s.beta[None])
        m = s.world_from_layer
        assert np.allclose(out.joints[0] @ m[:3, :3].T + m[:3, 3], s.joints_world, atol=1e-6)
        assert np.allclose(out.vertices[0] @ m[:3, :3].T + m[:3, 3], s.vertices_world, atol=1e-6)
        # bones are brighter or darker than air: the hand is in the image where the labels say
        assert s.volume.data[s.labels > 0].mean() > 3 * s.volume.data[:4].mean()


def _handedness(model, joints: np.ndarray) -> float:
    """Signed volume (mm^3) spanned by the wrist and three carpometacarpal joints: no pose moves them against
    each other, a mirror flips its sign."""
    cmc = [joints[model.bone_joint[model.bone_names.index(n)]] - joints[0] for n in ("met2", "met5", "met1")]
    return float(np.linalg.det(np.stack(cmc)))


def test_left_hands_are_the_mirror_image(right, left):
    assert (right.side, left.side) == ("right", "left")
    assert np.allclose(left.world_from_layer[:3, :3], np.diag([-1.0, 1.0, 1.0]))
    assert np.allclose(right.world_from_layer[:3, :3], np.eye(3))
    model, layer, demo = _context(None)
    reference = _handedness(model, model.joint_regressor @ model.template)
    assert abs(reference) > 100.0
    assert np.sign(_handedness(model, left.joints_world)) == -np.sign(reference)
    sides = {"left": 0, "right": 0}
    for seed in range(24):
        hand = pose.draw_hand(np.random.default_rng(seed), model, layer, demo)
        sides[hand.side] += 1
        assert np.sign(_handedness(model, hand.joints)) == np.sign(reference) * (1 if hand.side == "right" else -1)
        assert np.all(np.abs(hand.vertices.mean(axis=0)) <= 40.0 + 1e-6)
    assert min(sides.values()) >= 6


def test_contrast_families_order_tissues_as_their_weighting():
    grid = box_grid(np.eye(3), np.zeros(3), np.full(3, 19.0), 1.0)
    classes = np.zeros(grid.shape, np.uint8)
    blocks = {envelope.FAT: 0, envelope.FLUID: 4, envelope.MUSCLE: 8, envelope.MARROW: 12, envelope.CORTEX: 16}
    for cls, start in blocks.items():
        classes[start : start + 4] = cls
    means = {}
    for family in contrast.FAMILIES:
        image, record = contrast.render(np.random.default_rng(3), classes, grid, family)
        assert record["contrast"] == family
        means[family] = {cls: float(image[classes == cls].mean()) for cls in blocks}
    fat, fluid, muscle, marrow, cortex = envelope.FAT, envelope.FLUID, envelope.MUSCLE, envelope.MARROW, envelope.CORTEX
    assert means["t1"][fat] > means["t1"][muscle] > means["t1"][fluid] > means["t1"][cortex]
    assert means["t2"][fluid] > means["t2"][fat] > means["t2"][muscle]
    assert means["fs"][fluid] > means["fs"][muscle] > means["fs"][fat] and means["fs"][marrow] < means["fs"][muscle]
    assert means["pd"][fat] > means["pd"][muscle] and means["pd"][fluid] > means["pd"][muscle]
    assert all(m[cortex] < m[muscle] for m in means.values())


def test_scan_plans_stay_within_the_acquisition_ranges():
    rng = np.random.default_rng(0)
    points = rng.normal(scale=[60.0, 30.0, 15.0], size=(500, 3))
    planes, cuts = set(), 0
    for _ in range(200):
        long, palmar = np.array([1.0, 0.0, 0.1]), np.array([0.1, 0.2, 1.0])
        acq = scanner.plan(rng, long, palmar, points)
        spacing = acq.grid.spacing
        assert np.allclose(acq.grid.axes.T @ acq.grid.axes, np.eye(3), atol=1e-9)
        assert 0.3 - 1e-9 <= spacing[0] == spacing[1] <= 0.8 + 1e-9 and 0.8 - 1e-9 <= spacing[2] <= 3.0 + 1e-9
        assert max(acq.grid.shape[:2]) <= scanner.MAX_MATRIX and np.prod(acq.grid.shape) <= scanner.MAX_VOXELS
        planes.add(acq.plane)
        cuts += acq.cut is not None
    assert planes == set(scanner.PLANES) and 20 <= cuts <= 90


def test_generator_is_independent_of_training_code():
    """evalsynth uses the library only, and no training module uses evalsynth (only the evaluation does)."""

    def imports(path: Path) -> set[str]:
        tree = ast.parse(path.read_text())
        names = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
        return names | {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}

    for path in (PACKAGE / "evalsynth").glob("*.py"):
        foreign = {m for m in imports(path) if m.startswith("model_export") and "evalsynth" not in m}
        assert not foreign, (path.name, foreign)
    users = {p.relative_to(PACKAGE).as_posix() for p in PACKAGE.rglob("*.py") if "evalsynth" not in p.parts
             and any(m.startswith("model_export.evalsynth") for m in imports(p))}  # fmt: skip
    assert users == {"mri/evaluate.py"}
