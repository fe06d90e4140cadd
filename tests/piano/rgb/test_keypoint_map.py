import json

import numpy as np
import pytest

from piano.errors import ModelFileError
from piano.rgb.keypoint_map import DEFAULT_PARAMS, KEYPOINT_JOINT, PARAM_NAMES, KeypointMap, param_design
from piano.rgb.pipeline import DEFAULT_MODELS_DIR


def test_rows_are_affine_combinations():
    m = KeypointMap.default()
    assert m.matrix.shape == (21, 25)
    assert np.allclose(m.matrix.sum(axis=1), 1.0)


def test_commutes_with_rigid_motion_and_mirroring():
    m = KeypointMap.default()
    rng = np.random.default_rng(0)
    joints = rng.normal(size=(25, 3)) * 50
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    t = rng.normal(size=3) * 100
    assert np.allclose(m(joints @ q.T + t), m(joints) @ q.T + t)
    flip = np.array([-1.0, 1.0, 1.0])
    assert np.allclose(m(joints * flip), m(joints) * flip)


def test_zero_params_is_the_identity_correspondence():
    m = KeypointMap.from_params({k: 0.0 for k in PARAM_NAMES})
    expected = np.zeros((21, 25))
    expected[np.arange(21), list(KEYPOINT_JOINT)] = 1.0
    assert np.allclose(m.matrix, expected)


def test_design_matches_matrix():
    joints = np.random.default_rng(1).normal(size=(3, 25, 3))
    base, design = param_design(joints)
    p = {k: v + 0.1 * i for i, (k, v) in enumerate(DEFAULT_PARAMS.items())}
    m = KeypointMap.from_params(p)
    assert np.allclose(base + design @ np.array([p[k] for k in PARAM_NAMES]), m(joints))


def test_committed_map_loads_and_is_sane():
    m = KeypointMap.load(DEFAULT_MODELS_DIR / "keypoint_map.json")
    assert np.allclose(m.matrix.sum(axis=1), 1.0)
    # fingertip keypoints lie beyond the distal bone ends, the other scalars are modest shifts
    assert 0.0 < m.params["s_tip"] < 1.0 and 0.0 < m.params["s_tip1"] < 1.0
    assert all(abs(v) < 0.5 for k, v in m.params.items() if not k.startswith("s_tip"))


def test_tampered_matrix_rejected(tmp_path):
    data = json.loads((DEFAULT_MODELS_DIR / "keypoint_map.json").read_text())
    data["matrix"][0][0] += 0.5
    path = tmp_path / "map.json"
    path.write_text(json.dumps(data))
    with pytest.raises(ModelFileError):
        KeypointMap.load(path)
