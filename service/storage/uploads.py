"""Streaming multipart uploads with limits enforced while the bytes arrive.

The request body is read chunk by chunk straight from the ASGI channel and fed to python-multipart's
streaming parser; the ``file`` part goes to a temporary file, small text fields are kept in memory. The
limits hold before anything is buffered whole: total size (``Content-Length`` is checked first, the bytes
actually received are counted too), number of parts, header lines and header bytes per part, text field
size, the wait for each chunk (a client trickling bytes slower than that is cut off) and the time for the
whole body. Whatever happens, the temporary file is removed unless the caller took ownership of it.

Each spooled file is locked (``flock``) by the process that owns it for as long as it exists, so that a process
starting after a crash can tell the dead one's leftovers (patient data) from another live worker's uploads and
remove only those (:func:`sweep_orphan_uploads`).
"""

from __future__ import annotations

import asyncio
import contextlib
import fcntl
import os
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from python_multipart.multipart import MultipartParser, parse_options_header
from starlette.requests import Request

from service.config import Settings
from service.errors import ServiceError, bad_request, too_large

FILE_FIELD = "file"
UPLOAD_PREFIX, UPLOAD_SUFFIX = "upload-", ".part"


@dataclass
class Upload:
    """An uploaded file spooled to disk, plus the small form fields sent with it.

    ``filename`` is the client's name for the file; it may hold patient data, so it is never logged.
    Call :meth:`cleanup` (idempotent) when done; :func:`receive_upload` does it itself on any error.
    """

    path: Path
    size: int
    filename: str
    content_type: str
    fields: dict[str, str] = field(default_factory=dict)
    lock: object | None = field(default=None, repr=False)  # the open, flock'ed file (see the module docstring)

    def cleanup(self) -> None:
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()
        if self.lock is not None:
            self.lock.close()  # type: ignore[attr-defined]
            self.lock = None


def spool_bytes(settings: Settings, data: bytes) -> Path:
    """``data`` in a file of the upload folder (named as uploads are, so a crash's leftovers are swept alike),
    for a job that takes its input by path; the caller removes it."""
    settings.upload_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.NamedTemporaryFile(dir=settings.upload_dir, prefix=UPLOAD_PREFIX, suffix=UPLOAD_SUFFIX,
                                     delete=False) as out:  # fmt: skip
        out.write(data)
    return Path(out.name)


def sweep_orphan_uploads(upload_dir: Path) -> int:
    """Remove spooled uploads that no live process holds (left by a crash); returns how many went."""
    removed = 0
    for path in upload_dir.glob(f"{UPLOAD_PREFIX}*{UPLOAD_SUFFIX}"):
        try:
            with path.open("rb") as fh:
                fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
                path.unlink()
                removed += 1
        except (BlockingIOError, FileNotFoundError):  # a live upload, or gone meanwhile
            continue
    return removed


class _PartState:
    def __init__(self) -> None:
        self.headers: dict[str, str] = {}
        self.header_field = bytearray()
        self.header_value = bytearray()
        self.header_lines = 0
        self.header_bytes = 0
        self.name: str | None = None
        self.filename: str | None = None
        self.content_type = ""
        self.value = bytearray()


class _MultipartSink:
    """Callbacks for the streaming parser: enforce per-part limits, route data to the file or a field."""

    def __init__(self, settings: Settings, out: tempfile._TemporaryFileWrapper) -> None:
        self.settings = settings
        self.out = out
        self.parts = 0
        self.part: _PartState | None = None
        self.file_part: _PartState | None = None
        self.file_size = 0
        self.fields: dict[str, str] = {}
        self.ended = False
        self.error: ServiceError | None = None

    def callbacks(self) -> dict:
        return {
            "on_part_begin": self.on_part_begin,
            "on_header_field": self.on_header_field,
            "on_header_value": self.on_header_value,
            "on_header_end": self.on_header_end,
            "on_headers_finished": self.on_headers_finished,
            "on_part_data": self.on_part_data,
            "on_part_end": self.on_part_end,
            "on_end": self.on_end,
        }

    def _fail(self, error: ServiceError) -> None:
        self.error = error
        raise error

    def on_part_begin(self) -> None:
        self.parts += 1
        if self.parts > self.settings.max_parts:
            self._fail(bad_request("too_many_parts", f"more than {self.settings.max_parts} multipart parts"))
        self.part = _PartState()

    def _count_header_bytes(self, n: int) -> None:
        assert self.part is not None
        self.part.header_bytes += n
        if self.part.header_bytes > self.settings.max_header_bytes:
            self._fail(
                bad_request("header_too_large", f"multipart part headers exceed {self.settings.max_header_bytes} bytes")
            )

    def on_header_field(self, data: bytes, start: int, end: int) -> None:
        self._count_header_bytes(end - start)
        self.part.header_field += data[start:end]  # type: ignore[union-attr]

    def on_header_value(self, data: bytes, start: int, end: int) -> None:
        self._count_header_bytes(end - start)
        self.part.header_value += data[start:end]  # type: ignore[union-attr]

    def on_header_end(self) -> None:
        part = self.part
        assert part is not None
        part.header_lines += 1
        if part.header_lines > self.settings.max_part_headers:
            self._fail(
                bad_request("too_many_headers", f"more than {self.settings.max_part_headers} header lines in a part")
            )
        part.headers[part.header_field.decode("latin-1").strip().lower()] = part.header_value.decode("latin-1").strip()
        part.header_field.clear()
        part.header_value.clear()

    def on_headers_finished(self) -> None:
        part = self.part
        assert part is not None
        disposition, options = parse_options_header(part.headers.get("content-disposition", ""))
        if disposition != b"form-data" or b"name" not in options:
            self._fail(bad_request("invalid_multipart", "each part needs Content-Disposition: form-data; name=..."))
        part.name = options[b"name"].decode("utf-8", "replace")
        if b"filename" in options or part.name == FILE_FIELD:
            part.filename = options.get(b"filename", b"").decode("utf-8", "replace")
        part.content_type = part.headers.get("content-type", "")
        if part.name == FILE_FIELD:
            if self.file_part is not None:
                self._fail(bad_request("invalid_multipart", f"send exactly one {FILE_FIELD!r} part"))
            self.file_part = part

    def on_part_data(self, data: bytes, start: int, end: int) -> None:
        part = self.part
        assert part is not None
        if part is self.file_part:
            self.file_size += end - start
            self.out.write(data[start:end])
        elif part.filename is None:
            part.value += data[start:end]
            if len(part.value) > self.settings.max_field_bytes:
                self._fail(
                    bad_request(
                        "field_too_large", f"form field {part.name!r} exceeds {self.settings.max_field_bytes} bytes"
                    )
                )
        # Data of other file parts is ignored: only FILE_FIELD is read.

    def on_part_end(self) -> None:
        part = self.part
        if part is not None and part is not self.file_part and part.filename is None and part.name is not None:
            self.fields[part.name] = part.value.decode("utf-8", "replace")
        self.part = None

    def on_end(self) -> None:
        self.ended = True


def _parse_error(exc: Exception, settings: Settings) -> ServiceError:
    """The parser's own limits (a header line longer than allowed, too many header lines) in our terms."""
    message = str(exc)
    if "header size" in message:
        return bad_request("header_too_large", f"a multipart header line exceeds {settings.max_header_bytes} bytes")
    if "header count" in message:
        return bad_request("too_many_headers", f"more than {settings.max_part_headers} header lines in a part")
    return bad_request("invalid_multipart", f"malformed multipart body: {message}")


def _boundary(request: Request) -> bytes:
    content_type, options = parse_options_header(request.headers.get("content-type", ""))
    if content_type != b"multipart/form-data":
        raise ServiceError(415, "unsupported_media_type", f"send multipart/form-data with a {FILE_FIELD!r} part")
    boundary = options.get(b"boundary")
    if not boundary or len(boundary) > 200:
        raise bad_request("invalid_multipart", "multipart/form-data without a valid boundary")
    return boundary


async def receive_upload(request: Request, settings: Settings) -> Upload:
    """Read the request body into an :class:`Upload` (the ``file`` part on disk), enforcing every limit.

    Raises:
        ServiceError: 400 (malformed multipart, too many parts or header lines), 408 (too slow),
            413 (too large), 415 (not multipart), 422 (no file part); the temporary file is gone then.
    """
    boundary = _boundary(request)
    declared = request.headers.get("content-length")
    if declared is not None:
        try:
            declared_size = int(declared)
        except ValueError:
            raise bad_request("invalid_request", "Content-Length is not a number") from None
        if declared_size > settings.max_upload_bytes:
            raise too_large("payload_too_large", f"upload exceeds {settings.max_upload_bytes} bytes")
    settings.upload_dir.mkdir(parents=True, exist_ok=True)
    out = tempfile.NamedTemporaryFile(  # noqa: SIM115
        dir=settings.upload_dir, prefix=UPLOAD_PREFIX, suffix=UPLOAD_SUFFIX, delete=False
    )
    fcntl.flock(out.fileno(), fcntl.LOCK_EX)  # held until the file is removed
    path = Path(out.name)
    sink = _MultipartSink(settings, out)
    parser = MultipartParser(
        boundary,
        sink.callbacks(),  # type: ignore[arg-type]  # python-multipart types its callbacks as a TypedDict
        max_header_count=settings.max_part_headers + 1,  # our own counter fires first, with our message
        max_header_size=settings.max_header_bytes + 1,
    )
    received = 0
    deadline = time.monotonic() + settings.upload_timeout_s
    try:
        while True:
            wait = min(settings.upload_idle_timeout_s, deadline - time.monotonic())
            if wait <= 0:
                raise ServiceError(
                    408, "upload_timeout", f"the upload took longer than {settings.upload_timeout_s:g} s"
                )
            try:
                message = await asyncio.wait_for(request.receive(), timeout=wait)
            except TimeoutError:
                raise ServiceError(
                    408, "upload_timeout", f"no data for {settings.upload_idle_timeout_s:g} s; the upload is too slow"
                ) from None
            if message["type"] == "http.disconnect":
                raise bad_request("client_disconnected", "the client went away during the upload")
            chunk = message.get("body", b"")
            received += len(chunk)
            if received > settings.max_upload_bytes:
                raise too_large("payload_too_large", f"upload exceeds {settings.max_upload_bytes} bytes")
            if chunk:
                try:
                    parser.write(chunk)
                except ServiceError:
                    raise
                except Exception as exc:  # python-multipart's parse errors
                    raise sink.error or _parse_error(exc, settings) from None
            if not message.get("more_body", False):
                break
        if not sink.ended:
            raise bad_request("invalid_multipart", "the multipart body ends before its closing boundary")
        if sink.file_part is None:
            raise ServiceError(422, "missing_file", f"no {FILE_FIELD!r} part in the form")
        out.flush()
        return Upload(
            path=path,
            size=sink.file_size,
            filename=sink.file_part.filename or "",
            content_type=sink.file_part.content_type,
            fields=sink.fields,
            lock=out,
        )
    except BaseException:
        out.close()
        with contextlib.suppress(FileNotFoundError):
            os.unlink(path)
        raise
