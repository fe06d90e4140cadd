"""Volume: reorientation, crop, resampling and NIfTI I/O keep every sample at its world position."""

from __future__ import annotations

import gzip

import nibabel as nib
import numpy as np
import pytest

from piano.errors import InvalidInputError
from piano.io.volume import Volume
from piano.rotations import axis_angle_to_matrix


def oblique_affine(spacing=(0.5, 0.7, 1.3), axis=(0.3, -0.5, 0.8), origin=(-40.0, 12.5, 7.25)) -> np.ndarray:
    affine = np.eye(4)
    affine[:3, :3] = axis_angle_to_matrix(np.asarray(axis, dtype=np.float64)) @ np.diag(spacing)
    affine[:3, 3] = origin
    return affine


def f32(affine: np.ndarray) -> np.ndarray:
    """The affine rounded to float32 (what a NIfTI header can hold exactly)."""
    return affine.astype(np.float32).astype(np.float64)


def world_function(xyz: np.ndarray) -> np.ndarray:
    """A smooth linear field of world position: trilinear interpolation reproduces it exactly."""
    return 3.0 * xyz[..., 0] - 2.0 * xyz[..., 1] + 0.5 * xyz[..., 2] + 100.0


def sampled_volume(shape, affine) -> Volume:
    ijk = np.stack(np.meshgrid(*[np.arange(s) for s in shape], indexing="ij"), axis=-1)
    vol = Volume(np.zeros(shape, np.float32), affine)
    return Volume(world_function(vol.voxel_to_world(ijk)).astype(np.float32), affine)


def test_reorient_canonical_keeps_world_positions() -> None:
    # An LPI-ish oblique grid: axes permuted and flipped relative to RAS.
    base = oblique_affine(axis=(0.1, 0.2, 0.05))
    affine = base @ np.array([[0, 0, -1, 9], [-1, 0, 0, 11], [0, 1, 0, 0], [0, 0, 0, 1.0]])
    rng = np.random.default_rng(0)
    vol = Volume(rng.integers(0, 1000, (10, 12, 14)).astype(np.int16), affine)
    assert vol.orientation != ("R", "A", "S")
    canon = vol.reorient_canonical()
    assert canon.orientation == ("R", "A", "S")
    assert sorted(canon.shape) == sorted(vol.shape)
    # Each voxel of the canonical volume holds the value of the original voxel at the same world position.
    ijk = np.argwhere(np.ones(canon.shape, bool))
    src = np.rint(vol.world_to_voxel(canon.voxel_to_world(ijk))).astype(int)
    np.testing.assert_allclose(vol.world_to_voxel(canon.voxel_to_world(ijk)), src, atol=1e-9)
    np.testing.assert_array_equal(canon.data[tuple(ijk.T)], vol.data[tuple(src.T)])
    assert canon.reorient_canonical() is canon  # already canonical: unchanged


def test_crop_shifts_the_affine() -> None:
    vol = sampled_volume((20, 18, 9), oblique_affine())
    sub = vol.crop((3, -5, 2), (10, 7, 100))  # clipped to the volume
    assert sub.shape == (7, 7, 7)
    np.testing.assert_allclose(sub.voxel_to_world([0, 0, 0]), vol.voxel_to_world([3, 0, 2]))
    np.testing.assert_array_equal(sub.data, vol.data[3:10, 0:7, 2:9])
    with pytest.raises(InvalidInputError):
        vol.crop((5, 5, 5), (5, 9, 9))


def test_crop_world_covers_the_box() -> None:
    vol = sampled_volume((40, 40, 20), oblique_affine())
    centre = vol.voxel_to_world([20, 20, 10])
    sub = vol.crop_world(centre - 5.0, centre + 5.0)
    corners = np.array([[x, y, z] for x in (-5, 5) for y in (-5, 5) for z in (-5, 5)]) + centre
    ijk = sub.world_to_voxel(corners)
    assert np.all(ijk >= -1.0) and np.all(ijk <= np.array(sub.shape))  # within one voxel of the crop's centres
    assert np.prod(sub.shape) < np.prod(vol.shape)


def test_linear_resample_reproduces_a_linear_field_on_an_oblique_grid() -> None:
    src = sampled_volume((40, 36, 24), oblique_affine())
    # A target grid rotated differently, finer, lying inside the source.
    target_affine = oblique_affine(spacing=(0.4, 0.4, 0.4), axis=(-0.2, 0.4, 0.1))
    centre = src.voxel_to_world(np.array(src.shape) / 2)
    target_affine[:3, 3] = centre - target_affine[:3, :3] @ np.array([10, 10, 10])
    out = src.resample((21, 21, 21), target_affine)
    assert out.data.dtype == np.float32 and out.shape == (21, 21, 21)
    np.testing.assert_array_equal(out.affine, target_affine)
    expected = sampled_volume((21, 21, 21), target_affine).data
    np.testing.assert_allclose(out.data, expected, rtol=1e-5, atol=2e-3)


def test_nearest_resample_keeps_labels_and_dtype() -> None:
    rng = np.random.default_rng(1)
    labels = rng.integers(0, 21, (16, 16, 16)).astype(np.uint8)
    vol = Volume(labels, oblique_affine())
    # Same grid shifted by whole voxels and re-sampled: exact copy of the overlapping part, 0 outside.
    shift = np.eye(4)
    shift[:3, 3] = [2, -3, 1]
    out = vol.resample((16, 16, 16), vol.affine @ shift, interpolation="nearest")
    assert out.data.dtype == np.uint8
    np.testing.assert_array_equal(out.data[0:14, 3:16, 0:15], labels[2:16, 0:13, 1:16])
    assert not out.data[14:].any() and not out.data[:, :3].any()
    assert set(np.unique(out.data)) <= set(range(21))
    with pytest.raises(InvalidInputError):
        vol.resample((4, 4, 4), vol.affine, interpolation="cubic")  # type: ignore[arg-type]


@pytest.mark.parametrize("suffix", [".nii", ".nii.gz"])
def test_nifti_round_trip_keeps_affine_and_labels(tmp_path, suffix) -> None:
    rng = np.random.default_rng(2)
    labels = rng.integers(0, 21, (13, 11, 7)).astype(np.uint8)
    affine = f32(oblique_affine())
    path = tmp_path / f"labels{suffix}"
    Volume(labels, affine).to_nifti(path)
    back = Volume.from_nifti(path)
    assert back.data.dtype == np.uint8
    np.testing.assert_array_equal(back.data, labels)
    np.testing.assert_array_equal(back.affine, affine)  # float32-representable affine: bit-exact
    # Both the sform and the qform are set, in mm; other readers see the same geometry.
    img = nib.load(path)
    assert int(img.header["sform_code"]) == 1 and int(img.header["qform_code"]) == 1
    np.testing.assert_allclose(img.get_qform(), affine, atol=1e-4)
    assert img.header.get_xyzt_units()[0] == "mm"


def test_nifti_bytes_round_trip_int16_and_any_affine() -> None:
    rng = np.random.default_rng(3)
    data = rng.integers(-2000, 30000, (9, 8, 7)).astype(np.int64)  # fits int16
    affine = oblique_affine(origin=(-40.123456789, 12.3, 7.77))
    vol = Volume(data, affine)
    raw = vol.to_nifti_bytes()
    assert raw[:2] == b"\x1f\x8b" and raw == vol.to_nifti_bytes()  # deterministic
    back = Volume.from_nifti(raw)
    assert back.data.dtype == np.int16
    np.testing.assert_array_equal(back.data, data)
    np.testing.assert_allclose(back.affine, affine, rtol=1e-7, atol=1e-5)
    plain = Volume.from_nifti(gzip.decompress(raw))
    np.testing.assert_array_equal(plain.data, data)


def test_nifti_storage_types() -> None:
    affine = np.diag([0.5, 0.5, 1.0, 1.0])
    assert Volume(np.zeros((3, 3, 3), bool), affine).to_nifti().get_data_dtype() == np.uint8
    assert Volume(np.full((3, 3, 3), 70000, np.int64), affine).to_nifti().get_data_dtype() == np.int32
    assert Volume(np.zeros((3, 3, 3), np.float64), affine).to_nifti().get_data_dtype() == np.float32
    img = Volume(np.full((3, 3, 3), 12.6), affine).to_nifti(dtype=np.int16)
    assert img.get_data_dtype() == np.int16 and np.all(np.asarray(img.dataobj) == 13)
    with pytest.raises(InvalidInputError):
        Volume(np.full((3, 3, 3), 1e6), affine).to_nifti(dtype=np.int16)


def test_nifti_scaled_and_4d_singleton_input(tmp_path) -> None:
    data = np.arange(24, dtype=np.int16).reshape(2, 3, 4, 1)
    img = nib.Nifti1Image(data, np.eye(4))
    img.header.set_slope_inter(0.5, 10.0)
    path = tmp_path / "scaled.nii"
    nib.save(img, path)
    vol = Volume.from_nifti(path)
    assert vol.shape == (2, 3, 4) and vol.data.dtype == np.float32
    np.testing.assert_allclose(vol.data, data[..., 0] * 0.5 + 10.0)


def test_bad_nifti_input_is_refused(tmp_path) -> None:
    with pytest.raises(InvalidInputError):
        Volume.from_nifti(b"not a nifti file at all" * 20)
    with pytest.raises(InvalidInputError):
        Volume.from_nifti(b"\x1f\x8b garbage")
    with pytest.raises(InvalidInputError):
        Volume.from_nifti(tmp_path / "missing.nii")
    four_d = tmp_path / "4d.nii"
    nib.save(nib.Nifti1Image(np.zeros((3, 3, 3, 2), np.int16), np.eye(4)), four_d)
    with pytest.raises(InvalidInputError):
        Volume.from_nifti(four_d)
    packed = Volume(np.arange(8000, dtype=np.int16).reshape(20, 20, 20), np.eye(4)).to_nifti_bytes()
    for broken in (packed[:-30], packed[:40] + bytes(len(packed) - 80) + packed[-40:]):  # cut, corrupt deflate
        with pytest.raises(InvalidInputError, match="gzip"):
            Volume.from_nifti(broken)
    truncated = tmp_path / "truncated.nii"
    Volume(np.zeros((20, 20, 20), np.int16), np.eye(4)).to_nifti(truncated)
    truncated.write_bytes(truncated.read_bytes()[:2000])
    with pytest.raises(InvalidInputError):
        Volume.from_nifti(truncated)
