"""Pydantic models of the HTTP API (request bodies and responses); the field names are relied on by clients."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field

Vec3 = list[float]

# Parameter ranges the layer accepts (beyond them no hand is plausible; see service.runtime.layer.check_params).
MAX_BETA = 1e4
MAX_TRANSLATION_MM = 1e6
MAX_ANGLE_RAD = 12.566  # 4 pi
BetaValue = Annotated[float, Field(ge=-MAX_BETA, le=MAX_BETA, allow_inf_nan=False)]
AngleValue = Annotated[float, Field(ge=-MAX_ANGLE_RAD, le=MAX_ANGLE_RAD, allow_inf_nan=False)]
MmValue = Annotated[float, Field(ge=-MAX_TRANSLATION_MM, le=MAX_TRANSLATION_MM, allow_inf_nan=False)]
ThetaRow = Annotated[list[AngleValue], Field(min_length=3, max_length=3)]


class Joint(BaseModel):
    """One of the 25 PIANO joints."""

    name: str = Field(description="official joint name (carpal, met1, pro1, ..., dis5_end)")
    parent: str | None = Field(description="name of the parent joint; null for the root (carpal)")
    position_mm: Vec3 = Field(description="position in the hand's frame, millimetres", min_length=3, max_length=3)


class Hand(BaseModel):
    """One hand found in the input."""

    model_config = ConfigDict(extra="allow")

    side: Literal["right", "left"]
    confidence: float = Field(ge=0.0, le=1.0)
    beta: list[float] = Field(description="PIANO shape coefficients")
    theta: list[Vec3] = Field(description="20 axis-angle rows: row 0 global rotation, rows 1..19 the bones")
    translation_mm: Vec3 = Field(description="root (carpal) joint position passed to the layer as trans")
    joints: list[Joint]
    measurements: dict[str, Any] | None = Field(
        None, description="bone lengths (mm), joint angles (deg), bone volumes (mm^3); null if not computed"
    )
    frame: str = Field(description="world_ras_mm (MRI: the input's NIfTI world), camera_mm (photo), piano_mm (layer)")
    mirror: list[list[float]] = Field(
        description="4x4 applied after the right-hand PIANO layer: identity for right hands, x negated for left"
    )
    mesh_url: str = Field(description="GLB of the posed bones (metres, same frame)")
    obj_url: str | None = Field(
        None, description="OBJ of the posed bones, one object per bone (mm; MRI: tagged SPACE=RAS, ?space=lps)"
    )
    stl_url: str | None = Field(
        None, description="zip of 20 binary STL files, one per bone (mm; MRI: headers say SPACE=RAS, ?space=lps)"
    )
    labels_url: str | None = Field(None, description="label volume (.nii.gz, input grid) or label PNG (photo size)")
    seg_nrrd_url: str | None = Field(
        None, description="MRI: the label volume as a 3D Slicer segmentation (.seg.nrrd, 20 named and coded bones)"
    )
    preview_url: str = Field(description="PNG to glance at: the bones rendered (MRI: with a labelled slice)")
    seg_url: str | None = Field(None, description="MRI from DICOM: DICOM Segmentation of the bones")
    sr_url: str | None = Field(
        None, description="MRI from DICOM: the 25 joints as a DICOM Structured Report (TID 1500, 3D points in LPS mm)"
    )
    overlay_url: str | None = Field(None, description="photo: the bones drawn over the photo (PNG)")
    extras: dict[str, Any] | None = Field(
        None,
        description="how the hand was found and how sure the pipeline is (piano.result.Diagnostics): photo "
        "keypoints (px), camera, fit errors; MRI refinement, side source, fingers_uncertain, joint_sigma_mm, "
        "labels_source (the label volume from the image's evidence or the fit rasterised), fine_refit (the bones "
        "refitted to the 1 mm evidence)",
    )


class ResultDoc(BaseModel):
    """What POST /v1/mri, /v1/rgb and /v1/layer answer, and GET /v1/results/{id} returns again."""

    model_config = ConfigDict(extra="allow")

    id: str
    kind: Literal["mri", "rgb", "layer"]
    status: Literal["done"] = "done"
    input: dict[str, Any]
    hands: list[Hand]
    timings_ms: dict[str, float]
    models: dict[str, Any]
    result_url: str
    expires_at: float = Field(description="Unix time after which the result may be deleted")


class JobStatus(BaseModel):
    """Answer of an ``?async=true`` POST (202) and of GET /v1/results/{id} while the job runs."""

    id: str
    kind: Literal["mri", "rgb", "layer"]
    status: Literal["queued", "running", "failed"]
    progress: float = Field(ge=0.0, le=1.0)
    stage: str
    status_url: str
    error: dict[str, Any] | None = None


class ErrorBody(BaseModel):
    """Every error: a stable machine-readable code and a human message."""

    error: str
    detail: Any


class LayerHand(BaseModel):
    """PIANO parameters of one hand for POST /v1/layer."""

    model_config = ConfigDict(extra="forbid")

    beta: list[BetaValue] = Field(default_factory=lambda: [0.0] * 10, min_length=10, max_length=10)
    theta: list[ThetaRow] = Field(
        default_factory=lambda: [[0.0, 0.0, 0.0] for _ in range(20)],
        min_length=20,
        max_length=20,
        description="20 rows of 3 axis-angle components (radians)",
    )
    translation_mm: list[MmValue] = Field(default_factory=lambda: [0.0, 0.0, 0.0], min_length=3, max_length=3)
    side: Literal["right", "left"] = "right"


MAX_LAYER_HANDS = 64


class LayerBatch(BaseModel):
    """Several hands in one POST /v1/layer request."""

    model_config = ConfigDict(extra="forbid")

    hands: list[LayerHand] = Field(min_length=1, max_length=MAX_LAYER_HANDS)


LayerRequest = LayerHand | LayerBatch


FingerName = Literal["thumb", "index", "middle", "ring", "little"]
Position = Annotated[list[MmValue], Field(min_length=3, max_length=3)]


class RefitRequest(BaseModel):
    """A person's corrections to one hand of a result, for POST /v1/results/{id}/refit."""

    model_config = ConfigDict(extra="forbid")

    hand: int = Field(0, ge=0, le=63, description="which hand of the result (0 = first)")
    joints: dict[str, Position] = Field(
        default_factory=dict, max_length=25,
        description="joint name -> where it is (mm, in the result's frame: world_ras_mm for MRI, camera_mm for photos)",
    )  # fmt: skip
    reject_fingers: list[FingerName] = Field(
        default_factory=list, max_length=5, description="fingers fitted to evidence not their own ('not this one')"
    )


class Health(BaseModel):
    status: str


class RouteReady(BaseModel):
    """Whether one route (mri, rgb, layer) can take work now, and how loaded it is."""

    ready: bool
    reason: str | None = Field(description="why not: models missing, no worker, queue full; null when ready")
    queue_depth: int = Field(description="requests waiting for a slot")
    queue_size: int = Field(description="most requests that may wait; beyond it 503 queue_full")
    in_flight: int = Field(description="requests holding a slot")
    concurrency: int = Field(description="slots: the route's worker processes, or layer requests at once")
    workers: int | None = Field(description="worker processes alive (null: the route runs in the API process)")
    retry_after_s: int = Field(description="the Retry-After this route would answer now")


class Ready(BaseModel):
    ready: bool
    routes: dict[str, RouteReady]
    models: dict[str, Any]
