"""The ``piano mri INPUT... --out DIR`` subcommand (registered by :mod:`piano.cli`).

For each scan (NIfTI ``.nii``/``.nii.gz``, a DICOM MR series as a ``.zip``, or one DICOM ``.dcm`` file):
``<stem>.json`` (side, confidence, beta, theta, translation, named joints in world mm;
``refinement``, ``side_source`` and ``bone_surface_mm``: how the estimate was made, see :func:`piano.mri.predict`),
``<stem>.glb`` (bones, metres) and ``<stem>_labels.nii.gz`` (20 bone labels in the input's grid); a scan
without a hand gets only a JSON with ``"error": "no_hand_found"``. A progress bar runs over the files.
Exit status 0 when every file gave a hand, 1 when some had none or failed to read.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``mri`` on the ``piano`` command's subparsers."""
    from piano.cli_files import add_file_command

    p = add_file_command(
        subparsers,
        "mri",
        "hand MRI (NIfTI or DICOM) -> beta, theta, joints (JSON), bones (GLB), bone labels (NIfTI)",
        __doc__,
        "scans (.nii, .nii.gz, a DICOM series .zip, a DICOM .dcm) or folders of them",
    )
    p.add_argument("--encoder", type=Path, default=None, help="ONNX encoder (default: the committed one)")
    p.add_argument("--bonenet", type=Path, default=None, help="ONNX bone net (default: the committed one, if any)")
    p.add_argument("--no-bonenet", action="store_true", help="skip the refinement on the image's bones")
    p.add_argument("--fine-bonenet", type=Path, default=None,
                   help="ONNX fine bone net for labels from evidence (default: the committed one, if any)")  # fmt: skip
    p.add_argument("--finger-pose", type=Path, default=None,
                   help="ONNX finger pose net: the bone fit's start (default: the committed one, if any)")  # fmt: skip
    p.add_argument("--threads", type=int, default=0, help="onnxruntime threads (0: its default)")
    p.add_argument("--restart-fits", action="store_true",
                   help="fit poor bone fits again from other finger starts (slower; see docs/mri.md)")  # fmt: skip
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    """Process the files; prints one summary line per file that gave no hand or failed."""
    from piano.cli_files import expand_inputs, run_over_files
    from piano.fitting import Fitter
    from piano.io.scan import SUFFIXES
    from piano.lbs import NumpyPiano
    from piano.model import PianoModel
    from piano.mri import pipeline as mri
    from piano.mri.bones import BoneFit

    model = PianoModel.load(args.model)
    layer = NumpyPiano(model, 10)
    fitter = Fitter(model, 10)
    encoder = mri.load_encoder(args.encoder, intra_threads=args.threads)
    bonenet = None
    if not args.no_bonenet and (args.bonenet is not None or mri.default_bonenet_path().is_file()):
        bonenet = mri.load_bonenet(args.bonenet, intra_threads=args.threads)
    fine_bonenet = None
    if bonenet is not None and (args.fine_bonenet is not None or mri.default_fine_bonenet_path().is_file()):
        fine_bonenet = mri.load_fine_bonenet(args.fine_bonenet, intra_threads=args.threads)
    finger_pose = None
    if bonenet is not None and (args.finger_pose is not None or mri.default_finger_pose_path().is_file()):
        finger_pose = mri.load_finger_pose(args.finger_pose, intra_threads=args.threads)
    bone_fit = BoneFit(model, fitter) if bonenet is not None else None  # built once for all files
    trust = mri.MriTrust.from_manifests(args.encoder, args.bonenet)  # the limits calibrated for these models
    if args.restart_fits:
        trust = trust.with_restarts()

    def process(path: Path) -> dict:
        return mri.process_file(
            path, args.out, encoder, model, side=args.side, layer=layer, fitter=fitter, bonenet=bonenet,
            bone_fit=bone_fit, trust=trust, fine_bonenet=fine_bonenet, finger_pose=finger_pose,
        )  # fmt: skip

    return run_over_files(expand_inputs(args.inputs, SUFFIXES), process, args.out, "piano mri")
