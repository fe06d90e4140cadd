"""The MRI pipeline: a hand MRI volume in, PIANO's bones fitted to it out (numpy + onnxruntime).

Modules, in the order the data flows:

- :mod:`piano.mri.pipeline`: find the hand, the encoder's skeleton, the bone refinement, the calibrated trust
  limits (:class:`MriTrust`), label volumes and files; :func:`predict` is the entry point;
- :mod:`piano.mri.fingerpose`: each finger's joints read from the bone map in its estimated metacarpal's frame
  (the finger pose net), the bone fit's start;
- :mod:`piano.mri.bones`: the bone net's map (:class:`~piano.mri.bones.BoneMap`) and PIANO fitted to its
  boundaries (:class:`~piano.mri.bones.BoneFit`);
- :mod:`piano.mri.labels`: the fine bone net's maps at 1 mm over each part of the fitted hand, and the label
  volume from that evidence named by the fitted bones;
- :mod:`piano.mri.finefit`: PIANO refitted to those maps before they are labelled;
- :mod:`piano.mri.geometry` and :mod:`piano.mri.evidence`: the evidence-first successor, the hand read from
  the bone map alone (which bone each voxel is, a first pose from the bones' centroids);
- :mod:`piano.mri.cli`: ``piano mri``.

The names below are the pipeline's public API (``from piano import mri; mri.predict(...)``).
"""

from piano.mri.pipeline import (
    MriTrust,
    default_bonenet_path,
    default_encoder_path,
    default_fine_bonenet_path,
    default_finger_pose_path,
    find_hand,
    label_volume,
    load_bonenet,
    load_encoder,
    load_fine_bonenet,
    load_finger_pose,
    predict,
    process_file,
    refit,
    result_to_json,
    side_was_checked,
)

__all__ = [
    "MriTrust",
    "default_bonenet_path",
    "default_encoder_path",
    "default_fine_bonenet_path",
    "default_finger_pose_path",
    "find_hand",
    "label_volume",
    "load_bonenet",
    "load_encoder",
    "load_fine_bonenet",
    "load_finger_pose",
    "predict",
    "process_file",
    "refit",
    "result_to_json",
    "side_was_checked",
]
