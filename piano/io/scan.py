"""A scan file of any kind the MRI pipeline takes, read into a :class:`~piano.io.volume.Volume`.

``.nii`` / ``.nii.gz`` through nibabel; ``.zip`` as a DICOM MR series (any folder layout inside;
:func:`piano.io.dicom.read_series_zip`); ``.dcm`` as one DICOM file (a multi-frame Enhanced MR image,
:func:`piano.io.dicom.read_dicom_file`). DICOM's LPS patient frame becomes the same world RAS mm as NIfTI's.
"""

from __future__ import annotations

from pathlib import Path

from piano.errors import InvalidInputError
from piano.io.volume import Volume

SUFFIXES = (".nii", ".nii.gz", ".zip", ".dcm")


def scan_stem(path: str | Path) -> str:
    """The file's name without its scan suffix (``hand.nii.gz`` -> ``hand``, ``series.zip`` -> ``series``)."""
    name = Path(path).name
    for suffix in sorted(SUFFIXES, key=len, reverse=True):  # .nii.gz before .nii
        if name.lower().endswith(suffix):
            return name[: -len(suffix)]
    return name


def read_scan(path: str | Path) -> Volume:
    """The volume of a NIfTI file, a zip of one DICOM MR series, or one DICOM file.

    Raises:
        InvalidInputError: an unknown suffix (``unsupported_format``), or the reader's own codes (unreadable
            NIfTI, a zip with no or several MR series, uneven slices, ...).
    """
    name = Path(path).name.lower()
    if name.endswith((".nii", ".nii.gz")):
        return Volume.from_nifti(path)
    from piano.io import dicom

    if name.endswith(".zip"):
        return dicom.read_series_zip(path)
    if name.endswith(".dcm"):
        return dicom.read_dicom_file(path)[0]
    raise InvalidInputError(
        f"{Path(path).name}: not a scan this reads (NIfTI .nii/.nii.gz, a DICOM series .zip, a DICOM .dcm)",
        code="unsupported_format",
    )
