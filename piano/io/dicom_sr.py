"""The 25 PIANO joints of an MRI result as a DICOM Structured Report (TID 1500 Measurement Report, highdicom).

One Comprehensive 3D SR per hand, in the source series' study and Frame of Reference. Each joint is one
TID 1410 measurement group whose image region is a 3D point (SCOORD3D ``POINT`` in the patient frame, LPS mm,
geometric purpose DCM ``111010`` "Center"), with:

* Tracking Identifier: the PIANO joint name (``carpal``, ``met1``, ``pro1``, ..., ``dis5_end``) and a new UID;
* Finding Type: SCT ``711101009`` "Anatomical point";
* Finding Site: the anatomic region of the bone that starts at the joint (the codes of
  :mod:`piano.io.dicom_seg`; fingertips: their digit), with laterality SCT ``24028007`` / ``7771000``.

With the joints' uncertainty (an MRI result's ``joint_sigma_mm``), each group carries one measurement: SCT
``386136009`` "Standard Deviation" of the joint's position per axis, in mm (UCUM ``mm``; the root mean square of
the three axes' standard deviations). Evidence: the source series (and the SEG when given).
"""

from __future__ import annotations

from collections.abc import Sequence

import highdicom as hd
import numpy as np
from pydicom.dataset import Dataset
from pydicom.sr.codedict import codes

import piano
from piano.errors import InvalidInputError
from piano.io.dicom import DicomSource
from piano.io.dicom_seg import BONE_CODINGS, LATERALITY, MANUFACTURER, MODEL_NAME, REGION_DIGIT, with_type2

SR_SERIES_NUMBER = 9802
SR_SERIES_DESCRIPTION = "PIANO hand joints (research use)"
RAS_TO_LPS = np.diag([-1.0, -1.0, 1.0])


def _finding_site(joint_name: str, side: str | None) -> hd.sr.FindingSite:
    # A joint is where its bone starts; a fingertip (``dis<k>_end``) lies on its digit.
    by_name = {coding.tracking_id: coding.anatomic_region for coding in BONE_CODINGS}
    region = REGION_DIGIT[int(joint_name[3])] if joint_name.endswith("_end") else by_name[joint_name]
    laterality = LATERALITY.get(side or "")
    return hd.sr.FindingSite(anatomic_location=region, laterality=laterality)


def build_joints_sr(
    source: DicomSource,
    joints_mm: np.ndarray,
    joint_names: Sequence[str],
    *,
    side: str | None = None,
    seg: Dataset | None = None,
    sigma_mm: np.ndarray | None = None,
    series_number: int = SR_SERIES_NUMBER,
) -> Dataset:
    """A TID 1500 SR with the joints as 3D points.

    Args:
        source: the source series (:func:`piano.io.dicom.read_dicom_zip`).
        joints_mm: ``[25, 3]`` joint positions in the world RAS mm frame of the volume read from ``source``
            (the result's ``position_mm``).
        joint_names: the 25 PIANO joint names, in the same order.
        side: "left" / "right" for the laterality of the finding sites.
        seg: the SEG of the same result, added to the evidence.
        sigma_mm: ``[25, 3]`` each joint's standard deviation per world axis (mm), if known.

    Raises:
        InvalidInputError: ``bad_joints`` for a wrong shape, non-finite values or names.
    """
    joints = np.asarray(joints_mm, dtype=np.float64)
    names = list(joint_names)
    if joints.ndim != 2 or joints.shape[1] != 3 or joints.shape[0] != len(names) or not np.all(np.isfinite(joints)):
        raise InvalidInputError("joints must be finite [N, 3] positions with one name each", code="bad_joints")
    frame = source.frame_of_reference_uid
    spread = _joint_spread(sigma_mm, len(names))
    groups = []
    for j, (name, position) in enumerate(zip(names, joints @ RAS_TO_LPS.T, strict=True)):
        if name.removesuffix("_end") not in {c.tracking_id for c in BONE_CODINGS}:
            raise InvalidInputError(f"unknown joint name {name!r}", code="bad_joints")
        groups.append(
            hd.sr.PlanarROIMeasurementsAndQualitativeEvaluations(
                tracking_identifier=hd.sr.TrackingIdentifier(uid=hd.UID(), identifier=name),
                referenced_region=hd.sr.ImageRegion3D(
                    graphic_type=hd.sr.GraphicTypeValues3D.POINT,
                    graphic_data=position.reshape(1, 3),
                    frame_of_reference_uid=frame,
                ),
                finding_type=codes.SCT.AnatomicalPoint,
                finding_sites=[_finding_site(name, side)],
                geometric_purpose=codes.DCM.Center,
                measurements=None if spread is None else [_spread_measurement(spread[j])],
            )
        )
    observer = hd.sr.ObserverContext(
        observer_type=codes.DCM.Device,
        observer_identifying_attributes=hd.sr.DeviceObserverIdentifyingAttributes(
            uid=hd.UID(), name="piano-serve", manufacturer_name=MANUFACTURER, model_name=MODEL_NAME
        ),
    )
    report = hd.sr.MeasurementReport(
        observation_context=hd.sr.ObservationContext(observer_device_context=observer),
        procedure_reported=codes.SCT.ImagingProcedure,
        imaging_measurements=groups,
    )
    # As for the SEG, an anonymised source without Type 2 patient/study attributes gets them empty.
    evidence = [with_type2(ds) for ds in source.datasets] + ([seg] if seg is not None else [])
    return hd.sr.Comprehensive3DSR(
        evidence=evidence,
        content=report,
        series_instance_uid=hd.UID(),
        series_number=series_number,
        sop_instance_uid=hd.UID(),
        instance_number=1,
        manufacturer=MANUFACTURER,
        manufacturer_model_name=MODEL_NAME,
        is_complete=True,
        software_versions=piano.__version__,
        series_description=SR_SERIES_DESCRIPTION,
    )


def _spread_measurement(value: float) -> hd.sr.Measurement:
    return hd.sr.Measurement(name=codes.SCT.StandardDeviation, value=float(value), unit=codes.UCUM.Millimeter)


def _joint_spread(sigma_mm: np.ndarray | None, n: int) -> np.ndarray | None:
    """``[n]`` the root mean square of each joint's per-axis standard deviations, or None."""
    if sigma_mm is None:
        return None
    sigma = np.asarray(sigma_mm, dtype=np.float64)
    if sigma.shape != (n, 3) or not np.all(np.isfinite(sigma)) or np.any(sigma < 0):
        raise InvalidInputError("joint sigmas must be finite, non-negative [N, 3] values", code="bad_joints")
    return np.sqrt(np.mean(sigma**2, axis=1))


def sigmas_from_sr(sr: Dataset) -> dict[str, float]:
    """Joint name -> the standard deviation (mm) an SR made by :func:`build_joints_sr` gives it (joints
    without one are left out)."""
    out = {}
    for item in _measurement_groups(sr):
        name = _tracking_id(item)
        for child in item.ContentSequence:
            coded = child.ValueType == "NUM" and child.ConceptNameCodeSequence[0].CodeValue == "386136009"
            if name is not None and coded:
                out[name] = float(child.MeasuredValueSequence[0].NumericValue)
    return out


def _measurement_groups(sr: Dataset) -> list[Dataset]:
    return [item for group in sr.ContentSequence if group.ConceptNameCodeSequence[0].CodeValue == "126010"
            for item in group.ContentSequence]  # fmt: skip


def _tracking_id(item: Dataset) -> str | None:
    for child in item.ContentSequence:
        if child.ConceptNameCodeSequence[0].CodeValue == "112039":  # Tracking Identifier
            return str(child.TextValue)
    return None


def joints_from_sr(sr: Dataset) -> dict[str, np.ndarray]:
    """Joint name -> world RAS mm position, read back from an SR made by :func:`build_joints_sr`."""
    out = {}
    for item in _measurement_groups(sr):  # "Imaging Measurements"
        name = _tracking_id(item)
        for child in item.ContentSequence:
            if child.ValueType == "SCOORD3D" and name is not None:
                out[name] = RAS_TO_LPS @ np.asarray(child.GraphicData, dtype=np.float64).reshape(-1, 3)[0]
    return out
