"""``piano mri`` on files: a folder with a scan without a hand gives a no-hand JSON and exit status 1."""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import pytest
from nibabel.testing import data_path

from piano.mri import cli as mri_cli
from piano.mri import pipeline as mri
from piano.result import joints_by_name


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="piano")
    mri_cli.add_parser(parser.add_subparsers(dest="command", required=True))
    return parser


def test_arguments() -> None:
    args = _parser().parse_args(["mri", "a.nii.gz", "b.nii", "--out", "o", "--side", "left"])
    assert args.inputs == [Path("a.nii.gz"), Path("b.nii")] and args.side == "left" and args.func is mri_cli.run
    assert args.restart_fits is False  # restarts are asked for: they cost time
    assert _parser().parse_args(["mri", "a.nii", "--out", "o", "--restart-fits"]).restart_fits is True
    with pytest.raises(SystemExit):
        _parser().parse_args(["mri", "a.nii", "--out", "o", "--side", "both"])


def test_brain_image_gives_no_hand(tmp_path: Path) -> None:
    if not mri.default_encoder_path().is_file():
        pytest.skip("no committed encoder")
    folder = tmp_path / "in"
    folder.mkdir()
    shutil.copy(Path(data_path) / "anatomical.nii", folder / "anatomical.nii")
    args = _parser().parse_args(["mri", str(folder), "--out", str(tmp_path / "out")])
    assert args.func(args) == 1
    record = json.loads((tmp_path / "out" / "anatomical.json").read_text())
    assert record["error"] == "no_hand_found" and 0.0 <= record["confidence"] < 0.5
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary[0]["error"] == "no_hand_found"


def test_a_dicom_series_zip_gives_the_hand_its_nifti_gives(tmp_path: Path, model, demo_poses) -> None:
    """The same scan as a NIfTI file and as a zip of DICOM slices (LPS, shuffled): one hand, the same joints,
    and a label volume on the same world grid."""
    if not mri.default_encoder_path().is_file():
        pytest.skip("no committed encoder")
    import nibabel as nib
    import numpy as np

    from tests.piano.mri.test_pipeline import _phantom
    from tests.service.dicom_series import series_datasets, series_zip

    volume, *_ = _phantom(model, demo_poses[0], np.zeros(10), "right")
    folder = tmp_path / "in"
    folder.mkdir()
    volume.to_nifti(folder / "hand.nii.gz")
    series_zip(folder / "hand_dicom.zip", series_datasets(volume))
    args = _parser().parse_args(["mri", str(folder), "--out", str(tmp_path / "out"), "--no-bonenet"])
    assert args.func(args) == 0
    out = tmp_path / "out"
    nifti, dicom = (json.loads((out / f"{s}.json").read_text())["hands"][0] for s in ("hand", "hand_dicom"))
    assert dicom["side"] == nifti["side"]
    np.testing.assert_allclose(
        list(joints_by_name(dicom).values()), list(joints_by_name(nifti).values()), atol=0.05
    )  # mm
    a, b = nib.load(out / "hand_labels.nii.gz"), nib.load(out / "hand_dicom_labels.nii.gz")
    np.testing.assert_allclose(a.affine, b.affine, atol=1e-4)
    assert (np.asarray(a.dataobj) == np.asarray(b.dataobj)).mean() > 0.999
