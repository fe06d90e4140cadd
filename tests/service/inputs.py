"""Files for the bad-input tests, written with the real libraries (nibabel, zipfile, Pillow) or byte by byte."""

from __future__ import annotations

import gzip
import io
import struct
import zipfile
import zlib

import nibabel as nib
import numpy as np


def nifti_bytes(data: np.ndarray, affine: np.ndarray | None = None, *, compress: bool = True) -> bytes:
    img = nib.Nifti1Image(data, np.diag([0.8, 0.8, 1.5, 1.0]) if affine is None else affine)
    raw = img.to_bytes()
    return gzip.compress(raw, mtime=0) if compress else raw


def small_volume(shape=(24, 20, 12), seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 1000, size=shape).astype(np.int16)


def with_dims(raw_nii: bytes, dims: tuple[int, ...]) -> bytes:
    """An uncompressed NIfTI-1 whose header claims other dimensions (data left as it is)."""
    header = bytearray(raw_nii[:348])
    dim = [len(dims), *dims] + [1] * (7 - len(dims))
    header[40:56] = struct.pack("<8h", *dim)
    return bytes(header) + raw_nii[348:]


def with_pixdim(raw_nii: bytes, pixdim: tuple[float, float, float], *, sform: bool) -> bytes:
    """An uncompressed NIfTI-1 whose header says other voxel sizes (and, without ``sform``, has no sform)."""
    header = bytearray(raw_nii[:348])
    header[80:92] = struct.pack("<3f", *pixdim)
    if not sform:
        header[254:256] = struct.pack("<h", 0)
    return bytes(header) + raw_nii[348:]


def gzip_bomb_nifti(dims=(2000, 2000, 2000), dtype=np.int16, mib: int = 256, tail: bytes = b"") -> bytes:
    """A valid-looking NIfTI header announcing a huge volume, followed by a long run of zeros (and ``tail``),
    gzip'd as one stream."""
    header = with_dims(nib.Nifti1Image(np.zeros((2, 2, 2), dtype), np.eye(4)).to_bytes(), dims)[:352]
    comp = zlib.compressobj(9, zlib.DEFLATED, 31)
    out = [comp.compress(header)]
    block = bytes(1 << 20)
    for _ in range(mib):  # 256 MiB of zeros, ~250 KiB compressed
        out.append(comp.compress(block))
    out.append(comp.compress(tail))
    out.append(comp.flush())
    return b"".join(out)


def gzip_of_zeros(mib: int = 256) -> bytes:
    comp = zlib.compressobj(9, zlib.DEFLATED, 31)
    block = bytes(1 << 20)
    return b"".join([*(comp.compress(block) for _ in range(mib)), comp.flush()])


def zip_with(entries: dict[str, bytes], *, symlink: str | None = None) -> bytes:
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, data in entries.items():
            zf.writestr(name, data)
        if symlink is not None:
            info = zipfile.ZipInfo(symlink)
            info.external_attr = 0o120777 << 16
            zf.writestr(info, "/etc/passwd")
    return buffer.getvalue()


def zip_bomb(mib: int = 200) -> bytes:
    buffer = io.BytesIO()
    with (
        zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED, compresslevel=9) as zf,
        zf.open("slice0001.dcm", "w", force_zip64=True) as fh,
    ):
        block = bytes(1 << 20)
        for _ in range(mib):
            fh.write(block)
    return buffer.getvalue()


def zip_of_small_zero_entries(entries: int = 300, entry_bytes: int = 1 << 20) -> bytes:
    """A zip bomb made of many entries of at most 1 MiB of zeros each (each ~1 KiB compressed)."""
    buffer = io.BytesIO()
    block = bytes(entry_bytes)
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED, compresslevel=9) as zf:
        for i in range(entries):
            zf.writestr(f"IM{i:04d}.dcm", block)
    return buffer.getvalue()


def png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def png_bomb(width: int = 60000, height: int = 60000) -> bytes:
    """A PNG whose header declares ``width x height`` greyscale pixels with a tiny compressed body."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    comp = zlib.compressobj(9)
    row = bytes(width + 1)
    body = b"".join(comp.compress(row) for _ in range(64)) + comp.flush()
    return b"\x89PNG\r\n\x1a\n" + png_chunk(b"IHDR", ihdr) + png_chunk(b"IDAT", body) + png_chunk(b"IEND", b"")


def png_image(width: int = 64, height: int = 48, colour=(200, 180, 160)) -> bytes:
    from PIL import Image

    buffer = io.BytesIO()
    Image.new("RGB", (width, height), colour).save(buffer, format="PNG")
    return buffer.getvalue()


def multipart(parts: list[tuple[str, str | None, bytes]], boundary: str = "XyZboundary123") -> tuple[bytes, str]:
    """A multipart/form-data body from ``(name, filename or None, data)`` parts and its content type."""
    chunks = []
    for name, filename, data in parts:
        disp = f'form-data; name="{name}"' + (f'; filename="{filename}"' if filename is not None else "")
        chunks.append(f"--{boundary}\r\nContent-Disposition: {disp}\r\n\r\n".encode() + data + b"\r\n")
    chunks.append(f"--{boundary}--\r\n".encode())
    return b"".join(chunks), f"multipart/form-data; boundary={boundary}"
