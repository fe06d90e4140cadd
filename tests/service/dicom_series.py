"""Test helper: a :class:`~piano.io.volume.Volume` written as a real DICOM MR series (MR Image Storage).

Slice ``k`` of the volume becomes one instance whose pixel ``(row r, column c)`` is ``data[c, r, k]``; its
Image Position (Patient) is the world position of voxel ``(0, 0, k)`` and its Image Orientation (Patient) the
directions of the affine's first two columns, both converted from the volume's RAS world to DICOM's LPS.
So reading the series back (:func:`piano.io.dicom.read_dicom_zip`) must give the volume's own affine when
the affine is right-handed (slices then already run along the slice normal) and the same grid with the slice
axis reversed otherwise.
"""

from __future__ import annotations

import io
import zipfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pydicom
from pydicom.dataset import Dataset, FileDataset, FileMetaDataset
from pydicom.uid import ExplicitVRLittleEndian, MRImageStorage, generate_uid

from piano.io.volume import Volume

LPS = np.diag([-1.0, -1.0, 1.0, 1.0])


def series_datasets(
    volume: Volume,
    *,
    study_uid: str | None = None,
    series_uid: str | None = None,
    frame_of_reference_uid: str | None = None,
    series_number: int = 7,
    slope: float = 1.0,
    intercept: float = 0.0,
    patient_name: str = "Test^Hand",
    patient_id: str = "PIANO-TEST-1",
) -> list[FileDataset]:
    """One MR Image Storage dataset per slice (uncompressed, int16 stored values)."""
    affine = LPS @ volume.affine
    col0, col1 = affine[:3, 0], affine[:3, 1]
    if abs(float(col0 @ col1)) > 1e-6 * np.linalg.norm(col0) * np.linalg.norm(col1):
        raise ValueError("DICOM slices need orthogonal in-plane axes")
    row_dir = col0 / np.linalg.norm(col0)
    col_dir = col1 / np.linalg.norm(col1)
    spacing = (float(np.linalg.norm(col1)), float(np.linalg.norm(col0)))  # (between rows, between columns)
    stored = np.rint((np.asarray(volume.data, dtype=np.float64) - intercept) / slope)
    if stored.min() < -32768 or stored.max() > 32767:
        raise ValueError("values do not fit int16 with this slope/intercept")
    stored = stored.astype(np.int16)
    study_uid = study_uid or generate_uid()
    series_uid = series_uid or generate_uid()
    frame_of_reference_uid = frame_of_reference_uid or generate_uid()
    thickness = float(np.linalg.norm(affine[:3, 2]))
    out = []
    for k in range(volume.shape[2]):
        meta = FileMetaDataset()
        meta.MediaStorageSOPClassUID = MRImageStorage
        meta.MediaStorageSOPInstanceUID = generate_uid()
        meta.TransferSyntaxUID = ExplicitVRLittleEndian
        ds = FileDataset(None, Dataset(), file_meta=meta, preamble=b"\0" * 128)
        ds.SpecificCharacterSet = "ISO_IR 100"
        ds.SOPClassUID = MRImageStorage
        ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
        ds.ImageType = ["ORIGINAL", "PRIMARY", "M", "NONE"]
        ds.StudyDate = ds.SeriesDate = ds.ContentDate = "20240102"
        ds.StudyTime = ds.SeriesTime = ds.ContentTime = "101500"
        ds.AccessionNumber = "A1"
        ds.Modality = "MR"
        ds.Manufacturer = "piano-serve tests"
        ds.ReferringPhysicianName = ""
        ds.StudyDescription = "hand"
        ds.SeriesDescription = "synthetic hand"
        ds.PatientName = patient_name
        ds.PatientID = patient_id
        ds.PatientBirthDate = "19800101"
        ds.PatientSex = "O"
        ds.BodyPartExamined = "HAND"
        ds.Laterality = "R"
        ds.PatientPosition = "HFS"
        ds.ScanningSequence = "GR"
        ds.SequenceVariant = "SP"
        ds.ScanOptions = ""
        ds.MRAcquisitionType = "3D"
        ds.RepetitionTime = "20"
        ds.EchoTime = "5"
        ds.EchoTrainLength = "1"
        ds.MagneticFieldStrength = "3"
        ds.SliceThickness = f"{thickness:.6g}"
        ds.StudyInstanceUID = study_uid
        ds.SeriesInstanceUID = series_uid
        ds.StudyID = "1"
        ds.SeriesNumber = series_number
        ds.InstanceNumber = k + 1
        ds.ImagePositionPatient = [f"{v:.6f}" for v in affine[:3] @ np.array([0.0, 0.0, k, 1.0])]
        ds.ImageOrientationPatient = [f"{v:.8f}" for v in (*row_dir, *col_dir)]
        ds.FrameOfReferenceUID = frame_of_reference_uid
        ds.PositionReferenceIndicator = ""
        ds.SamplesPerPixel = 1
        ds.PhotometricInterpretation = "MONOCHROME2"
        ds.Rows = volume.shape[1]
        ds.Columns = volume.shape[0]
        ds.PixelSpacing = [f"{spacing[0]:.8f}", f"{spacing[1]:.8f}"]
        ds.BitsAllocated = 16
        ds.BitsStored = 16
        ds.HighBit = 15
        ds.PixelRepresentation = 1
        ds.WindowCenter = f"{(float(volume.data.min()) + float(volume.data.max())) / 2:.6g}"
        ds.WindowWidth = f"{max(float(volume.data.max()) - float(volume.data.min()), 1.0):.6g}"
        if slope != 1.0 or intercept != 0.0:
            ds.RescaleSlope = f"{slope:.8g}"
            ds.RescaleIntercept = f"{intercept:.8g}"
        ds.PixelData = np.ascontiguousarray(stored[:, :, k].T).tobytes()
        out.append(ds)
    return out


# Type 2 attributes (present, may be empty) that anonymised exports often leave out altogether.
ANONYMISED_AWAY = (
    "PatientName",
    "PatientID",
    "PatientBirthDate",
    "PatientSex",
    "StudyDate",
    "StudyTime",
    "StudyID",
    "AccessionNumber",
    "ReferringPhysicianName",
)


def anonymised(datasets: list[FileDataset]) -> list[FileDataset]:
    """The datasets with :data:`ANONYMISED_AWAY` deleted (in place), as an anonymiser may export them."""
    for ds in datasets:
        for name in ANONYMISED_AWAY:
            del ds[name]
    return datasets


def encode(ds: Dataset) -> bytes:
    """A dataset as the bytes of a DICOM Part 10 file."""
    buffer = io.BytesIO()
    ds.save_as(buffer, enforce_file_format=True)
    return buffer.getvalue()


def write_zip(path: Path, files: Sequence[tuple[str, bytes]]) -> Path:
    """A zip of ``(name, bytes)`` entries (deflated)."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, data in files:
            zf.writestr(name, data)
    return path


def series_zip(
    path: Path, datasets: Sequence[Dataset], *, shuffle_seed: int | None = 0, folder: str = "DICOM/S1"
) -> Path:
    """The datasets as a zip of Part 10 files, in shuffled order inside a folder (as exported by PACS tools)."""
    order = list(range(len(datasets)))
    if shuffle_seed is not None:
        np.random.default_rng(shuffle_seed).shuffle(order)
    return write_zip(path, [(f"{folder}/IM{i:04d}", encode(datasets[i])) for i in order])


def read_back(data: bytes) -> Dataset:
    return pydicom.dcmread(io.BytesIO(data))
