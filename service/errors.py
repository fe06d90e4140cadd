"""HTTP errors: library exceptions mapped to status codes once, every error answered as ``{"error", "detail"}``.

Unexpected exceptions become a 500 whose body names no internals (and whose log line names no input data).
"""

from __future__ import annotations

import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from piano.errors import (
    InvalidInputError,
    ModelFileError,
    ModelNotFoundError,
    ModelRuntimeError,
    NoHandFoundError,
    PianoError,
)

log = logging.getLogger("piano_serve")


class ServiceError(Exception):
    """An error the service answers with ``status`` and ``{"error": code, "detail": detail}``."""

    def __init__(self, status: int, code: str, detail: str, *, headers: dict[str, str] | None = None) -> None:
        super().__init__(detail)
        self.status = status
        self.code = code
        self.detail = detail
        self.headers = headers or {}


def bad_request(code: str, detail: str) -> ServiceError:
    return ServiceError(400, code, detail)


def too_large(code: str, detail: str) -> ServiceError:
    return ServiceError(413, code, detail)


def unprocessable(code: str, detail: str) -> ServiceError:
    return ServiceError(422, code, detail)


def model_unavailable(detail: str) -> ServiceError:
    return ServiceError(503, "model_unavailable", detail)


# Library error class -> HTTP status. Most specific first; PianoError (anything else raised on purpose) is 400.
_STATUS_BY_CLASS: tuple[tuple[type[PianoError], int], ...] = (
    (NoHandFoundError, 422),
    (InvalidInputError, 422),
    (ModelNotFoundError, 503),
    (ModelFileError, 503),
    (ModelRuntimeError, 503),
    (PianoError, 400),
)

# Some InvalidInputError codes describe a size limit or a malformed file rather than unusable content.
_STATUS_BY_CODE = {
    "too_many_voxels": 413,
    "too_large": 413,
    "image_too_large": 413,
    "decompressed_too_large": 413,
    "truncated_input": 400,
    "bad_header": 400,
    "bad_nifti": 400,
    "bad_zip": 400,
    "unsafe_zip_entry": 400,
    "encrypted_zip": 400,
    "too_many_entries": 413,
    "bad_dicom": 400,
    "no_dicom": 415,
    "unsupported_format": 415,
}


def from_piano_error(exc: PianoError) -> ServiceError:
    """The one mapping of library exceptions to HTTP errors."""
    status = _STATUS_BY_CODE.get(exc.code)
    if status is None:
        status = next(code for cls, code in _STATUS_BY_CLASS if isinstance(exc, cls))
    error = ServiceError(status, exc.code, exc.message)
    if isinstance(exc, NoHandFoundError) and exc.confidence is not None:
        error.detail = f"{exc.message} (confidence {exc.confidence:.3f})"
    return error


class WorkerLostError(Exception):
    """The worker process running a job died (killed, out of memory) before the job finished."""


SHUTDOWN_RETRY_AFTER_S = 5


def as_service_error(exc: BaseException, retry_after_s: int) -> ServiceError | None:
    """The one mapping of an expected failure to its HTTP error, for synchronous and asynchronous jobs alike
    (None: unexpected, a 500). ``retry_after_s``: the route's estimate, for the retryable refusals."""
    from service.runtime.batcher import BatcherClosedError, QueueFullError  # the batcher does not import this module
    from service.storage.store import StoreFullError  # nor does the store

    if isinstance(exc, ServiceError):
        return exc
    if isinstance(exc, PianoError):
        return from_piano_error(exc)
    retry = {"Retry-After": str(max(1, int(retry_after_s)))}
    if isinstance(exc, QueueFullError):
        return ServiceError(503, "queue_full", str(exc), headers=retry)
    if isinstance(exc, WorkerLostError):
        return ServiceError(503, "worker_lost", str(exc), headers=retry)
    if isinstance(exc, BatcherClosedError):
        return ServiceError(503, "shutting_down", str(exc), headers={"Retry-After": str(SHUTDOWN_RETRY_AFTER_S)})
    if isinstance(exc, StoreFullError):
        return ServiceError(507, "store_full", str(exc))
    return None


def error_body(code: str, detail: object) -> dict[str, object]:
    return {"error": code, "detail": detail}


def error_response(error: ServiceError) -> JSONResponse:
    return JSONResponse(error_body(error.code, error.detail), status_code=error.status, headers=error.headers)


_HTTP_CODES = {
    400: "bad_request",
    401: "unauthorized",
    403: "forbidden",
    404: "not_found",
    405: "method_not_allowed",
    406: "not_acceptable",
    408: "request_timeout",
    413: "payload_too_large",
    415: "unsupported_media_type",
    422: "validation_error",
    429: "too_many_requests",
    503: "unavailable",
}


def install_handlers(app: FastAPI) -> None:
    """Register the exception handlers that give every error the same JSON shape."""

    @app.exception_handler(ServiceError)
    async def _service_error(_: Request, exc: ServiceError) -> JSONResponse:
        return error_response(exc)

    @app.exception_handler(PianoError)
    async def _piano_error(_: Request, exc: PianoError) -> JSONResponse:
        return error_response(from_piano_error(exc))

    from service.runtime.batcher import BatcherClosedError, QueueFullError
    from service.storage.store import StoreFullError

    @app.exception_handler(StoreFullError)
    async def _store_full(_: Request, exc: StoreFullError) -> JSONResponse:
        return JSONResponse(error_body("store_full", str(exc)), status_code=507)

    @app.exception_handler(QueueFullError)
    @app.exception_handler(BatcherClosedError)
    @app.exception_handler(WorkerLostError)
    async def _retryable(_: Request, exc: Exception) -> JSONResponse:
        retry = getattr(exc, "retry_after_s", None) or 1
        return error_response(as_service_error(exc, max(1, round(retry))))  # type: ignore[arg-type]

    @app.exception_handler(RequestValidationError)
    async def _validation_error(_: Request, exc: RequestValidationError) -> JSONResponse:
        # Report where and what, never the submitted values (they may be large or personal).
        problems = [
            {"loc": [str(p) for p in err.get("loc", ())], "msg": str(err.get("msg", "")), "type": err.get("type")}
            for err in exc.errors()
        ]
        return JSONResponse(error_body("validation_error", problems), status_code=422)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(_: Request, exc: StarletteHTTPException) -> JSONResponse:
        code = _HTTP_CODES.get(exc.status_code, "http_error")
        return JSONResponse(error_body(code, str(exc.detail)), status_code=exc.status_code, headers=exc.headers)

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.error("unexpected %s on %s %s", type(exc).__name__, request.method, _route_of(request), exc_info=exc)
        return JSONResponse(error_body("internal_error", "internal server error"), status_code=500)


def _route_of(request: Request) -> str:
    route = request.scope.get("route")
    return getattr(route, "path", "?")
