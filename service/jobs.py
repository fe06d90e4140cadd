"""The work behind each POST, as plain blocking functions run in the job thread pool (never on the event loop).

Each job decodes its input, runs its pipeline (models through the batchers), encodes and stores the result,
reporting ``(stage, progress)`` as it goes. The upload's temporary file is removed when decoding is done,
whatever happens.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from piano.errors import InvalidInputError
from piano.result import HandResult
from piano.volume import Volume
from service import preview, results
from service.decode import decode_image, decode_volume
from service.errors import ServiceError
from service.layer import LEFT_MIRROR, check_params, layer_inputs, place
from service.state import Job, ServiceState
from service.store import new_result_id
from service.uploads import Upload

SIDES = ("auto", "left", "right")


def _ms(start: float) -> float:
    return round((time.perf_counter() - start) * 1000.0, 3)


def check_side(side: str) -> str:
    if side not in SIDES:
        raise ServiceError(422, "bad_side", f"side must be one of {', '.join(SIDES)}")
    return side


def store_result(
    state: ServiceState,
    job: Job,
    hands: list[HandResult],
    *,
    input_info: dict[str, Any],
    timings: dict[str, float],
    label_blobs: dict[int, bytes],
    slice_blobs: dict[int, bytes] | None = None,
    seg_blobs: dict[int, bytes] | None = None,
    overlay_blobs: dict[int, bytes] | None = None,
    measurements: bool = True,
    started: float,
) -> bytes:
    """Write every blob and ``result.json``; returns the response document as JSON bytes (encoded once)."""
    model = state.require_model()
    encode_start = time.perf_counter()
    store = state.store
    docs = []
    for i, hand in enumerate(hands):
        doc = results.hand_json(
            model,
            hand,
            result_id=job.id,
            index=i,
            kind=job.kind,
            has_labels=i in label_blobs,
            measurements=results.measurements_of(model, hand) if measurements else None,
        )
        store.put(job.id, results.hand_npz_name(i), results.hand_npz(hand))
        if i in label_blobs:
            store.put(job.id, results.labels_name(i, job.kind), label_blobs[i])
        if slice_blobs and i in slice_blobs:
            store.put(job.id, results.slice_name(i), slice_blobs[i])
        if seg_blobs and i in seg_blobs:
            store.put(job.id, results.seg_name(i), seg_blobs[i])
            doc["seg_url"] = results.seg_url(job.id, i)
        if overlay_blobs and i in overlay_blobs:
            store.put(job.id, results.overlay_raw_name(i), overlay_blobs[i])
            doc["overlay_url"] = results.overlay_url(job.id, i)
        docs.append(doc)
    timings = {**timings, "encode": _ms(encode_start)}
    timings["total"] = _ms(started)
    doc = {
        "id": job.id,
        "kind": job.kind,
        "status": "done",
        "input": input_info,
        "hands": docs,
        "timings_ms": timings,
        "models": state.models_info(),
        "result_url": results.result_url(job.id),
        "expires_at": time.time() + state.store.ttl_s,
    }
    body = results.dumps(doc)
    store.put(job.id, results.RESULT_JSON, body)
    return body


# -- layer ---------------------------------------------------------------------------------------------------


def layer_arrays(hands: list[dict[str, Any]]) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str]]:
    """``theta [N, 20, 3]``, ``beta [N, 10]``, ``translation [N, 3]`` and sides from validated request hands."""
    try:
        theta = np.asarray([h["theta"] for h in hands], dtype=np.float64)
        beta = np.asarray([h["beta"] for h in hands], dtype=np.float64)
        trans = np.asarray([h["translation_mm"] for h in hands], dtype=np.float64)
    except ValueError:
        raise InvalidInputError("theta rows must each have 3 numbers") from None
    check_params(theta, beta, trans)
    return theta, beta, trans, [h["side"] for h in hands]


def layer_hands(
    theta: np.ndarray, beta: np.ndarray, trans: np.ndarray, sides: list[str], outputs: dict[str, np.ndarray]
) -> list[HandResult]:
    """HandResults from the layer's batched outputs (translation and mirroring applied)."""
    mirrors = [LEFT_MIRROR if side == "left" else np.eye(4) for side in sides]
    vertices, joints = place(outputs["vertices"], outputs["joints"], trans, mirrors)
    return [
        HandResult(
            side=side,
            confidence=1.0,
            beta=beta[i],
            theta=theta[i],
            translation_mm=trans[i],
            joints=joints[i],
            vertices=vertices[i],
            frame="piano_mm",
            mirror=mirrors[i],
        )
        for i, side in enumerate(sides)
    ]


def finish_layer(
    state: ServiceState,
    job: Job | None,
    arrays: tuple,
    outputs: dict[str, np.ndarray],
    started: float,
    infer_ms: float,
    measurements: bool = True,
) -> bytes:
    if job is None:  # a synchronous request: its result id is made here, off the event loop
        job = Job(new_result_id(), "layer")
        state.store.create(job.id)
        try:
            return finish_layer(state, job, arrays, outputs, started, infer_ms, measurements)
        except BaseException:
            state.store.delete(job.id)  # never a half-written result (it would not expire while unfinished)
            raise
    theta, beta, trans, sides = arrays
    hands = layer_hands(theta, beta, trans, sides, outputs)
    return store_result(
        state,
        job,
        hands,
        input_info={"hands": len(hands)},
        timings={"inference": infer_ms},
        label_blobs={},
        measurements=measurements,
        started=started,
    )


def run_layer(state: ServiceState, job: Job, hands: list[dict[str, Any]], measurements: bool = True) -> bytes:
    """The whole layer request in one blocking call (used by ``?async=true``)."""
    started = time.perf_counter()
    arrays = layer_arrays(hands)
    job.update("inference", 0.2)
    outputs = state.require_layer()(layer_inputs(arrays[0], arrays[1], arrays[2]))
    infer_ms = _ms(started)
    job.update("encoding", 0.8)
    return finish_layer(state, job, arrays, outputs, started, infer_ms, measurements)


# -- MRI -----------------------------------------------------------------------------------------------------


def volume_info(volume: Volume, source_format: str) -> dict[str, Any]:
    return {
        "format": source_format,
        "shape": list(volume.shape),
        "spacing_mm": [round(float(s), 6) for s in volume.spacing],
        "affine": volume.affine.tolist(),
        "orientation": "".join(volume.orientation),
        "dtype": str(volume.data.dtype),
    }


def run_mri(state: ServiceState, job: Job, upload: Upload, side: str, series_uid: str | None = None) -> dict[str, Any]:
    started = time.perf_counter()
    job.update("decoding", 0.05)
    try:
        decoded = decode_volume(upload.path, state.settings, series_uid, lambda n: state.memory.reserve(job.id, n))
    finally:
        upload.cleanup()
    volume = decoded.volume
    timings = {"decode": _ms(started)}
    pipelines = state.pipelines
    if pipelines is None:
        state.require_model()
        raise ServiceError(503, "model_unavailable", "the service is still loading")
    t = time.perf_counter()
    hands = pipelines.run_mri(volume, side, job.update)
    timings["inference"] = _ms(t)
    job.update("labels", 0.7)
    t = time.perf_counter()
    labels: dict[int, bytes] = {}
    slices: dict[int, bytes] = {}
    segs: dict[int, bytes] = {}
    for i, hand in enumerate(hands):
        label_volume = pipelines.mri_labels(hand, volume)
        labels[i] = Volume(label_volume, volume.affine).to_nifti_bytes(dtype=np.uint8)
        picked = preview.extract_slice(volume.data, label_volume, volume.spacing)
        slices[i] = results.npz_bytes(**picked)
        if decoded.dicom_source is not None:
            segs[i] = _seg(decoded.dicom_source, label_volume, hand.side)
    timings["labels"] = _ms(t)
    job.update("encoding", 0.9)
    info = volume_info(volume, decoded.source_format)
    if decoded.dicom_source is not None:
        state.store.put(job.id, results.INPUT_VOLUME, volume.to_nifti_bytes())
        info["volume_url"] = results.volume_url(job.id)
    return store_result(
        state,
        job,
        hands,
        input_info=info,
        timings=timings,
        label_blobs=labels,
        slice_blobs=slices,
        seg_blobs=segs,
        started=started,
    )


def _seg(source: object, labels: np.ndarray, side: str) -> bytes:
    """The DICOM Segmentation of the bones referencing the source series (service.dicom_seg)."""
    from service import dicom_seg

    return dicom_seg.seg_bytes(dicom_seg.build_seg(source, labels, side=side))  # type: ignore[arg-type]


# -- photos --------------------------------------------------------------------------------------------------


def run_rgb(state: ServiceState, job: Job, upload: Upload, side: str) -> bytes:
    started = time.perf_counter()
    job.update("decoding", 0.05)
    try:
        image = decode_image(upload.path, state.settings)
    finally:
        upload.cleanup()
    timings = {"decode": _ms(started)}
    pipelines = state.pipelines
    if pipelines is None:
        state.require_model()
        raise ServiceError(503, "model_unavailable", "the service is still loading")
    t = time.perf_counter()
    hands = pipelines.run_rgb(image.rgb, image.exif, side, job.update)
    timings["inference"] = _ms(t)
    t = time.perf_counter()
    labels = {
        i: blob for i, hand in enumerate(hands) if (blob := pipelines.rgb_labels_png(hand, image.rgb)) is not None
    }
    overlays = {i: blob for i, hand in enumerate(hands) if (blob := pipelines.rgb_overlay_raw(hand)) is not None}
    timings["labels"] = _ms(t)
    height, width = image.rgb.shape[:2]
    return store_result(
        state,
        job,
        hands,
        input_info={"format": image.format, "size_px": [width, height]},
        timings=timings,
        label_blobs=labels,
        overlay_blobs=overlays,
        started=started,
    )
