"""A small DICOMweb client (QIDO-RS, WADO-RS, STOW-RS) on httpx, and the DICOMweb side of the bridge."""

from __future__ import annotations

import logging
import re
import uuid
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import httpx

from service.pacs.client import BridgeError, http_error, retryable_status

log = logging.getLogger("piano_pacs")

STUDY_UID, SERIES_UID, N_INSTANCES = "0020000D", "0020000E", "00201209"
_BOUNDARY = re.compile(r'boundary="?([^";]+)"?', re.IGNORECASE)


@dataclass(frozen=True)
class SeriesRef:
    study_uid: str
    series_uid: str
    instances: int


def _value(item: dict, tag: str) -> object | None:
    values = (item.get(tag) or {}).get("Value") or []
    return values[0] if values else None


def parse_multipart(body: bytes, content_type: str) -> list[bytes]:
    """The bodies of a ``multipart/related`` message (RFC 2046: parts are separated by CRLF--boundary)."""
    match = _BOUNDARY.search(content_type)
    if match is None:
        raise BridgeError("PACS WADO-RS: the answer is not multipart", retryable=False)
    delimiter = b"\r\n--" + match.group(1).encode()
    pieces = (b"\r\n" + body).split(delimiter)
    parts = []
    for piece in pieces[1:]:
        if piece.startswith(b"--"):
            break
        _headers, sep, content = piece.partition(b"\r\n\r\n")
        if sep:
            parts.append(content)
    return parts


def multipart_body(instances: Sequence[bytes]) -> tuple[bytes, str]:
    """A STOW-RS request body of Part 10 files and its Content-Type."""
    boundary = uuid.uuid4().hex
    chunks = []
    for data in instances:
        chunks += [f"--{boundary}\r\nContent-Type: application/dicom\r\n\r\n".encode(), data, b"\r\n"]
    chunks.append(f"--{boundary}--\r\n".encode())
    return b"".join(chunks), f'multipart/related; type="application/dicom"; boundary={boundary}'


class DicomWebClient:
    """QIDO-RS search for series, WADO-RS retrieval of a series, STOW-RS of instances."""

    def __init__(
        self,
        base_url: str,
        *,
        username: str | None = None,
        password: str | None = None,
        token: str | None = None,
        timeout_s: float = 120.0,
        max_series_bytes: int = 2 * 1024**3,
        transport: httpx.BaseTransport | None = None,
    ) -> None:
        auth = httpx.BasicAuth(username, password or "") if username else None
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self.max_series_bytes = max_series_bytes
        self._http = httpx.Client(
            base_url=base_url.rstrip("/"),
            auth=auth,
            headers=headers,
            timeout=httpx.Timeout(timeout_s, connect=10.0),
            transport=transport,
        )

    def close(self) -> None:
        self._http.close()

    def _get(self, step: str, url: str, **kwargs) -> httpx.Response:
        try:
            response = self._http.get(url, **kwargs)
        except httpx.HTTPError as exc:
            raise BridgeError(f"{step}: {type(exc).__name__}", retryable=True) from None
        if response.status_code not in (200, 204):
            raise http_error(step, response)
        return response

    def search_series(self, filters: dict[str, str], page_size: int = 100) -> Iterator[SeriesRef]:
        """Every series matching ``filters`` (QIDO-RS ``/series``, paged with limit/offset)."""
        offset = 0
        while True:
            params = {**filters, "includefield": N_INSTANCES, "limit": str(page_size), "offset": str(offset)}
            response = self._get("PACS QIDO-RS", "/series", params=params, headers={"Accept": "application/dicom+json"})
            items = response.json() if response.status_code == 200 and response.content else []
            for item in items:
                study, series = _value(item, STUDY_UID), _value(item, SERIES_UID)
                if study and series:
                    count = _value(item, N_INSTANCES)
                    yield SeriesRef(str(study), str(series), int(str(count)) if count else 1)
            if len(items) < page_size:
                return
            offset += len(items)

    def retrieve_series(self, study_uid: str, series_uid: str) -> list[bytes]:
        """The series' instances as Part 10 files (WADO-RS, streamed with a size limit)."""
        url = f"/studies/{study_uid}/series/{series_uid}"
        headers = {"Accept": 'multipart/related; type="application/dicom"; transfer-syntax=*'}
        try:
            with self._http.stream("GET", url, headers=headers) as response:
                if response.status_code != 200:
                    response.read()
                    raise http_error("PACS WADO-RS", response)
                chunks, size = [], 0
                for chunk in response.iter_bytes():
                    size += len(chunk)
                    if size > self.max_series_bytes:
                        raise BridgeError("PACS WADO-RS: the series exceeds max_series_bytes", retryable=False)
                    chunks.append(chunk)
                content_type = response.headers.get("content-type", "")
        except httpx.HTTPError as exc:
            raise BridgeError(f"PACS WADO-RS: {type(exc).__name__}", retryable=True) from None
        parts = parse_multipart(b"".join(chunks), content_type)
        if not parts:
            raise BridgeError("PACS WADO-RS: the series has no instances", retryable=True)
        return parts

    def store(self, instances: Sequence[bytes]) -> None:
        """STOW-RS the instances (to ``/studies``; the PACS files them by their Study Instance UID)."""
        body, content_type = multipart_body(instances)
        try:
            response = self._http.post(
                "/studies", content=body, headers={"Content-Type": content_type, "Accept": "application/dicom+json"}
            )
        except httpx.HTTPError as exc:
            raise BridgeError(f"PACS STOW-RS: {type(exc).__name__}", retryable=True) from None
        if response.status_code not in (200, 202):
            raise BridgeError(
                f"PACS STOW-RS: HTTP {response.status_code}", retryable=retryable_status(response.status_code)
            )
        failed: list[str] = []
        if response.content:
            try:
                failed = (response.json().get("00081198") or {}).get("Value") or []
            except (ValueError, AttributeError):
                failed = []
        if failed:
            raise BridgeError(f"PACS STOW-RS: {len(failed)} instance(s) refused", retryable=True)
