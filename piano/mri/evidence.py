"""The evidence-first MRI pipeline: the hand's identity and pose read from bone evidence alone.

Local evidence transfers across contrasts, protocols and patients; the global appearance of a scan (its
soft-tissue envelope, its contrast) does not. So after finding the hand (:func:`piano.mri.find_hand`) every
step reads bones, never intensities:

1. :func:`bone_map`: the bone net (``bonenet.onnx``, trained SynthSeg-style with
   ``python -m model_export.mri.bonenet --ranges full``) on a 2 mm world-aligned grid over the whole region
   ``find_hand`` returns (:func:`piano.mri.geometry.region_grid`): which voxels are bone.
2. :mod:`piano.mri.geometry`: the bone identity net (``boneid.onnx``, :mod:`model_export.mri.boneid`, trained
   on synthesised bone maps) labels the map with the 20 PIANO bones and the forearm from its shape alone, in
   the map's principal frame; PIANO posed on the labelled bones' centroids, as a right hand and as a left
   one, gives the start and the side.
3. :class:`piano.mri.bones.BoneFit`: PIANO fitted per bone, each bone's surface on its own labelled bone's
   boundary (a finger can no longer land on its neighbour), with a search over each finger's angles. With
   ``side="auto"`` and two sides that explain the centroids about as well, both are fitted and the one whose
   bones sit better on the map wins (``extras["side_source"] = "bone_fit"``).
4. :func:`label_volume`: the fitted bones rasterised in the input's own grid (``extras["labels_source"]``).
5. How sure: ``bone_surface_mm``, the fingers not to rely on (:func:`finger_quality`) and each joint's standard
   deviation (``joint_sigma_mm``, :func:`joint_sigma`), from limits calibrated on tuning scans and stored in
   the identity net's manifest (:class:`MriLimits`).

This pipeline is the successor of :func:`piano.mri.predict` (the encoder's global regression, then the bone
fit); the service and ``piano mri`` switch to it once a trained identity net is committed in ``models/mri``.

Frames: world RAS mm throughout; a left hand is fitted as a right PIANO hand in the world with x negated
(``HandResult.mirror = diag(-1, 1, 1, 1)``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from piano.errors import InvalidInputError, NoHandFoundError
from piano.fitting import Fitter
from piano.io.volume import Volume
from piano.lbs import NumpyPiano
from piano.model import FINGER_NAMES, PianoModel
from piano.mri.bones import SPACING_MM as BONE_SPACING_MM
from piano.mri.bones import BoneFit, BoneFitResult, BoneMap, binned_sigma, joint_surface_mm, world_result
from piano.mri.geometry import MIN_VISIBLE_SHARE, CentroidFit, bone_centroids, hand_map, identify, region_grid
from piano.mri.pipeline import encoder_resolution, find_hand, label_volume, load_bonenet, map_image, write_files
from piano.result import HandResult, result_to_json
from piano.runtime import Infer, OnnxModel

__all__ = ["MriFitters", "MriLimits", "MriModels", "bone_map", "label_volume", "load_models", "predict"]


@dataclass(frozen=True)
class MriLimits:
    """The pipeline's calibrated limits (chosen on tuning scans by ``python -m model_export.mri.evaluate
    --calibrate``, stored in ``boneid.json`` under ``"limits"``; these defaults stand in without one).

    Attributes:
        min_hand_bone_ml: less bone identified as hand bone than this is no hand.
        max_centroid_mm: a centroid fit worse than this (mm RMS) is no hand.
        bone_surface_max_mm: a bone fit whose bones lie farther than this (mean mm) from the map's boundaries
            is no hand: bones that fit nowhere are not a hand's.
        finger_surface_trust_mm: a finger farther than this from its bones is reported uncertain.
        side_margin: with ``side="auto"``, both sides are bone-fitted when the worse side's centroid cost is
            less than this factor times the better one's.
        sigma_edges_mm: finger surface distances (mm) that split the joints into bins for ``sigma_mm``.
        sigma_mm: per bin (``len(sigma_edges_mm) + 1``), a joint's standard deviation per axis (mm).
    """

    min_hand_bone_ml: float = 15.0
    max_centroid_mm: float = 12.0
    bone_surface_max_mm: float = 3.5
    finger_surface_trust_mm: float = 1.8
    side_margin: float = 1.5
    sigma_edges_mm: tuple[float, ...] = (1.4, 1.8, 2.4)
    sigma_mm: tuple[float, ...] = (1.5, 2.5, 4.0, 8.0)

    @classmethod
    def from_manifest(cls, path: str | Path | None) -> MriLimits:
        """The ``"limits"`` of a manifest (``boneid.json``) over these defaults; the defaults without one."""
        data = json.loads(Path(path).read_text()).get("limits", {}) if path and Path(path).is_file() else {}
        known = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items() if k in cls.__dataclass_fields__}
        return cls(**known)  # type: ignore[arg-type]  # the manifest's values, by field name


@dataclass(frozen=True)
class MriModels:
    """The pipeline's networks (any :class:`~piano.runtime.Infer`, e.g. a service batcher) and limits."""

    bonenet: Infer
    boneid: Infer
    limits: MriLimits = field(default_factory=MriLimits)


@dataclass
class MriFitters:
    """The fitters of one model, built once (layer tables, anatomical frames, vertex subsets) and reused;
    not shared between threads."""

    model: PianoModel
    fitter: Fitter = field(init=False)
    bone_fit: BoneFit = field(init=False)
    centroid_fit: CentroidFit = field(init=False)

    def __post_init__(self) -> None:
        self.fitter = Fitter(self.model, 10)
        self.bone_fit = BoneFit(self.model, self.fitter)
        self.centroid_fit = CentroidFit(self.model, self.fitter)

    @property
    def layer(self) -> NumpyPiano:
        return self.fitter.layer


def bone_map(bonenet: Infer, volume: Volume, shape: tuple[int, int, int], affine: np.ndarray) -> BoneMap:
    """The bone net on ``volume`` resampled (:func:`resample`, :func:`normalise`) to the 2 mm grid
    ``(shape, affine)`` (world-aligned; :func:`piano.mri.geometry.region_grid`)."""
    image = map_image(volume, shape, affine)
    logits = np.asarray(bonenet({"volume": np.ascontiguousarray(image[None, None], dtype=np.float32)})["logits"])
    prob = (1.0 / (1.0 + np.exp(-logits[0, 0].astype(np.float64)))).astype(np.float32)
    return BoneMap(prob, affine, BoneMap.fov_of(volume, shape, affine))


def predict(
    volume: Volume, models: MriModels, model: PianoModel, *, side: str = "auto", fitters: MriFitters | None = None
) -> list[HandResult]:
    """Run the MRI pipeline on one volume: at most one hand (the largest foreground component).

    Args:
        volume: any grid (oblique, anisotropic), world RAS mm.
        models: the bone net, the bone identity net and the limits (:func:`load_models`).
        model: the PIANO model.
        side: ``"auto"`` (decided from the fitted geometry), ``"left"`` or ``"right"`` (kept as given).
        fitters: prebuilt :class:`MriFitters` for ``model`` (saves ~0.1 s per call).

    Returns:
        One :class:`HandResult` in ``frame="world_ras_mm"``; its ``extras`` say how it was made and how sure it
        is: ``refinement`` ("bones"), ``side_source`` ("centroids", "bone_fit" or "request"), ``bone_surface_mm``,
        ``bone_coverage``, ``centroid_mm``, ``finger_surface_mm``, ``fingers_uncertain``, ``joint_sigma_mm``
        ``[25, 3]`` and ``labels_source``.

    Raises:
        NoHandFoundError: no hand-sized foreground, too little bone identified as a hand's, or (with
            ``side="auto"``) bones that no hand fits (:class:`MriLimits`).
        InvalidInputError: ``side`` not one of auto/left/right.
    """
    if side not in ("auto", "left", "right"):
        raise InvalidInputError(f"side must be auto, left or right, got {side!r}", code="bad_side")
    fitters = fitters or MriFitters(model)
    limits = models.limits
    location = find_hand(encoder_resolution(volume))
    bones = bone_map(models.bonenet, volume, *region_grid(location.center, location.extent_mm))
    classes = identify(models.boneid, bones)
    centroids = bone_centroids(classes, bones.affine)
    hand_ml = float(centroids.count.sum()) * BONE_SPACING_MM**3 / 1000.0
    if hand_ml < limits.min_hand_bone_ml:
        raise NoHandFoundError(
            f"no hand found: {hand_ml:.0f} ml of bone look like a hand's (at least {limits.min_hand_bone_ml:.0f})",
            confidence=0.0,
        )
    sides = {"auto": (False, True), "right": (False,), "left": (True,)}[side]
    starts = {m: fitters.centroid_fit.fit(centroids, m) for m in sides}
    order = sorted(sides, key=lambda m: starts[m][1])
    best_cost = starts[order[0]][1]
    # A side given by the caller is taken as given: its fit may be poor, but only the bone volume says no hand.
    forced = side != "auto"
    if not (forced or best_cost <= limits.max_centroid_mm):
        raise NoHandFoundError(
            f"no hand found: no hand's bones are arranged like these (centroid fit {best_cost:.1f} mm, at most "
            f"{limits.max_centroid_mm:.1f})",
            confidence=0.0,
        )
    hand = hand_map(bones, classes, fitters.centroid_fit.expected * MIN_VISIBLE_SHARE)
    both = len(order) == 2 and starts[order[1]][1] < limits.side_margin * best_cost
    fits = {m: _bone_fit(fitters, hand, starts[m][0], m) for m in (order if both else order[:1])}
    mirrored = min(fits, key=lambda m: fits[m].surface_mm)
    fitted = fits[mirrored]
    if not (forced or fitted.surface_mm <= limits.bone_surface_max_mm):
        raise NoHandFoundError(
            f"no hand found: the best hand's bones lie {fitted.surface_mm:.1f} mm from the bones in the image "
            f"(at most {limits.bone_surface_max_mm:.1f})",
            confidence=0.0,
        )
    quality = finger_quality(fitted, limits)
    source = "request" if forced else ("bone_fit" if both and mirrored != order[0] else "centroids")
    return [
        world_result(
            fitted.fit,
            mirrored,
            hand_confidence(fitted.surface_mm, limits),
            {
                "refinement": "bones",
                "side_source": source,
                "bone_surface_mm": fitted.surface_mm,
                "bone_coverage": fitted.coverage,
                "centroid_mm": starts[mirrored][1],
                "foreground_ml": location.volume_ml,
                "hand_bone_ml": hand_ml,
                "labels_source": "piano_fit",
                **quality,
                "joint_sigma_mm": joint_sigma(model, fitted, limits),
            },
        )
    ]


def hand_confidence(surface_mm: float, limits: MriLimits) -> float:
    """1 for bones that sit on the map as a trusted finger's do (:attr:`MriLimits.finger_surface_trust_mm`),
    falling linearly to 0.5 at :attr:`MriLimits.bone_surface_max_mm` (the no-hand limit) and below it beyond
    (a side forced by the caller can fit worse)."""
    lo, hi = limits.finger_surface_trust_mm, max(limits.bone_surface_max_mm, limits.finger_surface_trust_mm + 1e-6)
    return float(np.clip(1.0 - 0.5 * (surface_mm - lo) / (hi - lo), 0.0, 1.0))


def _bone_fit(fitters: MriFitters, hand: BoneMap, start: object, mirrored: bool) -> BoneFitResult:
    return fitters.bone_fit.fit(hand, start.theta, start.beta, start.trans, mirrored)  # type: ignore[attr-defined]


def finger_quality(fitted: BoneFitResult, limits: MriLimits) -> dict:
    """``finger_surface_mm`` (finger name -> mean mm of its visible bones from their labelled bones'
    boundaries, ``None`` outside the field of view) and ``fingers_uncertain``: those outside the field of view
    and those above :attr:`MriLimits.finger_surface_trust_mm`."""
    surface = {
        name: None if np.isnan(mm) else float(mm)
        for name, mm in zip(FINGER_NAMES, fitted.finger_surface_mm, strict=True)
    }
    uncertain = [n for n, mm in surface.items() if mm is None or mm > limits.finger_surface_trust_mm]
    return {"finger_surface_mm": surface, "fingers_uncertain": uncertain}


def joint_sigma(model: PianoModel, fitted: BoneFitResult, limits: MriLimits) -> np.ndarray:
    """``[25, 3]`` each joint's standard deviation per world axis (mm): the calibrated spread of joints whose
    finger sits as far from its bones (:attr:`MriLimits.sigma_mm`, binned by :attr:`MriLimits.sigma_edges_mm`)."""
    return binned_sigma(joint_surface_mm(model, fitted), limits.sigma_edges_mm, limits.sigma_mm)


def default_model_dir() -> Path:
    """The committed MRI models: ``models/mri/`` in the repository (each network beside its manifest)."""
    return Path(__file__).resolve().parents[2] / "models" / "mri"


BONENET = "bonenet.onnx"
BONEID = "boneid.onnx"


def load_models(directory: str | Path | None = None, *, intra_threads: int = 0, verify: bool = True) -> MriModels:
    """Open ``bonenet.onnx`` and ``boneid.onnx`` of ``directory`` (default :func:`default_model_dir`), each
    checked against the sha256 of the manifest beside it (``bonenet.json``, ``boneid.json``) with ``verify``,
    and the limits from ``boneid.json``.

    Raises:
        ModelRuntimeError: a missing file, a checksum mismatch, or a file onnxruntime cannot load.
    """
    directory = Path(directory) if directory is not None else default_model_dir()
    bonenet = load_network(directory / BONENET, intra_threads=intra_threads, verify=verify)
    boneid = load_network(directory / BONEID, intra_threads=intra_threads, verify=verify)
    return MriModels(bonenet, boneid, limits=MriLimits.from_manifest(directory / "boneid.json"))


def load_network(path: str | Path, *, intra_threads: int = 0, verify: bool = True) -> OnnxModel:
    """One of the pipeline's networks; with ``verify``, its sha256 checked against the manifest beside it
    (same name, ``.json``; :func:`piano.mri.load_bonenet`).

    Raises:
        ModelRuntimeError: missing file, checksum mismatch, or a file onnxruntime cannot load.
    """
    return load_bonenet(path, intra_threads=intra_threads, verify=verify)


def process_file(
    path: str | Path, out_dir: str | Path, models: MriModels, model: PianoModel, *, side: str = "auto",
    fitters: MriFitters | None = None,
) -> dict:  # fmt: skip
    """Run the pipeline on one NIfTI file and write ``<stem>.json``, ``<stem>.glb``, ``<stem>_labels.nii.gz``
    (:func:`piano.mri.pipeline.write_files`; a scan without a hand gets only the JSON, with its error)."""

    def run(volume: Volume) -> list[HandResult]:
        return predict(volume, models, model, side=side, fitters=fitters)

    return write_files(path, out_dir, model, run, result_to_json)
