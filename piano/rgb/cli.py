"""The ``piano rgb PHOTO... --out DIR`` subcommand (registered by :mod:`piano.cli`).

For each JPEG/PNG input (:func:`piano.rgb.pipeline.process_photo`): ``<stem>.json`` (per hand: side, confidence, beta,
theta, translation and named joints in ``camera_mm``, the detector's 21 keypoints in MediaPipe order, the
PIANO joints projected, the reprojection error, the camera used), ``<stem>_hand<k>.glb`` (bones in camera
space, metres), ``<stem>_labels.png`` (bone id + 1 per pixel, 0 background, the photo's size) and
``<stem>_overlay.png``; a photo without a hand gets only a JSON with ``"error": "no_hand_detected"``. A progress
bar runs over the files and ``summary.json`` lists them. Exit status 0 when every photo gave a hand, 1 when some
had none or could not be read.

Needs the hand detector converted at set-up (``artifacts/rgb/``; ``--detector``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

PHOTO_SUFFIXES = (".jpg", ".jpeg", ".png")


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``rgb`` on the ``piano`` command's subparsers."""
    from piano.cli_files import add_file_command

    p = add_file_command(
        subparsers,
        "rgb",
        "hand photo (JPEG/PNG) -> beta, theta, joints (JSON), bones (GLB), label and overlay PNGs",
        __doc__,
        "photos (.jpg, .jpeg, .png) or folders of them",
    )
    p.add_argument("--focal-px", type=float, default=None, help="focal length, pixels (default: EXIF, else 28 mm eq.)")
    p.add_argument("--detector", type=Path, default=None, help="converted hand detector (default: artifacts/rgb)")
    p.add_argument("--models", type=Path, default=None, help="regressor and keypoint map (default: models/rgb)")
    p.add_argument("--threads", type=int, default=0, help="onnxruntime threads (0: its default, one per core)")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    """Process the photos; prints one line per photo that gave no hand or could not be read."""
    from piano.cli_files import expand_inputs, run_over_files
    from piano.model import PianoModel
    from piano.rgb import pipeline as rgb

    model = PianoModel.load(args.model)
    models = rgb.load_models(args.detector or rgb.DEFAULT_DETECTOR_DIR, args.models, intra_threads=args.threads)
    context = rgb.RgbContext(model)

    def process(path: Path) -> dict:
        return rgb.process_photo(path, args.out, models, model, context=context, side=args.side, focal_px=args.focal_px)

    return run_over_files(expand_inputs(args.inputs, PHOTO_SUFFIXES), process, args.out, "piano rgb")
