"""The fit of PIANO onto a bone mask (piano.mri.bones): posed vertex subsets, the grid, distance fields, the
field of view, and the fit itself on exact masks."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from piano.anatomy import angles_to_theta, theta_to_angles
from piano.fitting import Fitter
from piano.io.labels import rasterize_bones
from piano.io.volume import Volume
from piano.model import N_BONES
from piano.mri.bones import (
    DATA_WEIGHT,
    N_PARTS,
    SPACING_MM,
    BoneFit,
    BoneMap,
    PosedPoints,
    cell_steps,
    map_grid,
    surface_and_coverage,
)


@pytest.fixture(scope="module")
def bone_fit(model) -> BoneFit:
    return BoneFit(model, Fitter(model, 10))


def test_posed_points_are_the_layer_vertices(model, bone_fit) -> None:
    rng = np.random.default_rng(0)
    theta = rng.normal(0, 0.4, (5, 20, 3))
    beta = rng.normal(0, 300, (5, 10))
    trans = rng.normal(0, 50, (5, 3))
    index = rng.choice(3345, 400, replace=False)
    points = PosedPoints(model, bone_fit.fitter, index)
    assert sorted(points.index) == sorted(index)
    want = bone_fit.fitter.layer(theta, beta, trans).vertices[:, points.index]
    np.testing.assert_allclose(points(theta, beta, trans), want, atol=1e-9)


def test_linearised_points_move_as_the_layer_vertices(model, bone_fit) -> None:
    """The points' first-order motion (the fits' Jacobian) matches differences of the whole layer's vertices
    for rows that turn one finger bone, the root, change the shape or move the hand."""
    rng = np.random.default_rng(2)
    step = 1e-6
    theta = np.repeat(rng.normal(0, 0.4, (1, 20, 3)), 6, axis=0)
    beta = np.repeat(rng.normal(0, 300, (1, 10)), 6, axis=0)
    trans = np.repeat(rng.normal(0, 50, (1, 3)), 6, axis=0)
    theta[1, 7, 0] += step  # dis2: itself only
    theta[2, 4] += step * np.array([0.3, -0.5, 0.8])  # met2: the index finger
    theta[3, 0, 1] += step  # the root: everything
    beta[4, 2] += 1e-3  # shape
    trans[5, 1] += step
    points = bone_fit.points
    motion = points.linearised(theta, beta, trans)
    vertices = bone_fit.fitter.layer(theta, beta, trans).vertices[:, points.index]
    want = vertices[1:] - vertices[0]
    np.testing.assert_allclose(motion.points, vertices[0], atol=1e-9)
    scale = np.abs(want).max(axis=(1, 2), keepdims=True)
    assert np.all(np.abs(motion.at() - want) <= 1e-4 * scale + 1e-12)
    assert np.abs(want[0, points.bone != 7]).max() == 0 and np.abs(motion.at()[0, points.bone != 7]).max() == 0
    index = rng.integers(0, len(points.index), 300)  # any subset, in any order
    np.testing.assert_allclose(motion.at(index), motion.at()[:, index], atol=1e-15)
    direction = rng.normal(size=(len(points.index), 3))
    np.testing.assert_allclose(motion.along(direction), np.einsum("ksc,sc->ks", motion.at(), direction), atol=1e-12)


def test_pose_nll_prefers_hands_bent_as_hands_bend(model, demo_poses, bone_fit) -> None:
    """Fingers curled into the palm are a likely pose, the same fingers bent backwards (as a hand of the wrong
    side must bend them to lie on a curled hand's bones) an unlikely one; the global rotation does not count."""
    frames = bone_fit.fitter.frames
    angles = np.zeros((19, 3))
    angles[:, 0] = np.radians(40.0)
    curled = angles_to_theta(frames, angles, np.zeros(3))
    bent_back = angles_to_theta(frames, -angles, np.zeros(3))
    turned = curled.copy()
    turned[0] = [0.4, -1.2, 2.0]
    assert bone_fit.pose_nll(curled) < bone_fit.pose_nll(bent_back)
    assert bone_fit.pose_nll(turned) == pytest.approx(bone_fit.pose_nll(curled))


def test_a_bone_fit_with_the_pose_prior_is_built_once_per_weight(bone_fit) -> None:
    """The polishing fit weighs the pose prior and keeps every other prior; it is built once per weight."""
    polisher = bone_fit.with_pose_prior(1.0)
    assert polisher.fitter.priors.pose_weight == 1.0 and bone_fit.fitter.priors.pose_weight == 0.0
    assert polisher.fitter.priors.limit_weight == bone_fit.fitter.priors.limit_weight
    assert bone_fit.with_pose_prior(1.0) is polisher and bone_fit.with_pose_prior(2.0) is not polisher


def test_trilinear_gradient_is_the_sampled_fields_slope() -> None:
    """The distance field's gradient (the fits' Jacobian) is the slope of the field's own trilinear samples,
    per part of a stacked field, and 0 beyond the grid along an axis."""
    rng = np.random.default_rng(3)
    shape = (3, 12, 14, 10)
    field = rng.normal(size=shape)
    bones = BoneMap(np.zeros(shape[1:], np.float32), np.diag([SPACING_MM] * 3 + [1.0]), np.ones(shape[1:], bool))
    world = rng.uniform(0.2, 1.0, (400, 3)) * (np.array(shape[1:]) - 1.2) * SPACING_MM  # off the voxel planes
    part = rng.integers(0, 3, 400)
    grad = bones.sample_gradient(cell_steps(field), world, part)
    h = 1e-5
    for axis in range(3):
        dx = np.eye(3)[axis] * h
        slope = (bones.sample(field, world + dx, part) - bones.sample(field, world - dx, part)) / (2 * h)
        np.testing.assert_allclose(grad[:, axis], slope, atol=1e-6)
    outside = np.array([[-3.0, 5.0, 5.0], [5.0, 5.0, SPACING_MM * 10 + 1.0]])
    g = bones.sample_gradient(cell_steps(field), outside, np.zeros(2, int))
    assert g[0, 0] == 0 and g[1, 2] == 0 and np.all(np.isfinite(g))


def test_map_grid_covers_the_bones_with_a_margin() -> None:
    verts = np.random.default_rng(1).uniform([-60, -30, 5], [70, 41, 33], (500, 3))
    shape, affine = map_grid(verts, margin_mm=10.0)
    assert all(n % 4 == 0 for n in shape)
    np.testing.assert_allclose(affine[:3, :3], np.eye(3) * SPACING_MM)
    ijk = (verts - affine[:3, 3]) / SPACING_MM
    assert ijk.min() >= 10.0 / SPACING_MM - 1e-9
    assert np.all(ijk.max(axis=0) <= np.array(shape) - 1 - 10.0 / SPACING_MM + 1e-9)
    # The map says whether other points lie as far inside it (the side check reuses a map when they do).
    bones = BoneMap(np.zeros(shape, np.float32), affine, np.ones(shape, bool))
    assert bones.covers(verts, 10.0 - 1e-6) and bones.covers(verts - [0, 0, 5.0], 5.0 - 1e-6)
    assert not bones.covers(verts - [0, 0, 5.0], 10.0) and not bones.covers(verts - [12.0, 0, 0], 0.0)


def test_signed_distance_and_field_of_view() -> None:
    shape = (40, 40, 40)
    affine = np.diag([SPACING_MM] * 3 + [1.0])
    mask = np.zeros(shape, bool)
    mask[10:20, 10:20, 10:20] = True
    fov = np.ones(shape, bool)
    fov[:, :, 30:] = False
    bones = BoneMap(mask.astype(np.float32), affine, fov)
    sdf = bones.signed_distance()
    assert sdf[15, 15, 15] < 0 < sdf[22, 15, 15]
    assert sdf[22, 15, 15] == pytest.approx(3 * SPACING_MM)
    assert np.all(sdf[:, :, 30:] == 0.0)  # no evidence outside the scan
    assert np.all(bones.boundary_distance(mask)[:, :, 30:] == pytest.approx(4.0))
    assert sdf.max() <= 10.0 and sdf.min() >= -10.0
    world = np.array([[22.0, 15.0, 15.0]]) * SPACING_MM
    assert bones.sample(sdf, world)[0] == pytest.approx(sdf[22, 15, 15])
    # A bone cut by the field of view has no surface at the cut.
    cut_mask = np.zeros(shape, bool)
    cut_mask[10:20, 10:20, 24:30] = True
    cut = BoneMap(cut_mask.astype(np.float32), affine, fov)
    edge = cut.edge()
    assert edge[15, 15, 24] and not edge[15, 15, 29] and edge[10, 15, 29]
    assert cut.signed_distance()[15, 15, 29] <= -4 * SPACING_MM

    # The field of view of a scan: voxels of the map grid inside the scan's own grid.
    scan = Volume(np.zeros((20, 20, 20), np.int16), np.diag([2.0, 2.0, 3.0, 1.0]))
    inside = BoneMap.fov_of(scan, shape, affine)
    assert inside[0, 0, 0] and inside[19, 19, 29] and not inside[20, 0, 0] and not inside[0, 0, 30]


def test_data_term_linearisation_matches_finite_differences(model, demo_poses, bone_fit) -> None:
    """The fit's Jacobian (the points' first-order motion times the distance field's gradient) is the data term's
    own, wherever the field is smooth: here a linear one, whose central-difference gradient is exact."""
    theta, beta, trans = demo_poses[3].copy(), np.linspace(-200, 100, 10), np.array([3.0, -4.0, 10.0])
    verts = bone_fit.fitter.layer(theta[None], beta[None], trans[None]).vertices[0]
    shape, affine = map_grid(verts)
    bones = BoneMap(np.zeros(shape, np.float32), affine, np.ones(shape, bool))
    ijk = np.stack(np.meshgrid(*[np.arange(n, dtype=np.float32) for n in shape], indexing="ij"), axis=-1)
    # float64: differences of float32 samples over a 1e-6 step would be mostly rounding at these values.
    sdf = ijk.astype(np.float64) @ np.array([0.4, -0.3, 0.2]) - 5.0
    rng = np.random.default_rng(3)
    edge = verts[rng.choice(len(verts), 50, replace=False)] + rng.normal(0, 1.0, (50, 3))
    corr = rng.choice(len(bone_fit.points.index), 50, replace=False)
    parts = np.zeros(len(bone_fit.points.index), int)
    residual, derivative = surface_and_coverage(
        bone_fit.points, np.ones(3), DATA_WEIGHT, lambda v: bones.sample(sdf[None], v, parts),
        lambda v: bones.sample_gradient(cell_steps(sdf[None]), v, parts), edge, corr,
    )  # fmt: skip

    frames = bone_fit.fitter.frames
    x = np.concatenate([theta[0], theta_to_angles(frames, theta).ravel(), beta / 300.0, trans])
    step = 1e-6
    batch = np.repeat(x[None], 1 + x.size, axis=0)
    batch[1 + np.arange(x.size), np.arange(x.size)] += step
    rows = (angles_to_theta(frames, batch[:, 3:60].reshape(-1, 19, 3), batch[:, :3]), batch[:, 60:70] * 300.0,
            batch[:, 70:])  # fmt: skip
    by_differences = (residual(*rows)[1:] - residual(*(r[:1] for r in rows))) / step
    linearised = derivative(*rows) / step
    assert np.abs(by_differences).max() > 1e-3
    np.testing.assert_allclose(linearised, by_differences, atol=1e-4 * np.abs(by_differences).max())


def _true_map(model, verts: np.ndarray, fov_cut_z: float | None = None) -> BoneMap:
    shape, affine = map_grid(verts)
    mask = rasterize_bones(model, verts, shape, affine) > 0
    fov = np.ones(shape, bool)
    if fov_cut_z is not None:
        z = affine[2, 3] + SPACING_MM * np.arange(shape[2])
        fov[:, :, z > fov_cut_z] = False
        mask &= fov
    return BoneMap(mask.astype(np.float32), affine, fov)


@pytest.mark.parametrize("mirrored", [False, True])
def test_fit_finds_a_finger_bent_the_wrong_way(model, demo_poses, bone_fit, mirrored: bool) -> None:
    theta = demo_poses[2].copy()
    theta[0] = [0.3, 2.0, -0.5]
    beta = np.linspace(-100, 200, 10)
    trans = np.array([5.0, -20.0, 30.0])
    out = bone_fit.fitter.layer(theta[None], beta[None], trans[None])
    sign = np.array([-1.0, 1.0, 1.0]) if mirrored else np.ones(3)
    bones = _true_map(model, out.vertices[0] * sign)
    frames = bone_fit.fitter.frames
    angles = theta_to_angles(frames, theta)
    angles[13 - 1, 0] += np.radians(60.0)  # pro4: the ring finger curled in
    start = angles_to_theta(frames, angles, theta[0])
    result = bone_fit.fit(bones, start, np.zeros(10), trans + np.array([2.0, 3.0, -2.0]), mirrored)
    err = np.linalg.norm(result.fit.joints - out.joints[0], axis=1)
    assert err.mean() < 1.0 and err.max() < 3.0
    assert result.surface_mm < 1.2 and result.coverage > 0.95


def test_bones_outside_the_field_of_view_keep_the_start(model, demo_poses, bone_fit) -> None:
    """A scan cut across the fingers says nothing about the fingertips: the fit must not drag them into the
    bones it does see."""
    theta = demo_poses[6].copy()
    beta = np.zeros(10)
    trans = np.zeros(3)
    out = bone_fit.fitter.layer(theta[None], beta[None], trans[None])
    joints = out.joints[0]
    cut = float(np.percentile(out.vertices[0][:, 2], 75))  # a quarter of the bones beyond the FOV (z)
    bones = _true_map(model, out.vertices[0], fov_cut_z=cut)
    result = bone_fit.fit(bones, theta, beta, trans + np.array([1.5, -1.5, 1.0]), False)
    err = np.linalg.norm(result.fit.joints - joints, axis=1)
    hidden = joints[:, 2] > cut + 10.0
    assert hidden.any()
    assert err[~hidden].mean() < 1.5
    assert err[hidden].max() < 6.0


def _true_parts_map(model, verts: np.ndarray) -> BoneMap:
    """The exact bone mask with each voxel's part (carpus, thumb .. little finger), as the finger net gives."""
    shape, affine = map_grid(verts)
    labels = rasterize_bones(model, verts, shape, affine)
    part = np.array([0] + [model.finger_of_bone(b) for b in range(N_BONES)])
    return BoneMap((labels > 0).astype(np.float32), affine, np.ones(shape, bool), parts=part[labels].astype(np.int8))


def test_part_fields_are_the_whole_grid_fields_of_each_part(model, demo_poses, bone_fit) -> None:
    """Each part's fields, computed on its bounding box, equal those of the part's mask on the whole grid."""
    out = bone_fit.fitter.layer(demo_poses[1][None], np.zeros((1, 10)), np.zeros((1, 3)))
    bones = _true_parts_map(model, out.vertices[0])
    fov = np.ones(bones.prob.shape, bool)
    fov[:, :, -6:] = False  # a field of view that cuts the grid
    bones = BoneMap(bones.prob * fov, bones.affine, fov, parts=bones.parts)
    fields = bones.fields()
    assert fields.sdf.shape == (N_PARTS, *bones.prob.shape) and len(fields.edges) == N_PARTS
    for part in range(N_PARTS):
        mask = bones.mask & (bones.parts == part)
        assert mask.any()
        np.testing.assert_allclose(fields.sdf[part], bones.signed_distance(mask))
        np.testing.assert_allclose(fields.search[part], bones.boundary_distance(mask))
        edge = np.argwhere(bones.edge(mask)) * SPACING_MM + bones.origin
        np.testing.assert_allclose(np.sort(fields.edges[part], axis=0), np.sort(edge, axis=0))


def test_parts_keep_a_finger_off_its_neighbours_bones(model, demo_poses, bone_fit) -> None:
    """A ring finger estimated on the middle finger's bones: on a map that tells the fingers apart the fit
    takes it back to its own."""
    theta = demo_poses[0].copy()
    theta[0] = [0.2, -0.3, 0.4]
    beta = np.linspace(100, -100, 10)
    trans = np.array([-5.0, 10.0, 20.0])
    out = bone_fit.fitter.layer(theta[None], beta[None], trans[None])
    bones = _true_parts_map(model, out.vertices[0])
    frames = bone_fit.fitter.frames
    angles = theta_to_angles(frames, theta)
    angles[12 - 1, 1] += np.radians(20.0)  # met4 turned toward the middle finger
    angles[13 - 1, 1] += np.radians(25.0)
    start = angles_to_theta(frames, angles, theta[0])
    result = bone_fit.fit(bones, start, beta, trans + np.array([1.0, -2.0, 1.0]), False)
    err = np.linalg.norm(result.fit.joints - out.joints[0], axis=1)
    assert err.mean() < 1.0 and err.max() < 3.0
    assert result.surface_mm < 1.2 and result.coverage > 0.95


def test_fingers_the_mask_does_not_show_are_reported_uncertain(model, demo_poses, bone_fit) -> None:
    """A finger with no bone under it in the mask (the bone net missed it) sits far from the mask's
    boundaries and is reported uncertain; a finger outside the field of view has no surface distance and is
    uncertain too; the fingers the mask shows are not."""
    from piano.model import FINGER_NAMES
    from piano.mri.pipeline import FINGER_SURFACE_TRUST_MM, finger_quality

    theta, beta, trans = demo_poses[3].copy(), np.zeros(10), np.zeros(3)
    out = bone_fit.fitter.layer(theta[None], beta[None], trans[None])
    verts = out.vertices[0]
    shape, affine = map_grid(verts)
    labels = rasterize_bones(model, verts, shape, affine)
    finger = np.array([0] + [model.finger_of_bone(b) for b in range(N_BONES)])[labels]
    # The field of view leaves out every voxel within 5 mm of the thumb's bones.
    vertex_finger = np.array([model.finger_of_bone(int(b)) for b in model.vertex_bone])
    centres = np.stack(np.meshgrid(*(np.arange(n) for n in shape), indexing="ij"), -1).reshape(-1, 3)
    dist, _ = cKDTree(verts[vertex_finger == 1]).query(centres * SPACING_MM + affine[:3, 3])
    fov = (dist > 5.0).reshape(shape)
    mask = (labels > 0) & (finger != 4) & fov  # the ring finger's bones missing from the mask
    result = bone_fit.fit(BoneMap(mask.astype(np.float32), affine, fov), theta, beta, trans, False)
    surface = dict(zip(FINGER_NAMES, result.finger_surface_mm, strict=True))
    assert np.isnan(surface["thumb"])
    assert max(surface["index"], surface["middle"], surface["little"]) < 1.0
    assert surface["ring"] > FINGER_SURFACE_TRUST_MM
    quality = finger_quality(result, trusted=True)
    assert quality["fingers_uncertain"] == ["thumb", "ring"]
    assert quality["finger_surface_mm"]["thumb"] is None and quality["finger_surface_mm"]["index"] < 1.0
    assert finger_quality(result, trusted=False)["fingers_uncertain"] == list(FINGER_NAMES)


def test_restarts_undo_two_fingers_curled_the_wrong_way_round(model, demo_poses, bone_fit) -> None:
    """The encoder's commonest finger error (the middle finger curled, the ring finger straight, the estimate the
    other way round): one fit from that start stays wrong even on an exact mask; the restarts put it right."""
    frames = bone_fit.fitter.frames
    angles = theta_to_angles(frames, demo_poses[0])
    angles[[8, 9, 10], 0] = np.radians([60.0, 80.0, 45.0])  # pro3, int3, dis3 (angle row = bone id - 1)
    angles[[12, 13, 14], 0] = np.radians([0.0, 5.0, 0.0])  # pro4, int4, dis4
    theta = angles_to_theta(frames, angles, np.array([0.3, 2.0, -0.5]))
    beta, trans = np.zeros(10), np.array([5.0, -20.0, 30.0])
    out = bone_fit.fitter.layer(theta[None], beta[None], trans[None])
    bones = _true_map(model, out.vertices[0])
    swapped = angles.copy()
    swapped[[8, 9, 10]], swapped[[12, 13, 14]] = angles[[12, 13, 14]], angles[[8, 9, 10]]
    start = angles_to_theta(frames, swapped, theta[0])
    first = bone_fit.fit(bones, start, beta, trans, False)
    assert np.linalg.norm(first.fit.joints - out.joints[0], axis=1).mean() > 10.0
    result = bone_fit.fit_restarted(bones, first, start, beta, trans, False)
    err = np.linalg.norm(result.fit.joints - out.joints[0], axis=1)
    assert err.mean() < 1.0 and err.max() < 3.0
    assert result.surface_mm < first.surface_mm


def test_restart_starts_keep_the_palm(model, demo_poses, bone_fit) -> None:
    frames = bone_fit.fitter.frames
    theta = demo_poses[3]
    starts = bone_fit.restart_thetas(theta)
    assert len(starts) == 6
    angles = theta_to_angles(frames, theta)
    palm_rows = np.array([0, 3, 7, 11, 15])  # the metacarpals (bones 1, 4, 8, 12, 16)
    for start in starts:
        np.testing.assert_allclose(start[0], theta[0])
        np.testing.assert_allclose(theta_to_angles(frames, start)[palm_rows], angles[palm_rows], atol=1e-9)
    flat = theta_to_angles(frames, starts[0])
    assert np.allclose(flat[[1, 2, 4, 5, 6], 1], 0.0)  # curled starts: no abduction of the phalanges
    index_middle = theta_to_angles(frames, starts[3])
    np.testing.assert_allclose(index_middle[[4, 5, 6]], angles[[8, 9, 10]], atol=1e-9)
    np.testing.assert_allclose(index_middle[[8, 9, 10]], angles[[4, 5, 6]], atol=1e-9)
