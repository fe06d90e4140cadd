import hashlib
import pickle

import numpy as np
import pytest

from piano.errors import ModelFileError, ModelNotFoundError
from piano.model import MODEL_REPOSITORY, MODEL_SHA256, PianoModel, find_model_file, safe_load_pickle


def test_loads_official_file(model, model_path):
    assert model.template.shape == (3345, 3)
    assert model.shape_basis.shape == (33, 3345, 3)
    assert model.faces.shape == (6610, 3) and model.faces.dtype == np.int64
    assert model.sha256 == MODEL_SHA256 == hashlib.sha256(model_path.read_bytes()).hexdigest()
    assert model.joint_names[:6] == ("carpal", "met1", "pro1", "dis1", "dis1_end", "met2")
    assert len(model.joint_names) == 25 and len(model.bone_names) == 20
    assert model.bone_names[:5] == ("carpal", "met1", "pro1", "dis1", "met2")
    assert model.bone_names[-1] == "dis5"
    assert model.parents[0] == -1 and all(model.parents[i] < i for i in range(1, 25))
    assert model.bone_colours.shape == (20, 3)
    assert len({tuple(c) for c in model.bone_colours.round(3)}) == 20


def test_vertex_bones_follow_skinning(model):
    assert np.array_equal(model.vertex_joint, model.skinning_weights.argmax(1))
    assert set(np.unique(model.vertex_bone)) == set(range(20))
    # fingertip joints drive no bone and no vertex
    tips = [i for i, n in enumerate(model.joint_names) if n.endswith("_end")]
    assert all(model.joint_bone[t] == -1 for t in tips)
    assert not np.isin(model.vertex_joint, tips).any()


def test_faces_of_each_bone_stay_inside_it(model):
    total = sum(len(model.bone_faces(b)) for b in range(20))
    assert total == len(model.faces)  # no triangle spans two bones


def test_does_not_import_trimesh_or_run_code(model_path, tmp_path, monkeypatch):
    class Evil:
        def __reduce__(self):
            return (exec, ("open('/tmp/pwned_by_pickle', 'w').write('x')",))

    bad = tmp_path / "evil.pkl"
    bad.write_bytes(pickle.dumps({"shape_mean": Evil()}))
    with pytest.raises(ModelFileError, match=r"builtins\.exec"):
        PianoModel.load(bad)


def test_missing_file_names_download_location(tmp_path, monkeypatch):
    monkeypatch.delenv("PIANO_MODEL", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    with pytest.raises(ModelNotFoundError) as err:
        find_model_file()
    assert MODEL_REPOSITORY in str(err.value) and "PIANO_MODEL" in str(err.value)


def test_search_order(model_path, tmp_path, monkeypatch):
    monkeypatch.setenv("PIANO_MODEL", str(model_path))
    assert find_model_file() == model_path
    monkeypatch.delenv("PIANO_MODEL")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    (tmp_path / "piano").mkdir()
    cached = tmp_path / "piano" / "PIANO_RIGHT_dict.pkl"
    cached.write_bytes(model_path.read_bytes())
    assert find_model_file() == cached
    assert find_model_file(model_path) == model_path


def _official_dict(model_path):
    return safe_load_pickle(model_path.read_bytes())


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda d: d.pop("jreg"), "lacks the entries"),
        (lambda d: d.__setitem__("shape_mean", d["shape_mean"][:100]), "shape_mean has shape"),
        (lambda d: d.__setitem__("faces", d["faces"] + 5000), "face indices"),
        (lambda d: d.__setitem__("sw", d["sw"] * 2), "sum to 1"),
        (lambda d: d["JOINT_PARENT_ID_DICT"].__setitem__(3, 7), "tree"),
        (lambda d: d["JOINT_PARENT_ID_DICT"].__setitem__(0, 2), "root"),
        (lambda d: d.__setitem__("jreg", np.full((25, 3345), np.nan, np.float32)), "NaN"),
        (lambda d: d.__setitem__("shape_basis", "not an array"), "must be an array"),
    ],
)
def test_invalid_model_contents_are_explained(model_path, mutate, message):
    d = _official_dict(model_path)
    mutate(d)
    with pytest.raises(ModelFileError, match=message):
        PianoModel.from_dict(d)


def test_truncated_and_garbage_files(model_path, tmp_path):
    truncated = tmp_path / "truncated.pkl"
    truncated.write_bytes(model_path.read_bytes()[:50_000])
    with pytest.raises(ModelFileError, match="not a readable pickle"):
        PianoModel.load(truncated)
    garbage = tmp_path / "garbage.pkl"
    garbage.write_bytes(b"\x89PNG\r\n\x1a\n not a pickle")
    with pytest.raises(ModelFileError):
        PianoModel.load(garbage)
    wrong = tmp_path / "list.pkl"
    wrong.write_bytes(pickle.dumps([1, 2, 3]))
    with pytest.raises(ModelFileError, match="expected the PIANO dictionary"):
        PianoModel.load(wrong)


def test_demo_poses(demo_poses):
    assert demo_poses.shape == (10, 20, 3)


def test_one_unit_of_beta_moves_a_vertex_by_hundredths_of_a_mm(model):
    """The scale the README and the fitter's beta prior rely on (the file has no shape variances)."""
    per_unit = np.linalg.norm(np.asarray(model.shape_basis[:10]), axis=2).max(axis=1)  # [10] mm per unit
    assert per_unit[0] <= 0.02 and 0.01 < per_unit.max() <= 0.03
