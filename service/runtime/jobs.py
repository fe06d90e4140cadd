"""The work behind each POST, as plain blocking functions (never run on the event loop).

An MRI or photo job (:func:`compute_mri`, :func:`compute_rgb`) decodes its input file, runs its pipeline
(models through the batchers), and encodes the result into an :class:`Outcome`: the result document and the
blobs to store. It runs where the pipeline lives (a worker process, or the API process's job threads in thread
mode) and reports ``(stage, progress)`` as it goes; :func:`save_result` then writes the outcome to the store
in the API process. The upload's temporary file is removed when decoding is done, whatever happens.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, cast

import numpy as np

from piano.errors import InvalidInputError
from piano.io.volume import Volume
from piano.model import PianoModel
from piano.result import Diagnostics, HandResult
from service import preview, results
from service.decode import decode_image, decode_volume
from service.errors import ServiceError
from service.runtime.layer import LEFT_MIRROR, check_params, place
from service.runtime.pipelines import Pipelines
from service.state import Job, ServiceState
from service.storage.store import ResultStore

SIDES = ("auto", "left", "right")
Progress = Callable[[str, float], None]


class PipelineContext(Protocol):
    """What a pipeline job needs from where it runs (:class:`ServiceState` or a worker process's context)."""

    settings: Any
    pipelines: Pipelines | None

    def require_model(self) -> Any: ...


@dataclass
class Outcome:
    """A finished job: the result document (without ``expires_at``) and the blobs to store beside it."""

    result_id: str
    doc: dict[str, Any]
    blobs: dict[str, bytes]


def _ms(start: float) -> float:
    return round((time.perf_counter() - start) * 1000.0, 3)


def check_side(side: str) -> str:
    if side not in SIDES:
        raise ServiceError(422, "bad_side", f"side must be one of {', '.join(SIDES)}")
    return side


def build_result(
    ctx: PipelineContext,
    result_id: str,
    kind: str,
    hands: list[HandResult],
    *,
    input_info: dict[str, Any],
    timings: dict[str, float],
    label_blobs: dict[int, bytes],
    slice_blobs: dict[int, bytes] | None = None,
    seg_blobs: dict[int, bytes] | None = None,
    sr_blobs: dict[int, bytes] | None = None,
    overlay_blobs: dict[int, bytes] | None = None,
    extra_blobs: dict[str, bytes] | None = None,
    measurements: bool = True,
    started: float,
) -> Outcome:
    """The result document and every blob of a result, not yet stored."""
    model = ctx.require_model()
    encode_start = time.perf_counter()
    blobs: dict[str, bytes] = dict(extra_blobs or {})
    docs = []
    for i, hand in enumerate(hands):
        doc = results.hand_json(
            model,
            hand,
            result_id=result_id,
            index=i,
            kind=kind,
            has_labels=i in label_blobs,
            measurements=results.measurements_of(model, hand) if measurements else None,
        )
        blobs[results.hand_npz_name(i)] = results.hand_npz(hand)
        if i in label_blobs:
            blobs[results.labels_name(i, kind)] = label_blobs[i]
        if slice_blobs and i in slice_blobs:
            blobs[results.slice_name(i)] = slice_blobs[i]
        if seg_blobs and i in seg_blobs:
            blobs[results.seg_name(i)] = seg_blobs[i]
            doc["seg_url"] = results.seg_url(result_id, i)
        if sr_blobs and i in sr_blobs:
            blobs[results.sr_name(i)] = sr_blobs[i]
            doc["sr_url"] = results.sr_url(result_id, i)
        if overlay_blobs and i in overlay_blobs:
            blobs[results.overlay_raw_name(i)] = overlay_blobs[i]
            doc["overlay_url"] = results.overlay_url(result_id, i)
        docs.append(doc)
    timings = {**timings, "encode": _ms(encode_start)}
    timings["total"] = _ms(started)
    doc = {
        "id": result_id,
        "kind": kind,
        "status": "done",
        "input": input_info,
        "hands": docs,
        "timings_ms": timings,
        "result_url": results.result_url(result_id),
    }
    return Outcome(result_id, doc, blobs)


def save_result(store: ResultStore, outcome: Outcome, models: dict[str, Any]) -> bytes:
    """Write every blob, then ``result.json`` (last: its presence means the result is complete); returns the
    response document as JSON bytes (encoded once). ``models``: the service's models, named in the document."""
    started = time.perf_counter()
    for name, data in outcome.blobs.items():
        store.put(outcome.result_id, name, data)
    doc = {**outcome.doc, "models": models, "expires_at": time.time() + store.ttl_s}
    doc["timings_ms"] = {**doc["timings_ms"], "store": _ms(started)}
    body = results.dumps(doc)
    store.put(outcome.result_id, results.RESULT_JSON, body)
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
    job: Job,
    arrays: tuple,
    outputs: dict[str, np.ndarray],
    started: float,
    infer_ms: float,
    measurements: bool = True,
) -> bytes:
    """The layer's outputs placed, measured, encoded and stored as ``job``'s result; the response JSON."""
    theta, beta, trans, sides = arrays
    hands = layer_hands(theta, beta, trans, sides, outputs)
    outcome = build_result(
        state,
        job.id,
        job.kind,
        hands,
        input_info={"hands": len(hands)},
        timings={"inference": infer_ms},
        label_blobs={},
        measurements=measurements,
        started=started,
    )
    return save_result(state.store, outcome, state.models_info())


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


def _pipelines(ctx: PipelineContext) -> Pipelines:
    if ctx.pipelines is None:
        ctx.require_model()
        raise ServiceError(503, "model_unavailable", "the service is still loading")
    return ctx.pipelines


def compute_mri(
    ctx: PipelineContext, result_id: str, path: Path, side: str, series_uid: str | None, progress: Progress
) -> Outcome:
    """Decode the scan at ``path`` (removed once read), fit the hand, encode labels, slices and DICOM SEG."""
    started = time.perf_counter()
    progress("decoding", 0.05)
    try:
        memory = getattr(ctx, "memory", None)  # the MRI jobs' memory budget where this process keeps one
        reserve = None if memory is None else (lambda n: memory.reserve(result_id, n))
        decoded = decode_volume(path, ctx.settings, series_uid, reserve)
    finally:
        path.unlink(missing_ok=True)
    volume = decoded.volume
    timings = {"decode": _ms(started)}
    pipelines = _pipelines(ctx)
    t = time.perf_counter()
    hands = pipelines.run_mri(volume, side, progress)
    timings["inference"] = _ms(t)
    progress("labels", 0.7)
    t = time.perf_counter()
    labels: dict[int, bytes] = {}
    slices: dict[int, bytes] = {}
    segs: dict[int, bytes] = {}
    srs: dict[int, bytes] = {}
    extra: dict[str, bytes] = {}
    for i, hand in enumerate(hands):
        if (bones := hand.artifacts.get("bone_map")) is not None:
            extra[results.bones_name(i)] = results.npz_bytes(**bones.arrays())
        label_volume = pipelines.mri_labels(hand, volume)
        labels[i] = Volume(label_volume, volume.affine).to_nifti_bytes(dtype=np.uint8)
        picked = preview.extract_slice(volume.data, label_volume, volume.spacing)
        slices[i] = results.npz_bytes(**picked)
        if decoded.dicom_source is not None:
            segs[i], srs[i] = _dicom_objects(decoded.dicom_source, label_volume, hand, ctx.require_model())
    timings["labels"] = _ms(t)
    progress("encoding", 0.9)
    info = volume_info(volume, decoded.source_format)
    if decoded.dicom_source is not None:
        extra[results.INPUT_VOLUME] = volume.to_nifti_bytes()
        info["volume_url"] = results.volume_url(result_id)
    return build_result(
        ctx,
        result_id,
        "mri",
        hands,
        input_info=info,
        timings=timings,
        label_blobs=labels,
        slice_blobs=slices,
        seg_blobs=segs,
        sr_blobs=srs,
        extra_blobs=extra,
        started=started,
    )


def _dicom_objects(source: object, labels: np.ndarray, hand: HandResult, model: PianoModel) -> tuple[bytes, bytes]:
    """The DICOM Segmentation of the bones and the joints' Structured Report (its evidence: the source series
    and that SEG), both in the source series' study (piano.io.dicom_seg, piano.io.dicom_sr)."""
    from piano.io import dicom_seg, dicom_sr

    seg = dicom_seg.build_seg(source, labels, side=hand.side)  # type: ignore[arg-type]
    sigma = hand.extras.get("joint_sigma_mm")
    sr = dicom_sr.build_joints_sr(source, hand.joints, model.joint_names, side=hand.side, seg=seg,  # type: ignore[arg-type]
                                  sigma_mm=None if sigma is None else np.asarray(sigma))  # fmt: skip
    return dicom_seg.part10_bytes(seg), dicom_seg.part10_bytes(sr)


# -- photos --------------------------------------------------------------------------------------------------


def compute_rgb(ctx: PipelineContext, result_id: str, path: Path, side: str, progress: Progress) -> Outcome:
    """Decode the photo at ``path`` (removed once read), fit every hand, encode label images and overlays."""
    started = time.perf_counter()
    progress("decoding", 0.05)
    try:
        image = decode_image(path, ctx.settings)
        photo = path.read_bytes()  # kept with the result: a refit draws its overlay on it
    finally:
        path.unlink(missing_ok=True)
    timings = {"decode": _ms(started)}
    pipelines = _pipelines(ctx)
    t = time.perf_counter()
    hands = pipelines.run_rgb(image.rgb, image.exif, side, progress)
    timings["inference"] = _ms(t)
    t = time.perf_counter()
    labels = {
        i: blob for i, hand in enumerate(hands) if (blob := pipelines.rgb_labels_png(hand, image.rgb)) is not None
    }
    overlays = {i: blob for i, hand in enumerate(hands) if (blob := pipelines.rgb_overlay_raw(hand)) is not None}
    timings["labels"] = _ms(t)
    height, width = image.rgb.shape[:2]
    return build_result(
        ctx,
        result_id,
        "rgb",
        hands,
        input_info={"format": image.format, "size_px": [width, height]},
        timings=timings,
        label_blobs=labels,
        overlay_blobs=overlays,
        extra_blobs={results.INPUT_PHOTO: photo},
        started=started,
    )


# -- refits -----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Refit:
    """A person's corrections to one hand of a result: joint index -> position (the result's frame, mm) and
    the fingers that sit on evidence not their own."""

    source_id: str
    hand: int
    joints: dict[int, list[float]]
    reject_fingers: tuple[str, ...]

    def joints_array(self) -> dict[int, np.ndarray]:
        return {j: np.asarray(p, dtype=np.float64) for j, p in self.joints.items()}

    def record(self, model: PianoModel) -> dict[str, Any]:
        """What the new result says it was made from (``refit_of``)."""
        return {"id": self.source_id, "hand": self.hand, "reject_fingers": list(self.reject_fingers),
                "joints": {model.joint_names[j]: p for j, p in self.joints.items()}}  # fmt: skip


def hand_from_doc(doc: dict[str, Any], vertices: np.ndarray) -> HandResult:
    """A hand of a stored result document back as a :class:`HandResult` (its vertices from the result's npz)."""
    extras = cast(
        Diagnostics, {k: np.asarray(v) if isinstance(v, list) else v for k, v in (doc.get("extras") or {}).items()}
    )
    return HandResult(
        side=doc["side"], confidence=float(doc["confidence"]), beta=np.asarray(doc["beta"], np.float64),
        theta=np.asarray(doc["theta"], np.float64), translation_mm=np.asarray(doc["translation_mm"], np.float64),
        joints=np.asarray([j["position_mm"] for j in doc["joints"]], np.float64),
        vertices=np.asarray(vertices, np.float64), frame=doc["frame"], mirror=np.asarray(doc["mirror"], np.float64),
        extras=extras,
    )  # fmt: skip


def refit_mri(ctx: PipelineContext, result_id: str, path: Path, hand_doc: dict, vertices: np.ndarray,
              refit: Refit, input_info: dict, progress: Progress) -> Outcome:  # fmt: skip
    """Fit one hand of an MRI result again to its stored bone map (``path``, removed once read) with a
    person's corrections; its labels in the input's grid."""
    from piano.mri import pipeline as mri
    from piano.mri.bones import BoneMap

    started = time.perf_counter()
    try:
        bones = BoneMap.from_arrays(results.load_npz(path.read_bytes()))
    finally:
        path.unlink(missing_ok=True)
    pipelines = _pipelines(ctx)
    progress("refit", 0.3)
    t = time.perf_counter()
    hand = pipelines.refit_mri(bones, hand_from_doc(hand_doc, vertices), refit.joints_array(), refit.reject_fingers)
    timings = {"refit": _ms(t)}
    shape, affine = tuple(input_info["shape"]), np.asarray(input_info["affine"], np.float64)
    labels = mri.label_volume(ctx.require_model(), hand, shape, affine)
    outcome = build_result(
        ctx, result_id, "mri", [hand], input_info=input_info, timings=timings,
        label_blobs={0: Volume(labels, affine).to_nifti_bytes(dtype=np.uint8)},
        extra_blobs={results.bones_name(0): results.npz_bytes(**bones.arrays())}, started=started,
    )  # fmt: skip
    outcome.doc["refit_of"] = refit.record(ctx.require_model())
    return outcome


def refit_rgb(ctx: PipelineContext, result_id: str, path: Path, hand_doc: dict, vertices: np.ndarray,
              refit: Refit, input_info: dict, progress: Progress) -> Outcome:  # fmt: skip
    """Fit one hand of a photo result again to its detector keypoints with a person's corrections; its
    overlay and labels drawn on the stored photo (``path``, removed once read)."""
    started = time.perf_counter()
    try:
        image = decode_image(path, ctx.settings)
        photo = path.read_bytes()
    finally:
        path.unlink(missing_ok=True)
    pipelines = _pipelines(ctx)
    progress("refit", 0.3)
    t = time.perf_counter()
    hand = pipelines.refit_rgb(image.rgb, hand_from_doc(hand_doc, vertices), refit.joints_array(),
                               refit.reject_fingers)  # fmt: skip
    timings = {"refit": _ms(t)}
    labels = pipelines.rgb_labels_png(hand, image.rgb)
    overlay = pipelines.rgb_overlay_raw(hand)
    outcome = build_result(
        ctx, result_id, "rgb", [hand], input_info=input_info, timings=timings,
        label_blobs={0: labels} if labels is not None else {},
        overlay_blobs={0: overlay} if overlay is not None else None,
        extra_blobs={results.INPUT_PHOTO: photo}, started=started,
    )  # fmt: skip
    outcome.doc["refit_of"] = refit.record(ctx.require_model())
    return outcome


# What a worker process can run, by name (the route's own job has the route's name):
# ``(ctx, result_id, *args, progress) -> Outcome``.
PIPELINE_JOBS: dict[str, Callable[..., Outcome]] = {
    "mri": compute_mri, "rgb": compute_rgb, "mri_refit": refit_mri, "rgb_refit": refit_rgb,
}  # fmt: skip
