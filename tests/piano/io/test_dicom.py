"""piano.io.dicom: DICOM MR series (zip) and Enhanced MR files to Volumes, with every refusal.

Real files: pydicom's bundled MR_small variants (uncompressed, RLE, JPEG 2000, JPEG-LS, big endian, implicit
VR) and the Enhanced MR emri_small variants from pydicom-data; synthetic series written by
tests/service/dicom_series.py as MR Image Storage objects with oblique geometry.
"""

from __future__ import annotations

import copy
import zipfile
from pathlib import Path

import highdicom as hd
import numpy as np
import pydicom
import pytest
from pydicom.data import get_testdata_file
from pydicom.dataset import Dataset
from pydicom.sequence import Sequence
from pydicom.uid import (
    JPEG2000Lossless,
    JPEGLSLossless,
    RLELossless,
    generate_uid,
)

from piano.errors import InvalidInputError
from piano.io.dicom import (
    GeometryTolerance,
    ZipLimits,
    read_dicom_file,
    read_dicom_zip,
    read_series_zip,
    volume_from_datasets,
)
from piano.io.volume import Volume
from piano.rotations import axis_angle_to_matrix
from tests.service.dicom_series import encode, series_datasets, series_zip, write_zip

MR_SMALL = [
    "MR_small.dcm",
    "MR_small_RLE.dcm",
    "MR_small_jp2klossless.dcm",
    "MR_small_jpeg_ls_lossless.dcm",
    "MR_small_bigendian.dcm",
    "MR_small_implicit.dcm",
]
EMRI = ["emri_small.dcm", "emri_small_RLE.dcm", "emri_small_jpeg_2k_lossless.dcm", "emri_small_jpeg_ls_lossless.dcm"]


def data_file(name: str) -> str:
    path = get_testdata_file(name, download=False)
    if path is None:
        pytest.skip(f"{name} is not installed (pip install pydicom-data)")
    return str(path)


def oblique_affine(right_handed: bool = True) -> np.ndarray:
    rotation = axis_angle_to_matrix(np.array([0.3, -0.2, 0.5]))
    affine = np.eye(4)
    affine[:3, :3] = rotation @ np.diag([0.7, 0.8, 1.5 if right_handed else -1.5])
    affine[:3, 3] = [10.0, -20.0, 30.0]
    return affine


@pytest.fixture
def volume() -> Volume:
    data = np.random.default_rng(0).integers(-100, 2000, size=(20, 24, 9)).astype(np.float32)
    return Volume(data, oblique_affine())


def refusal(excinfo: pytest.ExceptionInfo) -> str:
    return excinfo.value.code


# -- geometry and values ------------------------------------------------------------------------------------


def test_oblique_series_round_trip(tmp_path, volume):
    path = series_zip(tmp_path / "s.zip", series_datasets(volume))
    read, source = read_dicom_zip(path)
    assert read.shape == volume.shape
    np.testing.assert_allclose(read.affine, volume.affine, atol=1e-4)
    assert read.data.dtype == np.float32
    np.testing.assert_array_equal(read.data, volume.data)
    assert not source.is_multiframe and len(source.datasets) == volume.shape[2]
    assert all("PixelData" not in ds for ds in source.datasets)
    # Slices are kept in volume order: instance k sits at voxel (0, 0, k).
    for k, ds in enumerate(source.datasets):
        lps = np.diag([-1.0, -1.0, 1.0]) @ volume.voxel_to_world([0, 0, k])
        np.testing.assert_allclose(np.asarray(ds.ImagePositionPatient, dtype=float), lps, atol=1e-4)
    np.testing.assert_array_equal(read_series_zip(path).data, volume.data)


def test_left_handed_grid_is_sorted_along_the_normal(tmp_path, volume):
    flipped = Volume(volume.data, oblique_affine(right_handed=False))
    read, _ = read_dicom_zip(series_zip(tmp_path / "s.zip", series_datasets(flipped)))
    # Same voxels in space, slice axis reversed so that it runs along row x column.
    np.testing.assert_array_equal(read.data, flipped.data[:, :, ::-1])
    n = flipped.shape[2]
    for k in (0, 4, n - 1):
        np.testing.assert_allclose(read.voxel_to_world([3, 5, k]), flipped.voxel_to_world([3, 5, n - 1 - k]), atol=1e-4)
    assert np.linalg.det(read.affine[:3, :3]) > 0


def test_rescale_slope_intercept(tmp_path):
    data = np.linspace(-50.0, 450.0, 6 * 7 * 5).reshape(6, 7, 5).astype(np.float32)
    vol = Volume(data, oblique_affine())
    read, _ = read_dicom_zip(series_zip(tmp_path / "s.zip", series_datasets(vol, slope=0.25, intercept=-50.0)))
    np.testing.assert_allclose(read.data, np.round((data + 50.0) / 0.25) * 0.25 - 50.0, atol=1e-4)


def test_same_geometry_as_the_nifti_twin(tmp_path, volume):
    """A volume sent as NIfTI and as a DICOM zip decodes (through the service's decoder) to the same grid."""
    from service.config import Settings
    from service.decode import decode_volume

    nifti = tmp_path / "twin.nii.gz"
    nifti.write_bytes(volume.to_nifti_bytes(compress=True))
    dicom = series_zip(tmp_path / "twin.zip", series_datasets(volume))
    settings = Settings(store_dir=tmp_path / "store")
    from_nifti = decode_volume(nifti, settings).volume
    from_dicom = decode_volume(dicom, settings).volume
    assert from_nifti.shape == from_dicom.shape
    np.testing.assert_allclose(from_dicom.affine, from_nifti.affine, atol=1e-4)
    np.testing.assert_allclose(from_dicom.data, from_nifti.data, atol=1e-3)


@pytest.mark.parametrize("syntax", [RLELossless, JPEGLSLossless, JPEG2000Lossless], ids=["rle", "jpegls", "j2k"])
def test_compressed_synthetic_series(tmp_path, syntax):
    # 64 pixels or more per side: openjpeg's default 6 resolution levels need it.
    data = np.random.default_rng(1).integers(-300, 3000, size=(64, 72, 4)).astype(np.float32)
    volume = Volume(data, oblique_affine())
    datasets = series_datasets(volume)
    for ds in datasets:
        ds.compress(syntax)
    assert datasets[0].file_meta.TransferSyntaxUID == syntax
    read, _ = read_dicom_zip(series_zip(tmp_path / "s.zip", datasets))
    np.testing.assert_array_equal(read.data, volume.data)


@pytest.mark.parametrize("name", MR_SMALL)
def test_pydicom_mr_small_variants(tmp_path, name):
    """Real single-slice MR files in six encodings decode to the same pixels and header geometry."""
    reference = pydicom.dcmread(data_file("MR_small.dcm"))
    path = write_zip(tmp_path / "one.zip", [("a/" + name, Path(data_file(name)).read_bytes())])
    read, source = read_dicom_zip(path)
    assert read.shape == (64, 64, 1)
    np.testing.assert_array_equal(read.data[:, :, 0], reference.pixel_array.T.astype(np.float32))
    ipp = np.asarray(reference.ImagePositionPatient, dtype=float)
    np.testing.assert_allclose(read.affine[:3, 3], ipp * [-1, -1, 1], atol=1e-4)
    np.testing.assert_allclose(read.spacing[:2], [0.3125, 0.3125], atol=1e-6)
    assert read.spacing[2] == pytest.approx(float(reference.SliceThickness))  # one slice: thickness as its step
    assert source.series_instance_uid == reference.SeriesInstanceUID


def test_real_pixels_stacked_from_shuffled_slices(tmp_path):
    """Copies of a real JPEG 2000 slice placed along the normal come back in position order."""
    base = pydicom.dcmread(data_file("MR_small_jp2klossless.dcm"))
    reference = pydicom.dcmread(data_file("MR_small.dcm")).pixel_array
    iop = np.asarray(base.ImageOrientationPatient, float)
    normal = np.cross(iop[:3], iop[3:])
    files = []
    for k in (3, 0, 2, 1):
        ds = copy.deepcopy(base)
        ds.SOPInstanceUID = generate_uid()
        ds.file_meta.MediaStorageSOPInstanceUID = ds.SOPInstanceUID
        ds.InstanceNumber = 10 - k
        ds.ImagePositionPatient = [f"{v:.4f}" for v in np.asarray(base.ImagePositionPatient, float) + 1.25 * k * normal]
        files.append((f"x{k}.dcm", encode(ds)))
    read, _ = read_dicom_zip(write_zip(tmp_path / "s.zip", files))
    assert read.shape == (64, 64, 4)
    np.testing.assert_allclose(read.spacing, [0.3125, 0.3125, 1.25], atol=1e-4)
    for k in range(4):
        np.testing.assert_array_equal(read.data[:, :, k], reference.T)


def _with_geometry(ds: Dataset, spacing: float = 1.2) -> Dataset:
    """emri_small's geometry functional groups were removed when it was anonymised: add an oblique stack."""
    ds = copy.deepcopy(ds)
    row, col = np.array([0.8, 0.6, 0.0]), np.array([0.0, 0.0, -1.0])
    normal = np.cross(row, col)
    shared = Dataset()
    orientation = Dataset()
    orientation.ImageOrientationPatient = [*row, *col]
    measures = Dataset()
    measures.PixelSpacing = [0.9, 0.85]
    measures.SliceThickness = spacing
    shared.PlaneOrientationSequence = Sequence([orientation])
    shared.PixelMeasuresSequence = Sequence([measures])
    ds.SharedFunctionalGroupsSequence = Sequence([shared])
    frames = []
    n = int(ds.NumberOfFrames)
    for f in range(n):
        item = Dataset()
        position = Dataset()
        # Frames stored in reverse position order: the reader has to sort them.
        position.ImagePositionPatient = list(np.array([-40.0, 12.0, 80.0]) + spacing * (n - 1 - f) * normal)
        item.PlanePositionSequence = Sequence([position])
        frames.append(item)
    ds.PerFrameFunctionalGroupsSequence = Sequence(frames)
    ds.FrameOfReferenceUID = ds.get("FrameOfReferenceUID") or generate_uid()
    return ds


@pytest.mark.parametrize("name", EMRI)
def test_enhanced_mr_variants(tmp_path, name):
    reference = pydicom.dcmread(data_file("emri_small.dcm")).pixel_array  # [10, 64, 64]
    path = tmp_path / "e.dcm"
    path.write_bytes(encode(_with_geometry(pydicom.dcmread(data_file(name)))))
    read, source = read_dicom_file(path)
    assert read.shape == (64, 64, 10)
    assert source.is_multiframe and source.frame_numbers == tuple(range(10, 0, -1))
    np.testing.assert_allclose(read.spacing, [0.85, 0.9, 1.2], atol=1e-6)
    for k in range(10):
        np.testing.assert_array_equal(read.data[:, :, k], reference[9 - k].T)


def test_enhanced_mr_without_geometry_is_refused(tmp_path):
    with pytest.raises(InvalidInputError) as excinfo:
        read_dicom_file(data_file("emri_small.dcm"))
    assert refusal(excinfo) == "missing_geometry"


def test_legacy_converted_enhanced_mr(tmp_path, volume):
    datasets = series_datasets(volume)
    multi = hd.legacy.LegacyConvertedEnhancedMRImage(
        datasets[::-1], series_instance_uid=hd.UID(), series_number=3, sop_instance_uid=hd.UID(), instance_number=1
    )
    path = tmp_path / "legacy.dcm"
    path.write_bytes(encode(multi))
    read, source = read_dicom_file(path)
    np.testing.assert_allclose(read.affine, volume.affine, atol=1e-4)
    np.testing.assert_array_equal(read.data, volume.data)
    assert source.frame_numbers == tuple(range(9, 0, -1))
    # And inside a zip, with other files around it.
    zipped = write_zip(tmp_path / "l.zip", [("README.txt", b"not dicom"), ("e/1.dcm", path.read_bytes())])
    np.testing.assert_array_equal(read_dicom_zip(zipped)[0].data, volume.data)


# -- series selection ---------------------------------------------------------------------------------------


def test_several_series_refused_unless_one_is_chosen(tmp_path, volume):
    first = series_datasets(volume)
    second = series_datasets(Volume(volume.data[:, :, :5] * 2, volume.affine), study_uid=first[0].StudyInstanceUID)
    files = [(f"a/{i}", encode(ds)) for i, ds in enumerate(first)]
    files += [(f"b/{i}", encode(ds)) for i, ds in enumerate(second)]
    path = write_zip(tmp_path / "two.zip", files)
    with pytest.raises(InvalidInputError) as excinfo:
        read_dicom_zip(path)
    assert refusal(excinfo) == "multiple_series"
    assert first[0].SeriesInstanceUID in str(excinfo.value) and second[0].SeriesInstanceUID in str(excinfo.value)
    read, source = read_dicom_zip(path, series_uid=second[0].SeriesInstanceUID)
    np.testing.assert_array_equal(read.data, volume.data[:, :, :5] * 2)
    assert source.series_instance_uid == second[0].SeriesInstanceUID
    with pytest.raises(InvalidInputError) as excinfo:
        read_dicom_zip(path, series_uid="1.2.3.4")
    assert refusal(excinfo) == "series_not_found"


def test_non_image_objects_only(tmp_path):
    files = [(name, Path(data_file(name)).read_bytes()) for name in ("test-SR.dcm", "rtplan.dcm")]
    with pytest.raises(InvalidInputError) as excinfo:
        read_dicom_zip(write_zip(tmp_path / "sr.zip", files))
    assert refusal(excinfo) == "no_image_series"
    assert "RT Plan Storage" in str(excinfo.value)


def test_no_dicom_at_all(tmp_path):
    with pytest.raises(InvalidInputError) as excinfo:
        read_dicom_zip(write_zip(tmp_path / "t.zip", [("a.txt", b"hello" * 100)]))
    assert refusal(excinfo) == "no_dicom"


# -- broken series ------------------------------------------------------------------------------------------


def _refused(tmp_path, datasets, **kwargs) -> str:
    path = write_zip(tmp_path / "bad.zip", [(f"{i}.dcm", encode(ds)) for i, ds in enumerate(datasets)])
    with pytest.raises(InvalidInputError) as excinfo:
        read_dicom_zip(path, **kwargs)
    return refusal(excinfo)


def test_missing_slice(tmp_path, volume):
    datasets = series_datasets(volume)
    del datasets[4]
    assert _refused(tmp_path, datasets) == "missing_slices"


def test_duplicated_slice(tmp_path, volume):
    datasets = series_datasets(volume)
    again = copy.deepcopy(datasets[3])
    again.SOPInstanceUID = generate_uid()
    again.file_meta.MediaStorageSOPInstanceUID = again.SOPInstanceUID
    assert _refused(tmp_path, [*datasets, again]) == "duplicate_slices"


def test_non_uniform_spacing(tmp_path, volume):
    datasets = series_datasets(volume)
    normal = np.cross(
        np.asarray(datasets[0].ImageOrientationPatient[:3], float),
        np.asarray(datasets[0].ImageOrientationPatient[3:], float),
    )
    ds = datasets[5]
    ds.ImagePositionPatient = list(np.asarray(ds.ImagePositionPatient, float) + 0.3 * normal)
    assert _refused(tmp_path, datasets) == "nonuniform_spacing"
    # Within a looser tolerance the same series reads.
    path = write_zip(tmp_path / "ok.zip", [(f"{i}.dcm", encode(d)) for i, d in enumerate(datasets)])
    read_dicom_zip(path, tolerance=GeometryTolerance(absolute_mm=0.5, relative=0.0))


def test_mixed_orientations(tmp_path, volume):
    datasets = series_datasets(volume)
    rotation = axis_angle_to_matrix(np.array([0.0, 0.0, 0.1]))
    iop = np.asarray(datasets[2].ImageOrientationPatient, float).reshape(2, 3) @ rotation.T
    datasets[2].ImageOrientationPatient = list(iop.ravel())
    assert _refused(tmp_path, datasets) == "mixed_orientations"


def test_inconsistent_and_missing_headers(tmp_path, volume):
    datasets = series_datasets(volume)
    datasets[1].PixelSpacing = [0.5, 0.5]
    assert _refused(tmp_path, datasets) == "inconsistent_slices"
    datasets = series_datasets(volume)
    del datasets[1].ImagePositionPatient
    assert _refused(tmp_path, datasets) == "missing_geometry"


def test_voxel_limit(tmp_path, volume):
    path = series_zip(tmp_path / "s.zip", series_datasets(volume))
    with pytest.raises(InvalidInputError) as excinfo:
        read_dicom_zip(path, limits=ZipLimits(max_voxels=1000))
    assert refusal(excinfo) == "too_many_voxels"


# -- zip safety ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["../evil.dcm", "/abs.dcm", "C:/win.dcm", "a/../../b.dcm", "a\\..\\b.dcm"])
def test_zip_path_tricks(tmp_path, volume, name):
    data = encode(series_datasets(volume)[0])
    with pytest.raises(InvalidInputError) as excinfo:
        read_dicom_zip(write_zip(tmp_path / "p.zip", [("ok.dcm", data), (name, data)]))
    assert refusal(excinfo) == "unsafe_zip_entry"


def test_zip_symlink_and_encryption(tmp_path):
    link = zipfile.ZipInfo("link.dcm")
    link.external_attr = 0o120777 << 16
    path = tmp_path / "l.zip"
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr(link, "/etc/passwd")
    with pytest.raises(InvalidInputError) as excinfo:
        read_dicom_zip(path)
    assert refusal(excinfo) == "unsafe_zip_entry"
    # zipfile cannot write encrypted entries: set the "encrypted" flag bit in the local and central headers.
    path = write_zip(tmp_path / "e.zip", [("secret.dcm", b"x" * 10)])
    raw = bytearray(path.read_bytes())
    raw[6] |= 0x1
    central = raw.find(b"PK\x01\x02")
    raw[central + 8] |= 0x1
    path.write_bytes(bytes(raw))
    with pytest.raises(InvalidInputError) as excinfo:
        read_dicom_zip(path)
    assert refusal(excinfo) == "encrypted_zip"


def test_zip_bomb_and_entry_count(tmp_path):
    bomb = tmp_path / "bomb.zip"
    with zipfile.ZipFile(bomb, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("zeros.dcm", bytes(8 * 1024 * 1024))
    assert bomb.stat().st_size < 100_000
    with pytest.raises(InvalidInputError) as excinfo:
        read_dicom_zip(bomb, limits=ZipLimits(max_total_bytes=4 * 1024 * 1024))
    assert refusal(excinfo) == "decompressed_too_large"
    with pytest.raises(InvalidInputError) as excinfo:
        read_dicom_zip(bomb, limits=ZipLimits(max_entry_bytes=1024 * 1024))
    assert refusal(excinfo) == "decompressed_too_large"
    # A bomb whose headers claim 1000 bytes: refused while reading, whatever the headers say.
    raw = bytearray(bomb.read_bytes())
    raw[22:26] = (1000).to_bytes(4, "little")
    central = raw.find(b"PK\x01\x02")
    raw[central + 24 : central + 28] = (1000).to_bytes(4, "little")
    liar = tmp_path / "liar.zip"
    liar.write_bytes(bytes(raw))
    with zipfile.ZipFile(liar) as zf:
        assert zf.infolist()[0].file_size == 1000
    with pytest.raises(InvalidInputError) as excinfo:
        read_dicom_zip(liar, limits=ZipLimits(max_total_bytes=4 * 1024 * 1024))
    assert refusal(excinfo) in ("decompressed_too_large", "bad_zip")
    many = write_zip(tmp_path / "many.zip", [(f"{i}.txt", b"") for i in range(30)])
    with pytest.raises(InvalidInputError) as excinfo:
        read_dicom_zip(many, limits=ZipLimits(max_entries=20))
    assert refusal(excinfo) == "too_many_entries"


def test_not_a_zip(tmp_path):
    path = tmp_path / "x.zip"
    path.write_bytes(b"PK\x03\x04 truncated")
    with pytest.raises(InvalidInputError) as excinfo:
        read_dicom_zip(path)
    assert refusal(excinfo) == "bad_zip"


def test_volume_from_datasets_needs_images():
    with pytest.raises(InvalidInputError) as excinfo:
        volume_from_datasets([])
    assert refusal(excinfo) == "no_image_series"


# -- through the running service ----------------------------------------------------------------------------
