"""Label volumes: rasterisation accuracy on axis-aligned, anisotropic and oblique grids; label table files."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
import trimesh

import piano.io.labels as labels_module
from piano.errors import InvalidInputError
from piano.io.label_table import itksnap_label_text, official_bone_names, write_slicer_colour_table
from piano.io.labels import LABEL_TABLE, label_table, rasterize_bones, write_itksnap_labels, write_label_table_json
from piano.lbs import NumpyPiano
from piano.model import PianoModel
from piano.rotations import axis_angle_to_matrix


@pytest.fixture(scope="module")
def hands(model: PianoModel, demo_poses: np.ndarray) -> dict[str, np.ndarray]:
    """Posed hands: template, two demo poses with random shapes, one demo pose with the mean shape."""
    demo = demo_poses
    rng = np.random.default_rng(7)
    layer = NumpyPiano(model, n_shape=10)
    poses = np.stack([np.zeros((20, 3)), demo[3], demo[7], demo[1]])
    betas = np.stack([np.zeros(10), rng.normal(0, 1.0, 10), rng.normal(0, 1.0, 10), np.zeros(10)])
    out = layer(poses, betas)
    return {"template": out.vertices[0], "demo3": out.vertices[1], "demo7": out.vertices[2], "demo1": out.vertices[3]}


def mesh_volumes(model: PianoModel, vertices: np.ndarray) -> np.ndarray:
    return np.array([abs(trimesh.Trimesh(vertices, model.bone_faces(b), process=False).volume) for b in range(20)])


def grid_around(vertices: np.ndarray, spacing, rotation: np.ndarray | None = None, margin: float = 3.0):
    """Shape and affine of a grid (columns = rotation @ diag(spacing)) that contains ``vertices``."""
    rot = np.eye(3) if rotation is None else rotation
    lin = rot @ np.diag(np.asarray(spacing, dtype=np.float64))
    centre = (vertices.min(axis=0) + vertices.max(axis=0)) / 2
    local = (vertices - centre) @ np.linalg.inv(lin).T
    half = np.ceil(np.abs(local).max(axis=0) + margin / np.asarray(spacing)).astype(int)
    shape = tuple(int(s) for s in 2 * half + 1)
    affine = np.eye(4)
    affine[:3, :3] = lin
    affine[:3, 3] = centre - lin @ half
    return shape, affine


def voxel_volumes(labels: np.ndarray, affine: np.ndarray) -> np.ndarray:
    return np.bincount(labels.ravel(), minlength=21)[1:] * abs(np.linalg.det(affine[:3, :3]))


def winding_number(points: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """Generalised winding number of closed triangle soup ``tris [F,3,3]`` at ``points [N,3]`` (solid angles)."""
    a = tris[None, :, 0] - points[:, None]
    b = tris[None, :, 1] - points[:, None]
    c = tris[None, :, 2] - points[:, None]
    la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
    num = np.einsum("nfi,nfi->nf", a, np.cross(b, c))
    den = la * lb * lc + np.einsum("nfi,nfi->nf", a, b) * lc + np.einsum("nfi,nfi->nf", b, c) * la
    den += np.einsum("nfi,nfi->nf", c, a) * lb
    return np.arctan2(num, den).sum(axis=1) / (2 * np.pi)


def test_every_bone_is_a_closed_consistently_wound_surface(model: PianoModel) -> None:
    # Ray parity is exact only on closed surfaces; this is the assumption rasterize_bones documents.
    for b in range(20):
        mesh = trimesh.Trimesh(model.template, model.bone_faces(b), process=False)
        assert mesh.is_watertight, model.bone_names[b]
        assert mesh.is_winding_consistent, model.bone_names[b]
    assert sum(len(model.bone_faces(b)) for b in range(20)) == len(model.faces)


@pytest.mark.parametrize("name", ["template", "demo3", "demo7", "demo1"])
def test_each_bone_volume_within_3_percent_at_half_mm(model, hands, name) -> None:
    verts = hands[name]
    shape, affine = grid_around(verts, (0.5, 0.5, 0.5))
    expected = mesh_volumes(model, verts)
    # Each bone alone: no overlap between interpenetrating posed bones can hide or inflate an error.
    voxel_mm3 = abs(np.linalg.det(affine[:3, :3]))
    masks = [rasterize_bones(model, verts, shape, affine, bones=[b]) for b in range(20)]
    alone = np.array([np.count_nonzero(mask) for mask in masks]) * voxel_mm3
    rel = np.abs(alone - expected) / expected
    assert rel.max() < 0.03, dict(zip(model.bone_names, np.round(rel * 100, 2), strict=True))
    # All bones at once: the bones painted in order, a later bone winning where two overlap.
    expected_labels = np.zeros(shape, np.uint8)
    for mask in masks:
        np.copyto(expected_labels, mask, where=mask > 0)
    np.testing.assert_array_equal(rasterize_bones(model, verts, shape, affine), expected_labels)


def test_template_hand_has_no_overlaps_and_all_bones_within_3_percent(model, hands) -> None:
    verts = hands["template"]
    shape, affine = grid_around(verts, (0.5, 0.5, 0.5))
    rel = np.abs(voxel_volumes(rasterize_bones(model, verts, shape, affine), affine) / mesh_volumes(model, verts) - 1)
    assert rel.max() < 0.03


def random_rotation(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    axis *= rng.uniform(0.5, 2.5) / np.linalg.norm(axis)
    return axis_angle_to_matrix(axis)


@pytest.mark.parametrize("seed", [0, 1])
def test_oblique_anisotropic_grid_gives_the_same_volumes_and_right_bones(model, hands, seed) -> None:
    verts = hands["demo7"]
    rot = random_rotation(seed)
    spacing = (0.45, 0.6, 0.5)  # about the volume of a 0.5 mm voxel, but anisotropic and rotated
    shape, affine = grid_around(verts, spacing, rot)
    labels = rasterize_bones(model, verts, shape, affine)
    ref_shape, ref_affine = grid_around(verts, (0.5, 0.5, 0.5))
    reference = voxel_volumes(rasterize_bones(model, verts, ref_shape, ref_affine), ref_affine)
    oblique = voxel_volumes(labels, affine)
    assert np.all(np.abs(oblique - reference) / reference < 0.03)
    assert np.all(np.abs(oblique - mesh_volumes(model, verts)) / mesh_volumes(model, verts) < 0.03)

    # Sampled labelled voxel centres lie inside the bone they are labelled with (independent winding number),
    # and sampled background centres lie inside no bone.
    rng = np.random.default_rng(seed)
    idx = np.argwhere(labels > 0)
    pick = idx[rng.choice(len(idx), 300, replace=False)]
    world = pick @ affine[:3, :3].T + affine[:3, 3]
    values = labels[tuple(pick.T)]
    for b in np.unique(values) - 1:
        sel = values == b + 1
        wn = winding_number(world[sel], verts[model.bone_faces(int(b))])
        assert np.all(np.abs(wn) > 0.5), model.bone_names[b]
    near = np.argwhere(labels == 0)
    world_bg = near[rng.choice(len(near), 300, replace=False)] @ affine[:3, :3].T + affine[:3, 3]
    assert np.all(np.abs(winding_number(world_bg, verts[model.faces])) < 0.5)


def test_flipped_axes_give_the_mirrored_volume(model, hands) -> None:
    verts = hands["demo3"]
    shape, affine = grid_around(verts, (0.5, 0.7, 0.6))
    labels = rasterize_bones(model, verts, shape, affine)
    flip = np.diag([-1.0, 1.0, -1.0, 1.0])
    flip[:3, 3] = [shape[0] - 1, 0, shape[2] - 1]
    flipped = rasterize_bones(model, verts, shape, affine @ flip)
    np.testing.assert_array_equal(flipped, labels[::-1, :, ::-1])


def test_mirrored_left_hand_rasterises_like_the_right(model, hands) -> None:
    verts = hands["demo1"]
    shape, affine = grid_around(verts, (0.5, 0.5, 0.5))
    mirror = np.diag([-1.0, 1.0, 1.0, 1.0])
    left = rasterize_bones(model, verts * [-1, 1, 1], shape, mirror @ affine)
    np.testing.assert_array_equal(left, rasterize_bones(model, verts, shape, affine))


def test_rays_through_vertices_and_edges_are_counted_once(model, hands) -> None:
    # Vertices snapped to the voxel lattice: many rays pass exactly through vertices and along edges.
    h = 0.5
    verts = np.round(hands["template"] / h) * h
    shape, affine = grid_around(verts, (h, h, h))
    affine[:3, 3] = np.round(affine[:3, 3] / h) * h
    labels = rasterize_bones(model, verts, shape, affine, bones=[0, 4, 8])
    inv = np.linalg.inv(affine)
    ijk = verts @ inv[:3, :3].T + inv[:3, 3]
    assert np.allclose(ijk, np.round(ijk))  # really on the lattice
    vol = voxel_volumes(labels, affine)
    expected = mesh_volumes(model, verts)
    for b in (0, 4, 8):
        assert abs(vol[b] - expected[b]) / expected[b] < 0.03, model.bone_names[b]
    # A broken parity would leave whole streaks of voxels filled outside the hand: check the grid border is empty.
    for axis in range(3):
        assert not labels.take([0, -1], axis=axis).any()


def test_chunked_ray_casting_gives_the_same_labels(model, hands, monkeypatch) -> None:
    verts = hands["demo3"]
    shape, affine = grid_around(verts, (0.7, 0.5, 0.9), random_rotation(3))
    whole = rasterize_bones(model, verts, shape, affine)
    monkeypatch.setattr(labels_module, "_MAX_PAIRS", 50)  # forces many chunks, some of a single triangle
    np.testing.assert_array_equal(rasterize_bones(model, verts, shape, affine), whole)


def test_grid_without_the_hand_is_empty(model, hands) -> None:
    verts = hands["template"]
    shape, affine = grid_around(verts, (1.0, 1.0, 1.0))
    away = affine.copy()
    away[:3, 3] += 500.0
    labels = rasterize_bones(model, verts, shape, away)
    assert labels.shape == shape and labels.dtype == np.uint8 and not labels.any()


def test_partial_grid_cuts_bones_consistently(model, hands) -> None:
    verts = hands["demo7"]
    shape, affine = grid_around(verts, (0.6, 0.6, 0.6))
    full = rasterize_bones(model, verts, shape, affine)
    start = np.array(shape) // 3
    sub_affine = affine.copy()
    sub_affine[:3, 3] = affine[:3, :3] @ start + affine[:3, 3]
    sub_shape = tuple(int(s) for s in np.array(shape) - start - 5)
    part = rasterize_bones(model, verts, sub_shape, sub_affine)
    np.testing.assert_array_equal(
        part,
        full[
            start[0] : start[0] + sub_shape[0], start[1] : start[1] + sub_shape[1], start[2] : start[2] + sub_shape[2]
        ],
    )


def test_values_are_bone_ids_plus_one(model, hands) -> None:
    verts = hands["demo3"]
    shape, affine = grid_around(verts, (0.8, 0.8, 1.5))
    labels = rasterize_bones(model, verts, shape, affine)
    assert labels.dtype == np.uint8
    assert set(np.unique(labels).tolist()) == set(range(21))
    # The carpal label sits around the root joint's side of the hand: the mean of label 1 voxels is
    # close to the carpal mesh centroid.
    idx = np.argwhere(labels == 1)
    centre = idx.mean(axis=0) @ affine[:3, :3].T + affine[:3, 3]
    assert np.linalg.norm(centre - verts[model.vertex_bone == 0].mean(axis=0)) < 5.0


def test_bad_input_is_refused(model, hands) -> None:
    verts = hands["template"]
    shape, affine = grid_around(verts, (1.0, 1.0, 1.0))
    with pytest.raises(InvalidInputError):
        rasterize_bones(model, verts[:100], shape, affine)
    with pytest.raises(InvalidInputError):
        rasterize_bones(model, np.full_like(verts, np.nan), shape, affine)
    with pytest.raises(InvalidInputError):
        rasterize_bones(model, verts, (10, 0, 10), affine)
    with pytest.raises(InvalidInputError):
        rasterize_bones(model, verts, shape, np.zeros((4, 4)))
    with pytest.raises(InvalidInputError):
        rasterize_bones(model, verts, shape, affine, bones=[20])


def test_label_table_matches_the_model(model) -> None:
    assert label_table(model) == LABEL_TABLE
    assert official_bone_names() == model.bone_names
    assert [e.value for e in LABEL_TABLE] == list(range(21))
    assert LABEL_TABLE[0].name == "background" and LABEL_TABLE[0].bone is None
    assert [e.name for e in LABEL_TABLE[1:]] == [
        "carpal",
        "met1",
        "pro1",
        "dis1",
        "met2",
        "pro2",
        "int2",
        "dis2",
        "met3",
        "pro3",
        "int3",
        "dis3",
        "met4",
        "pro4",
        "int4",
        "dis4",
        "met5",
        "pro5",
        "int5",
        "dis5",
    ]
    colours = {e.rgb for e in LABEL_TABLE}
    assert len(colours) == 21  # every label distinguishable


def test_label_table_json(tmp_path) -> None:
    doc = json.loads(write_label_table_json(tmp_path / "labels.json").read_text())
    assert doc["background"] == 0
    assert [(d["value"], d["name"], tuple(d["rgb"]), d["bone"]) for d in doc["labels"]] == [
        (e.value, e.name, e.rgb, e.bone) for e in LABEL_TABLE
    ]


def test_itksnap_label_file_parses(tmp_path) -> None:
    path = write_itksnap_labels(tmp_path / "labels.txt")
    assert path.read_text() == itksnap_label_text()
    # ITK-SNAP's reader: '#' lines are comments; each other line is IDX R G B A VIS MSH "LABEL".
    pattern = re.compile(r'^\s*(\d+)\s+(\d+)\s+(\d+)\s+(\d+)\s+([0-9.]+)\s+([01])\s+([01])\s+"([^"]*)"\s*$')
    rows = []
    for line in path.read_text().splitlines():
        if line.startswith("#") or not line.strip():
            continue
        m = pattern.match(line)
        assert m, line
        rows.append(m.groups())
    assert [int(r[0]) for r in rows] == list(range(21))
    assert [r[7] for r in rows] == [e.name for e in LABEL_TABLE]
    assert all(0 <= int(c) <= 255 for r in rows for c in r[1:4])
    assert rows[0][4:7] == ("0", "0", "0") and all(r[4:7] == ("1", "1", "1") for r in rows[1:])


def test_slicer_colour_table_parses(tmp_path) -> None:
    # Slicer's reader: '#' lines are comments; each other line is "value name R G B A", 0..255.
    rows = [line.split() for line in write_slicer_colour_table(tmp_path / "bones.ctbl").read_text().splitlines()
            if line.strip() and not line.startswith("#")]  # fmt: skip
    assert all(len(r) == 6 for r in rows)
    assert [(int(r[0]), r[1], tuple(int(c) for c in r[2:5])) for r in rows] == [
        (e.value, e.name, e.rgb) for e in LABEL_TABLE
    ]
    assert rows[0][5] == "0" and all(r[5] == "255" for r in rows[1:])  # background transparent
