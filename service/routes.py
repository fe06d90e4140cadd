"""HTTP routes: inference POSTs, results, health, readiness and metrics."""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import io
import json
import logging
import time
from collections.abc import Awaitable, Callable
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Body, Depends, Query, Request
from fastapi.responses import JSONResponse, Response
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from piano.io.label_table import itksnap_label_text, label_table_document, slicer_colour_table_text
from service import jobs, preview, results
from service.batcher import QueueFullError
from service.errors import ServiceError, as_service_error, error_body
from service.layer import layer_inputs
from service.runtime.admission import Ticket
from service.schemas import ErrorBody, Health, JobStatus, LayerBatch, LayerRequest, Ready, RefitRequest, ResultDoc
from service.state import ROUTES, Job, ServiceState
from service.store import JOB_MARKER, StoreFullError, new_result_id, valid_id
from service.uploads import Upload, receive_upload, spool_bytes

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


ops_router = APIRouter(tags=["operations"])
v1_router = APIRouter(prefix="/v1", dependencies=[Depends(require_api_key)])

_ERRORS: dict[int | str, dict[str, Any]] = {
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

_MULTIPART_BODY = {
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


# -- operations ----------------------------------------------------------------------------------------------


@ops_router.get("/healthz", response_model=Health, summary="Liveness: the process answers")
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


@ops_router.get(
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


@ops_router.get(
    "/metrics",
    summary="Prometheus metrics",
    response_class=Response,
    dependencies=[Depends(require_metrics_access)],
    responses={401: _ERRORS[401], 404: {"model": ErrorBody, "description": "Served on METRICS_PORT instead"}},
)
async def metrics(request: Request) -> Response:
    state = get_state(request)
    return Response(state.metrics.render(), media_type=state.metrics.content_type)


# -- running jobs --------------------------------------------------------------------------------------------


async def _run_job(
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
                await asyncio.to_thread(_record_failure, state, job_id, error)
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
    task.add_done_callback(lambda done: _job_done(state, done))
    return JSONResponse(job.status_doc(), status_code=202, headers={"Location": results.result_url(job_id)})


def _record_failure(state: ServiceState, job_id: str, error: ServiceError | None) -> None:
    body = error_body(error.code, error.detail) if error else error_body("internal_error", "internal error")
    body.update({"id": job_id, "status": "failed", "http_status": error.status if error else 500})
    if error is not None and "Retry-After" in error.headers:
        body["retry_after_s"] = int(error.headers["Retry-After"])
    state.store.put(job_id, results.ERROR_JSON, results.dumps(body))


def _job_done(state: ServiceState, task: asyncio.Task) -> None:
    state.background.discard(task)
    if not task.cancelled() and (exc := task.exception()) is not None and as_service_error(exc, 1) is None:
        log.error("unexpected %s in an asynchronous job", type(exc).__name__, exc_info=exc)


async def _pipeline(state: ServiceState, route: str, job: Job, args: tuple, name: str | None = None) -> bytes:
    """The route's pipeline (or its job ``name``) on ``args`` where it runs (a worker process), then the outcome
    into the store."""
    outcome = await asyncio.wrap_future(state.run_pipeline(route, job, args, name))
    return await asyncio.get_running_loop().run_in_executor(
        state.executor, jobs.save_result, state.store, outcome, state.models_info()
    )


async def _admit_upload(state: ServiceState, route: str, request: Request) -> tuple[Ticket, Upload]:
    """Admit before reading the body (a full route costs no upload), then stream the upload to disk."""
    state.require_route(route)
    ticket = state.admission[route].admit()
    try:
        return ticket, await receive_upload(request, state.settings)
    except BaseException:
        ticket.release()
        raise


def _side(value: str | None, default: str) -> str:
    return jobs.check_side(value if value is not None else default)


# -- inference -----------------------------------------------------------------------------------------------


@v1_router.post(
    "/layer",
    tags=["inference"],
    response_model=ResultDoc,
    responses={**_ERRORS, 202: {"model": JobStatus}},
    summary="PIANO parameters to bones (the layer path, batched)",
)
async def post_layer(
    request: Request,
    body: Annotated[LayerRequest, Body()],
    run_async: Annotated[bool, Query(alias="async")] = False,
    measurements: Annotated[
        bool, Query(description="compute bone lengths, joint angles and volumes (about 3 ms per hand)")
    ] = True,
) -> Response:
    """Pose one hand (top-level ``beta``/``theta``/``translation_mm``/``side``) or several (``hands``)."""
    state = get_state(request)
    layer = state.require_layer()
    hands = _layer_hands(body, state.settings.max_layer_batch)
    arrays = jobs.layer_arrays(hands)
    admission = state.admission["layer"]
    ticket = admission.admit()

    async def work(job: Job) -> bytes:
        started = time.perf_counter()
        job.update("inference", 0.2)
        try:
            future = layer.submit(layer_inputs(arrays[0], arrays[1], arrays[2]))
        except QueueFullError as exc:  # the model's own queue: the same answer as the route's
            raise admission.queue_full_error(str(exc)) from exc
        outputs = await asyncio.wrap_future(future)
        infer_ms = round((time.perf_counter() - started) * 1000.0, 3)
        job.update("encoding", 0.8)
        return await asyncio.get_running_loop().run_in_executor(
            state.post_executor, jobs.finish_layer, state, job, arrays, outputs, started, infer_ms, measurements
        )

    return await _run_job(state, "layer", ticket, work, run_async)


def _layer_hands(body: LayerRequest, limit: int) -> list[dict[str, Any]]:
    if isinstance(body, LayerBatch):
        if len(body.hands) > limit:
            raise ServiceError(413, "too_many_hands", f"at most {limit} hands per request")
        return [h.model_dump() for h in body.hands]
    return [body.model_dump()]


@v1_router.post(
    "/mri",
    tags=["inference"],
    response_model=ResultDoc,
    responses={**_ERRORS, 202: {"model": JobStatus}},
    openapi_extra=_MULTIPART_BODY,
    summary="Hand MRI (NIfTI or DICOM zip) to bones",
)
async def post_mri(
    request: Request,
    side: Annotated[str | None, Query(description="auto, left or right", pattern="^(auto|left|right)$")] = None,
    series_uid: Annotated[
        str | None,
        Query(
            description="SeriesInstanceUID to read when the zip holds several series",
            max_length=64,
            pattern=r"^[0-9.]+$",
        ),
    ] = None,
    run_async: Annotated[bool, Query(alias="async")] = False,
) -> Response:
    """Multipart field ``file``: ``.nii``, ``.nii.gz`` or a ``.zip`` of one DICOM series (or an Enhanced MR
    file); ``side`` and ``series_uid`` as query parameters or form fields."""
    state = get_state(request)
    ticket, upload = await _admit_upload(state, "mri", request)
    try:
        chosen = _side(upload.fields.get("side"), side or "auto")
        series = upload.fields.get("series_uid", series_uid) or None
    except BaseException:
        ticket.release()
        upload.cleanup()
        raise
    args = (upload.path, chosen, series)
    return await _run_job(
        state, "mri", ticket, lambda job: _pipeline(state, "mri", job, args), run_async, upload.cleanup
    )


@v1_router.post(
    "/rgb",
    tags=["inference"],
    response_model=ResultDoc,
    responses={**_ERRORS, 202: {"model": JobStatus}},
    openapi_extra=_MULTIPART_BODY,
    summary="Photo (JPEG/PNG) to bones",
)
async def post_rgb(
    request: Request,
    side: Annotated[str | None, Query(description="auto, left or right", pattern="^(auto|left|right)$")] = None,
    run_async: Annotated[bool, Query(alias="async")] = False,
) -> Response:
    """Multipart field ``file``: a JPEG or PNG photo with one or more hands."""
    state = get_state(request)
    ticket, upload = await _admit_upload(state, "rgb", request)
    try:
        chosen = _side(upload.fields.get("side"), side or "auto")
    except BaseException:
        ticket.release()
        upload.cleanup()
        raise
    args = (upload.path, chosen)
    return await _run_job(
        state, "rgb", ticket, lambda job: _pipeline(state, "rgb", job, args), run_async, upload.cleanup
    )


@v1_router.post(
    "/results/{result_id}/refit",
    tags=["inference"],
    response_model=ResultDoc,
    responses={**_ERRORS, 202: {"model": JobStatus}},
    summary="Fit one hand again with a person's corrections (dragged joints, rejected fingers): a new result",
)
async def post_refit(
    request: Request,
    result_id: str,
    body: Annotated[RefitRequest, Body()],
    run_async: Annotated[bool, Query(alias="async")] = False,
) -> Response:
    """The hand ``hand`` of result ``result_id`` fitted again to the same evidence (an MRI result's bone map,
    a photo's detector keypoints) with ``joints`` held where a person put them and the ``reject_fingers`` freed
    from the evidence they sat on. Answers a new result (``refit_of`` names the source); the source stays."""
    state = get_state(request)
    if not valid_id(result_id) or state.job(result_id) is not None:
        raise _not_found()
    model = state.require_model()
    refit, hand_doc, evidence, vertices, info, kind = await asyncio.get_running_loop().run_in_executor(
        state.executor, _refit_inputs, state, model, result_id, body
    )
    state.require_route(kind)
    ticket = state.admission[kind].admit()
    try:
        path = await asyncio.to_thread(spool_bytes, state.settings, evidence)
    except BaseException:
        ticket.release()
        raise
    args = (path, hand_doc, vertices, refit, info)
    return await _run_job(
        state, kind, ticket, lambda job: _pipeline(state, kind, job, args, f"{kind}_refit"), run_async,
        lambda: path.unlink(missing_ok=True),
    )  # fmt: skip


def _refit_inputs(state: ServiceState, model: Any, result_id: str, body: RefitRequest) -> tuple:
    """What a refit job needs from the stored result, checked: 404/422 before any admission."""
    doc = _result_doc(state, result_id)
    kind = doc.get("kind")
    if kind not in ("mri", "rgb"):
        raise ServiceError(422, "refit_not_available", f"a {kind} result has no image evidence to fit again to")
    if body.hand >= len(doc["hands"]):
        raise ServiceError(404, "not_found", f"the result has no hand {body.hand}")
    names = list(model.joint_names)
    unknown = sorted(set(body.joints) - set(names))
    if unknown:
        raise ServiceError(422, "bad_refit", f"unknown joint(s) {unknown}; joints are {names}")
    if not body.joints and not body.reject_fingers:
        raise ServiceError(422, "bad_refit", "nothing to correct: give joints and/or reject_fingers")
    evidence = state.store.get(result_id, results.bones_name(body.hand) if kind == "mri" else results.INPUT_PHOTO)
    if evidence is None:
        raise ServiceError(422, "refit_not_available",
                           "this result kept no evidence to fit again to (no bone map or photo: made without a"
                           " bone net, or before the service kept them)")  # fmt: skip
    vertices = results.load_npz(_artifact(state, result_id, results.hand_npz_name(body.hand), None))["vertices"]
    refit = jobs.Refit(result_id, body.hand, {names.index(n): list(p) for n, p in body.joints.items()},
                       tuple(body.reject_fingers))  # fmt: skip
    return refit, doc["hands"][body.hand], evidence, vertices, doc["input"], kind


# -- results -------------------------------------------------------------------------------------------------


def _not_found() -> ServiceError:
    return ServiceError(404, "not_found", "no such result (unknown id, expired or deleted)")


@v1_router.get(
    "/results/{result_id}",
    tags=["results"],
    response_model=ResultDoc,
    responses={**_ERRORS, 202: {"model": JobStatus, "description": "Still running: progress"}},
    summary="The result JSON again, or the job's progress",
)
async def get_result(request: Request, result_id: str) -> Response:
    state = get_state(request)
    if not valid_id(result_id):
        raise _not_found()
    job = state.job(result_id)
    if job is not None:
        return JSONResponse(job.status_doc(), status_code=202)
    loop = asyncio.get_running_loop()
    data = await loop.run_in_executor(state.executor, state.store.get, result_id, results.RESULT_JSON)
    if data is not None:
        return Response(data, media_type="application/json")
    error = await loop.run_in_executor(state.executor, state.store.get, result_id, results.ERROR_JSON)
    if error is not None:
        body = json.loads(error)
        retry = body.get("retry_after_s")
        headers = {"Retry-After": str(retry)} if retry is not None else None
        return JSONResponse(body, status_code=int(body.get("http_status", 500)), headers=headers)
    raise _not_found()


@v1_router.delete(
    "/results/{result_id}", tags=["results"], status_code=204, responses=_ERRORS, summary="Delete a result now"
)
async def delete_result(request: Request, result_id: str) -> Response:
    state = get_state(request)
    if state.job(result_id) is not None:
        raise ServiceError(409, "job_running", "the job is still running; delete it when it has finished")
    deleted = await asyncio.get_running_loop().run_in_executor(state.executor, state.store.delete, result_id)
    if not deleted:
        raise _not_found()
    return Response(status_code=204)


def _result_doc(state: ServiceState, result_id: str) -> dict[str, Any]:
    data = state.store.get(result_id, results.RESULT_JSON)
    if data is None:
        raise _not_found()
    return json.loads(data)


_URL_FIELDS = (
    "mesh_url", "obj_url", "stl_url", "preview_url", "labels_url", "seg_nrrd_url", "seg_url", "sr_url", "overlay_url",
)  # fmt: skip


def _artifacts_of(doc: dict[str, Any], hand: int | None) -> list[str]:
    """The artifact names (``mesh.glb``, ``labels.png``, ...) this result offers for ``hand`` (None: the
    result's own, e.g. ``volume.nii.gz``), read from the URLs in its document."""
    urls = [doc["hands"][hand].get(f) for f in _URL_FIELDS] if hand is not None else [doc["input"].get("volume_url")]
    return [url.split("?")[0].rsplit("/", 1)[1] for url in urls if url]


def _check_artifact(state: ServiceState, result_id: str, hand: int | None, artifact: str) -> None:
    """404 ``not_found`` for an unknown result or hand; 404 ``artifact_not_available`` for an artifact this kind
    of result does not have (naming the ones it has)."""
    doc = _result_doc(state, result_id)
    if hand is not None and hand >= len(doc["hands"]):
        raise ServiceError(404, "not_found", f"the result has no hand {hand}")
    available = _artifacts_of(doc, hand)
    if artifact not in available:
        raise ServiceError(
            404,
            "artifact_not_available",
            f"this {doc.get('kind', '')} result has no {artifact}; it has: {', '.join(available) or 'none'}",
        )


def _artifact(state: ServiceState, result_id: str, name: str, make: Callable[[], bytes] | None) -> bytes:
    """A stored blob, made (and cached) on first request when ``make`` is given."""
    data = state.store.get(result_id, name)
    if data is None and make is not None:
        data = make()
        with contextlib.suppress(StoreFullError):  # kept with its result only if the result stays within the cap
            state.store.put(result_id, name, data)
    if data is None:
        raise _not_found()
    return data


async def _serve_artifact(
    request: Request,
    result_id: str,
    hand: int,
    artifact: str,
    name_of: Callable[[int], str],
    media_type: str,
    maker: Callable[[ServiceState, str, int], bytes] | None,
) -> Response:
    state = get_state(request)
    if not valid_id(result_id) or state.job(result_id) is not None:
        raise _not_found()

    def work() -> bytes:
        _check_artifact(state, result_id, hand, artifact)
        make = (lambda: maker(state, result_id, hand)) if maker is not None else None
        return _artifact(state, result_id, name_of(hand), make)

    data = await asyncio.get_running_loop().run_in_executor(state.executor, work)
    return Response(data, media_type=media_type, headers={"Cache-Control": "private, max-age=3600"})


def _make_mesh(state: ServiceState, result_id: str, hand: int) -> bytes:
    from piano.io.mesh import bones_to_glb

    arrays = results.load_npz(_artifact(state, result_id, results.hand_npz_name(hand), None))
    return bones_to_glb(state.require_model(), arrays["vertices"], arrays["joints"])


def _make_preview(state: ServiceState, result_id: str, hand: int) -> bytes:
    model = state.require_model()
    arrays = results.load_npz(_artifact(state, result_id, results.hand_npz_name(hand), None))
    image = preview.render_bones(model, arrays["vertices"], arrays["joints"])
    picked = state.store.get(result_id, results.slice_name(hand))
    if picked is not None:
        s = results.load_npz(picked)
        image = preview.side_by_side(image, preview.render_slice(model, s["image"], s["labels"], s["spacing"]))
    overlay = state.store.get(result_id, results.overlay_raw_name(hand))
    if overlay is not None:
        image = preview.side_by_side(image, preview.fit_square(results.load_npy(overlay), image.height))
    return preview.png_bytes(image)


HandIndex = Annotated[int, Query(ge=0, le=63, description="which hand (0 = first)")]
MeshSpace = Annotated[
    Literal["ras", "lps"] | None,
    Query(description="MRI: the patient frame to write (default ras; the file says which, as 3D Slicer reads)"),
]


@v1_router.get(
    "/results/{result_id}/mesh.glb",
    tags=["results"],
    responses=_ERRORS,
    response_class=Response,
    summary="The posed bones as GLB (metres)",
)
async def get_mesh(request: Request, result_id: str, hand: HandIndex = 0) -> Response:
    return await _serve_artifact(
        request, result_id, hand, "mesh.glb", results.mesh_name, "model/gltf-binary", _make_mesh
    )


@v1_router.get(
    "/results/{result_id}/mesh.obj",
    tags=["results"],
    responses=_ERRORS,
    response_class=Response,
    summary="The posed bones as Wavefront OBJ in mm, one object per bone (MRI: in the patient frame it states)",
)
async def get_obj(request: Request, result_id: str, hand: HandIndex = 0, space: MeshSpace = None) -> Response:
    return await _serve_mesh_file(request, result_id, hand, space, "mesh.obj", "text/plain; charset=utf-8")


@v1_router.get(
    "/results/{result_id}/bones.stl.zip",
    tags=["results"],
    responses=_ERRORS,
    response_class=Response,
    summary="The posed bones as 20 binary STL files in mm, one per bone, zipped (MRI: in the frame they state)",
)
async def get_stl_zip(request: Request, result_id: str, hand: HandIndex = 0, space: MeshSpace = None) -> Response:
    return await _serve_mesh_file(request, result_id, hand, space, "bones.stl.zip", "application/zip")


async def _serve_mesh_file(request: Request, result_id: str, hand: int, space: str | None, artifact: str,
                           media_type: str) -> Response:  # fmt: skip
    """A mesh file in millimetres: an MRI result's in the patient frame ``space`` (default RAS), stated in the
    file; a photo's or the layer's in its own frame, with no space to ask for."""
    state = get_state(request)
    if valid_id(result_id) and state.job(result_id) is None:
        kind = await asyncio.get_running_loop().run_in_executor(
            state.executor, lambda: _result_doc(state, result_id).get("kind")
        )
        if kind != "mri" and space is not None:
            raise ServiceError(400, "bad_space", f"a {kind} result has no patient frame; leave out space")
        space = (space or "ras") if kind == "mri" else None
    return await _serve_artifact(
        request, result_id, hand, artifact, lambda i: results.mesh_file_name(i, artifact, space), media_type,
        lambda st, rid, i: _make_mesh_file(st, rid, i, artifact, space),
    )  # fmt: skip


def _make_mesh_file(state: ServiceState, result_id: str, hand: int, artifact: str, space: str | None) -> bytes:
    from piano.io.mesh import bones_to_stl_zip, write_obj

    vertices = results.load_npz(_artifact(state, result_id, results.hand_npz_name(hand), None))["vertices"]
    space = space.upper() if space else None
    if artifact == "bones.stl.zip":
        return bones_to_stl_zip(state.require_model(), vertices, space=space)
    out = io.BytesIO()
    write_obj(state.require_model(), vertices, out, space=space)
    return out.getvalue()


@v1_router.get(
    "/results/{result_id}/preview.png",
    tags=["results"],
    responses=_ERRORS,
    response_class=Response,
    summary="A PNG to glance at (bones; MRI: a labelled slice)",
)
async def get_preview(request: Request, result_id: str, hand: HandIndex = 0) -> Response:
    return await _serve_artifact(
        request, result_id, hand, "preview.png", results.preview_name, "image/png", _make_preview
    )


@v1_router.get(
    "/results/{result_id}/labels.nii.gz",
    tags=["results"],
    responses=_ERRORS,
    response_class=Response,
    summary="MRI: the bone label volume in the input's grid",
)
async def get_labels_nifti(request: Request, result_id: str, hand: HandIndex = 0) -> Response:
    return await _serve_artifact(
        request, result_id, hand, "labels.nii.gz", lambda i: results.labels_name(i, "mri"), "application/gzip", None
    )


@v1_router.get(
    "/results/{result_id}/volume.nii.gz",
    tags=["results"],
    responses=_ERRORS,
    response_class=Response,
    summary="MRI from DICOM: the input volume as NIfTI (RAS world, mm), for viewers",
)
async def get_input_volume(request: Request, result_id: str) -> Response:
    state = get_state(request)
    if not valid_id(result_id) or state.job(result_id) is not None:
        raise _not_found()

    def work() -> bytes:
        _check_artifact(state, result_id, None, "volume.nii.gz")
        return _artifact(state, result_id, results.INPUT_VOLUME, None)

    data = await asyncio.get_running_loop().run_in_executor(state.executor, work)
    return Response(data, media_type="application/gzip", headers={"Cache-Control": "private, max-age=3600"})


@v1_router.get(
    "/results/{result_id}/labels.png",
    tags=["results"],
    responses=_ERRORS,
    response_class=Response,
    summary="Photo: the per-pixel bone label image",
)
async def get_labels_png(request: Request, result_id: str, hand: HandIndex = 0) -> Response:
    return await _serve_artifact(
        request, result_id, hand, "labels.png", lambda i: results.labels_name(i, "rgb"), "image/png", None
    )


_LABEL_TABLES: dict[str, tuple[str, Callable[[], str]]] = {
    "json": ("application/json", lambda: json.dumps(label_table_document(), indent=2) + "\n"),
    "ctbl": ("text/plain; charset=utf-8", slicer_colour_table_text),
    "txt": ("text/plain; charset=utf-8", itksnap_label_text),
}


@v1_router.get(
    "/label-table.{fmt}",
    tags=["results"],
    responses=_ERRORS,
    response_class=Response,
    summary="The bone label table (value, name, colour): JSON, 3D Slicer colour table (ctbl) or ITK-SNAP (txt)",
)
async def get_label_table(fmt: str) -> Response:
    if fmt not in _LABEL_TABLES:
        raise ServiceError(404, "not_found", f"no label table as {fmt!r}; there are: {', '.join(_LABEL_TABLES)}")
    media_type, text = _LABEL_TABLES[fmt]
    return Response(text(), media_type=media_type, headers={"Cache-Control": "public, max-age=86400"})


@v1_router.get(
    "/results/{result_id}/labels.seg.nrrd",
    tags=["results"],
    responses=_ERRORS,
    response_class=Response,
    summary="MRI: the label volume as a 3D Slicer segmentation (.seg.nrrd; LPS space, 20 named and coded bones)",
)
async def get_seg_nrrd(request: Request, result_id: str, hand: HandIndex = 0) -> Response:
    return await _serve_artifact(
        request, result_id, hand, "labels.seg.nrrd", results.seg_nrrd_name, "application/octet-stream", _make_seg_nrrd
    )


def _make_seg_nrrd(state: ServiceState, result_id: str, hand: int) -> bytes:
    from piano.io.seg_nrrd import seg_nrrd_from_nifti

    side = _result_doc(state, result_id)["hands"][hand].get("side")
    return seg_nrrd_from_nifti(_artifact(state, result_id, results.labels_name(hand, "mri"), None), side)


@v1_router.get(
    "/results/{result_id}/seg.dcm",
    tags=["results"],
    responses=_ERRORS,
    response_class=Response,
    summary="MRI from DICOM: the DICOM Segmentation of the 20 bones, referencing the source series",
)
async def get_seg(request: Request, result_id: str, hand: HandIndex = 0) -> Response:
    return await _serve_artifact(request, result_id, hand, "seg.dcm", results.seg_name, "application/dicom", None)


@v1_router.get(
    "/results/{result_id}/sr.dcm",
    tags=["results"],
    responses=_ERRORS,
    response_class=Response,
    summary="MRI from DICOM: the 25 joints as a DICOM Structured Report (TID 1500), referencing the series and SEG",
)
async def get_sr(request: Request, result_id: str, hand: HandIndex = 0) -> Response:
    return await _serve_artifact(request, result_id, hand, "sr.dcm", results.sr_name, "application/dicom", None)


@v1_router.get(
    "/results/{result_id}/overlay.png",
    tags=["results"],
    responses=_ERRORS,
    response_class=Response,
    summary="Photo: the bones drawn over the photo",
)
async def get_overlay(request: Request, result_id: str, hand: HandIndex = 0) -> Response:
    return await _serve_artifact(
        request, result_id, hand, "overlay.png", results.overlay_name, "image/png", _make_overlay
    )


def _make_overlay(state: ServiceState, result_id: str, hand: int) -> bytes:
    from PIL import Image

    raw = _artifact(state, result_id, results.overlay_raw_name(hand), None)
    return preview.png_bytes(Image.fromarray(results.load_npy(raw)))
