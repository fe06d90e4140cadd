"""uvicorn's httptools protocol with a bound on the request head (URL + header lines) in size and in time.

uvicorn limits the head only with its h11 parser; with httptools a client could send header lines without end,
or one header line that never ends, and the server would keep it all in memory (httptools joins the pieces of an
unfinished line over and over, so it costs CPU too). This subclass counts the head as it arrives: finished lines
as they are parsed, and every chunk that ends with the head still open. Past the limit it answers 431
``{"error": "request_header_too_large", ...}`` and closes the connection. A head must also arrive within
``head_timeout_s`` of the connection opening (or of its first byte on a kept-alive connection), else 408
``{"error": "request_timeout", ...}``, so slow clients cannot hold connections open forever.
"""

from __future__ import annotations

import asyncio
import json

from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol


class _HeadTooLarge(Exception):
    pass


class BoundedHttpToolsProtocol(HttpToolsProtocol):
    """``HttpToolsProtocol`` refusing request heads over ``max_head_bytes`` / ``max_header_lines`` or slower than
    ``head_timeout_s``."""

    max_head_bytes = 64 * 1024
    max_header_lines = 128
    head_timeout_s = 5.0

    _refused = False
    _head_bytes = 0  # URL and finished header lines of the current head
    _head_chunks = 0  # bytes of the chunks that ended inside the current head
    _head_open = True  # a new connection is waiting for its first head
    _head_started = False
    _head_timer: asyncio.TimerHandle | None = None

    @classmethod
    def with_limits(
        cls, max_head_bytes: int, max_header_lines: int, head_timeout_s: float = 5.0
    ) -> type[BoundedHttpToolsProtocol]:
        return type(
            "ConfiguredHttpToolsProtocol",
            (cls,),
            {"max_head_bytes": max_head_bytes, "max_header_lines": max_header_lines, "head_timeout_s": head_timeout_s},
        )

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._arm_head_timer()

    def connection_lost(self, exc: Exception | None) -> None:
        self._cancel_head_timer()
        super().connection_lost(exc)

    def data_received(self, data: bytes) -> None:
        if self._refused:
            return
        super().data_received(data)
        if self._head_open and self._head_started and not self._refused:
            # The whole chunk went into a head that is still unfinished (an endless line is never "parsed").
            self._head_chunks += len(data)
            if self._head_chunks > self.max_head_bytes:
                self._answer_and_close(431, "request_header_too_large", self._too_large_detail())

    def on_message_begin(self) -> None:
        super().on_message_begin()
        self._head_bytes = self._head_chunks = 0
        self._head_open = self._head_started = True
        if self._head_timer is None:
            self._arm_head_timer()

    def on_url(self, url: bytes) -> None:
        self._count(len(url))
        super().on_url(url)

    def on_header(self, name: bytes, value: bytes) -> None:
        self._count(len(name) + len(value) + 4)
        if len(self.headers) >= self.max_header_lines:
            self._refuse(f"more than {self.max_header_lines} header lines")
        super().on_header(name, value)

    def on_headers_complete(self) -> None:
        self._head_open = False
        self._cancel_head_timer()
        super().on_headers_complete()

    def _too_large_detail(self) -> str:
        return f"the request head exceeds {self.max_head_bytes} bytes"

    def _count(self, n: int) -> None:
        self._head_bytes += n
        if self._head_bytes > self.max_head_bytes:
            self._refuse(self._too_large_detail())

    def _arm_head_timer(self) -> None:
        self._cancel_head_timer()
        self._head_timer = self.loop.call_later(self.head_timeout_s, self._head_timed_out)

    def _cancel_head_timer(self) -> None:
        if self._head_timer is not None:
            self._head_timer.cancel()
            self._head_timer = None

    def _head_timed_out(self) -> None:
        self._head_timer = None
        if self._refused or not self._head_open or self.transport.is_closing():
            return
        if self._head_started:
            detail = f"the request head did not arrive within {self.head_timeout_s:g} s"
            self._answer_and_close(408, "request_timeout", detail)
        else:  # nothing sent at all: there is no request to answer
            self._refused = True
            self.transport.close()

    def _answer_and_close(self, status: int, code: str, detail: str) -> None:
        """Answer once with a JSON error and close; later data is ignored."""
        if self._refused:
            return
        self._refused = True
        self._cancel_head_timer()
        reason = {408: b"Request Timeout", 431: b"Request Header Fields Too Large"}[status]
        body = json.dumps({"error": code, "detail": detail}).encode()
        self.transport.write(
            b"HTTP/1.1 %d %s\r\ncontent-type: application/json\r\ncontent-length: %d\r\nconnection: close\r\n\r\n"
            % (status, reason, len(body))
            + body
        )
        self.transport.close()

    def _refuse(self, detail: str) -> None:
        """Answer 431 and stop the parser (its error path then does nothing more)."""
        self._answer_and_close(431, "request_header_too_large", detail)
        raise _HeadTooLarge(detail)

    def send_400_response(self, msg: str) -> None:
        if not self._refused:  # after our 431 the connection is closing: nothing more to say
            super().send_400_response(msg)
