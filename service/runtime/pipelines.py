"""The MRI and photo pipelines as the service calls them, their models behind the service's batchers.

A pipeline whose code or trained model is missing is recorded as unavailable (with the reason, shown at
``/readyz``); its route then answers 503 ``model_unavailable`` rather than anything made up.
"""

from __future__ import annotations

import hashlib
import json
import logging
import threading
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from piano.errors import PianoError
from piano.io.volume import Volume
from piano.model import PianoModel
from piano.result import HandResult
from service.config import Settings
from service.errors import model_unavailable

if TYPE_CHECKING:  # imported where they are used: each pipeline is optional
    from piano.lbs import NumpyPiano
    from piano.mri.pipeline import MriTrust
    from piano.rgb.pipeline import RgbModels

log = logging.getLogger("piano_serve")

MRI_ENCODER = "encoder.onnx"
MRI_BONENET = "bonenet.onnx"
MRI_FINE_BONENET = "bonenet_fine.onnx"
MRI_FINGER_POSE = "fingerpose.onnx"
Progress = Callable[[str, float], None]


def _manifest(directory: Path) -> dict[str, Any]:
    for name in ("manifest.json", "MANIFEST.json"):
        path = directory / name
        if path.is_file():
            try:
                data = json.loads(path.read_text())
            except (OSError, ValueError):
                return {}
            return data if isinstance(data, dict) else {}
    return {}


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _describe(path: Path) -> dict[str, str]:
    # File names only: responses must not tell clients where the server keeps its files.
    return {"file": path.name, "sha256": _sha256(path)} if path.is_file() else {"file": path.name}


class Pipelines:
    """Loads what is available; ``errors`` says why the rest is not."""

    def __init__(
        self,
        settings: Settings,
        model: PianoModel,
        make_batcher: Callable[..., Any],
        routes: tuple[str, ...] = ("mri", "rgb"),
    ) -> None:
        """``routes``: the pipelines to load (a worker process loads only its own route's)."""
        self.settings = settings
        self.model = model
        self.make_batcher = make_batcher
        self.errors: dict[str, str] = {}
        self.info: dict[str, Any] = {}
        self._mri_encoder: Any = None  # the batchers (or the Ray replicas' handles) in front of the models
        self._mri_bonenet: Any = None
        self._mri_fine_bonenet: Any = None
        self._mri_finger_pose: Any = None
        self._mri_trust: MriTrust | None = None
        self._mri_layer: NumpyPiano | None = None
        self._rgb_models: RgbModels | None = None
        self._local = threading.local()
        if "mri" in routes:
            self._load_mri()
        if "rgb" in routes:
            self._load_rgb()

    # -- MRI -----------------------------------------------------------------------------------------------

    def _load_mri(self) -> None:
        directory = self.settings.mri_model_dir
        path = directory / MRI_ENCODER
        try:
            import piano.mri.pipeline  # noqa: F401
        except ImportError as exc:
            self.errors["mri"] = f"the MRI pipeline (piano.mri) is not installed: {exc}"
            return
        if not path.is_file():
            self.errors["mri"] = f"the trained MRI encoder is missing at {path}"
            return
        try:
            from piano.mri.pipeline import load_encoder  # checks the sha256 recorded in the manifest beside it

            session = load_encoder(path, intra_threads=self.settings.onnx_threads)
        except PianoError as exc:
            self.errors["mri"] = exc.message
            return
        from piano.lbs import NumpyPiano

        self._mri_encoder = self.make_batcher(session, "mri_encoder")
        self._mri_layer = NumpyPiano(self.model, 10)
        manifest = _manifest(directory)
        self.info["mri_encoder"] = {
            "file": path.name,
            "sha256": _sha256(path),
            **{k: manifest[k] for k in ("version", "generator_version", "date", "metrics") if k in manifest},
        }
        # All optional: without the bone net the MRI route answers with the encoder's own (coarser) estimate,
        # without the fine bone net its label volumes are the fitted bones rasterised (extras.labels_source),
        # without the finger pose net the bone fit starts from the encoder's fingers.
        self._mri_bonenet = self._load_optional(directory / MRI_BONENET, "mri_bonenet", "encoder-only estimates")
        if self._mri_bonenet is not None:
            self._mri_finger_pose = self._load_optional(
                directory / MRI_FINGER_POSE, "mri_finger_pose", "bone fits from the encoder's fingers"
            )
        if self._mri_bonenet is not None and self.settings.mri_labels_from_evidence:
            self._mri_fine_bonenet = self._load_optional(
                directory / MRI_FINE_BONENET, "mri_bonenet_fine", "labels from the fit"
            )
        from piano.mri.pipeline import MriTrust

        trust = MriTrust.from_manifests(path, directory / MRI_BONENET)  # calibrated for these models
        self._mri_trust = trust.with_restarts() if self.settings.mri_restart_fits else trust

    @property
    def mri_trust(self) -> MriTrust | None:
        """The MRI pipeline's limits (None until the MRI models are loaded)."""
        return self._mri_trust

    def _load_optional(self, path: Path, name: str, without: str) -> Any:
        """A batcher for the optional MRI net at ``path`` (sha256-checked), or None; ``info[name]`` says which."""
        from piano.mri.pipeline import load_bonenet

        if not path.is_file():
            self.info[name] = {"file": path.name, "status": f"missing: {without}"}
            return None
        try:
            session = load_bonenet(path, intra_threads=self.settings.onnx_threads)
        except PianoError as exc:
            self.errors[name] = exc.message
            return None
        self.info[name] = {"file": path.name, "sha256": _sha256(path)}
        return self.make_batcher(session, name)

    def run_mri(self, volume: Volume, side: str, progress: Progress) -> list[HandResult]:
        """β, θ, joints (world RAS mm) of the hand in ``volume``."""
        if self._mri_encoder is None:
            raise model_unavailable(self.errors.get("mri", "the MRI pipeline is not available"))
        from piano.mri import pipeline as mri

        progress("inference", 0.3)
        bone_fit = self._bone_fit()
        return mri.predict(
            volume,
            self._mri_encoder,
            self.model,
            side=side,
            layer=self._mri_layer,
            fitter=bone_fit.fitter,
            bonenet=self._mri_bonenet,
            bone_fit=bone_fit,
            trust=self._mri_trust,
            fine_bonenet=self._mri_fine_bonenet,
            finger_pose=self._mri_finger_pose,
        )

    def _bone_fit(self):
        """One bone fit per job thread, built once (layer tables, anatomical frames, vertex subsets)."""
        bone_fit = getattr(self._local, "mri_bone_fit", None)
        if bone_fit is None:
            from piano.mri.bones import BoneFit

            bone_fit = self._local.mri_bone_fit = BoneFit(self.model)
        return bone_fit

    def refit_mri(self, bones, hand: HandResult, joints: dict, reject_fingers: tuple[str, ...]) -> HandResult:
        """``hand`` fitted again to its bone map with a person's corrections (:func:`piano.mri.refit`)."""
        if self._mri_encoder is None:
            raise model_unavailable(self.errors.get("mri", "the MRI pipeline is not available"))
        from piano.mri import pipeline as mri

        return mri.refit(bones, hand, self.model, joints=joints, reject_fingers=reject_fingers,
                         bone_fit=self._bone_fit(), trust=self._mri_trust)  # fmt: skip

    def mri_labels(self, hand: HandResult, volume: Volume) -> np.ndarray:
        """The hand's bones as a uint8 label volume in the input's own grid."""
        from piano.mri import pipeline as mri

        return mri.label_volume(self.model, hand, volume.shape, volume.affine)

    # -- photos --------------------------------------------------------------------------------------------

    def _load_rgb(self) -> None:
        try:
            from piano.rgb import pipeline as rgb
        except ImportError as exc:
            self.errors["rgb"] = f"the photo pipeline (piano.rgb) is not installed: {exc}"
            return
        try:
            models = rgb.load_models(
                self.settings.rgb_detector_dir, self.settings.rgb_model_dir, intra_threads=self.settings.onnx_threads
            )
        except PianoError as exc:
            self.errors["rgb"] = exc.message
            return
        except (OSError, ValueError) as exc:  # a missing or malformed keypoint map / regressor
            self.errors["rgb"] = f"the photo pipeline's models cannot be loaded: {exc}"
            return
        body = None
        if models.body is not None:  # the hand proposals from the body, when set-up built their models
            from piano.rgb.body import BodyModels

            body = BodyModels(
                pose=self.make_batcher(models.body.pose, "rgb_pose"),
                pose_landmarks=self.make_batcher(models.body.pose_landmarks, "rgb_pose_landmarks"),
                recrop=self.make_batcher(models.body.recrop, "rgb_recrop"),
            )
        self._rgb_models = rgb.RgbModels(
            palm=self.make_batcher(models.palm, "rgb_palm"),
            landmarks=self.make_batcher(models.landmarks, "rgb_landmarks"),
            lift=self.make_batcher(models.lift, "rgb_lift"),
            keypoint_map=models.keypoint_map,
            body=body,
        )
        self.info["rgb_detector"] = {
            "palm": _describe(self.settings.rgb_detector_dir / rgb.PALM_FILE),
            "landmarks": _describe(self.settings.rgb_detector_dir / rgb.LANDMARK_FILE),
        }
        self.info["rgb_lift"] = {
            **_describe(self.settings.rgb_model_dir / rgb.LIFT_FILE),
            **{k: v for k, v in _manifest(self.settings.rgb_model_dir).items() if k in ("version", "date", "metrics")},
        }

    def _rgb_context(self):
        """One fitting context per job thread (built once; the fitter is not shared between threads)."""
        context = getattr(self._local, "rgb_context", None)
        if context is None:
            from piano.rgb import pipeline as rgb

            context = self._local.rgb_context = rgb.RgbContext(self.model)
        return context

    def run_rgb(self, rgb_image: np.ndarray, exif: dict, side: str, progress: Progress) -> list[HandResult]:
        """Every hand in the photo: β, θ, joints in camera mm, label image and overlay in ``extras``."""
        if self._rgb_models is None:
            raise model_unavailable(self.errors.get("rgb", "the photo pipeline is not available"))
        from piano.rgb import pipeline as rgb

        progress("inference", 0.2)
        return rgb.predict(rgb_image, self._rgb_models, self.model, exif=exif, context=self._rgb_context(), side=side)

    def refit_rgb(self, rgb_image: np.ndarray, hand: HandResult, joints: dict, reject_fingers: tuple[str, ...]
                  ) -> HandResult:  # fmt: skip
        """``hand`` fitted again to its keypoints with a person's corrections (:func:`piano.rgb.refit`)."""
        if self._rgb_models is None:
            raise model_unavailable(self.errors.get("rgb", "the photo pipeline is not available"))
        from piano.rgb import pipeline as rgb

        return rgb.refit(rgb_image, hand, self._rgb_models, self.model, joints=joints, reject_fingers=reject_fingers,
                         context=self._rgb_context())  # fmt: skip

    def rgb_overlay_raw(self, hand: HandResult) -> bytes | None:
        """The photo with this hand's bones drawn over it as a raw ``.npy`` (PNG-encoded on first GET: encoding
        a megapixel PNG costs more than the whole fit, so it stays out of the request)."""
        overlay = hand.artifacts.get("overlay")
        if not isinstance(overlay, np.ndarray) or overlay.ndim != 3:
            return None
        from service.results import npy_bytes

        return npy_bytes(np.asarray(overlay, dtype=np.uint8))

    def rgb_labels_png(self, hand: HandResult, rgb: np.ndarray) -> bytes | None:
        """The pipeline's per-pixel bone label image (photo size) as PNG, if it made one."""
        labels = hand.artifacts.get("label_image")
        if not isinstance(labels, np.ndarray) or labels.shape != rgb.shape[:2]:
            return None
        from service.preview import label_png

        return label_png(labels)
