"""Running a request as a job: admission, the upload, the pipeline in its worker, the 202 while it runs,
the failure recorded for its status URL."""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Awaitable, Callable

from fastapi import Request
from fastapi.responses import JSONResponse, Response

from service import results
from service.errors import ServiceError, as_service_error, error_body
from service.runtime import jobs
from service.runtime.admission import Ticket
from service.state import Job, ServiceState
from service.storage.store import JOB_MARKER, new_result_id
from service.storage.uploads import Upload, receive_upload

log = logging.getLogger("piano_serve")


async def run_job(
    state: ServiceState,
    route: str,
    ticket: Ticket,
    work: Callable[[Job], Awaitable[bytes]],
    run_async: bool,
    cleanup: Callable[[], None] | None = None,
) -> Response:
    """Run ``work(job)`` once ``ticket`` has a slot of its route; answer its JSON (sync) or 202 + status URL.

    ``cleanup`` runs when the job ends however it ends (or when it never starts), e.g. to delete the upload.
    A failed job leaves no result behind: a synchronous one is deleted, an asynchronous one keeps only its
    ``error.json``. Errors are mapped once (:func:`service.errors.as_service_error`) for both.
    """
    job_id = new_result_id()
    try:
        # Off the event loop: an S3-compatible store makes this a network round trip.
        await asyncio.to_thread(state.store.create, job_id)
        if run_async:  # so that a restart can tell this job's status URL what became of it
            await asyncio.to_thread(state.store.put, job_id, JOB_MARKER, results.dumps({"kind": route}))
    except BaseException:
        ticket.release()
        if cleanup is not None:
            cleanup()
        raise
    job = state.new_job(job_id, route)

    async def execute() -> bytes:
        try:
            async with ticket:
                return await work(job)
        except BaseException as exc:
            error = as_service_error(exc, state.admission[route].retry_after_s())
            if run_async:
                await asyncio.to_thread(record_failure, state, job_id, error)
            else:
                await asyncio.to_thread(state.store.delete, job_id)
            if error is not None and error is not exc:
                raise error from exc  # carries the route's own Retry-After
            raise
        finally:
            state.end_job(job_id)
            if cleanup is not None:
                cleanup()

    if not run_async:
        return Response(await execute(), media_type="application/json")
    task = asyncio.create_task(execute())
    state.background.add(task)  # a task nobody references may be garbage-collected mid-run
    task.add_done_callback(lambda done: job_done(state, done))
    return JSONResponse(job.status_doc(), status_code=202, headers={"Location": results.result_url(job_id)})


def record_failure(state: ServiceState, job_id: str, error: ServiceError | None) -> None:
    body = error_body(error.code, error.detail) if error else error_body("internal_error", "internal error")
    body.update({"id": job_id, "status": "failed", "http_status": error.status if error else 500})
    if error is not None and "Retry-After" in error.headers:
        body["retry_after_s"] = int(error.headers["Retry-After"])
    state.store.put(job_id, results.ERROR_JSON, results.dumps(body))


def job_done(state: ServiceState, task: asyncio.Task) -> None:
    state.background.discard(task)
    if not task.cancelled() and (exc := task.exception()) is not None and as_service_error(exc, 1) is None:
        log.error("unexpected %s in an asynchronous job", type(exc).__name__, exc_info=exc)


async def run_pipeline(state: ServiceState, route: str, job: Job, args: tuple, name: str | None = None) -> bytes:
    """The route's pipeline (or its job ``name``) on ``args`` where it runs (a worker process), then the outcome
    into the store."""
    outcome = await asyncio.wrap_future(state.run_pipeline(route, job, args, name))
    return await asyncio.get_running_loop().run_in_executor(
        state.executor, jobs.save_result, state.store, outcome, state.models_info()
    )


async def admit_upload(state: ServiceState, route: str, request: Request) -> tuple[Ticket, Upload]:
    """Admit before reading the body (a full route costs no upload), then stream the upload to disk."""
    state.require_route(route)
    ticket = state.admission[route].admit()
    try:
        return ticket, await receive_upload(request, state.settings)
    except BaseException:
        ticket.release()
        raise


def side_of(value: str | None, default: str) -> str:
    return jobs.check_side(value if value is not None else default)
