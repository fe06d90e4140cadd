"""GLB / scene / OBJ export of posed bones (piano.io.mesh), checked with trimesh, three.js and the Khronos validator."""

from __future__ import annotations

import io
import json
import shutil
import struct
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh

from piano.errors import InvalidInputError
from piano.io.mesh import JOINT_NODE_PREFIX, bones_to_glb, bones_to_scene, write_obj
from piano.lbs import NumpyPiano
from piano.rotations import axis_angle_to_matrix, matrix_to_axis_angle

GLTF_TOOLS = Path(__file__).resolve().parents[3] / "tools" / "gltf"


@pytest.fixture(scope="module")
def hand(model, demo_poses):
    """A posed hand with a non-zero shape, a global rotation and a translation (not the rest pose)."""
    rng = np.random.default_rng(7)
    theta = demo_poses[3].copy()
    theta[0] = [0.3, -0.5, 0.2]
    beta = rng.normal(size=(1, 10))
    out = NumpyPiano(model)(theta[None], beta, trans=np.array([[12.0, -40.0, 250.0]]))
    return theta, beta, out.vertices[0], out.joints[0]


@pytest.fixture(scope="module")
def glb(model, hand):
    return bones_to_glb(model, hand[2], hand[3])


@pytest.fixture(scope="module")
def glb_file(glb, tmp_path_factory):
    path = tmp_path_factory.mktemp("glb") / "hand.glb"
    path.write_bytes(glb)
    return path


@pytest.fixture(scope="module")
def node_tools():
    """tools/gltf with its npm packages installed (npm ci on first use); skipped when node/npm are missing."""
    if shutil.which("node") is None or shutil.which("npm") is None:
        pytest.skip("node and npm are needed for the three.js and glTF validator checks (CI has them)")
    modules = GLTF_TOOLS / "node_modules"
    if not (modules / "three").is_dir() or not (modules / "gltf-validator").is_dir():
        result = subprocess.run(
            ["npm", "ci", "--no-audit", "--no-fund"], cwd=GLTF_TOOLS, capture_output=True, text=True, timeout=600
        )
        if result.returncode != 0:
            pytest.fail(f"npm ci in {GLTF_TOOLS} failed:\n{result.stderr[-2000:]}")
    return GLTF_TOOLS


def _node(tools: Path, script: str, *args: str) -> dict:
    result = subprocess.run(["node", str(tools / script), *args], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout)


# --- a small independent GLB reader, to check the file's content and skinning without any glTF library -----


def _parse_glb(data: bytes) -> tuple[dict, bytes]:
    magic, version, length = struct.unpack_from("<III", data, 0)
    assert (magic, version, length) == (0x46546C67, 2, len(data))
    json_len, json_type = struct.unpack_from("<II", data, 12)
    assert json_type == 0x4E4F534A
    doc = json.loads(data[20 : 20 + json_len])
    bin_len, bin_type = struct.unpack_from("<II", data, 20 + json_len)
    assert bin_type == 0x004E4942
    return doc, data[28 + json_len : 28 + json_len + bin_len]


def _accessor(doc: dict, blob: bytes, index: int) -> np.ndarray:
    acc = doc["accessors"][index]
    view = doc["bufferViews"][acc["bufferView"]]
    dtype = {5126: np.float32, 5121: np.uint8, 5123: np.uint16, 5125: np.uint32}[acc["componentType"]]
    width = {"SCALAR": 1, "VEC3": 3, "VEC4": 4, "MAT4": 16}[acc["type"]]
    item = np.dtype(dtype).itemsize * width
    stride = view.get("byteStride", item)
    start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    rows = [np.frombuffer(blob, dtype, width, start + i * stride) for i in range(acc["count"])]
    return np.stack(rows)


def _skin_in_python(doc: dict, blob: bytes, local_rotation: dict[int, np.ndarray]) -> dict[str, np.ndarray]:
    """Linear blend skinning as the glTF spec defines it, with extra local rotations on some joint nodes."""
    nodes = doc["nodes"]
    parent = {c: i for i, n in enumerate(nodes) for c in n.get("children", [])}
    world: dict[int, np.ndarray] = {}

    def world_of(i: int) -> np.ndarray:
        if i not in world:
            local = np.eye(4)
            local[:3, 3] = nodes[i].get("translation", [0, 0, 0])
            local[:3, :3] = local_rotation.get(i, np.eye(3))
            world[i] = (world_of(parent[i]) if i in parent else np.eye(4)) @ local
        return world[i]

    skin = doc["skins"][0]
    ibm = _accessor(doc, blob, skin["inverseBindMatrices"]).reshape(-1, 4, 4).transpose(0, 2, 1)  # column-major
    joint_mats = np.stack([world_of(j) @ ibm[k] for k, j in enumerate(skin["joints"])])
    posed = {}
    for mesh in doc["meshes"]:
        attrs = mesh["primitives"][0]["attributes"]
        pos = _accessor(doc, blob, attrs["POSITION"]).astype(np.float64)
        joints = _accessor(doc, blob, attrs["JOINTS_0"]).astype(np.int64)
        weights = _accessor(doc, blob, attrs["WEIGHTS_0"]).astype(np.float64) / 255.0
        skin_mat = np.einsum("vk,vkab->vab", weights, joint_mats[joints])
        posed[mesh["name"]] = np.einsum("vab,vb->va", skin_mat, np.c_[pos, np.ones(len(pos))])[:, :3]
    return posed


def _bone_vertices(model, vertices: np.ndarray, bone: int) -> np.ndarray:
    return vertices[model.vertex_bone == bone]


def _subtree(model, joint: int) -> set[int]:
    """Joints in the subtree rooted at ``joint`` (itself included)."""
    below = {joint}
    for j in range(joint + 1, len(model.parents)):
        if model.parents[j] in below:
            below.add(j)
    return below


# --- structure and content ----------------------------------------------------------------------------------


def test_glb_structure(model, hand, glb):
    doc, blob = _parse_glb(glb)
    assert doc["asset"]["version"] == "2.0"
    names = [n["name"] for n in doc["nodes"]]
    assert names[:25] == [JOINT_NODE_PREFIX + n for n in model.joint_names]
    assert names[25:] == list(model.bone_names)
    assert [m["name"] for m in doc["meshes"]] == list(model.bone_names)
    # the joint hierarchy is the kinematic tree, with translations only (identity bind rotations)
    for j in range(25):
        children = doc["nodes"][j].get("children", [])
        assert children == [c for c in range(25) if model.parents[c] == j]
        assert "rotation" not in doc["nodes"][j] and "matrix" not in doc["nodes"][j]
    assert doc["skins"][0]["joints"] == list(range(25))
    for b in range(20):
        node = doc["nodes"][25 + b]
        assert node["mesh"] == b and node["skin"] == 0
        material = doc["materials"][doc["meshes"][b]["primitives"][0]["material"]]
        np.testing.assert_allclose(material["pbrMetallicRoughness"]["baseColorFactor"][:3], model.bone_colours[b])
        attrs = doc["meshes"][b]["primitives"][0]["attributes"]
        assert set(attrs) == {"POSITION", "NORMAL", "JOINTS_0", "WEIGHTS_0"}
        # every vertex follows the joint at its bone's base, with full weight
        joints = _accessor(doc, blob, attrs["JOINTS_0"])
        assert np.all(joints[:, 0] == model.bone_joint[b]) and np.all(joints[:, 1:] == 0)
        assert np.all(_accessor(doc, blob, attrs["WEIGHTS_0"]) == [255, 0, 0, 0])
        normals = _accessor(doc, blob, attrs["NORMAL"])
        np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-6)
        # positions in metres, the bone's vertices in model order
        pos = _accessor(doc, blob, attrs["POSITION"])
        np.testing.assert_allclose(pos, _bone_vertices(model, hand[2], b) / 1000.0, rtol=0, atol=1e-7)


def test_normals_point_outwards(model, hand, glb):
    # each bone is a closed surface wound outwards (positive volume); its vertex normals agree with trimesh's
    doc, blob = _parse_glb(glb)
    for b in range(20):
        primitive = doc["meshes"][b]["primitives"][0]
        pos = _accessor(doc, blob, primitive["attributes"]["POSITION"]).astype(np.float64)
        normals = _accessor(doc, blob, primitive["attributes"]["NORMAL"])
        faces = _accessor(doc, blob, primitive["indices"]).reshape(-1, 3).astype(np.int64)
        reference = trimesh.Trimesh(pos, faces, process=False)
        assert reference.is_watertight and reference.volume > 0
        assert np.min(np.sum(normals * reference.vertex_normals, axis=1)) > 0.7


def test_bind_pose_renders_at_input(model, hand, glb):
    doc, blob = _parse_glb(glb)
    posed = _skin_in_python(doc, blob, {})
    for b, name in enumerate(model.bone_names):
        np.testing.assert_allclose(posed[name], _bone_vertices(model, hand[2], b) / 1000.0, atol=1e-7)


def test_rotating_a_joint_node_reposes_like_the_layer(model, hand, glb):
    """Rotating joint node pro2 by R (world axes: the bind pose has identity rotations) equals the PIANO layer
    posed with bone pro2's local rotation changed so that its world rotation is pre-multiplied by R."""
    theta, beta, vertices, _ = hand
    joint = model.joint_names.index("pro2")
    bone = model.joint_bone[joint]
    rot = axis_angle_to_matrix(np.array([0.2, -0.4, 0.7]))
    # world rotation of the parent joint (met2) from theta: global rotation times met2's local rotation
    chain = []
    j = int(model.parents[joint])
    while j >= 0:
        chain.append(axis_angle_to_matrix(theta[model.joint_bone[j]]))
        j = int(model.parents[j])
    parent_world = np.linalg.multi_dot(chain[::-1]) if len(chain) > 1 else chain[0]
    new_local = parent_world.T @ rot @ parent_world @ axis_angle_to_matrix(theta[bone])
    theta2 = theta.copy()
    theta2[bone] = matrix_to_axis_angle(new_local)
    trans = hand[3][0][None]  # keep the root joint where it is
    expected = NumpyPiano(model)(theta2[None], beta, trans=trans).vertices[0]

    doc, blob = _parse_glb(glb)
    posed = _skin_in_python(doc, blob, {joint: rot})
    moved = {model.joint_bone[j] for j in _subtree(model, joint) if model.joint_bone[j] >= 0}
    assert moved == {bone, bone + 1, bone + 2}  # pro2, int2, dis2
    for b, name in enumerate(model.bone_names):
        np.testing.assert_allclose(posed[name] * 1000.0, _bone_vertices(model, expected, b), atol=2e-3)
        if b not in moved:
            np.testing.assert_allclose(posed[name] * 1000.0, _bone_vertices(model, vertices, b), atol=2e-3)


def test_glb_loads_in_trimesh(model, hand, glb):
    scene = trimesh.load(io.BytesIO(glb), file_type="glb", force="scene", process=False)
    assert sorted(scene.geometry) == sorted(model.bone_names)
    assert len(scene.geometry) == 20
    assert {JOINT_NODE_PREFIX + n for n in model.joint_names} <= set(scene.graph.nodes)
    for b, name in enumerate(model.bone_names):
        mesh = scene.geometry[name]
        transform, geom = scene.graph[name]
        assert geom == name and np.allclose(transform, np.eye(4))
        np.testing.assert_allclose(mesh.vertices, _bone_vertices(model, hand[2], b) / 1000.0, atol=1e-7)
        assert mesh.is_watertight and mesh.volume > 0
    # joint nodes sit at the posed joints (metres)
    for j, name in enumerate(model.joint_names):
        np.testing.assert_allclose(scene.graph[JOINT_NODE_PREFIX + name][0][:3, 3], hand[3][j] / 1000.0, atol=1e-9)


def test_glb_size_and_speed(model, hand):
    vertices, joints = hand[2], hand[3]
    glb = bones_to_glb(model, vertices, joints)  # warm the per-model cache
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        bones_to_glb(model, vertices, joints)
        times.append(time.perf_counter() - t0)
    assert np.median(times) < 0.020
    # float32 positions and normals, uint8 skin attributes, uint16 indices: about 160 kB, nothing duplicated
    assert len(glb) < 200_000


def test_glb_name_and_bad_input(model, hand):
    doc, _ = _parse_glb(bones_to_glb(model, hand[2], hand[3], name="patient_7_right"))
    assert doc["scenes"][0]["name"] == "patient_7_right"
    with pytest.raises(InvalidInputError, match="vertices"):
        bones_to_glb(model, hand[2][:-1], hand[3])
    with pytest.raises(InvalidInputError, match="joints"):
        bones_to_glb(model, hand[2], hand[3][:24])
    bad = hand[2].copy()
    bad[5, 1] = np.nan
    with pytest.raises(InvalidInputError, match="NaN"):
        bones_to_glb(model, bad, hand[3])


# --- three.js and the Khronos validator ---------------------------------------------------------------------


def test_glb_passes_khronos_validator(node_tools, glb_file):
    report = _node(node_tools, "validate.mjs", str(glb_file))
    issues = report["issues"]
    assert issues["numErrors"] == 0, issues["messages"]
    assert issues["numWarnings"] == 0, issues["messages"]
    assert report["info"]["hasSkins"] and report["info"]["totalVertexCount"] == 3345


def test_validator_catches_a_broken_glb(node_tools, glb, tmp_path):
    # negative control: a POSITION min that disagrees with the data must be reported as an error
    doc, blob = _parse_glb(glb)
    doc["accessors"][0]["min"] = [v - 0.01 for v in doc["accessors"][0]["min"]]
    text = json.dumps(doc).encode()
    text += b" " * (-len(text) % 4)
    broken = struct.pack("<III", 0x46546C67, 2, 28 + len(text) + len(blob))
    broken += struct.pack("<II", len(text), 0x4E4F534A) + text + struct.pack("<II", len(blob), 0x004E4942) + blob
    path = tmp_path / "broken.glb"
    path.write_bytes(broken)
    report = _node(node_tools, "validate.mjs", str(path))
    assert report["issues"]["numErrors"] >= 1
    assert any(m["code"] == "ACCESSOR_MIN_MISMATCH" for m in report["issues"]["messages"])


def test_glb_loads_and_reposes_in_threejs(node_tools, model, hand, glb_file, tmp_path):
    _, _, vertices, joints = hand
    joint = model.joint_names.index("pro3")
    axis_angle = np.array([0.5, 0.1, -0.3])
    angle = np.linalg.norm(axis_angle)
    quat = [*(np.sin(angle / 2) * axis_angle / angle), np.cos(angle / 2)]  # three.js order x, y, z, w
    picks = [(name, i) for name in ("met3", "pro3", "int3", "dis3", "pro2") for i in (0, 17)]
    pose = tmp_path / "pose.json"
    pose.write_text(json.dumps({"rotations": {str(joint): quat}, "vertices": picks}))
    result = _node(node_tools, "load_three.mjs", str(glb_file), str(pose))

    assert result["scene_name"] == "piano_hand"
    names = [n["name"] for n in result["nodes"]]
    assert set(names) == set(model.bone_names) | {JOINT_NODE_PREFIX + n for n in model.joint_names}
    by_name = {n["name"]: n for n in result["nodes"]}
    for j, name in enumerate(model.joint_names):
        parent = model.parents[j]
        assert by_name[JOINT_NODE_PREFIX + name]["type"] == "Bone"
        assert by_name[JOINT_NODE_PREFIX + name]["parent"] == (
            JOINT_NODE_PREFIX + model.joint_names[parent] if parent >= 0 else None
        )
    meshes = {m["name"]: m for m in result["skinned_meshes"]}
    assert sorted(meshes) == sorted(model.bone_names)
    for b, name in enumerate(model.bone_names):
        mesh = meshes[name]
        assert mesh["skeleton_bones"] == [JOINT_NODE_PREFIX + n for n in model.joint_names]
        assert mesh["vertex_count"] == int(np.sum(model.vertex_bone == b))
        assert mesh["has_normals"] and mesh["has_skin_attributes"]
        np.testing.assert_allclose(mesh["color"], model.bone_colours[b], atol=1e-6)

    # rotating joint pro3 rotates pro3, int3, dis3 about that joint; met3 and the other fingers stay
    rot = axis_angle_to_matrix(axis_angle)
    centre = joints[joint] / 1000.0
    for (name, i), got in zip(picks, result["posed_vertices"], strict=True):
        v = _bone_vertices(model, vertices, model.bone_names.index(name))[i] / 1000.0
        want = rot @ (v - centre) + centre if name in ("pro3", "int3", "dis3") else v
        np.testing.assert_allclose(got, want, atol=1e-6)


# --- trimesh scene and OBJ ----------------------------------------------------------------------------------


def test_bones_to_scene(model, hand):
    scene = bones_to_scene(model, hand[2], hand[3])
    assert list(scene.geometry) == list(model.bone_names)
    for b, name in enumerate(model.bone_names):
        mesh = scene.geometry[name]
        np.testing.assert_allclose(mesh.vertices, _bone_vertices(model, hand[2], b) / 1000.0)
        assert mesh.is_watertight
        np.testing.assert_allclose(mesh.visual.material.baseColorFactor[:3] / 255.0, model.bone_colours[b], atol=3e-3)
    for j, name in enumerate(model.joint_names):
        np.testing.assert_allclose(scene.graph[JOINT_NODE_PREFIX + name][0][:3, 3], hand[3][j] / 1000.0, atol=1e-12)
    parent_of = scene.graph.transforms.parents
    for j, name in enumerate(model.joint_names):
        parent = model.parents[j]
        want = JOINT_NODE_PREFIX + model.joint_names[parent] if parent >= 0 else scene.graph.base_frame
        assert parent_of[JOINT_NODE_PREFIX + name] == want
    # without joints: bones only
    assert not any(n.startswith(JOINT_NODE_PREFIX) for n in bones_to_scene(model, hand[2]).graph.nodes)


def test_write_obj_roundtrip(model, hand, tmp_path):
    path = tmp_path / "hand.obj"
    write_obj(model, hand[2], path)
    loaded = trimesh.load(path, force="scene", process=False, split_objects=True)
    assert sorted(loaded.geometry) == sorted(model.bone_names)
    for b, name in enumerate(model.bone_names):
        mesh = loaded.geometry[name]
        np.testing.assert_allclose(mesh.vertices, _bone_vertices(model, hand[2], b), atol=1e-5)  # millimetres
        assert mesh.is_watertight
    # text and binary file objects get the same content
    text, binary = io.StringIO(), io.BytesIO()
    write_obj(model, hand[2], text)
    write_obj(model, hand[2], binary)
    assert text.getvalue() == path.read_text() == binary.getvalue().decode()


def test_mirrored_left_hand_keeps_outward_faces(model, demo_poses, tmp_path):
    import trimesh

    from piano.io.mesh import bones_to_scene, write_obj
    from piano.lbs import NumpyPiano

    out = NumpyPiano(model)(demo_poses[1:2], np.zeros((1, 10)))
    left = out.vertices[0] * np.array([-1.0, 1.0, 1.0])
    scene = bones_to_scene(model, left, out.joints[0] * np.array([-1.0, 1.0, 1.0]))
    volumes = [scene.geometry[name].volume for name in model.bone_names]
    assert min(volumes) > 0  # m^3, outward winding for every bone of the mirrored hand
    path = tmp_path / "left.obj"
    write_obj(model, left, path)
    loaded = trimesh.load(path, force="scene", process=False)
    assert all(g.volume > 0 for g in loaded.geometry.values())


def test_obj_states_its_patient_frame(model, hand, tmp_path):
    """RAS vertices written as RAS or as LPS land on the same bones once read in the frame the file states."""
    written = {}
    for space in ("RAS", "LPS"):
        path = tmp_path / f"{space}.obj"
        write_obj(model, hand[2], path, space=space)
        assert f"# SPACE={space}" in path.read_text().splitlines()[:3]
        loaded = trimesh.load(path, force="scene", process=False, split_objects=True)
        to_ras = np.array([-1.0, -1.0, 1.0]) if space == "LPS" else np.ones(3)
        written[space] = {name: g.vertices * to_ras for name, g in loaded.geometry.items()}
        assert all(g.volume > 0 for g in loaded.geometry.values())
    for b, name in enumerate(model.bone_names):
        np.testing.assert_allclose(written["LPS"][name], _bone_vertices(model, hand[2], b), atol=1e-5)
        np.testing.assert_allclose(written["RAS"][name], written["LPS"][name], atol=1e-5)
    untagged = tmp_path / "model.obj"
    write_obj(model, hand[2], untagged)
    assert "SPACE=" not in untagged.read_text()
    with pytest.raises(ValueError, match="space"):
        write_obj(model, hand[2], untagged, space="RSA")


def test_stl_archive_holds_each_bone_in_its_stated_frame(model, hand):
    import zipfile

    from piano.io.mesh import bones_to_stl_zip

    archives = {space: zipfile.ZipFile(io.BytesIO(bones_to_stl_zip(model, hand[2], space=space)))
                for space in ("RAS", "LPS", None)}  # fmt: skip
    assert sorted(archives["RAS"].namelist()) == sorted(f"{name}.stl" for name in model.bone_names)
    for b, name in enumerate(model.bone_names):
        meshes = {}
        for space, archive in archives.items():
            data = archive.read(f"{name}.stl")
            assert (f"SPACE={space}".encode() in data[:80]) == (space is not None)
            meshes[space] = trimesh.load(io.BytesIO(data), file_type="stl", process=True)
        want = _bone_vertices(model, hand[2], b)
        for space, to_ras in (("RAS", [1.0, 1.0, 1.0]), ("LPS", [-1.0, -1.0, 1.0]), (None, [1.0, 1.0, 1.0])):
            got = np.unique(np.round(meshes[space].vertices * to_ras, 3), axis=0)
            np.testing.assert_allclose(got, np.unique(np.round(want, 3), axis=0), atol=2e-3)  # float32 mm
            assert meshes[space].is_watertight and meshes[space].volume > 0  # outward, closed
