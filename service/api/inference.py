"""Inference: ``POST /v1/layer``, ``/v1/mri``, ``/v1/rgb`` and a result's refit."""

from __future__ import annotations

import asyncio
import time
from typing import Annotated, Any

from fastapi import Body, Query, Request
from fastapi.responses import Response

from service import results
from service.api.deps import ERRORS, MULTIPART_BODY, get_state, v1_router
from service.api.results import not_found, result_doc, stored_artifact
from service.api.running import admit_upload, run_job, run_pipeline, side_of
from service.errors import ServiceError
from service.runtime import jobs
from service.runtime.batcher import QueueFullError
from service.runtime.layer import layer_inputs
from service.schemas import JobStatus, LayerBatch, LayerRequest, RefitRequest, ResultDoc
from service.state import Job, ServiceState
from service.storage.store import valid_id
from service.storage.uploads import spool_bytes

router = v1_router()


@router.post(
    "/layer",
    tags=["inference"],
    response_model=ResultDoc,
    responses={**ERRORS, 202: {"model": JobStatus}},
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

    return await run_job(state, "layer", ticket, work, run_async)


def _layer_hands(body: LayerRequest, limit: int) -> list[dict[str, Any]]:
    if isinstance(body, LayerBatch):
        if len(body.hands) > limit:
            raise ServiceError(413, "too_many_hands", f"at most {limit} hands per request")
        return [h.model_dump() for h in body.hands]
    return [body.model_dump()]


@router.post(
    "/mri",
    tags=["inference"],
    response_model=ResultDoc,
    responses={**ERRORS, 202: {"model": JobStatus}},
    openapi_extra=MULTIPART_BODY,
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
    ticket, upload = await admit_upload(state, "mri", request)
    try:
        chosen = side_of(upload.fields.get("side"), side or "auto")
        series = upload.fields.get("series_uid", series_uid) or None
    except BaseException:
        ticket.release()
        upload.cleanup()
        raise
    args = (upload.path, chosen, series)
    return await run_job(
        state, "mri", ticket, lambda job: run_pipeline(state, "mri", job, args), run_async, upload.cleanup
    )


@router.post(
    "/rgb",
    tags=["inference"],
    response_model=ResultDoc,
    responses={**ERRORS, 202: {"model": JobStatus}},
    openapi_extra=MULTIPART_BODY,
    summary="Photo (JPEG/PNG) to bones",
)
async def post_rgb(
    request: Request,
    side: Annotated[str | None, Query(description="auto, left or right", pattern="^(auto|left|right)$")] = None,
    run_async: Annotated[bool, Query(alias="async")] = False,
) -> Response:
    """Multipart field ``file``: a JPEG or PNG photo with one or more hands."""
    state = get_state(request)
    ticket, upload = await admit_upload(state, "rgb", request)
    try:
        chosen = side_of(upload.fields.get("side"), side or "auto")
    except BaseException:
        ticket.release()
        upload.cleanup()
        raise
    args = (upload.path, chosen)
    return await run_job(
        state, "rgb", ticket, lambda job: run_pipeline(state, "rgb", job, args), run_async, upload.cleanup
    )


@router.post(
    "/results/{result_id}/refit",
    tags=["inference"],
    response_model=ResultDoc,
    responses={**ERRORS, 202: {"model": JobStatus}},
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
        raise not_found()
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
    return await run_job(
        state, kind, ticket, lambda job: run_pipeline(state, kind, job, args, f"{kind}_refit"), run_async,
        lambda: path.unlink(missing_ok=True),
    )  # fmt: skip


def _refit_inputs(state: ServiceState, model: Any, result_id: str, body: RefitRequest) -> tuple:
    """What a refit job needs from the stored result, checked: 404/422 before any admission."""
    doc = result_doc(state, result_id)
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
    vertices = results.load_npz(stored_artifact(state, result_id, results.hand_npz_name(body.hand), None))["vertices"]
    refit = jobs.Refit(result_id, body.hand, {names.index(n): list(p) for n, p in body.joints.items()},
                       tuple(body.reject_fingers))  # fmt: skip
    return refit, doc["hands"][body.hand], evidence, vertices, doc["input"], kind
