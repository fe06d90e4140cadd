"""Operations: liveness, readiness per route, Prometheus metrics."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Depends, Query, Request
from fastapi.responses import JSONResponse, Response

from service.api.deps import ERRORS, get_state, require_metrics_access
from service.schemas import ErrorBody, Health, Ready
from service.state import ROUTES, ServiceState

router = APIRouter(tags=["operations"])


@router.get("/healthz", response_model=Health, summary="Liveness: the process answers")
async def healthz() -> dict[str, str]:
    # Answered by the event loop alone: nothing here waits for a pipeline, a lock or a thread.
    return {"status": "ok"}


def _route_status(state: ServiceState, route: str) -> dict[str, Any]:
    admission = state.admission[route]
    pool = state.pools.get(route)
    reason = state.route_unavailable(route)
    return {
        "ready": reason is None,
        "reason": reason,
        "queue_depth": admission.stats.waiting,
        "queue_size": admission.queue_size,
        "in_flight": admission.stats.in_flight,
        "concurrency": admission.concurrency,
        "workers": pool.alive if pool is not None else None,
        "retry_after_s": admission.retry_after_s(),
    }


@router.get(
    "/readyz",
    response_model=Ready,
    summary="Readiness per route: models loaded and room in the queue",
    responses={503: {"model": Ready}},
)
async def readyz(
    request: Request,
    route: Annotated[
        str | None, Query(description="answer for this route alone (mri, rgb, layer)", pattern="^(mri|rgb|layer)$")
    ] = None,
) -> JSONResponse:
    """200 when every route (or ``route``) can take work; 503 when one's models are missing or its queue is
    full. Read from counters in memory: it never waits for the pipelines."""
    state = get_state(request)
    routes = {name: _route_status(state, name) for name in ROUTES}
    ready = state.started and all(status["ready"] for name, status in routes.items() if route in (None, name))
    body = {
        "ready": ready,
        "routes": routes,
        "models": {
            **state.models_info(),
            "unavailable": dict(state.load_errors),
        },
    }
    return JSONResponse(body, status_code=200 if ready else 503)


@router.get(
    "/metrics",
    summary="Prometheus metrics",
    response_class=Response,
    dependencies=[Depends(require_metrics_access)],
    responses={401: ERRORS[401], 404: {"model": ErrorBody, "description": "Served on METRICS_PORT instead"}},
)
async def metrics(request: Request) -> Response:
    state = get_state(request)
    return Response(state.metrics.render(), media_type=state.metrics.content_type)
