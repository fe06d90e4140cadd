"""Training losses of the MRI encoder: parameter loss + joint and vertex loss through the PIANO layer.

The encoder predicts rotation *matrices* (from 6D); :func:`piano.lbs.piano_forward` takes axis-angle, and a
matrix -> axis-angle conversion has no stable gradient near the identity (where most finger bones are).
So :func:`pose_from_matrices` runs the layer's forward on matrices (:meth:`PianoLayer.forward_rotations`,
the same code as the layer); tests/model_export/test_mri_losses.py checks it against the layer.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from piano.layer import PianoLayer
from piano.mri.pipeline import BETA_SCALE, TRANS_SCALE_MM
from piano.rotations import rot6d_to_matrix


def pose_from_matrices(
    layer: PianoLayer, rot: torch.Tensor, beta: torch.Tensor, trans: torch.Tensor, with_vertices: bool = True
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """PIANO forward from rotation matrices ``rot [B,20,3,3]``: ``(joints [B,25,3], vertices [B,3345,3])`` mm."""
    out = layer.forward_rotations(rot, beta, trans, with_vertices=with_vertices)
    return out.joints, out.vertices


def encoder_losses(
    layer: PianoLayer,
    outputs: tuple[torch.Tensor, ...],
    target: dict[str, torch.Tensor],
    weights: dict[str, float] | None = None,
) -> dict[str, torch.Tensor]:
    """All loss terms (and their weighted ``total``) for a batch.

    ``target``: ``rot [B,20,3,3]``, ``beta [B,10]`` (normalised), ``trans [B,3]`` (normalised), ``joints
    [B,25,3]`` and ``vertices [B,3345,3]`` mm in the crop frame, ``present [B]``, ``right [B]`` (0/1), and
    ``pose_mask [B]`` (1 where the crop shows a right hand whose parameters supervise the regression).
    """
    w = {"rot": 1.0, "beta": 0.5, "trans": 5.0, "joint": 0.1, "vertex": 0.05, "cls": 0.2, "direct": 0.2}
    w.update(weights or {})
    rot6d, beta, trans, logits = outputs[:4]
    mask = target["pose_mask"]
    denom = mask.sum().clamp(min=1.0)
    rot = rot6d_to_matrix(rot6d)
    l_rot = ((rot - target["rot"]) ** 2).sum(dim=(-1, -2)).mean(dim=1)
    l_beta = ((beta - target["beta"]) ** 2).mean(dim=1)
    l_trans = ((trans - target["trans"]) ** 2).sum(dim=1)
    joints, vertices = pose_from_matrices(layer, rot, beta * BETA_SCALE, trans * TRANS_SCALE_MM)
    l_joint = (joints - target["joints"]).norm(dim=-1).mean(dim=1)
    assert vertices is not None
    l_vertex = (vertices - target["vertices"]).norm(dim=-1).mean(dim=1)
    names = ["rot", "beta", "trans", "joint", "vertex"]
    values = [l_rot, l_beta, l_trans, l_joint, l_vertex]
    if len(outputs) > 4:  # directly regressed joints (mm error)
        names.append("direct")
        values.append((outputs[4] * TRANS_SCALE_MM - target["joints"]).norm(dim=-1).mean(dim=1))
    terms = {name: (value * mask).sum() / denom for name, value in zip(names, values, strict=True)}
    present = target["present"]
    l_present = F.binary_cross_entropy_with_logits(logits[:, 0], present)
    l_right = (F.binary_cross_entropy_with_logits(logits[:, 1], target["right"], reduction="none") * present).sum() / (
        present.sum().clamp(min=1.0)
    )
    terms["cls"] = l_present + l_right
    terms["total"] = sum(w[k] * terms[k] for k in w if k in terms)
    return terms
