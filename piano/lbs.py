"""PIANO forward kinematics and skinning, written once for numpy and torch.

M(beta, theta) = LBS(T + S beta, J(beta), theta, W), with the official layer's conventions. The official
skinning weights are one-hot (every vertex follows one bone rigidly), which this implementation uses. It is
laid out as a graph of few, large operations, so that numpy, torch and the exported ONNX graph
(:mod:`piano.export`) are all fast:

* Everything that depends on beta alone is linear in ``beta1 = (1, beta)``: the bone vectors (joint minus
  parent joint) come from one product with a precomputed basis.
* Per-bone quantities are stored bone-major and batch-last (``[20, 3, 4, B]``), so every small operation
  runs contiguously over the batch. The kinematic tree is five levels deep: bones are kept in level order
  and each level is one product of homogeneous transforms with its parent level (a slice of it, not a
  gather, for the official tree).
* Every vertex is posed as ``R (v - j_rest) + j_posed`` for its bone, and ``v - j_rest`` is linear in
  ``beta1``; so each output coordinate ``c`` is ``sum_f feature_f * basis_f(v)`` with ``F = 3 (n+1) + 1``
  features per bone, hand and ``c`` (``R[c, d] * beta1[n]``, then ``j_posed[c]``) and a constant basis.
  Skinning is one dense ``[3B, F] x [F, K_bone]`` product per bone (rows: coordinate, then hand), each
  piece transposed to ``[B, K_bone, 3]``; the vertices of each bone are contiguous in the official file,
  so the pieces side by side are the output in the official order. (numpy and torch transpose each piece
  while it is in cache; onnxruntime moves the transposes behind the concatenation and does one 2D
  transpose. At large batches these two memory-bound passes and the products are most of the time.)

All functions take numpy arrays or torch tensors (through ``array_api_compat``); gradients flow.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
from array_api_compat import array_namespace, device

from piano.errors import InvalidInputError, ModelFileError
from piano.model import N_BONES, N_JOINTS, PianoModel
from piano.rotations import axis_angle_to_matrix

Array = Any
Index = slice | np.ndarray  # a slice where the indices are contiguous (a view, no gather in ONNX)


class PianoOutput(NamedTuple):
    """Posed hand: ``vertices [B, 3345, 3]`` and ``joints [B, 25, 3]`` in millimetres."""

    vertices: Array
    joints: Array


@dataclass(frozen=True)
class LbsArrays:
    """Precomputed constants of the forward pass for a given number of shape components (float64)."""

    n_shape: int
    level_order: np.ndarray  # [20] bone ids in tree-level order (root first)
    levels: tuple[tuple[int, int, Index], ...]  # per level below the root: bones [start, stop), parent rows
    end_parent: Index  # [E] level-order row of the bone each fingertip hangs from
    joint_slot: Index  # [25] row of each official joint in (bones in level order, fingertips)
    rel_basis: np.ndarray  # [25*4, n+1] homogeneous bone vectors, then fingertip offsets, per unit of beta1
    feature_skin: np.ndarray  # [4, F] 0/1: copies R[c, d] to features n*3+d (all n) and j_posed[c] to F-1
    feature_beta: np.ndarray  # [n+1, F] 0/1: the beta1 factor of each feature (1 for the last)
    vertex_basis: np.ndarray  # [F, V] vertex minus its joint per unit of beta1 (rows n*3+d), then a row of 1
    bone_row: tuple[int, ...]  # [20] level-order row of each bone
    bone_columns: tuple[tuple[int, int], ...]  # [20] column range [start, stop) of each bone in vertex_basis
    vertex_order: np.ndarray | None  # gather to the official vertex order; None when grouped by bone already


def build_lbs_arrays(model: PianoModel, n_shape: int = 10) -> LbsArrays:
    """Precompute the constants of :func:`piano_forward` from the model."""
    if not 1 <= n_shape <= model.n_shape_max:
        raise InvalidInputError(f"n_shape must be in 1..{model.n_shape_max}, got {n_shape}")
    jreg = model.joint_regressor
    shape1 = np.concatenate([model.template[None], model.shape_basis[:n_shape]])  # [n+1, V, 3] per unit of beta1
    rest1 = np.einsum("jv,nvc->njc", jreg, shape1)  # [n+1, 25, 3] rest joints per unit of beta1

    parents, joint_bone, bone_joint = model.parents, model.joint_bone, model.bone_joint
    ends = np.flatnonzero(joint_bone < 0)
    if np.isin(parents, ends).any():
        raise ModelFileError("fingertip joints (joints without a bone) must be leaves of the kinematic tree")
    depth = np.zeros(N_JOINTS, dtype=np.int64)
    for j in range(1, N_JOINTS):
        depth[j] = depth[parents[j]] + 1
    level_order = np.argsort(depth[bone_joint], kind="stable")
    row = np.argsort(level_order)  # level-order row of each bone
    bone_depth = depth[bone_joint[level_order]]
    levels = []
    for d in range(1, int(bone_depth.max()) + 1):
        members = np.flatnonzero(bone_depth == d)
        parent_rows = row[joint_bone[parents[bone_joint[level_order[members]]]]]
        previous_start = int(np.flatnonzero(bone_depth == d - 1)[0])
        levels.append((int(members[0]), int(members[-1]) + 1, _index(parent_rows - previous_start)))

    # Homogeneous bone vectors: joint minus parent joint (the root: its rest position), w = 1 from beta1[0].
    joint_rows = np.concatenate([bone_joint[level_order], ends])
    rel = np.zeros((n_shape + 1, N_JOINTS, 4))
    rel[:, :, :3] = rest1[:, joint_rows]
    has_parent = parents[joint_rows] >= 0
    rel[:, has_parent, :3] -= rest1[:, parents[joint_rows[has_parent]]]
    rel[0, :, 3] = 1.0

    n_feat = 3 * (n_shape + 1) + 1
    feature_skin = np.zeros((4, n_feat))
    feature_beta = np.zeros((n_shape + 1, n_feat))
    for n in range(n_shape + 1):
        for d in range(3):
            feature_skin[d, n * 3 + d] = 1.0
            feature_beta[n, n * 3 + d] = 1.0
    feature_skin[3, n_feat - 1] = 1.0
    feature_beta[0, n_feat - 1] = 1.0

    columns, order = [], []
    vertex_basis = np.zeros((n_feat, model.template.shape[0]))
    start = 0
    for bone in range(N_BONES):
        verts = np.flatnonzero(model.vertex_bone == bone)
        offsets = shape1[:, verts] - rest1[:, bone_joint[bone]][:, None, :]  # [n+1, K, 3]
        vertex_basis[: n_feat - 1, start : start + len(verts)] = offsets.transpose(0, 2, 1).reshape(-1, len(verts))
        columns.append((start, start + len(verts)))
        order.append(verts)
        start += len(verts)
    vertex_basis[n_feat - 1] = 1.0
    stacked = np.concatenate(order)
    vertex_order = None if np.array_equal(stacked, np.arange(len(stacked))) else np.argsort(stacked)

    return LbsArrays(
        n_shape=n_shape,
        level_order=level_order.astype(np.int64),
        levels=tuple(levels),
        end_parent=_index(row[joint_bone[parents[ends]]]),
        joint_slot=_index(np.argsort(joint_rows)),
        rel_basis=rel.reshape(n_shape + 1, -1).T.copy(),
        feature_skin=feature_skin,
        feature_beta=feature_beta,
        vertex_basis=vertex_basis,
        bone_row=tuple(int(r) for r in row),
        bone_columns=tuple(columns),
        vertex_order=vertex_order,
    )


def _index(indices: np.ndarray) -> Index:
    """A slice when ``indices`` are contiguous and increasing (a view in numpy/torch, a Slice in ONNX)."""
    indices = np.asarray(indices, dtype=np.int64)
    if len(indices) and np.array_equal(indices, np.arange(indices[0], indices[0] + len(indices))):
        return slice(int(indices[0]), int(indices[0]) + len(indices))
    return indices


def piano_forward(
    arrays: LbsArrays,
    consts: dict[str, Array],
    pose: Array,
    beta: Array,
    trans: Array | None = None,
    scale: Array | None = None,
    with_vertices: bool = True,
) -> PianoOutput:
    """Pose the hand.

    Args:
        arrays: index tables from :func:`build_lbs_arrays`.
        consts: the float tables of ``arrays`` as arrays of the caller's library and dtype
            (see :func:`float_tables`).
        pose: ``[B, 20, 3]`` (or ``[B, 60]``) axis-angle; row 0 global rotation, row b rotates bone b.
        beta: ``[B, n_shape]``.
        trans: optional ``[B, 3]`` position of the root (carpal) joint, as in the official layer.
        scale: optional ``[B]`` or ``[B, 1]`` global scale about the root joint, applied before ``trans``.
        with_vertices: ``False`` skips skinning (``vertices`` is ``None``): joints alone, for fitting.
    """
    xp = array_namespace(pose, beta)
    batch = pose.shape[0]
    pose = _rows(xp.permute_dims(xp.reshape(pose, (batch, N_BONES, 3)), (1, 2, 0)), arrays.level_order)
    rot = axis_angle_to_matrix(pose, batch_last=True)  # [20, 3, 3, B]
    return _pose(arrays, consts, rot, beta, trans, scale, with_vertices)


def forward_from_rotations(
    arrays: LbsArrays,
    consts: dict[str, Array],
    rot: Array,
    beta: Array,
    trans: Array | None = None,
    scale: Array | None = None,
    with_vertices: bool = True,
) -> PianoOutput:
    """:func:`piano_forward` with the bone rotations given as matrices ``rot [B, 20, 3, 3]`` (rows as in pose)."""
    xp = array_namespace(rot, beta)
    rot = _rows(xp.permute_dims(rot, (1, 2, 3, 0)), arrays.level_order)
    return _pose(arrays, consts, rot, beta, trans, scale, with_vertices)


def _pose(
    arrays: LbsArrays,
    consts: dict[str, Array],
    rot: Array,
    beta: Array,
    trans: Array | None,
    scale: Array | None,
    with_vertices: bool,
) -> PianoOutput:
    """The forward pass from local bone rotations ``rot [20, 3, 3, B]`` in level order."""
    xp = array_namespace(rot, beta)
    batch = beta.shape[0]
    beta1 = xp.concat([xp.ones_like(beta[:, :1]), beta], axis=1)  # [B, n+1]
    rel = xp.reshape(consts["rel_basis"] @ xp.matrix_transpose(beta1), (N_JOINTS, 4, 1, batch))  # columns (t, 1)

    # Local transforms [[R, t], [0, 1]] ([20, 4, 4, B]), then the tree level by level.
    local = xp.concat([xp.concat([rot, xp.zeros_like(rot[:, :1])], axis=1), rel[:N_BONES]], axis=2)
    world = [local[:1, :3]]  # [1, 3, 4, B]: the root
    for start, stop, parent in arrays.levels:
        world.append(_compose(_rows(world[-1], parent), local[start:stop]))
    world = xp.concat(world, axis=0)  # [20, 3, 4, B] world transform of each bone, level order
    tips = _compose(_rows(world, arrays.end_parent), rel[N_BONES:])[:, :, 0]  # fingertips follow their bone
    joints = xp.concat([world[:, :, 3], tips], axis=0)  # [25, 3, B]
    rot_world = world[:, :, :3]

    root = joints[:1]
    if scale is not None:
        s = xp.reshape(scale, (1, 1, batch))
        joints = (joints - root) * s + root
        rot_world = rot_world * s[:, :, None]
    if trans is not None:
        joints = joints + (xp.reshape(xp.matrix_transpose(trans), (1, 3, batch)) - root)
    joints_out = xp.permute_dims(_rows(joints, arrays.joint_slot), (2, 0, 1))
    if not with_vertices:
        return PianoOutput(vertices=None, joints=joints_out)

    # Skinning: features [20, 3, B, F] (coordinate c, hand, feature), one product per bone:
    # features[bone] [3, B, F] @ vertex_basis[:, bone] [F, K] -> [3, B, K], transposed to [B, K, 3]; the pieces
    # side by side are the vertices in the official order.
    skin = xp.matrix_transpose(xp.concat([rot_world, joints[:N_BONES, :, None]], axis=2))  # [20, 3, B, 4]
    features = (skin @ consts["feature_skin"]) * (beta1 @ consts["feature_beta"])  # [20, 3, B, F]
    basis = consts["vertex_basis"]
    pieces = [
        xp.permute_dims(features[r] @ basis[:, a:b], (1, 2, 0))
        for r, (a, b) in zip(arrays.bone_row, arrays.bone_columns, strict=True)
    ]
    vertices = xp.concat(pieces, axis=1)  # [B, V, 3]
    if arrays.vertex_order is not None:
        vertices = xp.take(vertices, xp.asarray(arrays.vertex_order, device=device(vertices)), axis=1)
    return PianoOutput(vertices=vertices, joints=joints_out)


def _compose(a: Array, b: Array) -> Array:
    """Batch-last matrix product: ``a [..., I, J, B] x b [..., J, K, B] -> [..., I, K, B]``.

    A broadcast product and a sum over ``J``: contiguous over the batch, unlike a batched ``matmul`` of
    ``B`` tiny matrices.
    """
    xp = array_namespace(a, b)
    return xp.sum(a[..., :, :, None, :] * b[..., None, :, :, :], axis=-3)


def _rows(x: Array, index: Index) -> Array:
    """``x[index]`` along axis 0: a slice (view) or one gather (``take``, a single ONNX Gather)."""
    if isinstance(index, slice):
        return x[index]
    xp = array_namespace(x)
    return xp.take(x, xp.asarray(index, device=device(x)), axis=0)


FLOAT_TABLES = ("rel_basis", "feature_skin", "feature_beta", "vertex_basis")


def float_tables(arrays: LbsArrays, dtype: type = np.float64) -> dict[str, np.ndarray]:
    """The float constants of :func:`piano_forward` as numpy arrays of ``dtype``."""
    return {name: getattr(arrays, name).astype(dtype) for name in FLOAT_TABLES}


class NumpyPiano:
    """Torch-free PIANO layer: ``NumpyPiano(model, n_shape)(pose, beta, trans, scale) -> PianoOutput``."""

    def __init__(self, model: PianoModel, n_shape: int = 10, dtype: type = np.float64) -> None:
        self.model = model
        self.n_shape = n_shape
        self.arrays = build_lbs_arrays(model, n_shape)
        self.dtype = dtype
        self._consts = float_tables(self.arrays, dtype)

    def __call__(
        self,
        pose: np.ndarray,
        beta: np.ndarray | None = None,
        trans: np.ndarray | None = None,
        scale: np.ndarray | None = None,
        *,
        with_vertices: bool = True,
    ) -> PianoOutput:
        pose = np.asarray(pose, dtype=self.dtype)
        if pose.ndim == 2 and pose.shape == (N_BONES, 3):
            pose = pose[None]
        batch = pose.shape[0] if pose.ndim else 0
        beta = np.zeros((batch, self.n_shape), self.dtype) if beta is None else np.asarray(beta, dtype=self.dtype)
        if beta.ndim == 1 and pose.ndim == 3:
            beta = beta[None]
        check_inputs(pose, beta, self.n_shape)
        trans = None if trans is None else np.asarray(trans, dtype=self.dtype).reshape(batch, 3)
        scale = None if scale is None else np.asarray(scale, dtype=self.dtype).reshape(batch)
        out = piano_forward(self.arrays, self._consts, pose, beta, trans, scale, with_vertices)
        # The forward ends in transposed views; hand out C-contiguous arrays.
        return PianoOutput(
            vertices=None if out.vertices is None else np.ascontiguousarray(out.vertices),
            joints=np.ascontiguousarray(out.joints),
        )


def check_inputs(pose: Array, beta: Array, n_shape: int) -> None:
    """Raise :class:`InvalidInputError` unless ``pose`` is ``[B, 20, 3]``/``[B, 60]`` and ``beta`` ``[B, n_shape]``."""
    shape = tuple(pose.shape)
    if not (len(shape) == 3 and shape[1:] == (N_BONES, 3)) and not (len(shape) == 2 and shape[1] == N_BONES * 3):
        raise InvalidInputError(f"pose must be [B, {N_BONES}, 3] axis-angle, got {list(shape)}")
    if tuple(beta.shape) != (shape[0], n_shape):
        raise InvalidInputError(f"beta must be [B, {n_shape}] for B={shape[0]}, got {list(beta.shape)}")
