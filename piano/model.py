"""The PIANO model data: safe loading of the official file, validation, names, tree and bone colours.

The official file (``PIANO_RIGHT_dict.pkl`` from the public ``reyuwei/PIANO_model`` repository) is a
pickle. Unpickling runs arbitrary code, so it is read with a restricted unpickler that admits only the
numpy array reconstruction it needs; the ``faces`` array, pickled as a trimesh ``TrackedArray``, is read
back as a plain ``numpy.ndarray`` without importing trimesh.

Conventions (those of the official layer):

* 25 joints, official order ``carpal, met1, pro1, dis1, dis1_end, met2, pro2, int2, dis2, dis2_end, ...``;
  joint 0 (carpal) is the root.
* 20 bones; bone ``b`` hangs from the joint ``i`` with ``JOINT_ID_BONE_DICT[i] == b`` and is rotated by
  pose row ``b`` (row 0, the carpal bone, is the global rotation). Fingertip joints (``*_end``) have no bone.
* Millimetres; right hand.
"""

from __future__ import annotations

import hashlib
import io
import os
import pickle
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from piano.errors import ModelFileError, ModelNotFoundError

MODEL_FILENAME = "PIANO_RIGHT_dict.pkl"
MODEL_SHA256 = "e61737a84c1c9049730dd615673a29e3b1172ba9ca3340ecccaa9fbb8218de3e"
MODEL_REPOSITORY = "https://github.com/reyuwei/PIANO_model"
MODEL_URL = f"{MODEL_REPOSITORY}/raw/main/piano_model/{MODEL_FILENAME}"

N_JOINTS = 25
N_BONES = 20
N_VERTICES = 3345
N_SHAPE_MAX = 33
ROOT_JOINT = 0
# Fingers 1..5 of :meth:`PianoModel.finger_of_bone` (0 is the carpus).
FINGER_NAMES = ("thumb", "index", "middle", "ring", "little")

_MISSING_HELP = (
    "The official PIANO model file {name} was not found (looked at: {looked}).\n"
    "Download it from {repo} (folder piano_model/), for example with `piano fetch-model`,\n"
    "then pass its path explicitly, set PIANO_MODEL=/path/to/{name}, or place it at {cache}."
)

# Pickle globals the official file needs; everything else is refused.
_ALLOWED_GLOBALS = {
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
    ("trimesh.caching", "TrackedArray"),
}


def cache_dir() -> Path:
    """User cache directory for model files (``$XDG_CACHE_HOME/piano`` or ``~/.cache/piano``)."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "piano"


def find_model_file(path: str | os.PathLike[str] | None = None) -> Path:
    """Resolve the model file: explicit ``path``, else ``$PIANO_MODEL``, else the user cache.

    Raises:
        ModelNotFoundError: with instructions naming the official download location.
    """
    looked: list[str] = []
    candidates: list[Path] = []
    if path is not None:
        candidates.append(Path(path))
    elif os.environ.get("PIANO_MODEL"):
        candidates.append(Path(os.environ["PIANO_MODEL"]))
    else:
        candidates.append(cache_dir() / MODEL_FILENAME)
    for candidate in candidates:
        looked.append(str(candidate))
        if candidate.is_file():
            return candidate
    raise ModelNotFoundError(
        _MISSING_HELP.format(
            name=MODEL_FILENAME, looked=", ".join(looked), repo=MODEL_REPOSITORY, cache=cache_dir() / MODEL_FILENAME
        )
    )


class _RestrictedUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str):
        if (module, name) not in _ALLOWED_GLOBALS:
            raise ModelFileError(f"model file refers to {module}.{name}, which a PIANO model never needs; refusing it")
        if name == "TrackedArray":
            return np.ndarray
        if name == "_reconstruct":
            from numpy._core.multiarray import _reconstruct

            return _reconstruct
        return getattr(np, name)


def safe_load_pickle(data: bytes) -> object:
    """Unpickle bytes admitting only numpy arrays, dtypes and builtin containers."""
    try:
        return _RestrictedUnpickler(io.BytesIO(data)).load()
    except ModelFileError:
        raise
    except Exception as exc:  # any decoding failure means a corrupt file
        raise ModelFileError(f"model file is not a readable pickle: {type(exc).__name__}: {exc}") from exc


def default_bone_colours() -> np.ndarray:
    """One RGB colour per bone: a hue per ray (carpus grey), lighter towards the fingertip."""
    hues = {
        1: (0.90, 0.45, 0.30),
        2: (0.95, 0.75, 0.25),
        3: (0.40, 0.75, 0.35),
        4: (0.30, 0.60, 0.90),
        5: (0.65, 0.45, 0.85),
    }
    colours = [(0.75, 0.72, 0.68)]
    for finger in range(1, 6):
        n = 3 if finger == 1 else 4
        base = np.array(hues[finger])
        for k in range(n):
            colours.append(tuple(base + (1.0 - base) * 0.18 * k))
    return np.clip(np.array(colours, dtype=np.float32), 0.0, 1.0)


@dataclass(frozen=True, eq=False)
class PianoModel:
    """The official PIANO right-hand bone model, validated and with derived names and tables.

    Attributes:
        template: mean shape ``[3345, 3]`` mm.
        shape_basis: ``[33, 3345, 3]`` shape components (row k is component k).
        faces: ``[6610, 3]`` int64 triangle indices.
        joint_regressor: ``[25, 3345]``.
        skinning_weights: ``[3345, 25]`` (one-hot in the official file).
        parents: ``[25]`` parent joint index, -1 for the root.
        joint_bone: ``[25]`` bone id driven by each joint, -1 for fingertips.
        joint_names, bone_names: official names.
        vertex_joint, vertex_bone: ``[3345]`` joint / bone each vertex follows.
        bone_colours: ``[20, 3]`` RGB in 0..1.
        bone_joint: ``[20]`` joint at the base of each bone (the joint it rotates about).
    """

    template: np.ndarray
    shape_basis: np.ndarray
    faces: np.ndarray
    joint_regressor: np.ndarray
    skinning_weights: np.ndarray
    parents: np.ndarray
    joint_bone: np.ndarray
    joint_names: tuple[str, ...]
    bone_names: tuple[str, ...]
    vertex_joint: np.ndarray
    vertex_bone: np.ndarray
    bone_joint: np.ndarray
    bone_colours: np.ndarray = field(default_factory=default_bone_colours)
    source: str = ""
    sha256: str = ""

    @classmethod
    def load(cls, path: str | os.PathLike[str] | None = None) -> PianoModel:
        """Load and validate the official model file (see :func:`find_model_file` for the search order)."""
        file = find_model_file(path)
        data = file.read_bytes()
        return cls.from_dict(safe_load_pickle(data), source=str(file), sha256=hashlib.sha256(data).hexdigest())

    @classmethod
    def from_dict(cls, d: object, *, source: str = "", sha256: str = "") -> PianoModel:
        """Validate the official dictionary and build the model; raises :class:`ModelFileError`."""
        if not isinstance(d, dict):
            raise ModelFileError(f"model file holds a {type(d).__name__}, expected the PIANO dictionary")
        required = [
            "shape_mean",
            "shape_basis",
            "faces",
            "sw",
            "jreg",
            "JOINT_PARENT_ID_DICT",
            "JOINT_ID_BONE_DICT",
            "JOINT_ID_NAME_DICT",
        ]
        missing = [k for k in required if k not in d]
        if missing:
            raise ModelFileError(f"model file lacks the entries {missing}; is this the PIANO model dictionary?")

        template = _array(d, "shape_mean", (N_VERTICES, 3), np.float64)
        basis = _array(d, "shape_basis", (None, N_VERTICES * 3), np.float64)
        if not 1 <= basis.shape[0] <= N_SHAPE_MAX:
            raise ModelFileError(f"shape_basis has {basis.shape[0]} components, expected 1..{N_SHAPE_MAX}")
        faces = _array(d, "faces", (None, 3), None)
        if not np.issubdtype(faces.dtype, np.integer):
            raise ModelFileError(f"faces must be integers, got {faces.dtype}")
        faces = faces.astype(np.int64)
        if faces.size == 0 or faces.min() < 0 or faces.max() >= N_VERTICES:
            raise ModelFileError(f"face indices must lie in 0..{N_VERTICES - 1}")
        sw = _array(d, "sw", (N_VERTICES, N_JOINTS), np.float64)
        if not np.allclose(sw.sum(axis=1), 1.0, atol=1e-4):
            raise ModelFileError("skinning weight rows (sw) must each sum to 1")
        if not np.all(np.count_nonzero(sw > 1e-6, axis=1) == 1):
            raise ModelFileError("skinning weights must give each vertex exactly one bone (one-hot rows)")
        jreg = _array(d, "jreg", (N_JOINTS, N_VERTICES), np.float64)

        parents = _tree(d["JOINT_PARENT_ID_DICT"])
        joint_bone = np.full(N_JOINTS, -1, dtype=np.int64)
        bone_map = d["JOINT_ID_BONE_DICT"]
        if not isinstance(bone_map, dict) or sorted(bone_map.values()) != list(range(N_BONES)):
            raise ModelFileError(
                f"JOINT_ID_BONE_DICT must map joints to the {N_BONES} bone ids 0..{N_BONES - 1} once each"
            )
        for joint, bone in bone_map.items():
            if not (isinstance(joint, int) and 0 <= joint < N_JOINTS):
                raise ModelFileError(f"JOINT_ID_BONE_DICT has an invalid joint id {joint!r}")
            joint_bone[joint] = bone
        if joint_bone[ROOT_JOINT] != 0:
            raise ModelFileError("the root joint must drive bone 0 (carpal)")
        names = d["JOINT_ID_NAME_DICT"]
        if not isinstance(names, dict) or sorted(names) != list(range(N_JOINTS)):
            raise ModelFileError(f"JOINT_ID_NAME_DICT must name joints 0..{N_JOINTS - 1}")
        joint_names = tuple(str(names[i]) for i in range(N_JOINTS))
        bone_joint = np.array([int(np.flatnonzero(joint_bone == b)[0]) for b in range(N_BONES)], dtype=np.int64)
        bone_names = tuple(joint_names[j] for j in bone_joint)

        vertex_joint = np.argmax(sw, axis=1).astype(np.int64)
        vertex_bone = joint_bone[vertex_joint]
        if np.any(vertex_bone < 0):
            raise ModelFileError("some vertices are skinned to fingertip joints, which have no bone")
        for arr in (template, basis, sw, jreg):
            arr.setflags(write=False)
        return cls(
            template=template,
            shape_basis=basis.reshape(-1, N_VERTICES, 3),
            faces=faces,
            joint_regressor=jreg,
            skinning_weights=sw,
            parents=parents,
            joint_bone=joint_bone,
            joint_names=joint_names,
            bone_names=bone_names,
            vertex_joint=vertex_joint,
            vertex_bone=vertex_bone,
            bone_joint=bone_joint,
            source=source,
            sha256=sha256,
        )

    @property
    def n_shape_max(self) -> int:
        """Number of shape components the file provides (33 in the official file)."""
        return int(self.shape_basis.shape[0])

    def bone_faces(self, bone: int) -> np.ndarray:
        """Faces of one bone (all three corners belong to it), indices into the full vertex array."""
        mask = np.all(self.vertex_bone[self.faces] == bone, axis=1)
        return self.faces[mask]

    def finger_of_bone(self, bone: int) -> int:
        """0 for the carpal bone, 1 (thumb) .. 5 (little finger) otherwise (:data:`FINGER_NAMES` ``[f - 1]``)."""
        return 0 if bone == 0 else int(self.bone_names[bone][-1])

    def finger_of_joint(self, joint: int) -> int:
        """As :meth:`finger_of_bone` for a joint (a fingertip, ``dis1_end`` .. ``dis5_end``, is its finger's)."""
        name = self.joint_names[joint].removesuffix("_end")
        return 0 if joint == ROOT_JOINT else int(name[-1])


def load_demo_poses(path: str | os.PathLike[str] | None = None) -> np.ndarray:
    """The official demo poses ``[10, 20, 3]`` (``demo_pose.pkl`` next to the model file by default)."""
    file = Path(path) if path is not None else find_model_file().with_name("demo_pose.pkl")
    if not file.is_file():
        raise ModelNotFoundError(f"demo poses not found at {file}; download demo_pose.pkl from {MODEL_REPOSITORY}")
    poses = safe_load_pickle(file.read_bytes())
    if not isinstance(poses, np.ndarray) or poses.ndim != 3 or poses.shape[1:] != (N_BONES, 3):
        raise ModelFileError(f"{file} does not hold [N, {N_BONES}, 3] poses")
    return poses.astype(np.float64)


def _array(d: dict, key: str, shape: tuple[int | None, ...], dtype: type | None) -> np.ndarray:
    value = d[key]
    if not isinstance(value, np.ndarray):
        raise ModelFileError(f"{key} must be an array, got {type(value).__name__}")
    if value.ndim != len(shape) or any(s is not None and s != v for s, v in zip(shape, value.shape, strict=True)):
        want = "x".join("N" if s is None else str(s) for s in shape)
        raise ModelFileError(f"{key} has shape {list(value.shape)}, expected [{want}]")
    if dtype is not None:
        if not np.issubdtype(value.dtype, np.number):
            raise ModelFileError(f"{key} must be numeric, got {value.dtype}")
        value = value.astype(dtype)
        if not np.all(np.isfinite(value)):
            raise ModelFileError(f"{key} contains NaN or infinite values")
    return np.array(value)


def _tree(parent_map: object) -> np.ndarray:
    if not isinstance(parent_map, dict) or sorted(parent_map) != list(range(N_JOINTS)):
        raise ModelFileError(f"JOINT_PARENT_ID_DICT must give a parent for each of the {N_JOINTS} joints")
    parents = np.array([parent_map[i] for i in range(N_JOINTS)], dtype=np.int64)
    if parents[ROOT_JOINT] != -1:
        raise ModelFileError("joint 0 (carpal) must be the root (parent -1)")
    for i in range(1, N_JOINTS):
        if not 0 <= parents[i] < i:
            raise ModelFileError(
                f"joint {i} has parent {parents[i]}; the kinematic tree must be a tree rooted at joint 0"
            )
    return parents
