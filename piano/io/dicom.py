"""DICOM MR input: a series in a ``.zip`` (or one multi-frame Enhanced MR file) to a :class:`~piano.io.volume.Volume`.

Geometry comes from the headers alone, the way a DICOM viewer builds it:

* every frame's Image Orientation (Patient) must agree; the slice normal is ``row x column``;
* frames are sorted by their Image Position (Patient) projected on the normal; the slice step is taken from the
  positions (never from Slice Thickness), and every position must lie on one straight, evenly spaced line
  (within a tolerance), so missing, duplicated or irregular slices are refused rather than silently stacked;
* stored values go through Rescale Slope / Intercept (per frame; for Enhanced MR from the Pixel Value
  Transformation functional group) to float32;
* DICOM's patient frame (LPS) becomes the NIfTI-style RAS world used elsewhere by negating x and y.

The volume is indexed ``data[i, j, k]`` with ``i`` the column, ``j`` the row and ``k`` the sorted slice, so the
affine's columns are ``row_direction * column_spacing``, ``column_direction * row_spacing`` and the slice step.

Compressed transfer syntaxes decode through pydicom's pixel-data plugins: RLE natively, JPEG 2000 with
``pylibjpeg-openjpeg``, JPEG / JPEG-LS with ``pylibjpeg-libjpeg`` or ``pyjpegls``.

The zip is read in memory, never extracted: entries are still checked for path tricks, links and encryption,
their count is limited, and their decompressed size is limited while reading (not trusted from the headers),
so a zip bomb stops at the limit. Every refusal is an :class:`~piano.errors.InvalidInputError` with a code.

What the DICOM Segmentation needs from the source (headers without pixel data, in volume order, and the
source frame of each slice) is returned as a :class:`DicomSource` beside the volume.
"""

from __future__ import annotations

import io
import re
import zipfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

import numpy as np
import pydicom
from pydicom.dataset import Dataset
from pydicom.errors import InvalidDicomError
from pydicom.uid import EnhancedMRImageStorage, LegacyConvertedEnhancedMRImageStorage, MRImageStorage

from piano.errors import InvalidInputError
from piano.io.volume import Volume

MR_SOP_CLASSES = frozenset({MRImageStorage, EnhancedMRImageStorage, LegacyConvertedEnhancedMRImageStorage})
LPS_TO_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])

# Direction cosines written with 4-6 decimals jitter by ~1e-5; 1e-3 is about 0.06 degrees.
ORIENTATION_TOLERANCE = 1e-3
_DICM_OFFSET = 128
_CHUNK = 1 << 20
_DRIVE = re.compile(r"^[A-Za-z]:")


@dataclass(frozen=True)
class ZipLimits:
    """Bounds on what one upload may expand to (defaults suit a hand MRI series with room to spare)."""

    max_entries: int = 4096
    max_total_bytes: int = 2 * 1024**3
    max_entry_bytes: int = 512 * 1024**2
    max_voxels: int = 512 * 512 * 512


@dataclass(frozen=True)
class GeometryTolerance:
    """How far slice positions may stray from one evenly spaced line before the series is refused.

    A slice may be off its expected position by ``max(absolute_mm, relative * spacing)``; a gap wider than
    ``missing_factor`` slice steps is reported as missing slices.
    """

    absolute_mm: float = 0.01
    relative: float = 0.01
    missing_factor: float = 1.5


@dataclass(frozen=True, eq=False)
class DicomSource:
    """The source series as the DICOM Segmentation needs it.

    Attributes:
        datasets: the source instances' headers (pixel data removed): one per slice in volume ``k`` order for
            a single-frame series, or the one multi-frame instance.
        frame_numbers: for a multi-frame source, the 1-based source frame number of each volume slice ``k``;
            ``None`` for single-frame series (slice ``k`` is ``datasets[k]``).
        shape: the volume's shape ``(columns, rows, slices)``.
        affine: the volume's affine (voxel -> world RAS mm).
    """

    datasets: tuple[Dataset, ...]
    frame_numbers: tuple[int, ...] | None
    shape: tuple[int, int, int]
    affine: np.ndarray = field(repr=False)

    @property
    def is_multiframe(self) -> bool:
        return self.frame_numbers is not None

    @property
    def series_instance_uid(self) -> str:
        return str(self.datasets[0].SeriesInstanceUID)

    @property
    def study_instance_uid(self) -> str:
        return str(self.datasets[0].StudyInstanceUID)

    @property
    def frame_of_reference_uid(self) -> str:
        return str(self.datasets[0].FrameOfReferenceUID)

    @property
    def sop_instance_uids(self) -> tuple[str, ...]:
        return tuple(str(ds.SOPInstanceUID) for ds in self.datasets)


@dataclass(frozen=True)
class _Frame:
    """One 2D frame of the series with its geometry (LPS mm) and where its pixels are."""

    dataset_index: int
    frame_number: int | None  # 1-based for multi-frame instances
    position: np.ndarray  # [3] Image Position (Patient), LPS
    orientation: np.ndarray  # [6] Image Orientation (Patient)
    spacing: tuple[float, float]  # Pixel Spacing: (between rows, between columns)
    slope: float
    intercept: float
    instance_number: int


def _refuse(code: str, message: str) -> InvalidInputError:
    return InvalidInputError(message, code=code)


# -- zip reading ----------------------------------------------------------------------------------------------


def check_zip_entry(info: zipfile.ZipInfo) -> None:
    """Refuse an entry with an absolute path, a drive letter, ``..``, a NUL, a link or encryption."""
    name = info.filename
    parts = PurePosixPath(name.replace("\\", "/")).parts
    if "\x00" in name or name.startswith(("/", "\\")) or _DRIVE.match(name) or ".." in parts:
        raise _refuse("unsafe_zip_entry", "the zip has an entry with an absolute path or '..' in its path")
    if (info.external_attr >> 16) & 0o170000 == 0o120000:
        raise _refuse("unsafe_zip_entry", "the zip has a symbolic link entry")
    if info.flag_bits & 0x1:
        raise _refuse("encrypted_zip", "encrypted zip entries are not supported")


def iter_zip_files(path: str | Path, limits: ZipLimits) -> Iterable[bytes]:
    """The bytes of each regular file in the zip, with every entry checked and sizes bounded while reading."""
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError) as exc:
        raise _refuse("bad_zip", f"not a readable zip file: {exc}") from None
    with zf:
        infos = zf.infolist()
        if len(infos) > limits.max_entries:
            raise _refuse("too_many_entries", f"the zip has {len(infos)} entries, over {limits.max_entries}")
        for info in infos:
            check_zip_entry(info)
        declared = sum(info.file_size for info in infos if not info.is_dir())
        if declared > limits.max_total_bytes:
            raise _refuse("decompressed_too_large", "the zip's contents exceed the decompressed size limit")
        total = 0
        for info in infos:
            if info.is_dir():
                continue
            chunks = []
            size = 0
            try:
                with zf.open(info) as fh:
                    while chunk := fh.read(_CHUNK):
                        size += len(chunk)
                        total += len(chunk)
                        if size > limits.max_entry_bytes or total > limits.max_total_bytes:
                            raise _refuse(
                                "decompressed_too_large", "the zip's contents exceed the decompressed size limit"
                            )
                        chunks.append(chunk)
            except (zipfile.BadZipFile, EOFError, OSError, ValueError) as exc:
                raise _refuse("bad_zip", f"a zip entry cannot be read: {type(exc).__name__}") from None
            yield b"".join(chunks)


# -- parsing and grouping -------------------------------------------------------------------------------------


def _parse(data: bytes, *, headers_only: bool) -> Dataset | None:
    """A DICOM Part 10 file (128-byte preamble + ``DICM``) or ``None`` for anything else."""
    if len(data) < _DICM_OFFSET + 4 or data[_DICM_OFFSET : _DICM_OFFSET + 4] != b"DICM":
        return None
    try:
        return pydicom.dcmread(io.BytesIO(data), stop_before_pixels=headers_only)
    except (InvalidDicomError, EOFError, ValueError, KeyError, TypeError, OSError) as exc:
        raise _refuse("bad_dicom", f"a DICOM file in the upload cannot be parsed: {type(exc).__name__}") from None


def _sop_class_name(uid: object) -> str:
    try:
        return pydicom.uid.UID(str(uid)).name
    except Exception:  # a malformed UID is still worth naming in the refusal
        return str(uid)


def _select_series(headers: list[Dataset], series_uid: str | None) -> list[int]:
    """Indices of the MR image instances of the one series to read."""
    if not headers:
        raise _refuse("no_dicom", "the upload holds no DICOM files (Part 10 files with the 'DICM' prefix)")
    groups: dict[str, list[int]] = {}
    others: set[str] = set()
    for index, ds in enumerate(headers):
        sop_class = str(ds.get("SOPClassUID", ""))
        if sop_class in MR_SOP_CLASSES and "Rows" in ds:
            groups.setdefault(str(ds.get("SeriesInstanceUID", "")), []).append(index)
        else:
            others.add(_sop_class_name(sop_class) if sop_class else "objects without a SOP class")
    if not groups:
        found = ", ".join(sorted(others))
        raise _refuse("no_image_series", f"the upload holds no MR images, only: {found}")
    if series_uid is not None:
        if series_uid not in groups:
            raise _refuse("series_not_found", f"no MR series with SeriesInstanceUID {series_uid} in the upload")
        return groups[series_uid]
    if len(groups) > 1:
        listing = "; ".join(f"{uid} ({len(idx)} instances)" for uid, idx in sorted(groups.items()))
        raise _refuse(
            "multiple_series",
            f"the upload holds {len(groups)} MR series; choose one by SeriesInstanceUID: {listing}",
        )
    return next(iter(groups.values()))


# -- geometry -------------------------------------------------------------------------------------------------


def _floats(value: object, n: int, what: str) -> np.ndarray:
    try:
        out = np.asarray([float(v) for v in value], dtype=np.float64)  # type: ignore[attr-defined]
    except (TypeError, ValueError):
        raise _refuse("missing_geometry", f"{what} is malformed") from None
    if out.shape != (n,) or not np.all(np.isfinite(out)):
        raise _refuse("missing_geometry", f"{what} must have {n} finite values")
    return out


def _rescale(item: Dataset | None) -> tuple[float, float] | None:
    if item is None or ("RescaleSlope" not in item and "RescaleIntercept" not in item):
        return None
    slope = float(item.get("RescaleSlope", 1.0) or 1.0)
    intercept = float(item.get("RescaleIntercept", 0.0) or 0.0)
    return slope, intercept


def _first(seq_owner: Dataset | None, keyword: str) -> Dataset | None:
    if seq_owner is None or keyword not in seq_owner or not seq_owner[keyword].value:
        return None
    return seq_owner[keyword].value[0]


def _single_frame(ds: Dataset, index: int) -> _Frame:
    for keyword in ("ImagePositionPatient", "ImageOrientationPatient", "PixelSpacing"):
        if keyword not in ds or ds[keyword].value in (None, ""):
            raise _refuse("missing_geometry", f"an MR image has no {keyword}; its position in space is unknown")
    spacing = _floats(ds.PixelSpacing, 2, "PixelSpacing")
    slope, intercept = _rescale(ds) or (1.0, 0.0)
    return _Frame(
        dataset_index=index,
        frame_number=None,
        position=_floats(ds.ImagePositionPatient, 3, "ImagePositionPatient"),
        orientation=_floats(ds.ImageOrientationPatient, 6, "ImageOrientationPatient"),
        spacing=(float(spacing[0]), float(spacing[1])),
        slope=slope,
        intercept=intercept,
        instance_number=int(ds.get("InstanceNumber", 0) or 0),
    )


def _multi_frames(ds: Dataset, index: int) -> list[_Frame]:
    """Frames of an Enhanced / Legacy Converted Enhanced MR instance from its functional groups."""
    n = int(ds.get("NumberOfFrames", 1) or 1)
    shared = _first(ds, "SharedFunctionalGroupsSequence")
    per_frame = ds.get("PerFrameFunctionalGroupsSequence")
    if per_frame is None or len(per_frame) != n:
        raise _refuse(
            "missing_geometry",
            "the multi-frame MR image has no per-frame functional groups for each frame; its geometry is unknown",
        )

    def group(item: Dataset, keyword: str) -> Dataset | None:
        return _first(item, keyword) or _first(shared, keyword)

    frames = []
    for number, item in enumerate(per_frame, start=1):
        position = group(item, "PlanePositionSequence")
        orientation = group(item, "PlaneOrientationSequence")
        measures = group(item, "PixelMeasuresSequence")
        if position is None or orientation is None or measures is None or "PixelSpacing" not in measures:
            raise _refuse(
                "missing_geometry",
                "a frame of the multi-frame MR image lacks its plane position, orientation or pixel spacing",
            )
        spacing = _floats(measures.PixelSpacing, 2, "PixelSpacing")
        transform = group(item, "PixelValueTransformationSequence")
        slope, intercept = _rescale(transform) or _rescale(ds) or (1.0, 0.0)
        frames.append(
            _Frame(
                dataset_index=index,
                frame_number=number,
                position=_floats(position.ImagePositionPatient, 3, "ImagePositionPatient"),
                orientation=_floats(orientation.ImageOrientationPatient, 6, "ImageOrientationPatient"),
                spacing=(float(spacing[0]), float(spacing[1])),
                slope=slope,
                intercept=intercept,
                instance_number=number,
            )
        )
    return frames


def _fallback_step(ds: Dataset) -> float:
    """Slice step of a one-slice series (no second position to measure it from)."""
    for keyword in ("SpacingBetweenSlices", "SliceThickness"):
        value = ds.get(keyword)
        if value not in (None, "") and float(value) > 0:
            return float(value)
    measures = _first(_first(ds, "SharedFunctionalGroupsSequence"), "PixelMeasuresSequence")
    if measures is not None and measures.get("SliceThickness") not in (None, ""):
        return float(measures.SliceThickness)
    return 1.0


def _geometry(
    frames: list[_Frame], tolerance: GeometryTolerance, one_slice_step: float
) -> tuple[list[_Frame], np.ndarray]:
    """Frames sorted along the slice normal and the LPS affine (voxel (column, row, slice) -> mm)."""
    orientation = frames[0].orientation
    if any(np.max(np.abs(f.orientation - orientation)) > ORIENTATION_TOLERANCE for f in frames):
        raise _refuse(
            "mixed_orientations",
            "the series mixes slices of different orientations (Image Orientation (Patient) differs); send one stack",
        )
    row_dir, col_dir = orientation[:3], orientation[3:]
    if (
        abs(np.linalg.norm(row_dir) - 1) > 1e-2
        or abs(np.linalg.norm(col_dir) - 1) > 1e-2
        or abs(float(row_dir @ col_dir)) > 1e-2
    ):
        raise _refuse("missing_geometry", "Image Orientation (Patient) is not two orthogonal unit vectors")
    row_dir = row_dir / np.linalg.norm(row_dir)
    col_dir = col_dir / np.linalg.norm(col_dir)
    spacing = frames[0].spacing
    if any(abs(f.spacing[0] - spacing[0]) > 1e-4 or abs(f.spacing[1] - spacing[1]) > 1e-4 for f in frames):
        raise _refuse("inconsistent_slices", "the slices of the series have different pixel spacings")
    if min(spacing) <= 0:
        raise _refuse("missing_geometry", "Pixel Spacing must be positive")
    normal = np.cross(row_dir, col_dir)
    along = np.array([f.position @ normal for f in frames])
    order = sorted(range(len(frames)), key=lambda i: (along[i], frames[i].instance_number))
    frames = [frames[i] for i in order]
    along = along[order]
    n = len(frames)
    if n == 1:
        step = normal * one_slice_step
    else:
        gaps = np.diff(along)
        step_size = float(np.median(gaps))
        allowed = max(tolerance.absolute_mm, tolerance.relative * abs(step_size))
        duplicates = int(np.count_nonzero(gaps <= allowed))
        if duplicates:
            raise _refuse(
                "duplicate_slices",
                f"{duplicates} slice(s) of the series share a position with another "
                "(repeated files, several echoes or time points in one series?)",
            )
        if step_size <= allowed:
            raise _refuse("duplicate_slices", "most slices of the series share positions")
        missing = int(np.count_nonzero(gaps > tolerance.missing_factor * step_size))
        if missing:
            raise _refuse(
                "missing_slices",
                f"the series has {missing} gap(s) wider than "
                f"{tolerance.missing_factor:g} slice steps of {step_size:.4g} mm: slices are missing",
            )
        positions = np.stack([f.position for f in frames])
        step = (positions[-1] - positions[0]) / (n - 1)
        expected = positions[0] + np.arange(n)[:, None] * step
        off = float(np.max(np.linalg.norm(positions - expected, axis=1)))
        if off > allowed:
            raise _refuse(
                "nonuniform_spacing",
                f"the slice positions stray up to {off:.4g} mm from even spacing "
                f"(tolerance {allowed:.4g} mm); resample the series to uniform slices first",
            )
    affine = np.eye(4)
    affine[:3, 0] = row_dir * spacing[1]
    affine[:3, 1] = col_dir * spacing[0]
    affine[:3, 2] = step
    affine[:3, 3] = frames[0].position
    return frames, affine


# -- pixels ---------------------------------------------------------------------------------------------------


def _pixels(ds: Dataset) -> np.ndarray:
    """Stored values of every frame ``[frames, rows, columns]`` (decoding compressed transfer syntaxes)."""
    if int(ds.get("SamplesPerPixel", 1) or 1) != 1:
        raise _refuse("unsupported_pixel_data", "colour MR images are not supported (Samples per Pixel != 1)")
    try:
        array = ds.pixel_array
    except (NotImplementedError, RuntimeError) as exc:
        syntax = ds.file_meta.get("TransferSyntaxUID", "unknown")
        raise _refuse(
            "unsupported_pixel_data",
            f"pixel data in transfer syntax {_sop_class_name(syntax)} cannot be decoded here: {exc}",
        ) from None
    except (ValueError, AttributeError, KeyError, TypeError) as exc:
        raise _refuse("bad_dicom", f"the pixel data of an MR image cannot be read: {exc}") from None
    if array.ndim == 2:
        array = array[None]
    return array


def _stack(datasets: Sequence[Dataset], frames: list[_Frame], rows: int, cols: int) -> np.ndarray:
    """``data[i, j, k]``: column, row, sorted slice; rescaled to float32."""
    data = np.empty((cols, rows, len(frames)), dtype=np.float32)
    decoded: dict[int, np.ndarray] = {}
    for k, frame in enumerate(frames):
        if frame.dataset_index not in decoded:
            decoded = {frame.dataset_index: _pixels(datasets[frame.dataset_index])}
        array = decoded[frame.dataset_index]
        index = 0 if frame.frame_number is None else frame.frame_number - 1
        if array.shape[1:] != (rows, cols) or index >= array.shape[0]:
            raise _refuse("bad_dicom", "an MR image's pixel data does not match its Rows/Columns/Number of Frames")
        plane = array[index].astype(np.float32)
        if frame.slope != 1.0 or frame.intercept != 0.0:
            plane = plane * np.float32(frame.slope) + np.float32(frame.intercept)
        data[:, :, k] = plane.T
    return data


# -- public API -----------------------------------------------------------------------------------------------


def volume_from_datasets(
    datasets: Sequence[Dataset],
    *,
    limits: ZipLimits | None = None,
    tolerance: GeometryTolerance | None = None,
) -> tuple[Volume, DicomSource]:
    """The volume of one MR series given as parsed instances (single-frame slices or one multi-frame image).

    Raises:
        InvalidInputError: codes ``missing_geometry``, ``mixed_orientations``, ``inconsistent_slices``,
            ``duplicate_slices``, ``missing_slices``, ``nonuniform_spacing``, ``unsupported_pixel_data``,
            ``bad_dicom``, ``unsupported_series``, ``too_many_voxels``.
    """
    limits = limits or ZipLimits()
    tolerance = tolerance or GeometryTolerance()
    if not datasets:
        raise _refuse("no_image_series", "no MR images were given")
    multi = [
        ds for ds in datasets if "PerFrameFunctionalGroupsSequence" in ds or int(ds.get("NumberOfFrames", 1) or 1) > 1
    ]
    if multi and len(datasets) > 1:
        raise _refuse(
            "unsupported_series",
            "a series of several multi-frame MR images (or multi-frame mixed with "
            "single-frame) is not supported; send one Enhanced MR image or single-frame slices",
        )
    rows, cols = int(datasets[0].get("Rows", 0) or 0), int(datasets[0].get("Columns", 0) or 0)
    if (
        rows <= 0
        or cols <= 0
        or any((int(ds.get("Rows", 0) or 0), int(ds.get("Columns", 0) or 0)) != (rows, cols) for ds in datasets)
    ):
        raise _refuse("inconsistent_slices", "the slices of the series have different or missing Rows/Columns")
    frames = _multi_frames(datasets[0], 0) if multi else [_single_frame(ds, i) for i, ds in enumerate(datasets)]
    if rows * cols * len(frames) > limits.max_voxels:
        raise _refuse(
            "too_many_voxels",
            f"the series has {rows * cols * len(frames)} voxels, over the limit of {limits.max_voxels}",
        )
    frames, affine_lps = _geometry(frames, tolerance, _fallback_step(datasets[0]))
    data = _stack(datasets, frames, rows, cols)
    affine = LPS_TO_RAS @ affine_lps
    volume = Volume(data, affine)
    headers = []
    for ds in datasets[:1] if multi else [datasets[f.dataset_index] for f in frames]:
        header = ds.copy()
        for keyword in ("PixelData", "FloatPixelData", "DoubleFloatPixelData"):
            if keyword in header:
                del header[keyword]
        headers.append(header)
    source = DicomSource(
        datasets=tuple(headers),
        frame_numbers=tuple(int(f.frame_number) for f in frames) if multi else None,  # type: ignore[arg-type]
        shape=volume.shape,
        affine=affine.copy(),
    )
    for keyword in ("StudyInstanceUID", "SeriesInstanceUID", "FrameOfReferenceUID", "SOPInstanceUID"):
        if not all(keyword in ds and ds[keyword].value for ds in headers):
            raise _refuse(
                "missing_geometry" if keyword == "FrameOfReferenceUID" else "bad_dicom", f"an MR image has no {keyword}"
            )
    return volume, source


def read_dicom_zip(
    path: str | Path,
    series_uid: str | None = None,
    *,
    limits: ZipLimits | None = None,
    tolerance: GeometryTolerance | None = None,
) -> tuple[Volume, DicomSource]:
    """Read the MR series in a zip of DICOM files (any folder layout; non-DICOM files are ignored).

    Args:
        path: the zip file.
        series_uid: the SeriesInstanceUID to read when the zip holds several MR series.
        limits: entry count, decompressed size and voxel bounds.
        tolerance: how even the slice spacing must be.

    Raises:
        InvalidInputError: the zip codes (``bad_zip``, ``unsafe_zip_entry``, ``encrypted_zip``,
            ``too_many_entries``, ``decompressed_too_large``), ``no_dicom``, ``no_image_series``,
            ``multiple_series``, ``series_not_found`` and those of :func:`volume_from_datasets`.
    """
    limits = limits or ZipLimits()
    blobs: list[bytes] = []
    headers: list[Dataset] = []
    for data in iter_zip_files(path, limits):
        header = _parse(data, headers_only=True)
        if header is not None:
            blobs.append(data)
            headers.append(header)
    chosen = _select_series(headers, series_uid)
    datasets = [_parse(blobs[i], headers_only=False) for i in chosen]
    return volume_from_datasets(datasets, limits=limits, tolerance=tolerance)  # type: ignore[arg-type]


def read_dicom_file(
    path: str | Path,
    *,
    limits: ZipLimits | None = None,
    tolerance: GeometryTolerance | None = None,
) -> tuple[Volume, DicomSource]:
    """Read one DICOM MR file: a multi-frame Enhanced MR image (or a lone single-frame slice).

    Raises:
        InvalidInputError: ``no_dicom``, ``no_image_series`` and those of :func:`volume_from_datasets`.
    """
    limits = limits or ZipLimits()
    path = Path(path)
    if path.stat().st_size > limits.max_entry_bytes:
        raise _refuse("decompressed_too_large", "the DICOM file exceeds the size limit")
    ds = _parse(path.read_bytes(), headers_only=False)
    if ds is None:
        raise _refuse("no_dicom", "the file is not a DICOM Part 10 file (no 'DICM' prefix)")
    _select_series([ds], None)
    return volume_from_datasets([ds], limits=limits, tolerance=tolerance)


def read_series_zip(path: str | Path, series_uid: str | None = None) -> Volume:
    """The volume of :func:`read_dicom_zip` alone."""
    return read_dicom_zip(path, series_uid)[0]
