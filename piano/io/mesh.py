"""Posed PIANO bones as meshes: a skinned binary glTF 2.0 (GLB), a trimesh scene, and Wavefront OBJ.

Frame and units
    The functions take the posed ``vertices [3345, 3]`` and ``joints [25, 3]`` in millimetres, in the frame
    the caller's pipeline works in: for MRI the RAS world frame of the input volume (as its affine says),
    for photos the camera frame. GLB and scene keep that frame and only convert to **metres**, as the glTF
    specification asks. No axis swap is applied (glTF's "+Y up" is a viewer convention; a hand from an MRI
    may appear lying down), so coordinates read from the file map back to the input with a factor 1000.
    OBJ files stay in millimetres (OBJ has no unit; the rest of the service speaks mm).

GLB layout (read by :func:`bones_to_glb`'s consumers, e.g. a web viewer)
    * One scene named ``name``. Its root nodes are the skeleton root (the carpal joint) and the 20 bone
      nodes; skinned mesh nodes are kept at the root, as the glTF specification recommends, because a
      skinned mesh ignores the transforms of its parents.
    * 25 joint nodes, named ``JOINT_NODE_PREFIX + model.joint_names[j]`` (``joint_carpal``, ``joint_met1``,
      ..., ``joint_dis5_end``), nested following ``model.parents``. The prefix exists because the official
      bone names are the names of the joints at their base, and a loader such as three.js or trimesh needs
      unique node names. Bind pose: every joint node carries only a translation (its posed position minus
      its parent's) and the identity rotation, and the inverse bind matrix of joint ``j`` is the translation
      by ``-joints[j]``. The skinned meshes therefore render exactly at the given vertices, and rotating a
      joint node about its own origin rotates every bone below it about that joint, in the axes of the
      input frame.
    * 20 bone nodes and meshes named ``model.bone_names`` (official order), one primitive each with
      ``POSITION`` (float32, metres), ``NORMAL`` (float32, area-weighted vertex normals), ``JOINTS_0`` (the
      joint at the bone's base, ``model.bone_joint``) and ``WEIGHTS_0`` (1, 0, 0, 0) attributes, uint16
      indices, and a material named after the bone whose ``baseColorFactor`` is ``model.bone_colours``.
    * All bone nodes share one skin (``skins[0]``, named ``name``) whose joints are the 25 joint nodes in
      official joint order, so ``skeleton.bones[j]`` in three.js is joint ``j``.

The GLB is written with numpy and :mod:`json` directly: the structure is a few flat tables (accessors,
buffer views, meshes, nodes, one skin) and a library that cannot write skins (trimesh) or that adds a
serialisation layer slower than the geometry itself would not make it clearer.
"""

from __future__ import annotations

import io
import json
import os
import struct
import weakref
import zipfile
from dataclasses import dataclass, replace
from typing import IO, TYPE_CHECKING

import numpy as np
import scipy.sparse

from piano.errors import InvalidInputError, ModelFileError
from piano.model import N_BONES, N_JOINTS, N_VERTICES, PianoModel

if TYPE_CHECKING:
    import trimesh

JOINT_NODE_PREFIX = "joint_"
MM_PER_METRE = 1000.0

# glTF enums (glTF 2.0 specification, section 5).
_FLOAT, _UNSIGNED_BYTE, _UNSIGNED_SHORT = 5126, 5121, 5123
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963
_TRIANGLES = 4
_GLB_MAGIC, _GLB_VERSION = 0x46546C67, 2
_CHUNK_JSON, _CHUNK_BIN = 0x4E4F534A, 0x004E4942

# Bone materials: matte, non-metallic, like a bone rendering in a radiology viewer.
_ROUGHNESS = 0.7


@dataclass(frozen=True)
class _Topology:
    """Everything about the GLB that depends only on the model, computed once per model."""

    order: np.ndarray  # [V] model vertex index at each GLB vertex slot (vertices grouped by bone)
    vertex_start: np.ndarray  # [21] first GLB vertex of each bone (+ total)
    faces: np.ndarray  # [F, 3] int64 faces indexing GLB vertex slots, grouped by bone
    local_faces: np.ndarray  # [F, 3] uint16 faces relative to each bone's first vertex
    face_start: np.ndarray  # [21] first face of each bone (+ total)
    incidence: scipy.sparse.csr_matrix  # [V, F] vertex-face incidence (sums face normals onto vertices)
    joints_u8: np.ndarray  # [V, 4] JOINTS_0 of each GLB vertex
    weights_u8: np.ndarray  # [max bone vertex count, 4] WEIGHTS_0 (255, 0, 0, 0), shared by all bones


_TOPOLOGY_CACHE: weakref.WeakKeyDictionary[PianoModel, _Topology] = weakref.WeakKeyDictionary()


def _topology(model: PianoModel) -> _Topology:
    cached = _TOPOLOGY_CACHE.get(model)
    if cached is not None:
        return cached
    order = np.argsort(model.vertex_bone, kind="stable")
    counts = np.bincount(model.vertex_bone, minlength=N_BONES)
    vertex_start = np.concatenate([[0], np.cumsum(counts)])
    slot = np.empty_like(order)
    slot[order] = np.arange(order.size)
    bone_faces = [slot[model.bone_faces(b)] for b in range(N_BONES)]
    faces = np.concatenate(bone_faces)
    if len(faces) != len(model.faces):
        raise ModelFileError("some model faces span two bones; the per-bone meshes would lose them")
    face_start = np.concatenate([[0], np.cumsum([len(f) for f in bone_faces])])
    local = np.concatenate([f - vertex_start[b] for b, f in enumerate(bone_faces)])
    if counts.max() > np.iinfo(np.uint16).max:
        raise ModelFileError("a bone has more vertices than uint16 indices can address")
    n_faces = len(faces)
    incidence = scipy.sparse.csr_matrix(
        (np.ones(3 * n_faces), (faces.reshape(-1), np.repeat(np.arange(n_faces), 3))), shape=(order.size, n_faces)
    )
    joints_u8 = np.zeros((order.size, 4), dtype=np.uint8)
    joints_u8[:, 0] = model.bone_joint[model.vertex_bone[order]]
    weights_u8 = np.zeros((int(counts.max()), 4), dtype=np.uint8)
    weights_u8[:, 0] = 255
    topo = _Topology(
        order=order,
        vertex_start=vertex_start,
        faces=faces,
        local_faces=local.astype(np.uint16),
        face_start=face_start,
        incidence=incidence,
        joints_u8=joints_u8,
        weights_u8=weights_u8,
    )
    _TOPOLOGY_CACHE[model] = topo
    return topo


def _check_inputs(vertices: np.ndarray, joints: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
    vertices = np.asarray(vertices, dtype=np.float64)
    if vertices.shape != (N_VERTICES, 3):
        raise InvalidInputError(f"vertices must be [{N_VERTICES}, 3] mm, got {list(vertices.shape)}")
    if not np.all(np.isfinite(vertices)):
        raise InvalidInputError("vertices contain NaN or infinite values")
    if joints is not None:
        joints = np.asarray(joints, dtype=np.float64)
        if joints.shape != (N_JOINTS, 3):
            raise InvalidInputError(f"joints must be [{N_JOINTS}, 3] mm, got {list(joints.shape)}")
        if not np.all(np.isfinite(joints)):
            raise InvalidInputError("joints contain NaN or infinite values")
    return vertices, joints


def _oriented(positions: np.ndarray, topo: _Topology) -> _Topology:
    """``topo`` with its triangles wound outward for these positions.

    A mirrored hand (a left hand: the right-hand layer's output with x negated) turns every triangle inside
    out; such a hand has a negative signed volume, and reversing the winding makes its normals, culling and
    volumes right again.
    """
    tri = positions[topo.faces]
    signed_volume = np.einsum("fi,fi->", tri[:, 0], np.cross(tri[:, 1], tri[:, 2]))
    if signed_volume >= 0:
        return topo
    return replace(topo, faces=topo.faces[:, ::-1].copy(), local_faces=topo.local_faces[:, ::-1].copy())


def _vertex_normals(positions: np.ndarray, topo: _Topology) -> np.ndarray:
    """Area-weighted unit vertex normals of the GLB-ordered positions (every vertex lies on a face)."""
    tri = positions[topo.faces]
    face_normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # length = 2 * area
    normals = topo.incidence @ face_normals
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    # A vertex whose face normals cancel exactly has no defined normal; any unit vector keeps the file valid.
    return np.where(length > 0, normals / np.where(length > 0, length, 1.0), [0.0, 0.0, 1.0])


def bones_to_glb(model: PianoModel, vertices: np.ndarray, joints: np.ndarray, *, name: str = "piano_hand") -> bytes:
    """Posed bones as a skinned binary glTF 2.0 file (see the module docstring for frame and layout).

    Args:
        model: the PIANO model (names, faces, tree, colours).
        vertices: ``[3345, 3]`` posed vertices in mm (e.g. ``NumpyPiano(...).vertices[0]``).
        joints: ``[25, 3]`` posed joints in mm, in the same frame.
        name: scene and skin name.

    Returns:
        The GLB bytes; positions in metres.

    Raises:
        InvalidInputError: wrong shapes or non-finite values.
    """
    vertices, checked = _check_inputs(vertices, joints)
    if checked is None:
        raise InvalidInputError("the GLB's skin needs the posed joints [25, 3] mm")
    joints = checked
    topo = _topology(model)
    v_mm = vertices[topo.order]
    topo = _oriented(v_mm, topo)
    positions = (v_mm / MM_PER_METRE).astype(np.float32)
    normals = _vertex_normals(v_mm, topo).astype(np.float32)
    joints_m = joints / MM_PER_METRE
    # Inverse bind matrices: joint j's bind-pose world transform is the translation to joints[j] (identity
    # rotations), so its inverse is the translation back. glTF matrices are column-major.
    ibm = np.tile(np.eye(4, dtype=np.float32), (N_JOINTS, 1, 1))
    ibm[:, 3, :3] = -joints_m
    bone_min = np.minimum.reduceat(positions, topo.vertex_start[:-1], axis=0)
    bone_max = np.maximum.reduceat(positions, topo.vertex_start[:-1], axis=0)

    blob = _BinaryBuffer()
    views = {
        "position": blob.add(positions, target=_ARRAY_BUFFER, stride=12),
        "normal": blob.add(normals, target=_ARRAY_BUFFER, stride=12),
        "joints": blob.add(topo.joints_u8, target=_ARRAY_BUFFER, stride=4),
        "weights": blob.add(topo.weights_u8, target=_ARRAY_BUFFER, stride=4),
        "indices": blob.add(topo.local_faces, target=_ELEMENT_ARRAY_BUFFER),
        "ibm": blob.add(ibm),
    }
    accessors: list[dict] = []

    def accessor(view: str, offset: int, count: int, component: int, kind: str, **extra: object) -> int:
        accessors.append(
            {"bufferView": views[view], "byteOffset": offset, "count": count, "componentType": component, "type": kind}
            | extra
        )
        return len(accessors) - 1

    meshes, materials, bone_nodes = [], [], []
    for b in range(N_BONES):
        v0, v1 = int(topo.vertex_start[b]), int(topo.vertex_start[b + 1])
        f0, f1 = int(topo.face_start[b]), int(topo.face_start[b + 1])
        count = v1 - v0
        attributes = {
            "POSITION": accessor(
                "position", 12 * v0, count, _FLOAT, "VEC3", min=bone_min[b].tolist(), max=bone_max[b].tolist()
            ),
            "NORMAL": accessor("normal", 12 * v0, count, _FLOAT, "VEC3"),
            "JOINTS_0": accessor("joints", 4 * v0, count, _UNSIGNED_BYTE, "VEC4"),
            "WEIGHTS_0": accessor("weights", 0, count, _UNSIGNED_BYTE, "VEC4", normalized=True),
        }
        indices = accessor("indices", 6 * f0, 3 * (f1 - f0), _UNSIGNED_SHORT, "SCALAR")
        bone = model.bone_names[b]
        meshes.append(
            {
                "name": bone,
                "primitives": [{"attributes": attributes, "indices": indices, "material": b, "mode": _TRIANGLES}],
            }
        )
        colour = [float(c) for c in model.bone_colours[b]] + [1.0]
        materials.append(
            {
                "name": bone,
                "pbrMetallicRoughness": {
                    "baseColorFactor": colour,
                    "metallicFactor": 0.0,
                    "roughnessFactor": _ROUGHNESS,
                },
            }
        )
        bone_nodes.append({"name": bone, "mesh": b, "skin": 0})
    ibm_accessor = accessor("ibm", 0, N_JOINTS, _FLOAT, "MAT4")

    joint_nodes = []
    for j in range(N_JOINTS):
        parent = int(model.parents[j])
        local = joints_m[j] - (joints_m[parent] if parent >= 0 else 0.0)
        node: dict = {"name": JOINT_NODE_PREFIX + model.joint_names[j], "translation": local.tolist()}
        children = np.flatnonzero(model.parents == j).tolist()
        if children:
            node["children"] = children
        joint_nodes.append(node)

    document = {
        "asset": {"version": "2.0", "generator": f"piano-serve {_version()} (piano.io.mesh)"},
        "scene": 0,
        "scenes": [{"name": name, "nodes": [0, *range(N_JOINTS, N_JOINTS + N_BONES)]}],
        "nodes": joint_nodes + bone_nodes,
        "meshes": meshes,
        "materials": materials,
        "skins": [{"name": name, "inverseBindMatrices": ibm_accessor, "joints": list(range(N_JOINTS)), "skeleton": 0}],
        "accessors": accessors,
        "bufferViews": blob.views,
        "buffers": [{"byteLength": blob.length}],
    }
    return _pack_glb(document, blob.data())


class _BinaryBuffer:
    """The GLB binary chunk under construction: 4-byte aligned buffer views, one per array."""

    def __init__(self) -> None:
        self.parts: list[bytes] = []
        self.views: list[dict] = []
        self.length = 0

    def add(self, array: np.ndarray, *, target: int | None = None, stride: int | None = None) -> int:
        data = np.ascontiguousarray(array).tobytes()
        view: dict = {"buffer": 0, "byteOffset": self.length, "byteLength": len(data)}
        if stride is not None:  # several accessors (one per bone) share a vertex buffer view
            view["byteStride"] = stride
        if target is not None:
            view["target"] = target
        pad = -len(data) % 4
        self.parts.append(data + b"\0" * pad)
        self.views.append(view)
        self.length += len(data) + pad
        return len(self.views) - 1

    def data(self) -> bytes:
        return b"".join(self.parts)


def _pack_glb(document: dict, binary: bytes) -> bytes:
    """GLB container: 12-byte header, JSON chunk padded with spaces, BIN chunk padded with zeros."""
    text = json.dumps(document, separators=(",", ":")).encode("utf-8")
    text += b" " * (-len(text) % 4)
    binary += b"\0" * (-len(binary) % 4)
    total = 12 + 8 + len(text) + 8 + len(binary)
    return b"".join(
        [
            struct.pack("<III", _GLB_MAGIC, _GLB_VERSION, total),
            struct.pack("<II", len(text), _CHUNK_JSON),
            text,
            struct.pack("<II", len(binary), _CHUNK_BIN),
            binary,
        ]
    )


def _version() -> str:
    from piano import __version__

    return __version__


def bones_to_scene(model: PianoModel, vertices: np.ndarray, joints: np.ndarray | None = None) -> trimesh.Scene:
    """Posed bones as a :class:`trimesh.Scene` in metres (same frame, names and colours as the GLB).

    One geometry and node per bone (``model.bone_names``), each a watertight :class:`trimesh.Trimesh` with
    a PBR material of the bone's colour. When ``joints`` are given the scene graph also holds the 25 joint
    nodes (``JOINT_NODE_PREFIX + joint name``) as a hierarchy following ``model.parents``, each placed by a
    translation relative to its parent, as in the GLB. trimesh cannot hold a skin; use :func:`bones_to_glb`
    for a re-posable file.
    """
    import trimesh

    vertices, joints = _check_inputs(vertices, joints)
    topo = _topology(model)
    v_mm = vertices[topo.order]
    topo = _oriented(v_mm, topo)
    normals = _vertex_normals(v_mm, topo)
    positions = v_mm / MM_PER_METRE
    scene = trimesh.Scene()
    for b, bone in enumerate(model.bone_names):
        v0, v1 = topo.vertex_start[b], topo.vertex_start[b + 1]
        f0, f1 = topo.face_start[b], topo.face_start[b + 1]
        material = trimesh.visual.material.PBRMaterial(
            name=bone,
            baseColorFactor=np.append(model.bone_colours[b], 1.0),
            metallicFactor=0.0,
            roughnessFactor=_ROUGHNESS,
        )
        mesh = trimesh.Trimesh(
            vertices=positions[v0:v1],
            faces=topo.local_faces[f0:f1].astype(np.int64),
            vertex_normals=normals[v0:v1],
            visual=trimesh.visual.TextureVisuals(material=material),
            process=False,
        )
        scene.add_geometry(mesh, geom_name=bone, node_name=bone)
    if joints is not None:
        joints_m = joints / MM_PER_METRE
        for j in range(N_JOINTS):
            parent = int(model.parents[j])
            transform = np.eye(4)
            transform[:3, 3] = joints_m[j] - (joints_m[parent] if parent >= 0 else 0.0)
            frame_from = JOINT_NODE_PREFIX + model.joint_names[parent] if parent >= 0 else scene.graph.base_frame
            scene.graph.update(
                frame_from=frame_from, frame_to=JOINT_NODE_PREFIX + model.joint_names[j], matrix=transform
            )
    return scene


def write_obj(
    model: PianoModel, vertices: np.ndarray, path_or_file: str | os.PathLike[str] | IO, *, space: str | None = None
) -> None:
    """Write posed bones as Wavefront OBJ in millimetres: one object and group per bone, with normals.

    Each bone's object lists its own vertices and normals followed by its faces (OBJ indices are global and
    1-based), so the file splits into the 20 closed bone surfaces in any OBJ reader.

    Args:
        vertices: ``[3345, 3]`` mm; with ``space``, in the patient's RAS frame (an MRI result's world).
        path_or_file: a path, or an open text or binary file.
        space: None (no anatomical frame stated: the layer's or a camera's frame), ``"RAS"`` (written as
            given, tagged ``# SPACE=RAS``) or ``"LPS"`` (x and y negated, tagged ``# SPACE=LPS``): the comment
            3D Slicer reads to place a mesh file (without one it assumes LPS).
    """
    vertices = _in_space(vertices, space)
    topo = _topology(model)
    v_mm = vertices[topo.order]
    topo = _oriented(v_mm, topo)
    normals = _vertex_normals(v_mm, topo)
    out = io.StringIO()
    out.write(f"# PIANO bones, {N_BONES} objects, millimetres (piano-serve {_version()})\n")
    if space is not None:
        out.write(f"# SPACE={space}\n")
    for b, bone in enumerate(model.bone_names):
        v0, v1 = topo.vertex_start[b], topo.vertex_start[b + 1]
        f0, f1 = topo.face_start[b], topo.face_start[b + 1]
        out.write(f"o {bone}\ng {bone}\n")
        np.savetxt(out, v_mm[v0:v1], fmt="v %.5f %.5f %.5f")
        np.savetxt(out, normals[v0:v1], fmt="vn %.6f %.6f %.6f")
        corners = np.repeat(topo.faces[f0:f1] + 1, 2, axis=1)  # v//vn with the same index
        np.savetxt(out, corners, fmt="f %d//%d %d//%d %d//%d")
    text = out.getvalue()
    if hasattr(path_or_file, "write"):
        if isinstance(path_or_file, io.TextIOBase):
            path_or_file.write(text)
        else:
            path_or_file.write(text.encode("utf-8"))
    else:
        with open(path_or_file, "w", encoding="utf-8") as f:
            f.write(text)


def _in_space(vertices: np.ndarray, space: str | None) -> np.ndarray:
    """Checked RAS (or frameless) vertices as a mesh file of ``space`` stores them: LPS negates x and y."""
    if space not in (None, "RAS", "LPS"):
        raise ValueError(f"space must be None, 'RAS' or 'LPS', got {space!r}")
    vertices, _ = _check_inputs(vertices, None)
    if space == "LPS":
        vertices = vertices * np.array([-1.0, -1.0, 1.0])  # a rotation: faces keep their outward winding
    return vertices


_STL_TRIANGLE = np.dtype([("normal", "<f4", 3), ("corners", "<f4", (3, 3)), ("attribute", "<u2")])


def bones_to_stl_zip(model: PianoModel, vertices: np.ndarray, *, space: str | None = None) -> bytes:
    """Posed bones as a zip of 20 binary STL files in millimetres, ``<bone>.stl`` (STL holds one surface per
    file, so one per bone). ``space`` as in :func:`write_obj`: each file's 80-byte header ends in ``SPACE=RAS``
    or ``SPACE=LPS``, as 3D Slicer writes and reads it."""
    vertices = _in_space(vertices, space)
    topo = _topology(model)
    v_mm = vertices[topo.order]
    topo = _oriented(v_mm, topo)
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for b, bone in enumerate(model.bone_names):
            tri = v_mm[topo.faces[topo.face_start[b] : topo.face_start[b + 1]]]
            normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
            normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
            records = np.zeros(len(tri), dtype=_STL_TRIANGLE)
            records["normal"], records["corners"] = normal, tri
            header = f"PIANO bone {bone}, mm, piano-serve {_version()}" + (f" SPACE={space}" if space else "")
            zf.writestr(f"{bone}.stl", header.encode("ascii")[:80].ljust(80, b" ")
                        + np.uint32(len(tri)).tobytes() + records.tobytes())  # fmt: skip
    return buffer.getvalue()
