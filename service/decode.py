"""Decoding uploads: NIfTI (plain or gzip), DICOM series zips and photos, each with bomb-proof limits.

Formats are recognised by their bytes, never by the client's file name. Limits are checked before the
expensive step they guard: a NIfTI header is parsed from the first bytes and its voxel count and data size
checked before the rest is decompressed, and decompression stops at the size the header announces (a gzip
bomb cannot expand beyond it); zip entries are checked for path tricks, links, encryption, count, declared
sizes and compression ratio before any is read; an image's pixel count is read from its header before
its pixels are decoded. Every refusal is a :class:`~service.errors.ServiceError` or a library
:class:`~piano.errors.PianoError` with a code, which the service answers as a 4xx.
"""

from __future__ import annotations

import re
import struct
import zipfile
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

import numpy as np
from isal import isal_zlib  # zlib's API, twice as fast at inflating

from piano.errors import PianoError
from piano.io.volume import Volume
from service.config import Settings
from service.errors import ServiceError, bad_request, too_large, unprocessable
from service.runtime.memory import dicom_job_bytes, volume_job_bytes

# Reserves an estimated number of bytes for the job before the volume is decompressed (service.runtime.memory).
Reserve = Callable[[int], None]

GZIP_MAGIC = b"\x1f\x8b"
ZIP_MAGIC = b"PK\x03\x04"
EMPTY_ZIP_MAGIC = b"PK\x05\x06"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
JPEG_MAGIC = b"\xff\xd8\xff"
DICM_OFFSET = 128

_NIFTI1_HEADER = 348
_NIFTI2_HEADER = 540
# Bytes per voxel of the NIfTI datatypes nibabel reads (NIfTI-1 standard, nifti1.h).
_NIFTI_DTYPE_BYTES = {
    2: 1,
    4: 2,
    8: 4,
    16: 4,
    32: 8,
    64: 8,
    128: 3,
    256: 1,
    512: 2,
    768: 4,
    1024: 8,
    1280: 8,
    1536: 16,
    1792: 16,
    2048: 32,
    2304: 4,
}
_CHUNK = 1 << 20
# Below this many decompressed bytes the compression ratio is not judged: tiny or empty volumes compress a lot.
_RATIO_FLOOR = 1 << 20


def sniff(head: bytes) -> str:
    """The format of a file from its first bytes (at least 348): nifti1, nifti2, gzip, zip, dicom, png, jpeg."""
    if head.startswith(GZIP_MAGIC):
        return "gzip"
    if head.startswith(ZIP_MAGIC) or head.startswith(EMPTY_ZIP_MAGIC):
        return "zip"
    if head.startswith(PNG_MAGIC):
        return "png"
    if head.startswith(JPEG_MAGIC):
        return "jpeg"
    if len(head) >= DICM_OFFSET + 4 and head[DICM_OFFSET : DICM_OFFSET + 4] == b"DICM":
        return "dicom"
    if len(head) >= 4:
        for order in "<>":
            size = struct.unpack(order + "i", head[:4])[0]
            if size == _NIFTI1_HEADER and len(head) >= _NIFTI1_HEADER:
                return "nifti1"
            if size == _NIFTI2_HEADER and len(head) >= 12:
                return "nifti2"
    return "unknown"


# -- NIfTI ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class NiftiHeaderInfo:
    """What the service checks in a NIfTI header before reading the data."""

    dims: tuple[int, ...]
    data_bytes: int  # vox_offset + voxel data
    voxels: int
    bytes_per_voxel: int = 2

    @property
    def job_bytes(self) -> int:
        """The estimated peak memory of an MRI job on this volume (service.runtime.memory)."""
        return volume_job_bytes(self.voxels, self.bytes_per_voxel)


def check_nifti_header(head: bytes, settings: Settings) -> NiftiHeaderInfo:
    """Validate a NIfTI-1/2 header: 3D (or 4D with one volume), sane sizes, a known datatype, one file.

    Raises:
        ServiceError: 400 bad_header, 422 not_3d, 413 too_many_voxels / decompressed_too_large.
    """
    kind = sniff(head)
    if kind not in ("nifti1", "nifti2"):
        raise ServiceError(415, "unsupported_format", "not a NIfTI-1/2 file (wrong magic bytes)")
    order = "<" if struct.unpack("<i", head[:4])[0] in (_NIFTI1_HEADER, _NIFTI2_HEADER) else ">"
    if kind == "nifti1":
        if len(head) < _NIFTI1_HEADER:
            raise bad_request("truncated_input", "the NIfTI header is truncated")
        dim = struct.unpack(order + "8h", head[40:56])
        datatype = struct.unpack(order + "h", head[70:72])[0]
        pixdim = struct.unpack(order + "8f", head[76:108])
        vox_offset = struct.unpack(order + "f", head[108:112])[0]
        sform_code = struct.unpack(order + "h", head[254:256])[0]
        magic = head[344:348]
        if magic == b"ni1\x00":
            raise ServiceError(415, "unsupported_format", "a two-file NIfTI (.hdr/.img); send a single .nii or .nii.gz")
        if magic != b"n+1\x00":
            raise ServiceError(415, "unsupported_format", "not a NIfTI-1 file (magic bytes missing)")
    else:
        if len(head) < _NIFTI2_HEADER:
            raise bad_request("truncated_input", "the NIfTI-2 header is truncated")
        if head[4:8] != b"n+2\x00":
            raise ServiceError(415, "unsupported_format", "not a single-file NIfTI-2 (magic bytes missing)")
        datatype = struct.unpack(order + "h", head[12:14])[0]
        dim = struct.unpack(order + "8q", head[16:80])
        pixdim = struct.unpack(order + "8d", head[104:168])
        vox_offset = struct.unpack(order + "q", head[168:176])[0]
        sform_code = struct.unpack(order + "i", head[348:352])[0]
    ndim = dim[0]
    if not 1 <= ndim <= 7:
        raise bad_request("bad_header", f"NIfTI header has an invalid number of dimensions ({ndim})")
    dims = tuple(int(d) for d in dim[1 : ndim + 1])
    if any(d < 1 for d in dims):
        raise bad_request("bad_header", f"NIfTI header has non-positive dimensions {list(dims)}")
    if ndim < 3:
        raise unprocessable("not_3d", f"a {ndim}D image (shape {list(dims)}); /v1/mri needs a 3D volume")
    spacing = pixdim[1:4]
    if sform_code <= 0 and not all(np.isfinite(s) and s != 0 for s in spacing):
        # Without an sform the voxel size comes from pixdim; nibabel would take a zero as 1 mm and the scan would
        # be processed at the wrong scale.
        raise bad_request("bad_header", f"the header's voxel sizes (pixdim) are zero or invalid: {list(spacing)}")
    if any(d > 1 for d in dims[3:]):
        raise unprocessable("not_3d", f"a {ndim}D image (shape {list(dims)}); send one 3D volume")
    if any(d > settings.max_dim for d in dims[:3]):
        raise too_large("too_many_voxels", f"volume axis longer than {settings.max_dim} voxels: {list(dims)}")
    voxels = int(np.prod(dims, dtype=np.int64))
    if voxels > settings.max_voxels:
        raise too_large("too_many_voxels", f"{voxels} voxels exceed the limit of {settings.max_voxels}")
    bytes_per_voxel = _NIFTI_DTYPE_BYTES.get(int(datatype))
    if bytes_per_voxel is None:
        raise bad_request("bad_header", f"unsupported NIfTI datatype code {datatype}")
    if not np.isfinite(vox_offset) or vox_offset < len(head[:4]) or vox_offset > 1 << 24:
        raise bad_request("bad_header", f"invalid vox_offset {vox_offset}")
    data_bytes = int(vox_offset) + voxels * bytes_per_voxel
    if data_bytes > settings.max_decompressed_bytes:
        raise too_large("decompressed_too_large", f"the volume needs {data_bytes} bytes, over the limit")
    return NiftiHeaderInfo(dims=dims, data_bytes=data_bytes, voxels=voxels, bytes_per_voxel=bytes_per_voxel)


def _bomb_ratio(out_bytes: int, in_bytes: int, settings: Settings) -> bool:
    return out_bytes > _RATIO_FLOOR and out_bytes > settings.max_compression_ratio * max(in_bytes, 1)


def _check_gzip_header(head: bytes, file_size: int, settings: Settings) -> NiftiHeaderInfo:
    """The header of a gzip'd NIfTI, also refused when the file is too small to hold the data it announces without
    inflating beyond ``max_compression_ratio`` (a bomb, known before any memory is reserved for it)."""
    info = check_nifti_header(head, settings)
    if _bomb_ratio(info.data_bytes, file_size, settings):
        raise too_large(
            "decompressed_too_large",
            f"{file_size} compressed bytes announce {info.data_bytes}: more than {settings.max_compression_ratio:g} "
            "times, as gzip bombs do",
        )
    return info


def _read_gzip_bounded(path: Path, limit: int, settings: Settings, reserve: Reserve | None = None) -> bytes:
    """Decompress a gzip'd NIfTI, never producing more bytes than its header announces (nor than ``limit``).

    The header is checked as soon as its bytes are out (and the job's memory reserved), so a bomb stops after a
    few KiB of output; so does a stream inflating more than ``max_compression_ratio`` times its input.
    """
    decomp = isal_zlib.decompressobj(wbits=31)
    out = bytearray()
    expected: int | None = None
    pending = b""
    read = 0
    file_size = path.stat().st_size
    with path.open("rb") as fh:
        while True:
            if not pending:
                pending = fh.read(_CHUNK)
                if not pending:
                    break
                read += len(pending)
            want = (expected if expected is not None else _NIFTI2_HEADER) - len(out)
            try:
                # At most a few MiB per call, so that the ratio is judged before a bomb's output piles up.
                out += decomp.decompress(pending, max(min(want, 4 * _CHUNK), 1))
            except isal_zlib.error as exc:  # type: ignore[misc]  # isal ships no stubs
                raise bad_request("truncated_input", f"corrupt gzip data: {exc}") from None
            pending = decomp.unconsumed_tail
            if expected is None and len(out) >= _NIFTI2_HEADER:
                info = _check_gzip_header(bytes(out[:_NIFTI2_HEADER]), file_size, settings)
                if reserve is not None:
                    reserve(info.job_bytes)
                expected = info.data_bytes
            if _bomb_ratio(len(out), read - len(pending), settings):
                raise too_large(
                    "decompressed_too_large",
                    f"the gzip stream inflates more than {settings.max_compression_ratio:g} times, as gzip bombs do",
                )
            if (expected is not None and len(out) >= expected) or decomp.eof:
                break
    if expected is None:
        if not out or not decomp.eof:
            raise bad_request("truncated_input", "the gzip stream is empty or truncated")
        if sniff(bytes(out)) != "nifti1":
            raise ServiceError(415, "unsupported_format", "the gzip file does not hold a NIfTI volume")
        info = _check_gzip_header(bytes(out), file_size, settings)
        if reserve is not None:
            reserve(info.job_bytes)
        expected = info.data_bytes
    if len(out) < expected:
        raise bad_request("truncated_input", f"the .nii.gz is truncated: {len(out)} of {expected} bytes")
    if expected > limit:
        raise too_large("decompressed_too_large", f"decompressed data exceed {limit} bytes")
    del out[expected:]
    return bytes(out)


def _volume_from_nifti_bytes(raw: bytes) -> Volume:
    try:
        volume = Volume.from_nifti(raw)
    except PianoError:
        raise
    except Exception as exc:  # nibabel raises many kinds on malformed headers
        raise bad_request("bad_header", f"unreadable NIfTI header: {type(exc).__name__}") from None
    check_finite(volume.data)
    return volume


def check_finite(data: np.ndarray) -> None:
    """Refuse NaN / Inf voxels (422 non_finite_voxels)."""
    if data.dtype.kind in "fc" and not np.all(np.isfinite(data)):
        bad = int(np.count_nonzero(~np.isfinite(data)))
        raise unprocessable("non_finite_voxels", f"the volume has {bad} NaN or infinite voxels")


# -- zip (DICOM series) -------------------------------------------------------------------------------------

_DRIVE = re.compile(r"^[A-Za-z]:")


def check_zip_entries(zf: zipfile.ZipFile, settings: Settings) -> list[zipfile.ZipInfo]:
    """The regular-file entries of a zip, after refusing path tricks, links, encryption and bombs.

    Raises:
        ServiceError: 400 unsafe_zip_entry / encrypted_zip / empty_archive, 413 too_many_entries /
            decompressed_too_large.
    """
    infos = zf.infolist()
    if len(infos) > settings.max_zip_entries:
        raise too_large("too_many_entries", f"the zip has {len(infos)} entries, over {settings.max_zip_entries}")
    files: list[zipfile.ZipInfo] = []
    total = compressed = 0
    for info in infos:
        name = info.filename
        parts = PurePosixPath(name.replace("\\", "/")).parts
        if "\x00" in name or name.startswith(("/", "\\")) or _DRIVE.match(name) or any(p == ".." for p in parts):
            raise bad_request("unsafe_zip_entry", "the zip has an entry with an absolute path or '..' in its path")
        mode = (info.external_attr >> 16) & 0o170000
        if mode == 0o120000:
            raise bad_request("unsafe_zip_entry", "the zip has a symbolic link entry")
        if info.flag_bits & 0x1:
            raise bad_request("encrypted_zip", "encrypted zip entries are not supported")
        if info.is_dir():
            continue
        total += info.file_size
        compressed += info.compress_size
        if total > settings.max_decompressed_bytes:
            raise too_large("decompressed_too_large", "the zip's contents exceed the decompressed size limit")
        # Per entry, and over the whole archive: many small entries of zeros are a bomb too.
        if _bomb_ratio(info.file_size, info.compress_size, settings) or _bomb_ratio(total, compressed, settings):
            raise too_large("decompressed_too_large", "the zip has a compression ratio typical of zip bombs")
        files.append(info)
    if not files:
        raise bad_request("empty_archive", "the zip holds no files")
    return files


def _dicom_io():
    try:
        from piano.io import dicom as dicom_io
    except ImportError:
        raise ServiceError(503, "dicom_unavailable", "DICOM input is not available in this installation") from None
    return dicom_io


def _dicom_limits(settings: Settings):
    dicom_io = _dicom_io()
    return dicom_io.ZipLimits(
        max_entries=settings.max_zip_entries,
        max_total_bytes=settings.max_decompressed_bytes,
        max_entry_bytes=settings.max_decompressed_bytes,
        max_voxels=settings.max_voxels,
    )


def _read_dicom_zip(
    path: Path, settings: Settings, series_uid: str | None, reserve: Reserve | None = None
) -> tuple[Volume, object]:
    try:
        with zipfile.ZipFile(path) as zf:
            entries = check_zip_entries(zf, settings)
    except zipfile.BadZipFile as exc:
        raise bad_request("truncated_input", f"not a readable zip file: {exc}") from None
    if reserve is not None:
        reserve(dicom_job_bytes(sum(info.file_size for info in entries)))
    volume, source = _dicom_io().read_dicom_zip(path, series_uid, limits=_dicom_limits(settings))
    check_finite(volume.data)
    return volume, source


def _read_dicom_file(path: Path, settings: Settings, reserve: Reserve | None = None) -> tuple[Volume, object]:
    if reserve is not None:
        reserve(dicom_job_bytes(path.stat().st_size))
    volume, source = _dicom_io().read_dicom_file(path, limits=_dicom_limits(settings))
    check_finite(volume.data)
    return volume, source


@dataclass
class DecodedVolume:
    """A decoded MRI upload: the volume, its format name and, for DICOM, the source series' headers
    (a :class:`piano.io.dicom.DicomSource`, needed for the DICOM Segmentation)."""

    volume: Volume
    source_format: str
    dicom_source: object | None = None


def decode_volume(
    path: Path, settings: Settings, series_uid: str | None = None, reserve: Reserve | None = None
) -> DecodedVolume:
    """Decode an MRI upload (NIfTI-1/2, gzip-compressed NIfTI, zip of a DICOM series, DICOM file).

    ``reserve`` is called with the job's estimated peak memory (service.runtime.memory) as soon as the header or the
    zip's directory tells it, before the voxels are decompressed; it raises to refuse the volume.

    Raises:
        ServiceError / PianoError: every refusal, with a code (see the module docstring).
    """
    size = path.stat().st_size
    if size == 0:
        raise bad_request("empty_file", "the uploaded file is empty")
    with path.open("rb") as fh:
        head = fh.read(_NIFTI2_HEADER)
    kind = sniff(head)
    if kind == "gzip":
        raw = _read_gzip_bounded(path, settings.max_decompressed_bytes, settings, reserve)
        return DecodedVolume(_volume_from_nifti_bytes(raw), "nifti_gz")
    if kind in ("nifti1", "nifti2"):
        info = check_nifti_header(head, settings)
        if size < info.data_bytes:
            raise bad_request("truncated_input", f"the .nii is truncated: {size} of {info.data_bytes} bytes")
        if reserve is not None:
            reserve(info.job_bytes)
        return DecodedVolume(_volume_from_nifti_bytes(path.read_bytes()[: info.data_bytes]), "nifti")
    if kind == "zip":
        volume, source = _read_dicom_zip(path, settings, series_uid, reserve)
        return DecodedVolume(volume, "dicom_zip", source)
    if kind == "dicom":
        volume, source = _read_dicom_file(path, settings, reserve)
        return DecodedVolume(volume, "dicom", source)
    if kind in ("png", "jpeg"):
        raise ServiceError(415, "unsupported_format", f"a {kind.upper()} photo; /v1/mri takes NIfTI or a DICOM zip")
    if len(head) < 4 or (sniff(head + bytes(_NIFTI2_HEADER)) in ("nifti1", "nifti2")):
        raise bad_request("truncated_input", "the file is too short to be a NIfTI volume")
    raise ServiceError(415, "unsupported_format", "unrecognised file (wrong magic bytes); send .nii, .nii.gz or .zip")


# -- images ---------------------------------------------------------------------------------------------------


@dataclass
class DecodedImage:
    """A decoded photo: ``rgb [H, W, 3] uint8`` (EXIF orientation applied) and its EXIF tags."""

    rgb: np.ndarray
    format: str
    exif: dict = field(default_factory=dict)


def decode_image(path: Path, settings: Settings) -> DecodedImage:
    """Decode a JPEG or PNG photo, refusing pixel bombs before decoding the pixels.

    Raises:
        ServiceError: 400 empty_file / truncated_input, 413 image_too_large, 415 unsupported_format.
    """
    from PIL import Image

    from piano.rgb.pipeline import photo_pixels

    size = path.stat().st_size
    if size == 0:
        raise bad_request("empty_file", "the uploaded file is empty")
    with path.open("rb") as fh:
        head = fh.read(16)
    kind = sniff(head)
    if kind not in ("png", "jpeg"):
        raise ServiceError(415, "unsupported_format", "send a JPEG or PNG photo (wrong magic bytes)")
    # PIL's own bomb guard as a second line: above 2x this limit it raises DecompressionBombError.
    Image.MAX_IMAGE_PIXELS = settings.max_image_pixels
    try:
        with Image.open(path, formats=["PNG", "JPEG"]) as img:
            width, height = img.size
            if width < 1 or height < 1 or width * height > settings.max_image_pixels:
                raise too_large("image_too_large", f"{width}x{height} pixels exceed {settings.max_image_pixels}")
            rgb, exif = photo_pixels(img)
    except ServiceError:
        raise
    except Image.DecompressionBombError:
        raise too_large("image_too_large", "the image has more pixels than allowed") from None
    except (OSError, ValueError, SyntaxError, struct.error, zlib.error) as exc:
        raise bad_request("truncated_input", f"cannot decode the image: {type(exc).__name__}") from None
    return DecodedImage(rgb=rgb, format=kind, exif=exif)
