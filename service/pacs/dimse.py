"""DIMSE with pynetdicom: a C-STORE SCP that files incoming MR instances by series, and a C-STORE SCU.

Received instances are written to ``incoming_dir/<series hash>/<instance hash>.dcm`` (hashes, so no UID text
reaches a path) through a temporary name and an atomic rename, and only then counted in the state store; an
instance of a series that is no longer collecting (already processed) is acknowledged and dropped.
"""

from __future__ import annotations

import hashlib
import io
import logging
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pydicom
from pydicom.uid import (
    JPEG2000,
    DeflatedExplicitVRLittleEndian,
    ExplicitVRBigEndian,
    ExplicitVRLittleEndian,
    ImplicitVRLittleEndian,
    JPEG2000Lossless,
    JPEGBaseline8Bit,
    JPEGExtended12Bit,
    JPEGLossless,
    JPEGLosslessSV1,
    JPEGLSLossless,
    JPEGLSNearLossless,
    RLELossless,
)
from pynetdicom import AE, evt
from pynetdicom.sop_class import (  # type: ignore[attr-defined]  # generated at import time
    EnhancedMRImageStorage,
    LegacyConvertedEnhancedMRImageStorage,
    MRImageStorage,
    Verification,
)

from service.pacs.client import BridgeError
from service.pacs.state import StateStore, series_tag

log = logging.getLogger("piano_pacs")

MR_STORAGE = (MRImageStorage, EnhancedMRImageStorage, LegacyConvertedEnhancedMRImageStorage)
# Everything piano.io.dicom can decode.
TRANSFER_SYNTAXES = [
    ExplicitVRLittleEndian,
    ImplicitVRLittleEndian,
    DeflatedExplicitVRLittleEndian,
    ExplicitVRBigEndian,
    JPEG2000Lossless,
    JPEG2000,
    JPEGLSLossless,
    JPEGLSNearLossless,
    RLELossless,
    JPEGLosslessSV1,
    JPEGLossless,
    JPEGBaseline8Bit,
    JPEGExtended12Bit,
]
SUCCESS, PROCESSING_FAILURE, CANNOT_UNDERSTAND = 0x0000, 0x0110, 0xC000


def _hash(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()[:24]


class StoreReceiver:
    """The C-STORE SCP (``start`` serves in background threads until ``stop``)."""

    def __init__(self, incoming_dir: Path, state: StateStore, *, ae_title: str = "PIANO") -> None:
        self.incoming_dir = Path(incoming_dir)
        self.state = state
        self.ae = AE(ae_title=ae_title)
        for sop_class in MR_STORAGE:
            self.ae.add_supported_context(sop_class, TRANSFER_SYNTAXES)
        self.ae.add_supported_context(Verification)
        self._server: Any = None  # pynetdicom's ThreadedAssociationServer while serving

    def series_dir(self, series_uid: str) -> Path:
        return self.incoming_dir / series_tag(series_uid)

    def start(self, host: str, port: int) -> int:
        """Listen on ``host:port`` (port 0: any free port); returns the port."""
        self.incoming_dir.mkdir(parents=True, exist_ok=True)
        self._server = self.ae.start_server((host, port), block=False, evt_handlers=[(evt.EVT_C_STORE, self._on_store)])
        return int(self._server.server_address[1])

    def stop(self) -> None:
        if self._server is not None:
            self._server.shutdown()
            self._server = None

    def _on_store(self, event: evt.Event) -> int:
        try:
            ds = event.dataset
            series_uid, study_uid = str(ds.get("SeriesInstanceUID", "")), str(ds.get("StudyInstanceUID", ""))
            sop_uid = str(ds.get("SOPInstanceUID", ""))
        except Exception:  # an undecodable dataset is refused, whatever it contains
            return CANNOT_UNDERSTAND
        if not (series_uid and study_uid and sop_uid):
            return CANNOT_UNDERSTAND
        record = self.state.get(series_uid)
        if record is not None and record.status != "collecting":
            log.warning("series %s: instance received after the series was complete; dropped", record.tag)
            return SUCCESS
        directory = self.series_dir(series_uid)
        try:
            directory.mkdir(parents=True, exist_ok=True)
            final = directory / f"{_hash(sop_uid)}.dcm"
            temporary = final.with_suffix(".part")
            temporary.write_bytes(event.encoded_dataset())
            os.replace(temporary, final)
        except OSError as exc:
            log.error("series %s: cannot store a received instance: %s", series_tag(series_uid), type(exc).__name__)
            return PROCESSING_FAILURE
        if not self.state.add_instance(series_uid, study_uid, "dimse"):
            final.unlink(missing_ok=True)
        return SUCCESS


def send_instances(
    instances: Sequence[bytes],
    *,
    host: str,
    port: int,
    ae_title: str,
    calling_ae_title: str = "PIANO",
    timeout_s: float = 60.0,
) -> None:
    """C-STORE Part 10 files to ``ae_title`` at ``host:port``.

    Raises:
        BridgeError: (retryable) no association, or a status other than success / warning.
    """
    datasets = [pydicom.dcmread(io.BytesIO(data)) for data in instances]
    ae = AE(ae_title=calling_ae_title)
    ae.acse_timeout = ae.dimse_timeout = ae.network_timeout = timeout_s
    for ds in datasets:
        ae.add_requested_context(ds.SOPClassUID, ds.file_meta.TransferSyntaxUID)
    assoc = ae.associate(host, port, ae_title=ae_title)
    if not assoc.is_established:
        raise BridgeError("DIMSE: no association with the destination AE", retryable=True)
    try:
        for ds in datasets:
            status = assoc.send_c_store(ds)
            code = int(status.Status) if status and "Status" in status else None
            # 0x0000 success; 0xB000, 0xB007, 0xB006: warnings (stored, with coercion or similar).
            if code is None or not (code == SUCCESS or 0xB000 <= code <= 0xBFFF):
                shown = "no response" if code is None else f"status 0x{code:04X}"
                raise BridgeError(f"DIMSE C-STORE: {shown}", retryable=True)
    finally:
        assoc.release()
