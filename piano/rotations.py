"""Rotation representations shared by the layer, fitting and training.

Functions take numpy arrays or torch tensors alike (through ``array_api_compat``) and keep torch's
autograd intact, so the torch layer, the numpy forward and the ONNX export run the same code.

* axis-angle: ``[..., 3]``, direction = axis, norm = angle in radians (the PIANO/MANO/SMPL convention).
* matrix: ``[..., 3, 3]`` rotation matrices acting on column vectors.
* 6D: ``[..., 6]``, the first two matrix columns (Zhou et al., CVPR 2019), continuous for learning.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from array_api_compat import array_namespace, device

Array = Any  # numpy.ndarray or torch.Tensor

# Added to the squared angle so the norm has a gradient at zero; below float32 resolution of any real angle.
_EPS2 = 1e-16
_MIN_ANGLE = 1e-12


def axis_angle_to_matrix(aa: Array, *, batch_last: bool = False) -> Array:
    """Axis-angle ``[..., 3]`` to rotation matrices ``[..., 3, 3]`` (through the unit quaternion, stable near 0).

    ``batch_last=True`` takes ``[..., 3, N]`` and returns ``[..., 3, 3, N]``: every operation then runs
    contiguously over the ``N`` hands (the layout of :mod:`piano.lbs`, fast in onnxruntime).
    """
    xp = array_namespace(aa)
    axis = -2 if batch_last else -1
    # The clip keeps exported graphs finite at zero even if an optimiser folds the tiny epsilon away.
    angle = xp.clip(xp.sqrt(xp.sum(aa * aa, axis=axis, keepdims=True) + _EPS2), min=_MIN_ANGLE)
    half = angle * 0.5
    xyz = aa * (xp.sin(half) / angle)
    return quaternion_to_matrix(xp.concat([xp.cos(half), xyz], axis=axis), batch_last=batch_last)


def _quaternion_product_table() -> np.ndarray:
    """``[16, 9]``: rotation matrix minus identity as a linear map of the 16 products ``q_a q_b`` of (w, x, y, z).

    ``R = I + 2 [[-(yy+zz), xy-wz, xz+wy], [xy+wz, -(xx+zz), yz-wx], [xz-wy, yz+wx, -(xx+yy)]]``.
    """
    w, x, y, z = range(4)
    terms = {
        (0, 0): [(-1, y, y), (-1, z, z)], (0, 1): [(1, x, y), (-1, w, z)], (0, 2): [(1, x, z), (1, w, y)],
        (1, 0): [(1, x, y), (1, w, z)], (1, 1): [(-1, x, x), (-1, z, z)], (1, 2): [(1, y, z), (-1, w, x)],
        (2, 0): [(1, x, z), (-1, w, y)], (2, 1): [(1, y, z), (1, w, x)], (2, 2): [(-1, x, x), (-1, y, y)],
    }  # fmt: skip
    table = np.zeros((4, 4, 3, 3))
    for (i, j), products in terms.items():
        for sign, a, b in products:
            table[a, b, i, j] = 2.0 * sign
    return table.reshape(16, 9)


_QUATERNION_PRODUCTS = _quaternion_product_table()
_EYE_FLAT = np.eye(3).reshape(9)


def quaternion_to_matrix(q: Array, *, batch_last: bool = False) -> Array:
    """Unit quaternions ``[..., 4]`` (w, x, y, z) to rotation matrices ``[..., 3, 3]``.

    One outer product and one product with a constant table (see :func:`_quaternion_product_table`) rather
    than nine separate expressions: the same arithmetic, and a handful of large operations in ONNX.
    ``batch_last=True``: ``[..., 4, N] -> [..., 3, 3, N]``.
    """
    xp = array_namespace(q)
    table = xp.asarray(_QUATERNION_PRODUCTS, dtype=q.dtype, device=device(q))
    eye = xp.asarray(_EYE_FLAT, dtype=q.dtype, device=device(q))
    if batch_last:
        lead, n = q.shape[:-2], q.shape[-1]
        products = xp.reshape(q[..., :, None, :] * q[..., None, :, :], (*lead, 16, n))
        return xp.reshape(xp.matrix_transpose(table) @ products + eye[:, None], (*lead, 3, 3, n))
    products = xp.reshape(q[..., :, None] * q[..., None, :], (*q.shape[:-1], 16))
    return xp.reshape(products @ table + eye, (*q.shape[:-1], 3, 3))


def rot6d_to_matrix(r6: Array) -> Array:
    """6D ``[..., 6]`` (two columns, any scale) to rotation matrices by Gram-Schmidt."""
    xp = array_namespace(r6)
    a, b = r6[..., 0:3], r6[..., 3:6]
    c0 = a / xp.sqrt(xp.sum(a * a, axis=-1, keepdims=True) + 1e-12)
    b = b - xp.sum(c0 * b, axis=-1, keepdims=True) * c0
    c1 = b / xp.sqrt(xp.sum(b * b, axis=-1, keepdims=True) + 1e-12)
    c2 = xp.stack(
        [
            c0[..., 1] * c1[..., 2] - c0[..., 2] * c1[..., 1],
            c0[..., 2] * c1[..., 0] - c0[..., 0] * c1[..., 2],
            c0[..., 0] * c1[..., 1] - c0[..., 1] * c1[..., 0],
        ],
        axis=-1,
    )
    return xp.stack([c0, c1, c2], axis=-1)


def matrix_to_rot6d(m: Array) -> Array:
    """Rotation matrices ``[..., 3, 3]`` to 6D ``[..., 6]`` (first column, then second)."""
    xp = array_namespace(m)
    return xp.concat([m[..., :, 0], m[..., :, 1]], axis=-1)


def matrix_to_axis_angle(m: np.ndarray) -> np.ndarray:
    """Rotation matrices ``[..., 3, 3]`` to axis-angle ``[..., 3]`` with angles in ``[0, pi]`` (numpy)."""
    from scipy.spatial.transform import Rotation

    m = np.asarray(m, dtype=np.float64)
    flat = Rotation.from_matrix(m.reshape(-1, 3, 3)).as_rotvec()
    return flat.reshape(*m.shape[:-2], 3)


def kabsch(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Proper rotation ``R`` and translation ``t`` minimising ``sum_i w_i |R src_i + t - dst_i|^2`` (numpy)."""
    src, dst = np.asarray(src, dtype=np.float64), np.asarray(dst, dtype=np.float64)
    w = np.ones(len(src)) if weights is None else np.asarray(weights, dtype=np.float64)
    w = w / w.sum()
    cs, cd = w @ src, w @ dst
    u, _, vt = np.linalg.svd(((dst - cd) * w[:, None]).T @ (src - cs))
    d = np.sign(np.linalg.det(u @ vt))
    r = u @ np.diag([1.0, 1.0, d]) @ vt
    return r, cd - r @ cs


def axis_angle_left_jacobian(aa: np.ndarray) -> np.ndarray:
    """The left Jacobian ``[..., 3, 3]`` of the exponential map at axis-angle ``aa [..., 3]`` (numpy).

    ``exp(aa + d) = exp(J d) exp(aa)`` to first order in ``d``: a small change ``d`` of an axis-angle turns
    the rotation by ``J d`` (axis-angle) in the frame the rotation maps into.
    ``J = I + (1 - cos t) / t^2 [aa]x + (t - sin t) / t^3 [aa]x^2`` with ``t = |aa|``.
    """
    aa = np.asarray(aa, dtype=np.float64)
    t2 = np.sum(aa * aa, axis=-1)[..., None, None]
    t = np.sqrt(t2)
    small = t2 < 1e-8  # the series' next terms are below 1e-9 there
    safe_t, safe_t2 = np.where(small, 1.0, t), np.where(small, 1.0, t2)
    a = np.where(small, 0.5 - t2 / 24.0, (1.0 - np.cos(safe_t)) / safe_t2)
    b = np.where(small, 1.0 / 6.0 - t2 / 120.0, (safe_t - np.sin(safe_t)) / (safe_t2 * safe_t))
    x, y, z = aa[..., 0], aa[..., 1], aa[..., 2]
    zero = np.zeros_like(x)
    k = np.stack([zero, -z, y, z, zero, -x, -y, x, zero], axis=-1).reshape(*aa.shape[:-1], 3, 3)
    return np.eye(3) + a * k + b * (k @ k)
