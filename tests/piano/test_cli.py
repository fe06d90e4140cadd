"""The ``piano`` command, run in-process through :func:`piano.cli.main` (and once as ``python -m``)."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from piano import cli
from piano.io.label_table import label_table
from piano.io.volume import Volume
from piano.lbs import NumpyPiano
from piano.model import MODEL_SHA256, load_demo_poses
from piano.mri import cli as mri_cli

ROOT = Path(__file__).resolve().parents[2]


def _run(capsys, *argv: str) -> tuple[int, str, str]:
    status = cli.main(list(argv))
    out, err = capsys.readouterr()
    assert "Traceback" not in err
    return status, out, err


def _obj_vertices(path: Path) -> np.ndarray:
    return np.array(
        [[float(x) for x in line.split()[1:]] for line in path.read_text().splitlines() if line[:2] == "v "]
    )


# -- info, registration ----------------------------------------------------------------------------------


def test_info(capsys, model_path):
    status, out, _ = _run(capsys, "info", "--model", str(model_path))
    assert status == 0
    assert str(model_path) in out and MODEL_SHA256 in out and "the official file" in out
    assert "3345 vertices, 6610 faces, 25 joints, 20 bones, 33 shape components" in out
    assert "0 carpal" in out and "24 dis5_end" in out
    status, out, _ = _run(capsys, "info", "--model", str(model_path), "--json")
    info = json.loads(out)
    assert info["official"] and info["sha256"] == MODEL_SHA256 and info["joint_names"][4] == "dis1_end"
    assert len(info["bone_names"]) == 20 and info["parents"][0] == -1


def test_info_without_model_names_the_download(capsys, tmp_path, monkeypatch):
    monkeypatch.delenv("PIANO_MODEL", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    status, _, err = _run(capsys, "info")
    assert status == 1 and "github.com/reyuwei/PIANO_model" in err and "piano fetch-model" in err


def test_bad_model_file_is_a_clear_error(capsys, tmp_path):
    bad = tmp_path / "bad.pkl"
    bad.write_bytes(b"not a pickle at all")
    status, _, err = _run(capsys, "info", "--model", str(bad))
    assert status == 1 and err.startswith("piano: error: model file is not a readable pickle")


def test_every_command_is_registered():
    parser = cli.build_parser()
    args = parser.parse_args(["mri", "a.nii", "--out", "o"])
    assert args.func is mri_cli.run
    for argv in (
        ["info"],
        ["fetch-model"],
        ["export-layer", "--out", "x.onnx"],
        ["mesh", "--demo", "1", "--out", "a.glb"],
    ):
        assert callable(parser.parse_args(argv).func)
    args = parser.parse_args(
        ["labels", "p.json", "--out", "l.nii.gz", "--shape", "4", "5", "6", "--spacing", "1", "1", "2"]
    )
    assert args.shape == [4, 5, 6] and args.spacing == [1.0, 1.0, 2.0] and args.params == Path("p.json")


def test_console_script_entry_point():
    text = (ROOT / "pyproject.toml").read_text()
    assert re.search(r'^piano = "piano\.cli:main"$', text, re.MULTILINE)
    done = subprocess.run(
        [sys.executable, "-m", "piano.cli", "mesh", "--demo", "1", "--out", "hand.stl"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
    )
    assert done.returncode == 1 and "Traceback" not in done.stderr
    assert done.stderr.strip() == "piano: error: --out must end in .glb or .obj, got 'hand.stl'"
    done = subprocess.run([sys.executable, "-m", "piano.cli", "bogus"], capture_output=True, text=True, cwd=ROOT)
    assert done.returncode == 2 and "invalid choice" in done.stderr


# -- fetch-model -----------------------------------------------------------------------------------------


def test_fetch_model_from_file_url(capsys, model_path, tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    url = model_path.resolve().as_uri()
    status, out, _ = _run(capsys, "fetch-model", "--url", url)
    dest = tmp_path / "cache" / "piano" / "PIANO_RIGHT_dict.pkl"
    assert status == 0 and str(dest) in out
    assert dest.read_bytes() == model_path.read_bytes()
    status, out, _ = _run(capsys, "fetch-model", "--url", url)
    assert status == 0 and "already" in out
    # the fetched file is what `info` then finds in the cache
    monkeypatch.delenv("PIANO_MODEL", raising=False)
    status, out, _ = _run(capsys, "info")
    assert status == 0 and str(dest) in out


def test_fetch_model_refuses_a_corrupt_file(capsys, model_path, tmp_path):
    corrupt = tmp_path / "corrupt.pkl"
    data = bytearray(model_path.read_bytes())
    data[len(data) // 2] ^= 0xFF  # one flipped byte
    corrupt.write_bytes(bytes(data))
    dest = tmp_path / "out" / "model.pkl"
    status, _, err = _run(capsys, "fetch-model", "--url", corrupt.as_uri(), "--dest", str(dest))
    assert status == 1 and "sha256" in err and MODEL_SHA256 in err and "nothing was saved" in err
    assert not dest.exists() and list(dest.parent.iterdir()) == []  # no partial download left behind


def test_fetch_model_keeps_a_good_file_when_a_download_fails(capsys, model_path, tmp_path):
    dest = tmp_path / "model.pkl"
    dest.write_bytes(model_path.read_bytes())
    status, _, err = _run(
        capsys, "fetch-model", "--url", (tmp_path / "missing.pkl").as_uri(), "--dest", str(dest), "--force"
    )
    assert status == 1 and err.startswith("piano: error: cannot download")
    assert dest.read_bytes() == model_path.read_bytes()
    status, _, err = _run(capsys, "fetch-model", "--url", "nonsense", "--dest", str(dest), "--force")
    assert status == 1 and "cannot download nonsense" in err


# -- export-layer (the export itself: tests/piano/test_export.py) ----------------------------------------


def test_export_layer_argument_errors(capsys, model_path, tmp_path):
    status, _, err = _run(capsys, "export-layer", "--out", str(tmp_path / "x.onnx"), "--n-shape", "40")
    assert status == 1 and "--n-shape must be in 1..33" in err
    assert not (tmp_path / "x.onnx").exists()


# -- mesh ------------------------------------------------------------------------------------------------


def _params(tmp_path: Path, name: str, **fields) -> Path:
    path = tmp_path / name
    path.write_text(json.dumps(fields))
    return path


def test_mesh_demo_glb_and_obj(capsys, model, model_path, tmp_path):
    trimesh = pytest.importorskip("trimesh")
    glb, obj = tmp_path / "demo.glb", tmp_path / "demo.obj"
    assert _run(capsys, "mesh", "--demo", "3", "--out", str(glb))[0] == 0
    assert _run(capsys, "mesh", "--demo", "3", "--out", str(obj))[0] == 0
    scene = trimesh.load(glb, force="scene")
    assert len(scene.geometry) == 20
    poses = load_demo_poses(model_path.with_name("demo_pose.pkl"))
    want = NumpyPiano(model)(poses[3], np.zeros(10), np.zeros(3)).vertices[0]
    got = _obj_vertices(obj)
    assert got.shape == (3345, 3)
    # OBJ lists vertices bone by bone; as sets of points they are the posed demo hand (mm, root at the origin)
    assert np.abs(np.sort(got, axis=0) - np.sort(want, axis=0)).max() < 1e-4
    assert obj.read_text().count("\no ") == 20


def test_mesh_from_params_left_hand_is_mirrored(capsys, model_path, tmp_path):
    theta = (load_demo_poses(model_path.with_name("demo_pose.pkl"))[5]).tolist()
    beta = np.linspace(-200, 200, 10).tolist()
    common = {"beta": beta, "theta": theta, "translation_mm": [10.0, -20.0, 30.0]}
    right = _params(tmp_path, "right.json", **common)
    left = _params(tmp_path, "left.json", **common, side="left")
    for name in ("right", "left"):
        assert _run(capsys, "mesh", str(tmp_path / f"{name}.json"), "--out", str(tmp_path / f"{name}.obj"))[0] == 0
    v_right, v_left = _obj_vertices(tmp_path / "right.obj"), _obj_vertices(tmp_path / "left.obj")
    assert np.abs(v_left - v_right * [-1, 1, 1]).max() < 1e-4
    assert right.is_file() and left.is_file()


def test_mesh_picks_a_hand_of_a_results_file(capsys, model, tmp_path):
    hands = [
        {"beta": [0.0] * 10, "theta": [[0.0] * 3] * 20, "translation_mm": [0.0, 0.0, 0.0], "confidence": 0.9},
        {"beta": [0.0] * 10, "theta": [[0.0] * 3] * 20, "translation_mm": [100.0, 0.0, 0.0], "side": "right"},
    ]
    path = _params(tmp_path, "result.json", input="scan.nii.gz", hands=hands)
    assert _run(capsys, "mesh", str(path), "--hand", "1", "--out", str(tmp_path / "h1.obj"))[0] == 0
    rest = NumpyPiano(model)(np.zeros((20, 3)), np.zeros(10), np.array([100.0, 0.0, 0.0])).vertices[0]
    assert np.abs(np.sort(_obj_vertices(tmp_path / "h1.obj"), axis=0) - np.sort(rest, axis=0)).max() < 1e-4
    status, _, err = _run(capsys, "mesh", str(path), "--hand", "2", "--out", str(tmp_path / "h2.obj"))
    assert status == 1 and "has 2 hands" in err


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"beta": [0.0] * 10}, "lacks 'theta'"),
        ({"theta": [[0.0] * 3] * 19}, "'theta' must be [20x3]"),
        ({"theta": [[0.0] * 3] * 20, "beta": [0.0] * 40}, "beta must have 1..33 values"),
        ({"theta": [[0.0] * 3] * 20, "translation_mm": [0.0, "x", 1.0]}, "'translation_mm' must be numbers"),
        ({"theta": [[0.0] * 3] * 20, "side": "middle"}, "side must be 'right' or 'left'"),
    ],
)
def test_mesh_bad_params(capsys, tmp_path, fields, message):
    path = _params(tmp_path, "p.json", **fields)
    status, _, err = _run(capsys, "mesh", str(path), "--out", str(tmp_path / "x.glb"))
    assert status == 1 and message in err
    assert not (tmp_path / "x.glb").exists()


def test_mesh_unreadable_inputs(capsys, tmp_path):
    (tmp_path / "broken.json").write_text("{not json")
    status, _, err = _run(capsys, "mesh", str(tmp_path / "broken.json"), "--out", str(tmp_path / "x.glb"))
    assert status == 1 and "is not a readable JSON file" in err
    status, _, err = _run(capsys, "mesh", str(tmp_path / "nope.json"), "--out", str(tmp_path / "x.glb"))
    assert status == 1 and "parameter file not found" in err
    status, _, err = _run(capsys, "mesh", "--demo", "10", "--out", str(tmp_path / "x.glb"))
    assert status == 1 and "--demo must be in 0..9" in err
    with pytest.raises(SystemExit) as exc:
        cli.main(["mesh", "--out", str(tmp_path / "x.glb")])  # neither params nor --demo: argparse, status 2
    assert exc.value.code == 2


# -- labels ----------------------------------------------------------------------------------------------


def test_labels_on_a_grid_around_the_hand(capsys, model, model_path, tmp_path):
    out = tmp_path / "labels.nii.gz"
    status, printed, _ = _run(
        capsys, "labels", "--demo", "0", "--out", str(out), "--shape", "150", "120", "100", "--spacing", "1", "1", "1.5"
    )
    assert status == 0 and str(out) in printed
    volume = Volume.from_nifti(out)
    assert volume.shape == (150, 120, 100)
    assert np.allclose(np.diag(volume.affine)[:3], [1.0, 1.0, 1.5])
    assert set(np.unique(volume.data)) == set(range(21))  # background and all 20 bones
    # the grid is centred on the hand's bounding box
    pose = load_demo_poses(model_path.with_name("demo_pose.pkl"))[0]
    vertices = NumpyPiano(model)(pose, np.zeros(10), np.zeros(3)).vertices[0]
    centre = (vertices.min(axis=0) + vertices.max(axis=0)) / 2
    grid_centre = volume.affine[:3, :3] @ ((np.array(volume.shape) - 1) / 2) + volume.affine[:3, 3]
    assert np.abs(grid_centre - centre).max() < 1e-3  # NIfTI stores the affine in float32
    table = json.loads((tmp_path / "labels_labels.json").read_text())
    assert [e["name"] for e in table["labels"]] == [e.name for e in label_table(model)]
    assert [e["value"] for e in table["labels"]] == list(range(21))
    assert "carpal" in (tmp_path / "labels_itksnap.txt").read_text()
    assert "1 carpal " in (tmp_path / "labels_labels.ctbl").read_text()


def test_labels_on_a_reference_grid(capsys, tmp_path):
    affine = np.array([[0.8, 0.1, 0.0, -40.0], [0.0, 0.9, 0.2, -90.0], [0.1, 0.0, 1.2, -60.0], [0.0, 0.0, 0.0, 1.0]])
    reference = tmp_path / "scan.nii"
    Volume(np.zeros((110, 90, 80), np.int16), affine).to_nifti(reference)
    params = _params(tmp_path, "p.json", theta=[[0.0] * 3] * 20, translation_mm=[0.0, -50.0, -10.0])
    out = tmp_path / "seg.nii"
    status, _, _ = _run(capsys, "labels", str(params), "--reference", str(reference), "--out", str(out), "--no-table")
    assert status == 0
    volume = Volume.from_nifti(out)
    assert volume.shape == (110, 90, 80) and np.allclose(volume.affine, affine, atol=1e-5)
    assert volume.data.dtype == np.uint8 and volume.data.max() > 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.json", "scan.nii", "seg.nii"]


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--shape", "10", "10", "10"], "--shape needs --spacing"),
        (["--reference", "missing.nii"], "reference NIfTI not found"),
        (["--shape", "10", "10", "10", "--spacing", "1", "0", "1"], "--spacing must be positive"),
    ],
)
def test_labels_bad_grid(capsys, tmp_path, extra, message):
    status, _, err = _run(capsys, "labels", "--demo", "1", "--out", str(tmp_path / "l.nii.gz"), *extra)
    assert status == 1 and message in err


def test_labels_bad_output_name(capsys, tmp_path):
    status, _, err = _run(
        capsys,
        "labels",
        "--demo",
        "1",
        "--out",
        str(tmp_path / "l.png"),
        "--shape",
        "4",
        "4",
        "4",
        "--spacing",
        "1",
        "1",
        "1",
    )
    assert status == 1 and "must end in .nii or .nii.gz" in err
