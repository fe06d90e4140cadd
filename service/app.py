"""The FastAPI application: ``create_app(settings)`` wires state, middleware, error handlers and routes.

The event loop only parses requests, streams uploads to disk, admits them per route and sends responses: MRI
and photo pipelines run in worker processes (``service.runtime``), the layer's model call in its batcher's
thread and the store's I/O in thread pools, so ``/healthz`` stays fast while the service is saturated.
"""

from __future__ import annotations

import asyncio
import logging
from contextlib import asynccontextmanager

from fastapi import FastAPI
from starlette.middleware.cors import CORSMiddleware

from service.api import ROUTERS
from service.config import Settings
from service.errors import install_handlers
from service.limits import BodyLimitMiddleware
from service.metrics import MetricsMiddleware
from service.state import ServiceState

log = logging.getLogger("piano_serve")

DESCRIPTION = """
Hand bones from MRI volumes and photos with the PIANO parametric hand bone model.

* `POST /v1/mri` — NIfTI (`.nii`, `.nii.gz`) or a DICOM series as `.zip`; `POST /v1/rgb` — a JPEG/PNG photo;
  `POST /v1/layer` — PIANO parameters straight to the layer.
* Each answers the result JSON (β, θ, translation, 25 joints in mm, measurements, URLs of the GLB mesh,
  label volume / label image and preview PNG). `?async=true` answers 202 with a `status_url` to poll.
* Errors are `{"error": code, "detail": message}` with a 4xx status for bad input, 503 when a model is
  unavailable, and 503 + Retry-After when the route's queue is full (`queue_full`) or the worker running the
  job died (`worker_lost`).
* Units: mm in JSON and NIfTI, metres in GLB. Frames: `world_ras_mm` (MRI: the input's NIfTI world),
  `camera_mm` (photo), `piano_mm` (layer). Left hands: the right-hand layer output mirrored by `mirror`.
"""


def create_app(settings: Settings | None = None, *, state: ServiceState | None = None) -> FastAPI:
    """The service as an ASGI app (models load at start-up, in a thread).

    ``state``: a prepared :class:`ServiceState` (Ray mode passes one whose models are Serve deployments).
    """
    settings = settings or (state.settings if state is not None else Settings())
    state = state if state is not None else ServiceState(settings)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        await asyncio.get_running_loop().run_in_executor(state.executor, state.start)
        sweeper = asyncio.create_task(_sweep_periodically(state))
        port = settings.metrics_port
        stop_metrics = state.metrics.serve_on_port(settings.host, port) if port is not None else None
        try:
            yield
        finally:
            sweeper.cancel()
            if stop_metrics is not None:
                stop_metrics()
            state.close()

    app = FastAPI(
        title="piano-serve",
        version="0.1.0",
        description=DESCRIPTION,
        lifespan=lifespan,
        docs_url="/docs",
        redoc_url=None,
    )
    app.state.service = state
    install_handlers(app)
    for router in ROUTERS:
        app.include_router(router)
    _mount_viewer(app)
    _document_auth(app, bool(settings.api_keys))
    app.add_middleware(BodyLimitMiddleware, settings=settings)  # inside CORS: its refusals carry CORS headers
    if settings.cors_origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=settings.cors_origins,
            allow_methods=["GET", "POST", "DELETE"],
            allow_headers=["Authorization", "Content-Type"],
            expose_headers=["Retry-After", "Location"],
            max_age=600,
        )
    app.add_middleware(MetricsMiddleware, metrics=state.metrics)
    return app


def _document_auth(app: FastAPI, enabled: bool) -> None:
    """The OpenAPI document names the Bearer scheme only when this server is configured with API keys."""
    if enabled:
        return
    build = app.openapi

    def openapi() -> dict:
        if app.openapi_schema is None:
            schema = build()
            for item in schema.get("paths", {}).values():
                for operation in item.values():
                    if isinstance(operation, dict):
                        operation.pop("security", None)
            schema.get("components", {}).pop("securitySchemes", None)
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]


def _mount_viewer(app: FastAPI) -> None:
    """Serve the web viewer's built files at ``/`` when they are there (service/web/static)."""
    from pathlib import Path

    from starlette.staticfiles import StaticFiles

    static = Path(__file__).with_name("web") / "static"
    if (static / "index.html").is_file():
        app.mount("/", _BesideTheRoutes(StaticFiles(directory=static, html=True), app), name="viewer")


class _BesideTheRoutes:
    """The viewer's files at ``/``, except for a path an API route serves with other methods (``GET /v1/rgb``):
    that route answers (405 with ``Allow``), as it would without the catch-all mount, rather than the files' 404."""

    def __init__(self, files, app: FastAPI) -> None:
        self.files = files
        self.app = app

    async def __call__(self, scope, receive, send) -> None:
        from starlette.routing import Match

        if scope["type"] == "http":
            for route in self.app.router.routes:
                match, child_scope = route.matches(scope)
                if match == Match.PARTIAL:  # the path is the route's, the method is not
                    await route.handle({**scope, **child_scope}, receive, send)
                    return
        await self.files(scope, receive, send)


async def _sweep_periodically(state: ServiceState, every_s: float = 300.0) -> None:
    loop = asyncio.get_running_loop()
    while True:
        await asyncio.sleep(min(every_s, state.settings.store_ttl_s))
        try:
            await loop.run_in_executor(state.executor, state.store.sweep)
        except Exception:  # a failed sweep is retried next time; it must not end the loop
            log.exception("result store sweep failed")
