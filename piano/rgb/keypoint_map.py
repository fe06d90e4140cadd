"""PIANO bone joints -> the detector's 21 skin keypoints: the "additional linear layer" of the PIANO paper.

PIANO's 25 joints are bone joints (carpal root, metacarpal bases, phalanx bases, distal bone ends); a hand
keypoint detector marks points on or in the skin (MediaPipe/OpenPose order: wrist, thumb CMC/MCP/IP/tip,
finger MCP/PIP/DIP/tip). Each keypoint is modelled as an affine combination of joints of its own ray
(weights summing to one, so the map commutes with rotation, translation and mirroring of the hand):

==================  ====================================================================================
keypoint            model (``J[name]`` a PIANO joint, ``s_*`` calibrated scalars)
==================  ====================================================================================
wrist               ``J[carpal] + s_wrist (J[carpal] - J[pro3]) + s_wrist_lateral (J[pro2] - J[pro5])``
thumb CMC           ``J[met1] + s_cmc1 (J[pro1] - J[met1])``
thumb MCP           ``J[pro1] + s_mcp1 (J[dis1] - J[pro1])``
thumb IP            ``J[dis1] + s_ip1 (J[dis1_end] - J[dis1])``
thumb tip           ``J[dis1_end] + s_tip1 (J[dis1_end] - J[dis1])``  (soft-tissue pad beyond the bone)
finger MCP          ``J[pro k] + s_mcp (J[int k] - J[pro k])``
finger PIP          ``J[int k] + s_pip (J[dis k] - J[int k])``
finger DIP          ``J[dis k] + s_dip (J[dis k_end] - J[dis k])``
finger tip          ``J[dis k_end] + s_tip (J[dis k_end] - J[dis k])``
==================  ====================================================================================

The scalars are fitted by ``model_export.rgb.calibrate_keypoints`` (alternating least squares: fit PIANO to
the detector's metric keypoints of real photos, then solve the scalars, with a ridge towards the anatomical
defaults) and stored with the fitted matrix in ``models/rgb/keypoint_map.json``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from piano.errors import ModelFileError
from piano.model import N_JOINTS

N_KEYPOINTS = 21

# Anatomical defaults: keypoints at the joint centres; fingertip keypoints ~1/3 of the distal bone beyond
# its end (the pulp); the detector's wrist a little proximal of the carpal joint.
DEFAULT_PARAMS = {
    "s_wrist": 0.1,
    "s_wrist_lateral": 0.0,
    "s_cmc1": 0.0,
    "s_mcp1": 0.0,
    "s_ip1": 0.0,
    "s_tip1": 0.35,
    "s_mcp": 0.0,
    "s_pip": 0.0,
    "s_dip": 0.0,
    "s_tip": 0.35,
}
PARAM_NAMES = tuple(DEFAULT_PARAMS)


def _joint_index() -> dict[str, int]:
    names = ["carpal", "met1", "pro1", "dis1", "dis1_end"]
    for k in range(2, 6):
        names += [f"met{k}", f"pro{k}", f"int{k}", f"dis{k}", f"dis{k}_end"]
    return {n: i for i, n in enumerate(names)}


_J = _joint_index()


def _identity_joints() -> tuple[int, ...]:
    out = [_J["carpal"], _J["met1"], _J["pro1"], _J["dis1"], _J["dis1_end"]]
    for k in range(2, 6):
        out += [_J[f"pro{k}"], _J[f"int{k}"], _J[f"dis{k}"], _J[f"dis{k}_end"]]
    return tuple(out)


# Identity correspondence (for reference and tests): keypoint -> the joint it sits at.
KEYPOINT_JOINT = _identity_joints()


def basis_terms() -> list[list[tuple[str | None, int, int, float]]]:
    """Per keypoint, the terms ``(param or None, joint a, joint b, sign)``: value = sum sign * p * (J[a] - J[b]).

    A ``None`` param marks the base joint (``J[a]``, weight one).
    """
    terms: list[list[tuple[str | None, int, int, float]]] = []
    j = _J
    terms.append([(None, j["carpal"], -1, 1.0), ("s_wrist", j["carpal"], j["pro3"], 1.0),
                  ("s_wrist_lateral", j["pro2"], j["pro5"], 1.0)])  # fmt: skip
    terms.append([(None, j["met1"], -1, 1.0), ("s_cmc1", j["pro1"], j["met1"], 1.0)])
    terms.append([(None, j["pro1"], -1, 1.0), ("s_mcp1", j["dis1"], j["pro1"], 1.0)])
    terms.append([(None, j["dis1"], -1, 1.0), ("s_ip1", j["dis1_end"], j["dis1"], 1.0)])
    terms.append([(None, j["dis1_end"], -1, 1.0), ("s_tip1", j["dis1_end"], j["dis1"], 1.0)])
    for k in range(2, 6):
        terms.append([(None, j[f"pro{k}"], -1, 1.0), ("s_mcp", j[f"int{k}"], j[f"pro{k}"], 1.0)])
        terms.append([(None, j[f"int{k}"], -1, 1.0), ("s_pip", j[f"dis{k}"], j[f"int{k}"], 1.0)])
        terms.append([(None, j[f"dis{k}"], -1, 1.0), ("s_dip", j[f"dis{k}_end"], j[f"dis{k}"], 1.0)])
        terms.append([(None, j[f"dis{k}_end"], -1, 1.0), ("s_tip", j[f"dis{k}_end"], j[f"dis{k}"], 1.0)])
    return terms


def matrix_from_params(params: dict[str, float]) -> np.ndarray:
    """``[21, 25]`` map matrix (rows sum to one) for the scalars ``params`` (missing ones: defaults)."""
    p = {**DEFAULT_PARAMS, **params}
    w = np.zeros((N_KEYPOINTS, N_JOINTS))
    for k, row in enumerate(basis_terms()):
        for name, a, b, sign in row:
            if name is None:
                w[k, a] += 1.0
            else:
                w[k, a] += sign * p[name]
                w[k, b] -= sign * p[name]
    return w


def param_design(joints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Keypoints as ``base + D @ params`` for joints ``[..., 25, 3]``.

    Returns (base ``[..., 21, 3]``, D ``[..., 21, 3, P]``), P = len(PARAM_NAMES).
    """
    joints = np.asarray(joints, dtype=np.float64)
    base = np.zeros((*joints.shape[:-2], N_KEYPOINTS, 3))
    design = np.zeros((*joints.shape[:-2], N_KEYPOINTS, 3, len(PARAM_NAMES)))
    for k, row in enumerate(basis_terms()):
        for name, a, b, sign in row:
            if name is None:
                base[..., k, :] += joints[..., a, :]
            else:
                design[..., k, :, PARAM_NAMES.index(name)] += sign * (joints[..., a, :] - joints[..., b, :])
    return base, design


@dataclass(frozen=True)
class KeypointMap:
    """The calibrated linear map; ``keypoints = map(joints)``."""

    matrix: np.ndarray  # [21, 25]
    params: dict[str, float] = field(default_factory=lambda: dict(DEFAULT_PARAMS))
    info: dict = field(default_factory=dict)

    def __call__(self, joints: np.ndarray) -> np.ndarray:
        """Joints ``[..., 25, 3]`` -> keypoints ``[..., 21, 3]``."""
        return np.einsum("kj,...jc->...kc", self.matrix, np.asarray(joints))

    @classmethod
    def default(cls) -> KeypointMap:
        """The uncalibrated anatomical defaults."""
        return cls(matrix=matrix_from_params(DEFAULT_PARAMS), params=dict(DEFAULT_PARAMS), info={"source": "defaults"})

    @classmethod
    def from_params(cls, params: dict[str, float], info: dict | None = None) -> KeypointMap:
        return cls(matrix=matrix_from_params(params), params={**DEFAULT_PARAMS, **params}, info=info or {})

    @classmethod
    def load(cls, path: str | Path) -> KeypointMap:
        """Read ``keypoint_map.json`` (the scalars are authoritative; the stored matrix is checked against them)."""
        path = Path(path)
        try:
            data = json.loads(path.read_text())
            params = {k: float(data["params"][k]) for k in PARAM_NAMES}
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise ModelFileError(f"cannot read keypoint map {path}: {exc}") from exc
        matrix = matrix_from_params(params)
        if "matrix" in data and not np.allclose(np.asarray(data["matrix"], dtype=np.float64), matrix, atol=1e-6):
            raise ModelFileError(f"keypoint map {path}: stored matrix does not match its parameters")
        return cls(matrix=matrix, params=params, info={k: v for k, v in data.items() if k not in ("params", "matrix")})

    def save(self, path: str | Path) -> None:
        data = {"params": self.params, "matrix": np.round(self.matrix, 8).tolist(), **self.info}
        Path(path).write_text(json.dumps(data, indent=2) + "\n")
