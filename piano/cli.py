"""The ``piano`` command: model file, ONNX layer, bone meshes and label volumes from the shell.

Subcommands (``piano <command> --help`` for each):

* ``info``: the model file in use (path, sha256, whether it is the official file), counts and names.
* ``fetch-model``: download the official model file into the user cache, checking its sha256.
* ``export-layer``: the PIANO layer as ONNX for onnxruntime (needs torch: the ``train`` extra).
* ``mesh``: posed bones from a parameter JSON (or an official demo pose) as GLB (metres) or OBJ (mm).
* ``labels``: posed bones as a label NIfTI on a reference scan's grid or a given shape and spacing.
* ``mri``: hand MRI -> parameters, bones and labels (:mod:`piano.mri.cli`).

Parameter JSON: ``{"beta": [...], "theta": [[x, y, z] x 20], "translation_mm": [x, y, z]}``, the field
names of the service's hand JSON (optional ``"side": "left"`` or a 4x4 ``"mirror"``); a file with
``"hands": [...]`` (a service or ``piano mri`` result) gives hand ``--hand N``. ``translation_mm`` is the
root (carpal) joint's position, as in the service (default: the origin).

User errors print ``piano: error: ...`` and exit with status 1 (2 for bad arguments); no tracebacks.
A subcommand is one ``add_<name>(subparsers)`` function that sets ``func`` (returning the exit status)
plus one entry in :data:`COMMANDS`.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import urllib.error
import urllib.request
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from piano.errors import InvalidInputError, ModelFileError, PianoError
from piano.model import MODEL_FILENAME, MODEL_SHA256, MODEL_URL, N_BONES, cache_dir

LEFT_MIRROR = np.diag([-1.0, 1.0, 1.0, 1.0])
MAX_DOWNLOAD_BYTES = 1 << 30  # the official file is ~4 MB; refuse anything absurd


class CliError(PianoError):
    """A command-line problem that is not a library error (download failure, bad file argument)."""

    code = "cli_error"


# -- info ------------------------------------------------------------------------------------------------


def add_info(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("info", help="model file path, sha256, counts and names")
    p.add_argument("--model", type=Path, default=None, help="model file (default: $PIANO_MODEL, else the cache)")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    p.set_defaults(func=cmd_info)


def cmd_info(args: argparse.Namespace) -> int:
    from piano.model import PianoModel

    model = PianoModel.load(args.model)
    info = {
        "path": model.source,
        "sha256": model.sha256,
        "official": model.sha256 == MODEL_SHA256,
        "vertices": int(model.template.shape[0]),
        "faces": int(model.faces.shape[0]),
        "joints": len(model.joint_names),
        "bones": len(model.bone_names),
        "shape_components": model.n_shape_max,
        "joint_names": list(model.joint_names),
        "bone_names": list(model.bone_names),
        "parents": model.parents.tolist(),
    }
    if args.json:
        print(json.dumps(info, indent=1))
        return 0
    print(f"model file:  {info['path']}")
    print(f"sha256:      {info['sha256']} ({'the official file' if info['official'] else 'NOT the official file'})")
    print(
        f"counts:      {info['vertices']} vertices, {info['faces']} faces, {info['joints']} joints, "
        f"{info['bones']} bones, {info['shape_components']} shape components"
    )
    print("joints:      " + ", ".join(f"{i} {n}" for i, n in enumerate(model.joint_names)))
    print("bones:       " + ", ".join(f"{i} {n}" for i, n in enumerate(model.bone_names)))
    return 0


# -- fetch-model -----------------------------------------------------------------------------------------


def add_fetch_model(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("fetch-model", help="download the official model file and check its sha256")
    p.add_argument("--url", default=MODEL_URL, help="where to download from (default: the official repository)")
    p.add_argument(
        "--dest",
        type=Path,
        default=None,
        help=f"destination file (default: the user cache, {cache_dir() / MODEL_FILENAME})",
    )
    p.add_argument("--force", action="store_true", help="download even if the destination already holds the file")
    p.set_defaults(func=cmd_fetch_model)


def cmd_fetch_model(args: argparse.Namespace) -> int:
    dest = args.dest if args.dest is not None else cache_dir() / MODEL_FILENAME
    if dest.is_dir():
        dest = dest / MODEL_FILENAME
    if not args.force and dest.is_file() and _sha256_file(dest) == MODEL_SHA256:
        print(f"{dest} is already the official model file (sha256 {MODEL_SHA256})")
        return 0
    fetch_model(args.url, dest)
    print(f"saved {dest} (sha256 {MODEL_SHA256})")
    return 0


def fetch_model(url: str, dest: Path, expected_sha256: str = MODEL_SHA256) -> Path:
    """Download ``url`` to ``dest`` atomically, keeping it only if its sha256 is ``expected_sha256``.

    Raises:
        CliError: the download failed.
        ModelFileError: the downloaded bytes are not the expected file (nothing is written).
    """
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.with_name(f".{dest.name}.{os.getpid()}.part")  # same folder: os.replace is atomic
    digest = hashlib.sha256()
    size = 0
    try:
        try:
            with urllib.request.urlopen(url, timeout=60) as response, tmp.open("wb") as fh:
                while block := response.read(1 << 20):
                    size += len(block)
                    if size > MAX_DOWNLOAD_BYTES:
                        raise CliError(f"{url} is larger than {MAX_DOWNLOAD_BYTES} bytes; not a PIANO model file")
                    digest.update(block)
                    fh.write(block)
        except (urllib.error.URLError, OSError, ValueError) as exc:
            reason = getattr(exc, "reason", exc)
            raise CliError(f"cannot download {url}: {reason}") from exc
        got = digest.hexdigest()
        if got != expected_sha256:
            raise ModelFileError(
                f"the file from {url} ({size} bytes) has sha256 {got}, expected {expected_sha256}; "
                "it is not the official PIANO model file, nothing was saved"
            )
        os.replace(tmp, dest)
    finally:
        tmp.unlink(missing_ok=True)
    return dest


def _sha256_file(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as fh:
        while block := fh.read(1 << 20):
            digest.update(block)
    return digest.hexdigest()


# -- export-layer ----------------------------------------------------------------------------------------


def add_export_layer(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export-layer", help="the PIANO layer as ONNX (inputs pose, beta; outputs vertices, joints)")
    p.add_argument("--out", type=Path, required=True, help="output .onnx file")
    p.add_argument("--n-shape", type=int, default=10, help="length of beta (default 10)")
    p.add_argument("--with-trans", action="store_true", help="add the input trans [B, 3] (root joint position)")
    p.add_argument("--model", type=Path, default=None, help="model file (default: $PIANO_MODEL, else the cache)")
    p.add_argument("--no-verify", action="store_true", help="skip the onnxruntime-vs-torch check")
    p.set_defaults(func=cmd_export_layer)


def cmd_export_layer(args: argparse.Namespace) -> int:
    from piano.model import PianoModel

    model = PianoModel.load(args.model)
    if not 1 <= args.n_shape <= model.n_shape_max:
        raise InvalidInputError(f"--n-shape must be in 1..{model.n_shape_max}, got {args.n_shape}")
    try:
        from piano.export import export_layer
    except ImportError as exc:
        raise CliError(
            f"export-layer needs torch, onnx and onnxscript (pip install 'piano-serve[train]'): {exc}"
        ) from exc
    path = export_layer(model, args.out, n_shape=args.n_shape, with_trans=args.with_trans, verify=not args.no_verify)
    print(f"wrote {path} ({path.stat().st_size} bytes, sha256 {_sha256_file(path)})")
    return 0


# -- mesh and labels -------------------------------------------------------------------------------------


def _add_params(p: argparse.ArgumentParser) -> None:
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("params", nargs="?", type=Path, help="parameter JSON (beta, theta, translation_mm)")
    source.add_argument("--demo", type=int, metavar="K", help="official demo pose K (0..9), mean shape")
    p.add_argument("--hand", type=int, default=0, help="which hand of a file with 'hands' (default 0)")
    p.add_argument("--model", type=Path, default=None, help="model file (default: $PIANO_MODEL, else the cache)")


def add_mesh(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("mesh", help="posed bones as GLB (metres, skinned) or OBJ (mm), by the output's extension")
    _add_params(p)
    p.add_argument("--out", type=Path, required=True, help="output file: .glb or .obj")
    p.set_defaults(func=cmd_mesh)


def cmd_mesh(args: argparse.Namespace) -> int:
    suffix = args.out.suffix.lower()
    if suffix not in (".glb", ".obj"):
        raise CliError(f"--out must end in .glb or .obj, got {args.out.name!r}")
    from piano.io import mesh
    from piano.model import PianoModel

    model = PianoModel.load(args.model)
    vertices, joints = _posed(model, args)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".glb":
        args.out.write_bytes(mesh.bones_to_glb(model, vertices, joints, name=args.out.stem))
    else:
        mesh.write_obj(model, vertices, args.out)
    print(f"wrote {args.out}")
    return 0


def add_labels(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("labels", help="posed bones as a label NIfTI (0 background, bone id + 1)")
    _add_params(p)
    p.add_argument("--out", type=Path, required=True, help="output .nii or .nii.gz")
    grid = p.add_mutually_exclusive_group(required=True)
    grid.add_argument("--reference", type=Path, help="NIfTI whose grid (shape and affine) the labels use")
    grid.add_argument("--shape", type=int, nargs=3, metavar=("I", "J", "K"), help="grid shape (with --spacing)")
    p.add_argument("--spacing", type=float, nargs=3, metavar=("X", "Y", "Z"), help="voxel size in mm (with --shape)")
    p.add_argument(
        "--origin",
        type=float,
        nargs=3,
        metavar=("X", "Y", "Z"),
        help="world mm of voxel (0, 0, 0) (with --shape; default: the grid centred on the hand)",
    )
    p.add_argument("--no-table", action="store_true", help="skip the label table files next to the NIfTI")
    p.set_defaults(func=cmd_labels)


def cmd_labels(args: argparse.Namespace) -> int:
    name = args.out.name.lower()
    if not name.endswith((".nii", ".nii.gz")):
        raise CliError(f"--out must end in .nii or .nii.gz, got {args.out.name!r}")
    if args.shape is not None and args.spacing is None:
        raise CliError("--shape needs --spacing (voxel size in mm)")
    if args.shape is None and (args.spacing is not None or args.origin is not None):
        raise CliError("--spacing and --origin go with --shape (a --reference brings its own grid)")
    from piano.io.label_table import (
        label_table,
        write_itksnap_labels,
        write_label_table_json,
        write_slicer_colour_table,
    )
    from piano.io.labels import rasterize_bones
    from piano.io.volume import Volume
    from piano.model import PianoModel

    model = PianoModel.load(args.model)
    vertices, _ = _posed(model, args)
    if args.reference is not None:
        if not args.reference.is_file():
            raise CliError(f"reference NIfTI not found: {args.reference}")
        reference = Volume.from_nifti(args.reference)
        shape, affine = reference.shape, reference.affine
    else:
        shape = tuple(args.shape)
        spacing = np.asarray(args.spacing, dtype=np.float64)
        if np.any(spacing <= 0) or not np.all(np.isfinite(spacing)):
            raise CliError(f"--spacing must be positive, got {args.spacing}")
        if args.origin is not None:
            origin = np.asarray(args.origin, dtype=np.float64)
        else:
            centre = (vertices.min(axis=0) + vertices.max(axis=0)) / 2
            origin = centre - spacing * (np.asarray(shape) - 1) / 2
        affine = np.eye(4)
        affine[:3, :3] = np.diag(spacing)
        affine[:3, 3] = origin
    labels = rasterize_bones(model, vertices, shape, affine)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    Volume(labels, affine).to_nifti(args.out)
    written = [args.out]
    if not args.no_table:
        stem = args.out.name.removesuffix(".gz").removesuffix(".nii")
        table = label_table(model)
        written.append(write_label_table_json(args.out.with_name(f"{stem}_labels.json"), table))
        written.append(write_itksnap_labels(args.out.with_name(f"{stem}_itksnap.txt"), table))
        written.append(write_slicer_colour_table(args.out.with_name(f"{stem}_labels.ctbl"), table))
    print(f"wrote {', '.join(str(p) for p in written)} ({int(np.count_nonzero(labels))} bone voxels)")
    return 0


def _posed(model: Any, args: argparse.Namespace) -> tuple[np.ndarray, np.ndarray]:
    """Posed ``vertices [3345, 3]`` and ``joints [25, 3]`` (mm) from ``--demo`` or the parameter JSON."""
    from piano.lbs import NumpyPiano
    from piano.model import load_demo_poses

    if args.demo is not None:
        poses = load_demo_poses(Path(model.source).with_name("demo_pose.pkl") if model.source else None)
        if not 0 <= args.demo < len(poses):
            raise CliError(f"--demo must be in 0..{len(poses) - 1}, got {args.demo}")
        theta, beta, trans, mirror = poses[args.demo], np.zeros(10), np.zeros(3), np.eye(4)
    else:
        theta, beta, trans, mirror = read_params(args.params, args.hand)
    if not 1 <= len(beta) <= model.n_shape_max:
        raise InvalidInputError(f"beta must have 1..{model.n_shape_max} values, got {len(beta)}")
    out = NumpyPiano(model, len(beta))(theta[None], beta[None], trans[None])
    vertices = out.vertices[0] @ mirror[:3, :3].T + mirror[:3, 3]
    joints = out.joints[0] @ mirror[:3, :3].T + mirror[:3, 3]
    return vertices, joints


def read_params(path: Path, hand: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``theta [20, 3]``, ``beta [n]``, ``translation_mm [3]`` and the 4x4 mirror from a parameter JSON file.

    Raises:
        CliError: the file is missing or not JSON; InvalidInputError: the fields are wrong.
    """
    try:
        record = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise CliError(f"parameter file not found: {path}") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CliError(f"{path} is not a readable JSON file: {exc}") from None
    if isinstance(record, dict) and "hands" in record:
        hands = record["hands"]
        if not isinstance(hands, list) or not 0 <= hand < len(hands):
            count = len(hands) if isinstance(hands, list) else 0
            raise InvalidInputError(f"{path} has {count} hands; --hand {hand} is not one of them")
        record = hands[hand]
    if not isinstance(record, dict):
        raise InvalidInputError(f"{path} must hold a JSON object with beta, theta and translation_mm")
    theta = _numbers(record, "theta", (N_BONES, 3), None)
    beta = _numbers(record, "beta", (None,), np.zeros(10))
    trans = _numbers(record, "translation_mm", (3,), np.zeros(3))
    if "mirror" in record:
        mirror = _numbers(record, "mirror", (4, 4), None)
    else:
        side = record.get("side", "right")
        if side not in ("right", "left"):
            raise InvalidInputError(f"side must be 'right' or 'left', got {side!r}")
        mirror = LEFT_MIRROR if side == "left" else np.eye(4)
    return theta, beta, trans, mirror


def _numbers(record: dict, key: str, shape: tuple[int | None, ...], default: np.ndarray | None) -> np.ndarray:
    if key not in record:
        if default is None:
            raise InvalidInputError(f"the parameter JSON lacks {key!r}")
        return default
    try:
        value = np.asarray(record[key], dtype=np.float64)
    except (TypeError, ValueError):
        raise InvalidInputError(f"{key!r} must be numbers") from None
    if value.ndim != len(shape) or any(s is not None and s != v for s, v in zip(shape, value.shape, strict=True)):
        want = "x".join("N" if s is None else str(s) for s in shape)
        raise InvalidInputError(f"{key!r} must be [{want}] numbers, got shape {list(value.shape)}")
    if not np.all(np.isfinite(value)):
        raise InvalidInputError(f"{key!r} contains NaN or infinite values")
    return value


# -- mri (piano.mri.cli) ---------------------------------------------------------------------------------


def add_mri(sub: argparse._SubParsersAction) -> None:
    from piano.mri import cli as mri_cli

    mri_cli.add_parser(sub)


# -- rgb (piano.rgb.cli) ---------------------------------------------------------------------------------


def add_rgb(sub: argparse._SubParsersAction) -> None:
    from piano.rgb import cli as rgb_cli

    rgb_cli.add_parser(sub)


# -- entry point -----------------------------------------------------------------------------------------

COMMANDS: tuple[Callable[[argparse._SubParsersAction], None], ...] = (
    add_info,
    add_fetch_model,
    add_export_layer,
    add_mesh,
    add_labels,
    add_mri,
    add_rgb,
)


def build_parser() -> argparse.ArgumentParser:
    """The ``piano`` argument parser with every subcommand of :data:`COMMANDS`."""
    parser = argparse.ArgumentParser(
        prog="piano", description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="command")
    for add in COMMANDS:
        add(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``piano``; returns the exit status (0 ok, 1 error, 2 bad arguments)."""
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except PianoError as exc:
        print(f"piano: error: {exc.message}", file=sys.stderr)
        return 1
    except OSError as exc:  # unwritable output folder, full disk, ...
        print(f"piano: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("piano: interrupted", file=sys.stderr)
        return 130


def _version() -> str:
    from piano import __version__

    return __version__


if __name__ == "__main__":
    sys.exit(main())
