"""Results: the result document, its files (meshes, label volumes, DICOM SEG and SR, previews), deletion,
and the bone label table."""

from __future__ import annotations

import asyncio
import contextlib
import io
import json
from collections.abc import Callable
from typing import Annotated, Any, Literal

from fastapi import Query, Request
from fastapi.responses import JSONResponse, Response

from piano.io.label_table import itksnap_label_text, label_table_document, slicer_colour_table_text
from service import preview, results
from service.api.deps import ERRORS, get_state, v1_router
from service.errors import ServiceError
from service.schemas import JobStatus, ResultDoc
from service.state import ServiceState
from service.storage.store import StoreFullError, valid_id

router = v1_router()


def not_found() -> ServiceError:
    return ServiceError(404, "not_found", "no such result (unknown id, expired or deleted)")


@router.get(
    "/results/{result_id}",
    tags=["results"],
    response_model=ResultDoc,
    responses={**ERRORS, 202: {"model": JobStatus, "description": "Still running: progress"}},
    summary="The result JSON again, or the job's progress",
)
async def get_result(request: Request, result_id: str) -> Response:
    state = get_state(request)
    if not valid_id(result_id):
        raise not_found()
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
    raise not_found()


@router.delete(
    "/results/{result_id}", tags=["results"], status_code=204, responses=ERRORS, summary="Delete a result now"
)
async def delete_result(request: Request, result_id: str) -> Response:
    state = get_state(request)
    if state.job(result_id) is not None:
        raise ServiceError(409, "job_running", "the job is still running; delete it when it has finished")
    deleted = await asyncio.get_running_loop().run_in_executor(state.executor, state.store.delete, result_id)
    if not deleted:
        raise not_found()
    return Response(status_code=204)


def result_doc(state: ServiceState, result_id: str) -> dict[str, Any]:
    data = state.store.get(result_id, results.RESULT_JSON)
    if data is None:
        raise not_found()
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
    doc = result_doc(state, result_id)
    if hand is not None and hand >= len(doc["hands"]):
        raise ServiceError(404, "not_found", f"the result has no hand {hand}")
    available = _artifacts_of(doc, hand)
    if artifact not in available:
        raise ServiceError(
            404,
            "artifact_not_available",
            f"this {doc.get('kind', '')} result has no {artifact}; it has: {', '.join(available) or 'none'}",
        )


def stored_artifact(state: ServiceState, result_id: str, name: str, make: Callable[[], bytes] | None) -> bytes:
    """A stored blob, made (and cached) on first request when ``make`` is given."""
    data = state.store.get(result_id, name)
    if data is None and make is not None:
        data = make()
        with contextlib.suppress(StoreFullError):  # kept with its result only if the result stays within the cap
            state.store.put(result_id, name, data)
    if data is None:
        raise not_found()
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
        raise not_found()

    def work() -> bytes:
        _check_artifact(state, result_id, hand, artifact)
        make = (lambda: maker(state, result_id, hand)) if maker is not None else None
        return stored_artifact(state, result_id, name_of(hand), make)

    data = await asyncio.get_running_loop().run_in_executor(state.executor, work)
    return Response(data, media_type=media_type, headers={"Cache-Control": "private, max-age=3600"})


def _make_mesh(state: ServiceState, result_id: str, hand: int) -> bytes:
    from piano.io.mesh import bones_to_glb

    arrays = results.load_npz(stored_artifact(state, result_id, results.hand_npz_name(hand), None))
    return bones_to_glb(state.require_model(), arrays["vertices"], arrays["joints"])


def _make_preview(state: ServiceState, result_id: str, hand: int) -> bytes:
    model = state.require_model()
    arrays = results.load_npz(stored_artifact(state, result_id, results.hand_npz_name(hand), None))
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


@router.get(
    "/results/{result_id}/mesh.glb",
    tags=["results"],
    responses=ERRORS,
    response_class=Response,
    summary="The posed bones as GLB (metres)",
)
async def get_mesh(request: Request, result_id: str, hand: HandIndex = 0) -> Response:
    return await _serve_artifact(
        request, result_id, hand, "mesh.glb", results.mesh_name, "model/gltf-binary", _make_mesh
    )


@router.get(
    "/results/{result_id}/mesh.obj",
    tags=["results"],
    responses=ERRORS,
    response_class=Response,
    summary="The posed bones as Wavefront OBJ in mm, one object per bone (MRI: in the patient frame it states)",
)
async def get_obj(request: Request, result_id: str, hand: HandIndex = 0, space: MeshSpace = None) -> Response:
    return await _serve_mesh_file(request, result_id, hand, space, "mesh.obj", "text/plain; charset=utf-8")


@router.get(
    "/results/{result_id}/bones.stl.zip",
    tags=["results"],
    responses=ERRORS,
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
            state.executor, lambda: result_doc(state, result_id).get("kind")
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

    vertices = results.load_npz(stored_artifact(state, result_id, results.hand_npz_name(hand), None))["vertices"]
    space = space.upper() if space else None
    if artifact == "bones.stl.zip":
        return bones_to_stl_zip(state.require_model(), vertices, space=space)
    out = io.BytesIO()
    write_obj(state.require_model(), vertices, out, space=space)
    return out.getvalue()


@router.get(
    "/results/{result_id}/preview.png",
    tags=["results"],
    responses=ERRORS,
    response_class=Response,
    summary="A PNG to glance at (bones; MRI: a labelled slice)",
)
async def get_preview(request: Request, result_id: str, hand: HandIndex = 0) -> Response:
    return await _serve_artifact(
        request, result_id, hand, "preview.png", results.preview_name, "image/png", _make_preview
    )


@router.get(
    "/results/{result_id}/labels.nii.gz",
    tags=["results"],
    responses=ERRORS,
    response_class=Response,
    summary="MRI: the bone label volume in the input's grid",
)
async def get_labels_nifti(request: Request, result_id: str, hand: HandIndex = 0) -> Response:
    return await _serve_artifact(
        request, result_id, hand, "labels.nii.gz", lambda i: results.labels_name(i, "mri"), "application/gzip", None
    )


@router.get(
    "/results/{result_id}/volume.nii.gz",
    tags=["results"],
    responses=ERRORS,
    response_class=Response,
    summary="MRI from DICOM: the input volume as NIfTI (RAS world, mm), for viewers",
)
async def get_input_volume(request: Request, result_id: str) -> Response:
    state = get_state(request)
    if not valid_id(result_id) or state.job(result_id) is not None:
        raise not_found()

    def work() -> bytes:
        _check_artifact(state, result_id, None, "volume.nii.gz")
        return stored_artifact(state, result_id, results.INPUT_VOLUME, None)

    data = await asyncio.get_running_loop().run_in_executor(state.executor, work)
    return Response(data, media_type="application/gzip", headers={"Cache-Control": "private, max-age=3600"})


@router.get(
    "/results/{result_id}/labels.png",
    tags=["results"],
    responses=ERRORS,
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


@router.get(
    "/label-table.{fmt}",
    tags=["results"],
    responses=ERRORS,
    response_class=Response,
    summary="The bone label table (value, name, colour): JSON, 3D Slicer colour table (ctbl) or ITK-SNAP (txt)",
)
async def get_label_table(fmt: str) -> Response:
    if fmt not in _LABEL_TABLES:
        raise ServiceError(404, "not_found", f"no label table as {fmt!r}; there are: {', '.join(_LABEL_TABLES)}")
    media_type, text = _LABEL_TABLES[fmt]
    return Response(text(), media_type=media_type, headers={"Cache-Control": "public, max-age=86400"})


@router.get(
    "/results/{result_id}/labels.seg.nrrd",
    tags=["results"],
    responses=ERRORS,
    response_class=Response,
    summary="MRI: the label volume as a 3D Slicer segmentation (.seg.nrrd; LPS space, 20 named and coded bones)",
)
async def get_seg_nrrd(request: Request, result_id: str, hand: HandIndex = 0) -> Response:
    return await _serve_artifact(
        request, result_id, hand, "labels.seg.nrrd", results.seg_nrrd_name, "application/octet-stream", _make_seg_nrrd
    )


def _make_seg_nrrd(state: ServiceState, result_id: str, hand: int) -> bytes:
    from piano.io.seg_nrrd import seg_nrrd_from_nifti

    side = result_doc(state, result_id)["hands"][hand].get("side")
    return seg_nrrd_from_nifti(stored_artifact(state, result_id, results.labels_name(hand, "mri"), None), side)


@router.get(
    "/results/{result_id}/seg.dcm",
    tags=["results"],
    responses=ERRORS,
    response_class=Response,
    summary="MRI from DICOM: the DICOM Segmentation of the 20 bones, referencing the source series",
)
async def get_seg(request: Request, result_id: str, hand: HandIndex = 0) -> Response:
    return await _serve_artifact(request, result_id, hand, "seg.dcm", results.seg_name, "application/dicom", None)


@router.get(
    "/results/{result_id}/sr.dcm",
    tags=["results"],
    responses=ERRORS,
    response_class=Response,
    summary="MRI from DICOM: the 25 joints as a DICOM Structured Report (TID 1500), referencing the series and SEG",
)
async def get_sr(request: Request, result_id: str, hand: HandIndex = 0) -> Response:
    return await _serve_artifact(request, result_id, hand, "sr.dcm", results.sr_name, "application/dicom", None)


@router.get(
    "/results/{result_id}/overlay.png",
    tags=["results"],
    responses=ERRORS,
    response_class=Response,
    summary="Photo: the bones drawn over the photo",
)
async def get_overlay(request: Request, result_id: str, hand: HandIndex = 0) -> Response:
    return await _serve_artifact(
        request, result_id, hand, "overlay.png", results.overlay_name, "image/png", _make_overlay
    )


def _make_overlay(state: ServiceState, result_id: str, hand: int) -> bytes:
    from PIL import Image

    raw = stored_artifact(state, result_id, results.overlay_raw_name(hand), None)
    return preview.png_bytes(Image.fromarray(results.load_npy(raw)))
