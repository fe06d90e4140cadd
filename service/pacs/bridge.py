"""The bridge loop: series from the PACS -> piano-serve -> DICOM SEG and SR back to the PACS, one series at a time.

:class:`Bridge` holds what both modes share (claiming due series from the state store, running them through
the service, recording success or a retryable / permanent failure); :class:`DicomWebBridge` and
:class:`DimseBridge` add how series are found, fetched and how the SEG and SR go back.
"""

from __future__ import annotations

import io
import logging
import shutil
import threading
import time
from pathlib import Path

import pydicom

from service.pacs.client import BridgeError, ServiceClient, series_zip
from service.pacs.config import PacsSettings
from service.pacs.dicomweb import DicomWebClient
from service.pacs.state import RetryPolicy, SeriesRecord, StateStore, series_tag

log = logging.getLogger("piano_pacs")


def _sop_uid(data: bytes) -> str:
    return str(pydicom.dcmread(io.BytesIO(data), stop_before_pixels=True).SOPInstanceUID)


class Bridge:
    """Shared processing; subclasses implement :meth:`discover`, :meth:`fetch` and :meth:`deliver`."""

    origin = "bridge"

    def __init__(self, settings: PacsSettings, state: StateStore, service: ServiceClient) -> None:
        self.settings = settings
        self.state = state
        self.service = service

    # -- to implement ------------------------------------------------------------------------------------------

    def discover(self) -> None:
        """Find new series / instances and mark complete ones pending."""

    def fetch(self, record: SeriesRecord) -> list[bytes]:
        raise NotImplementedError

    def deliver(self, record: SeriesRecord, objects: list[bytes]) -> None:
        raise NotImplementedError

    def finished(self, record: SeriesRecord) -> None:
        """Called once a series is done (or failed for good): drop what was kept for it."""

    # -- shared ------------------------------------------------------------------------------------------------

    def process(self, record: SeriesRecord) -> str:
        """Run one claimed series; returns its new status."""
        start = time.monotonic()
        try:
            # A result made by an earlier attempt (whose SEG the PACS did not take) is reused while the service
            # keeps it: no second inference for one series.
            result = self.service.existing_result(record.result_id) if record.result_id else None
            if result is None:
                result = self.service.infer_series(series_zip(self.fetch(record)), record.series_uid)
                self.state.note_result(record.series_uid, result.result_id)
            self.deliver(record, result.objects)
            self.state.succeed(record.series_uid, result.result_id, [_sop_uid(s) for s in result.objects])
        except BridgeError as exc:
            status = self.state.fail(record.series_uid, str(exc), retryable=exc.retryable)
            log.warning("series %s: attempt %d failed, now %s: %s", record.tag, record.attempts, status, exc)
        except Exception as exc:  # an unexpected failure must not stop the bridge; retried within max_attempts
            status = self.state.fail(record.series_uid, f"internal error: {type(exc).__name__}", retryable=True)
            log.error(
                "series %s: attempt %d failed, now %s: internal error %s",
                record.tag,
                record.attempts,
                status,
                type(exc).__name__,
            )
            log.debug("internal error details", exc_info=True)
        else:
            status = "done"
            log.info(
                "series %s: done in %.1f s, %d SEG(s) and %d SR(s) stored",
                record.tag,
                time.monotonic() - start,
                len(result.segs),
                len(result.srs),
            )
        if status in ("done", "failed"):
            self.finished(record)
        return status

    def process_due(self, limit: int | None = None) -> int:
        """Process every series that is due now (or ``limit`` of them); returns how many were tried."""
        done = 0
        while limit is None or done < limit:
            record = self.state.claim()
            if record is None:
                break
            self.process(record)
            done += 1
        return done

    def run_once(self) -> int:
        self.discover()
        return self.process_due()

    def run_forever(self, stop: threading.Event) -> None:
        recovered = self.state.recover()
        if recovered:
            log.info("%d series interrupted by the last stop are pending again", recovered)
        while not stop.is_set():
            try:
                self.run_once()
            except Exception as exc:  # keep polling after any failure of one round
                log.error("bridge round failed: %s", type(exc).__name__)
                log.debug("round failure details", exc_info=True)
            stop.wait(self.settings.poll_interval_s)

    def close(self) -> None:
        self.service.close()
        self.state.close()


class DicomWebBridge(Bridge):
    """QIDO-RS polling, WADO-RS fetch, STOW-RS of the SEGs."""

    origin = "dicomweb"

    def __init__(self, settings: PacsSettings, state: StateStore, service: ServiceClient, pacs: DicomWebClient) -> None:
        super().__init__(settings, state, service)
        self.pacs = pacs

    def discover(self) -> None:
        try:
            for ref in self.pacs.search_series(self.settings.qido_filters, self.settings.qido_page_size):
                self.state.observe(ref.series_uid, ref.study_uid, self.origin, ref.instances)
        except BridgeError as exc:
            log.warning("QIDO-RS poll failed: %s", exc)
        promoted = self.state.promote_stable(self.settings.series_stable_s)
        if promoted:
            log.info("%d series complete and queued", promoted)

    def fetch(self, record: SeriesRecord) -> list[bytes]:
        return self.pacs.retrieve_series(record.study_uid, record.series_uid)

    def deliver(self, record: SeriesRecord, objects: list[bytes]) -> None:
        self.pacs.store(objects)

    def close(self) -> None:
        self.pacs.close()
        super().close()


class DimseBridge(Bridge):
    """A C-STORE SCP collects series on disk; the SEGs go to the destination AE by C-STORE."""

    origin = "dimse"

    def __init__(self, settings: PacsSettings, state: StateStore, service: ServiceClient) -> None:
        from service.pacs.dimse import StoreReceiver

        super().__init__(settings, state, service)
        self.receiver = StoreReceiver(settings.incoming_dir, state, ae_title=settings.ae_title)

    def start(self) -> None:
        self.receiver.start(self.settings.bind_host, self.settings.port)

    def discover(self) -> None:
        promoted = self.state.promote_stable(self.settings.series_stable_s)
        if promoted:
            log.info("%d series complete and queued", promoted)

    def fetch(self, record: SeriesRecord) -> list[bytes]:
        files = sorted(self.receiver.series_dir(record.series_uid).glob("*.dcm"))
        if not files:
            raise BridgeError("DIMSE: no received instances on disk for the series", retryable=False)
        return [f.read_bytes() for f in files]

    def deliver(self, record: SeriesRecord, objects: list[bytes]) -> None:
        from service.pacs.dimse import send_instances

        send_instances(
            objects,
            host=self.settings.destination_host,
            port=self.settings.destination_port,
            ae_title=self.settings.destination_ae_title,
            calling_ae_title=self.settings.ae_title,
            timeout_s=self.settings.dimse_timeout_s,
        )

    def finished(self, record: SeriesRecord) -> None:
        directory: Path = self.receiver.series_dir(record.series_uid)
        shutil.rmtree(directory, ignore_errors=True)
        log.debug("series %s: received files removed", series_tag(record.series_uid))

    def close(self) -> None:
        self.receiver.stop()
        super().close()


def make_bridge(settings: PacsSettings) -> Bridge:
    """The bridge for ``settings.mode`` with its state store and clients."""
    policy = RetryPolicy(settings.max_attempts, settings.backoff_base_s, settings.backoff_max_s)
    state = StateStore(settings.state_db, policy)
    key = settings.service_api_key.get_secret_value() if settings.service_api_key else None
    service = ServiceClient(
        settings.service_url, api_key=key, timeout_s=settings.service_timeout_s, with_sr=settings.send_sr
    )
    if settings.mode == "dimse":
        return DimseBridge(settings, state, service)
    pacs = DicomWebClient(
        settings.dicomweb_url,
        username=settings.dicomweb_username,
        password=settings.dicomweb_password.get_secret_value() if settings.dicomweb_password else None,
        token=settings.dicomweb_token.get_secret_value() if settings.dicomweb_token else None,
        timeout_s=settings.dicomweb_timeout_s,
        max_series_bytes=settings.max_series_bytes,
    )
    return DicomWebBridge(settings, state, service, pacs)
