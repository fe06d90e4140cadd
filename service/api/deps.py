"""What every route shares: the service state, API-key and metrics access, the OpenAPI error and upload
descriptions."""

from __future__ import annotations

import hmac
import logging
from typing import Annotated, Any

from fastapi import APIRouter, Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from service.errors import ServiceError
from service.runtime import jobs
from service.schemas import ErrorBody
from service.state import ServiceState

log = logging.getLogger("piano_serve")

_bearer = HTTPBearer(auto_error=False, description="API key, when the service is configured with keys")


def get_state(request: Request) -> ServiceState:
    return request.app.state.service


async def require_api_key(
    request: Request, credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]
) -> None:
    """Bearer API keys, checked in constant time; no keys configured means no authentication."""
    keys = get_state(request).settings.api_keys
    if not keys:
        return
    token = credentials.credentials if credentials is not None else ""
    if not any(hmac.compare_digest(token.encode(), key.encode()) for key in keys):
        raise ServiceError(
            401,
            "unauthorized",
            "a valid API key is required (Authorization: Bearer <key>)",
            headers={"WWW-Authenticate": "Bearer"},
        )


async def require_metrics_access(
    request: Request, credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]
) -> None:
    """``/metrics`` on the main port: absent when a separate metrics port is configured, else behind the keys."""
    if get_state(request).settings.metrics_port is not None:
        raise ServiceError(404, "not_found", "metrics are served on the metrics port")
    await require_api_key(request, credentials)


ERRORS: dict[int | str, dict[str, Any]] = {
    code: {"model": ErrorBody, "description": text}
    for code, text in {
        400: "Malformed input",
        401: "Missing or wrong API key",
        404: "No such result",
        408: "Upload too slow",
        409: "The job is still running",
        413: "Input over a size limit",
        415: "Unsupported file type",
        422: "Input that cannot be used (not 3D, NaN voxels, no hand, ...)",
        503: "Model unavailable, queue full or worker lost (see Retry-After)",
    }.items()
}

MULTIPART_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["file"],
                    "properties": {
                        "file": {"type": "string", "format": "binary"},
                        "side": {"type": "string", "enum": list(jobs.SIDES)},
                        "series_uid": {"type": "string", "pattern": "^[0-9.]+$", "maxLength": 64},
                    },
                }
            }
        },
    }
}


def v1_router() -> APIRouter:
    """A router for ``/v1`` routes: behind the API keys."""
    return APIRouter(prefix="/v1", dependencies=[Depends(require_api_key)])
