"""Size and time limits on request bodies other than uploads (JSON for /v1/layer, anything sent elsewhere).

Uploads (``POST /v1/mri``, ``POST /v1/rgb``) are read by :mod:`service.storage.uploads`, which enforces its own
limits while streaming. Every other body passes through this middleware: at most ``max_json_bytes``, each
chunk within ``upload_idle_timeout_s`` and the whole body within ``upload_timeout_s``, so a client can neither
make the service buffer an endless JSON body nor hold a request open by trickling one.
"""

from __future__ import annotations

import asyncio
import time

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.config import Settings
from service.errors import ServiceError

UPLOAD_PATHS = frozenset({"/v1/mri", "/v1/rgb"})


class BodyLimitMiddleware:
    """Bounds non-upload request bodies in size and time (413 / 408 JSON errors through the app's handlers)."""

    def __init__(self, app: ASGIApp, settings: Settings) -> None:
        self.app = app
        self.settings = settings

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope.get("path") in UPLOAD_PATHS:
            await self.app(scope, receive, send)
            return
        settings = self.settings
        for name, value in scope.get("headers", ()):
            if name == b"content-length" and value.isdigit() and int(value) > settings.max_json_bytes:
                await _reject(send, 413, "payload_too_large", f"request body over {settings.max_json_bytes} bytes")
                return
        received = 0
        deadline = time.monotonic() + settings.upload_timeout_s
        responded = False

        async def refuse(status: int, code: str, detail: str) -> None:
            # Answer here and now: the framework would turn an error raised while it reads the body into a
            # generic 400. What the app sends afterwards is dropped.
            nonlocal responded
            if not responded:
                responded = True
                await _reject(send, status, code, detail)
            raise ServiceError(status, code, detail)

        async def bounded_receive() -> Message:
            nonlocal received
            wait = min(settings.upload_idle_timeout_s, deadline - time.monotonic())
            if wait <= 0:
                await refuse(408, "request_timeout", "the request body took too long")
            try:
                message = await asyncio.wait_for(receive(), timeout=wait)
            except TimeoutError:
                await refuse(408, "request_timeout", "the request body arrives too slowly")
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > settings.max_json_bytes:
                    await refuse(413, "payload_too_large", f"request body over {settings.max_json_bytes} bytes")
            return message

        async def guarded_send(message: Message) -> None:
            if not responded:
                await send(message)

        try:
            await self.app(scope, bounded_receive, guarded_send)
        except ServiceError:
            if not responded:
                raise


async def _reject(send: Send, status: int, code: str, detail: str) -> None:
    import json

    body = json.dumps({"error": code, "detail": detail}).encode()
    await send(
        {
            "type": "http.response.start",
            "status": status,
            "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())],
        }
    )
    await send({"type": "http.response.body", "body": body})
