"""The bridge's side of the piano-serve HTTP API: a series zip in, the DICOM SEG (and joints SR) of each hand out."""

from __future__ import annotations

import io
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass, field

import httpx


class BridgeError(Exception):
    """A failed step; ``retryable`` says whether trying again later may succeed.

    The message names the step, the HTTP status and the service's error code only: the service's
    ``detail`` can quote UIDs and is not kept.
    """

    def __init__(self, message: str, *, retryable: bool) -> None:
        super().__init__(message)
        self.retryable = retryable


def retryable_status(status: int) -> bool:
    """Statuses worth retrying: timeouts, rate limits, server errors (503 while models load or queues fill)."""
    return status in (408, 425, 429) or status >= 500


def http_error(step: str, response: httpx.Response) -> BridgeError:
    code = ""
    try:
        body = response.json()
        if isinstance(body, dict) and isinstance(body.get("error"), str):
            code = " " + body["error"][:64]
    except ValueError:
        pass
    return BridgeError(f"{step}: HTTP {response.status_code}{code}", retryable=retryable_status(response.status_code))


def series_zip(instances: Sequence[bytes]) -> bytes:
    """Part 10 files as an in-memory zip (stored: DICOM pixel data rarely deflates much)."""
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_STORED) as zf:
        for i, data in enumerate(instances):
            zf.writestr(f"series/{i:05d}.dcm", data)
    return buffer.getvalue()


@dataclass(frozen=True)
class InferenceResult:
    """A result's DICOM objects: the SEG of each hand and, when asked for, each hand's joints SR."""

    result_id: str
    segs: list[bytes]
    srs: list[bytes] = field(default_factory=list)

    @property
    def objects(self) -> list[bytes]:
        """What goes back to the PACS: the SEGs, then the SRs."""
        return [*self.segs, *self.srs]


class ServiceClient:
    """``POST /v1/mri`` with a zip, then ``GET`` every hand's ``seg_url`` (and ``sr_url`` with ``with_sr``)."""

    def __init__(
        self,
        base_url: str,
        *,
        api_key: str | None = None,
        timeout_s: float = 900.0,
        transport: httpx.BaseTransport | None = None,
        with_sr: bool = True,
    ) -> None:
        self.with_sr = with_sr
        headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self._http = httpx.Client(
            base_url=base_url.rstrip("/"),
            headers=headers,
            timeout=httpx.Timeout(timeout_s, connect=10.0),
            transport=transport,
        )

    def close(self) -> None:
        self._http.close()

    def infer_series(self, zip_bytes: bytes, series_uid: str) -> InferenceResult:
        """Run one series through the service; the SEG of each hand it found.

        Raises:
            BridgeError: connection problems and 408/429/5xx are retryable; other 4xx (the series cannot be
                used, no hand found) are not, and neither is a result without a SEG.
        """
        try:
            response = self._http.post(
                "/v1/mri",
                files={"file": ("series.zip", zip_bytes, "application/zip")},
                data={"series_uid": series_uid},
            )
        except httpx.HTTPError as exc:
            raise BridgeError(f"service: {type(exc).__name__}", retryable=True) from None
        if response.status_code != 200:
            raise http_error("service POST /v1/mri", response)
        return self._result(response, "service POST /v1/mri")

    def existing_result(self, result_id: str) -> InferenceResult | None:
        """The SEGs of a result made earlier (a retry after the PACS refused them), or None once the service
        has forgotten it (expired or deleted)."""
        try:
            response = self._http.get(f"/v1/results/{result_id}")
        except httpx.HTTPError as exc:
            raise BridgeError(f"service GET result: {type(exc).__name__}", retryable=True) from None
        if response.status_code == 404:
            return None
        if response.status_code != 200:
            raise http_error("service GET result", response)
        return self._result(response, "service GET result")

    def _result(self, response: httpx.Response, step: str) -> InferenceResult:
        try:
            doc = response.json()
            result_id = str(doc["id"])
            hands = list(doc.get("hands") or [])
        except (ValueError, KeyError, TypeError):
            raise BridgeError(f"{step}: unexpected answer", retryable=False) from None
        hands = [hand for hand in hands if isinstance(hand, dict)]
        urls = [hand.get("seg_url") for hand in hands]
        if not hands or not all(urls):
            raise BridgeError("service: the result has no DICOM SEG", retryable=False)
        # An SR is fetched where the result has one (results made before the service served SRs have none).
        sr_urls = [hand["sr_url"] for hand in hands if hand.get("sr_url")] if self.with_sr else []
        return InferenceResult(result_id, [self._get(url, "seg.dcm") for url in urls],
                               [self._get(url, "sr.dcm") for url in sr_urls])  # fmt: skip

    def _get(self, url: str, artifact: str) -> bytes:
        try:
            got = self._http.get(url)
        except httpx.HTTPError as exc:
            raise BridgeError(f"service GET {artifact}: {type(exc).__name__}", retryable=True) from None
        if got.status_code != 200:
            raise http_error(f"service GET {artifact}", got)
        return got.content
