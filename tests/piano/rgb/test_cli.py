"""``piano rgb`` on a folder of real photos (needs the converted detector models from set-up)."""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image, ImageOps

from piano import cli
from piano.result import joints_by_name
from piano.rgb import cli as rgb_cli
from piano.rgb import pipeline as rgb

ROOT = Path(__file__).resolve().parents[3]
ARTIFACTS = ROOT / "artifacts" / "rgb"
PHOTOS = ROOT.parent / "shared" / "hand_photos"

pytestmark = pytest.mark.skipif(
    not (ARTIFACTS / rgb.PALM_FILE).is_file() or not (ARTIFACTS / rgb.LANDMARK_FILE).is_file(),
    reason="detector ONNX models not built: run `python -m model_export.rgb.convert --out artifacts/rgb/` (set-up)",
)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="piano")
    rgb_cli.add_parser(parser.add_subparsers(dest="command", required=True))
    return parser


def test_arguments() -> None:
    args = _parser().parse_args(["rgb", "a.jpg", "dir", "--out", "o", "--side", "left", "--focal-px", "900"])
    assert args.inputs == [Path("a.jpg"), Path("dir")] and args.side == "left" and args.focal_px == 900.0
    assert args.func is rgb_cli.run
    with pytest.raises(SystemExit):
        _parser().parse_args(["rgb", "a.jpg", "--out", "o", "--side", "both"])


@pytest.fixture(scope="module")
def results(tmp_path_factory) -> tuple[Path, int]:
    folder = tmp_path_factory.mktemp("photos")
    for name in ("photo1.jpg", "photo2.jpg"):
        if not (PHOTOS / name).is_file():
            pytest.fail(f"sample photo {PHOTOS / name} missing (../shared/hand_photos)")
        shutil.copy(PHOTOS / name, folder / name)
    # photo3's right hand seen in a mirror is a left hand; saved as PNG
    ImageOps.mirror(ImageOps.exif_transpose(Image.open(PHOTOS / "photo3.jpg")).convert("RGB")).save(folder / "left.png")
    (folder / "broken.jpg").write_bytes(b"\xff\xd8\xff\xe0 not really a jpeg")
    (folder / "notes.txt").write_text("not a photo: ignored in a folder")
    out = tmp_path_factory.mktemp("out")
    status = cli.main(["rgb", str(folder), "--out", str(out), "--detector", str(ARTIFACTS)])
    return out, status


def test_every_photo_accounted_for(results) -> None:
    out, status = results
    assert status == 1  # photo2 has no hand the detector finds, broken.jpg does not decode
    summary = {Path(r["input"]).name: r for r in json.loads((out / "summary.json").read_text())}
    assert set(summary) == {"broken.jpg", "left.png", "photo1.jpg", "photo2.jpg"}
    assert summary["broken.jpg"]["error"] == "unreadable_image"
    assert summary["photo2.jpg"]["error"] == "no_hand_detected"
    assert json.loads((out / "photo2.json").read_text())["error"] == "no_hand_detected"
    assert not list(out.glob("photo2_*")) and not list(out.glob("broken*"))
    # photo3's second, crossed hand is found through the body when set-up built the body models
    assert summary["photo1.jpg"]["hands"] == 2 and summary["left.png"]["hands"] in (1, 2)


def test_hand_files(results, model) -> None:
    out, _ = results
    width, height = Image.open(PHOTOS / "photo1.jpg").size
    record = json.loads((out / "photo1.json").read_text())
    assert record["image_size"] == [width, height] and len(record["hands"]) == 2
    labels = np.asarray(Image.open(out / "photo1_labels.png"))
    assert labels.shape == (height, width) and labels.dtype == np.uint8 and labels.max() <= 20
    assert Image.open(out / "photo1_overlay.png").size == (width, height)
    for k, hand in enumerate(record["hands"]):
        assert hand["side"] == "right" and hand["frame"] == "camera_mm"
        assert list(joints_by_name(hand)) == list(model.joint_names)
        kp = np.array(hand["extras"]["keypoints_2d_px"])
        assert kp.shape == (21, 2) and np.array(hand["extras"]["joints_2d_px"]).shape == (25, 2)
        assert hand["extras"]["reprojection_error_px_at_256"] < 6.0
        # the hand's bones are drawn where its keypoints are
        (x0, y0), (x1, y1) = kp.min(0).astype(int), kp.max(0).astype(int)
        assert (labels[y0 : y1 + 1, x0 : x1 + 1] > 0).mean() > 0.05
        # its GLB holds the bones in camera space, in metres
        scene = trimesh.load(out / f"photo1_hand{k}.glb", force="scene", process=False)
        joints_m = np.array(list(joints_by_name(hand).values())) / 1000.0
        assert np.allclose(scene.bounds.mean(axis=0), joints_m.mean(axis=0), atol=0.03)


def test_left_hand(results) -> None:
    out, _ = results
    hand = json.loads((out / "left.json").read_text())["hands"][0]  # the palm detector's (best palm first)
    assert hand["side"] == "left" and np.allclose(np.array(hand["mirror"]), np.diag([-1.0, 1.0, 1.0, 1.0]))
    assert (out / "left_hand0.glb").is_file() and (out / "left_labels.png").is_file()
