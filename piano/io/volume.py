"""A volume and its affine as one value type.

``Volume.data`` is a 3D array indexed ``[i, j, k]``; ``Volume.affine`` maps voxel indices ``(i, j, k, 1)``
to world millimetres in the RAS+ frame used by NIfTI (x to the subject's Right... i.e. +x = Right,
+y = Anterior, +z = Superior, as nibabel's ``affine`` does). DICOM input is converted to this frame
(LPS to RAS: negate x and y).

Operations (each returns a new ``Volume``; the world position of every sample is kept exactly):
:meth:`Volume.reorient_canonical` (axes permuted/flipped to the closest RAS+ orientation, as nibabel's
``as_closest_canonical``; no interpolation), :meth:`Volume.crop` / :meth:`Volume.crop_world`,
:meth:`Volume.resample` (trilinear for intensities, nearest for labels, onto any grid), and NIfTI I/O
(:meth:`Volume.from_nifti`, :meth:`Volume.to_nifti`, :meth:`Volume.to_nifti_bytes`).

NIfTI affines: written to both the sform and the qform (code 1, scanner), with units mm. The sform holds
the full affine (shears included); the header stores it as float32, so an affine comes back exactly when
its entries are float32 numbers and otherwise rounded to float32 (relative error below 1e-7). nibabel reads
the sform first, so the qform (rotation + zooms only) matters only to readers that ignore the sform.
"""

from __future__ import annotations

import io
import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np
from isal import igzip, isal_zlib  # gzip, 2-50x faster (Intel ISA-L); same format and API

from piano.errors import InvalidInputError

if TYPE_CHECKING:
    import nibabel as nib

# Largest NIfTI we decode (voxels): 2 GiB of float32; a hand MRI is a few tens of millions at most.
MAX_NIFTI_VOXELS = 512 * 1024 * 1024


@dataclass(frozen=True, eq=False)
class Volume:
    """A 3D scalar volume on a grid given by ``affine`` (voxel index -> world mm, RAS+)."""

    data: np.ndarray
    affine: np.ndarray

    def __post_init__(self) -> None:
        if self.data.ndim != 3:
            raise InvalidInputError(f"a volume must be 3D, got shape {list(self.data.shape)}", code="not_3d")
        affine = np.asarray(self.affine, dtype=np.float64)
        if affine.shape != (4, 4) or not np.all(np.isfinite(affine)):
            raise InvalidInputError("the affine must be a finite 4x4 matrix", code="bad_affine")
        if abs(np.linalg.det(affine[:3, :3])) < 1e-9:
            raise InvalidInputError("the affine is singular (zero voxel size)", code="bad_affine")
        object.__setattr__(self, "affine", affine)

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(int(s) for s in self.data.shape)  # type: ignore[return-value]

    @property
    def spacing(self) -> np.ndarray:
        """Voxel size along i, j, k in mm (column norms of the affine)."""
        return np.linalg.norm(self.affine[:3, :3], axis=0)

    def voxel_to_world(self, ijk: np.ndarray) -> np.ndarray:
        """``[..., 3]`` voxel coordinates to world mm."""
        ijk = np.asarray(ijk, dtype=np.float64)
        return ijk @ self.affine[:3, :3].T + self.affine[:3, 3]

    def world_to_voxel(self, xyz: np.ndarray) -> np.ndarray:
        """``[..., 3]`` world mm to (fractional) voxel coordinates."""
        inv = np.linalg.inv(self.affine)
        xyz = np.asarray(xyz, dtype=np.float64)
        return xyz @ inv[:3, :3].T + inv[:3, 3]

    @property
    def orientation(self) -> tuple[str, str, str]:
        """Axis codes of the voxel axes, e.g. ``("R", "A", "S")`` (the direction each index axis points to)."""
        import nibabel as nib

        return tuple(nib.aff2axcodes(self.affine))

    # -- geometry ---------------------------------------------------------------------------------------

    def reorient_canonical(self) -> Volume:
        """The same samples with axes permuted and flipped so that i, j, k point closest to R, A, S.

        No interpolation: the data is a (view of a) transposed/flipped array and the affine changes to match,
        so every sample keeps its world position.
        """
        from nibabel.orientations import apply_orientation, inv_ornt_aff, io_orientation

        ornt = io_orientation(self.affine)
        if np.array_equal(ornt, [[0, 1], [1, 1], [2, 1]]):
            return self
        data = apply_orientation(self.data, ornt)
        return Volume(data, self.affine @ inv_ornt_aff(ornt, self.shape))

    def crop(self, start: tuple[int, int, int] | np.ndarray, stop: tuple[int, int, int] | np.ndarray) -> Volume:
        """Voxels ``start <= ijk < stop`` (clipped to the volume) with the affine shifted to match.

        Raises:
            InvalidInputError: the (clipped) box is empty.
        """
        lo = np.maximum(np.asarray(start, dtype=np.int64).reshape(3), 0)
        hi = np.minimum(np.asarray(stop, dtype=np.int64).reshape(3), self.shape)
        if np.any(hi <= lo):
            raise InvalidInputError(
                f"crop box {lo.tolist()}..{hi.tolist()} is empty inside a volume of shape {list(self.shape)}",
                code="empty_crop",
            )
        shift = np.eye(4)
        shift[:3, 3] = lo
        return Volume(self.data[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]], self.affine @ shift)

    def crop_world(self, lo_mm: np.ndarray, hi_mm: np.ndarray, margin_mm: float = 0.0) -> Volume:
        """The smallest crop whose voxel centres cover the world box ``lo_mm..hi_mm`` (plus a margin)."""
        lo = np.asarray(lo_mm, dtype=np.float64).reshape(3) - margin_mm
        hi = np.asarray(hi_mm, dtype=np.float64).reshape(3) + margin_mm
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        ijk = self.world_to_voxel(corners)
        return self.crop(np.floor(ijk.min(axis=0)).astype(np.int64), np.ceil(ijk.max(axis=0)).astype(np.int64) + 1)

    def resample(
        self,
        shape: tuple[int, int, int],
        affine: np.ndarray,
        *,
        interpolation: Literal["linear", "nearest"] = "linear",
        cval: float = 0.0,
    ) -> Volume:
        """Sample this volume on another grid ``(shape, affine)`` (world mm, any orientation and spacing).

        ``"linear"`` (trilinear, float32 output) is for intensities, ``"nearest"`` (input dtype kept) for
        label volumes. Points outside this volume get ``cval``. There is no anti-aliasing pre-filter:
        when shrinking by a large factor, smooth or box-average first.
        """
        from scipy import ndimage

        grid = tuple(int(s) for s in shape)
        if len(grid) != 3 or min(grid) < 1:
            raise InvalidInputError(f"target shape must be three positive integers, got {shape!r}", code="bad_shape")
        target = Volume(np.empty((1, 1, 1), dtype=np.uint8), affine).affine  # validates the affine
        if interpolation not in ("linear", "nearest"):
            raise InvalidInputError(f"interpolation must be 'linear' or 'nearest', got {interpolation!r}")
        # Target voxel -> source voxel, the homogeneous matrix scipy applies to output coordinates.
        matrix = np.linalg.inv(self.affine) @ target
        # Snap round-off (1e-15 from inverting the affine) on grids that share voxel positions: otherwise a
        # border sample at index -1e-15 counts as outside the volume and gets cval.
        snapped = np.round(matrix)
        matrix = np.where(np.abs(matrix - snapped) < 1e-9, snapped, matrix)
        if interpolation == "linear":
            src = self.data if self.data.dtype == np.float32 else self.data.astype(np.float32)
            out = ndimage.affine_transform(src, matrix, output_shape=grid, order=1, mode="constant", cval=cval)
        else:
            src = self.data.view(np.uint8) if self.data.dtype == np.bool_ else self.data
            out = ndimage.affine_transform(
                src, matrix, output_shape=grid, order=0, mode="constant", cval=cval, output=src.dtype
            )
            if self.data.dtype == np.bool_:
                out = out.view(np.bool_)
        return Volume(out, target)

    # -- NIfTI ------------------------------------------------------------------------------------------

    @classmethod
    def from_nifti(cls, source: str | os.PathLike[str] | bytes | nib.Nifti1Image | nib.Nifti2Image) -> Volume:
        """Read a NIfTI-1/2 volume from a path (``.nii``, ``.nii.gz``, ``.hdr/.img``), bytes or a nibabel image.

        The affine is nibabel's (sform if set, else qform, else zooms). Stored integers keep their dtype;
        data with a scale factor (``scl_slope``) is returned scaled, as float32. Trailing singleton
        dimensions (``[I, J, K, 1]``) are dropped.

        Raises:
            InvalidInputError: not a readable NIfTI file, not 3D, or absurdly large.
        """
        import nibabel as nib

        img = source if isinstance(source, nib.Nifti1Image | nib.Nifti2Image) else _load_nifti(source)
        shape = tuple(int(s) for s in img.shape)
        while len(shape) > 3 and shape[-1] == 1:
            shape = shape[:-1]
        if len(shape) != 3:
            raise InvalidInputError(f"expected a 3D volume, the NIfTI image has shape {list(img.shape)}", code="not_3d")
        if int(np.prod(shape, dtype=np.int64)) > MAX_NIFTI_VOXELS:
            raise InvalidInputError(f"NIfTI volume {list(shape)} is too large", code="too_large")
        try:
            data = np.asanyarray(img.dataobj).reshape(shape)
        except Exception as exc:  # truncated or inconsistent files surface here
            raise InvalidInputError(f"cannot read the NIfTI voxel data: {exc}", code="bad_nifti") from exc
        if data.dtype.kind == "f" and data.dtype != np.float32 and img.header.get_data_dtype().kind != "f":
            data = data.astype(np.float32)  # scaled integers: float32 is ample and halves memory
        if not data.dtype.isnative:
            data = data.astype(data.dtype.newbyteorder("="))
        affine = np.asarray(img.affine, dtype=np.float64)
        return cls(data, affine)

    def to_nifti(
        self, path: str | os.PathLike[str] | None = None, *, dtype: np.dtype | type | None = None
    ) -> nib.Nifti1Image:
        """This volume as a NIfTI-1 image (optionally saved to ``path``; ``.nii.gz`` compresses).

        Storage type: ``dtype`` if given; else ``uint8`` for bool/uint8 data (label volumes), ``int16`` for
        integer data that fits in int16, ``int32`` for other integers, ``float32`` for floats. Values are
        stored as they are (no scale factor); float data written to an integer type is rounded and must fit.

        Raises:
            InvalidInputError: the values do not fit the storage type.
        """
        import nibabel as nib

        data = _storage_array(self.data, dtype)
        img = nib.Nifti1Image(data, self.affine)
        img.header.set_data_dtype(data.dtype)
        img.header.set_xyzt_units("mm")
        img.set_sform(self.affine, code=1)
        img.set_qform(self.affine, code=1)
        img.header.set_slope_inter(1.0, 0.0)
        if path is not None:
            nib.save(img, os.fspath(path))
        return img

    def to_nifti_bytes(
        self, *, compress: bool = True, compresslevel: int = 2, dtype: np.dtype | type | None = None
    ) -> bytes:
        """This volume as the bytes of a single-file NIfTI-1 (``.nii.gz`` when ``compress``, else ``.nii``).

        NIfTI stores voxels in Fortran order: a Fortran-ordered ``data`` (as :func:`piano.io.labels.rasterize_bones`
        and :meth:`from_nifti` return) is written without a transposed copy. ``compresslevel``: ISA-L's 0-3
        (2: a label volume in 2 ms, about as small as zlib's level 6 makes it in 70).
        """
        raw = self.to_nifti(dtype=dtype).to_bytes()
        # mtime=0: the same volume gives the same bytes (cacheable, testable).
        return igzip.compress(raw, compresslevel=compresslevel, mtime=0) if compress else raw


def _load_nifti(source: str | os.PathLike[str] | bytes) -> nib.Nifti1Image | nib.Nifti2Image:
    import nibabel as nib

    if isinstance(source, bytes | bytearray | memoryview):
        raw = bytes(source)
        if raw[:2] == b"\x1f\x8b":
            try:
                raw = igzip.decompress(raw)
            except (OSError, EOFError, isal_zlib.error) as exc:  # type: ignore[misc]  # isal ships no stubs
                raise InvalidInputError(f"corrupt gzip data: {exc}", code="bad_nifti") from exc
        for klass in (nib.Nifti1Image, nib.Nifti2Image):
            try:
                return klass.from_stream(io.BytesIO(raw))
            except Exception:  # not this NIfTI flavour: try the next, report below
                continue
        raise InvalidInputError("the data is not a single-file NIfTI-1 or NIfTI-2 image", code="bad_nifti")
    path = Path(source)
    if not path.is_file():
        raise InvalidInputError(f"no such file: {path}", code="not_found")
    try:
        img = nib.load(path)
    except Exception as exc:
        raise InvalidInputError(f"{path.name} is not a readable NIfTI image: {exc}", code="bad_nifti") from exc
    if not isinstance(img, nib.Nifti1Image | nib.Nifti2Image):
        raise InvalidInputError(f"{path.name} is a {type(img).__name__}, not a NIfTI image", code="bad_nifti")
    return img


def _storage_array(data: np.ndarray, dtype: np.dtype | type | None) -> np.ndarray:
    """``data`` converted to its NIfTI storage type (see :meth:`Volume.to_nifti`)."""
    if dtype is None:
        target: np.dtype
        if data.dtype in (np.bool_, np.uint8):
            target = np.dtype(np.uint8)
        elif data.dtype.kind in "iu":
            fits16 = data.size == 0 or (int(data.min()) >= -32768 and int(data.max()) <= 32767)
            target = np.dtype(np.int16 if fits16 else np.int32)
        elif data.dtype.kind == "f":
            target = np.dtype(np.float32)
        else:
            raise InvalidInputError(f"cannot store {data.dtype} voxels in NIfTI", code="bad_dtype")
    else:
        target = np.dtype(dtype)
    if target == data.dtype:
        return data
    if target.kind in "iu":
        values = np.rint(data) if data.dtype.kind == "f" else data
        info = np.iinfo(target)
        if values.size and (not np.all(np.isfinite(values)) or values.min() < info.min or values.max() > info.max):
            raise InvalidInputError(f"voxel values do not fit {target} ({info.min}..{info.max})", code="bad_dtype")
        return values.astype(target)
    return data.astype(target)
