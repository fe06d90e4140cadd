"""The bone identity net: which bone each bone voxel of a bone map is, read from the map alone.

The bone net (:mod:`model_export.mri.bonenet`) answers a local question that transfers across contrasts and
patients: is this voxel bone. Which bone it is, and so the hand's pose, is a question of shape: the thumb
stands apart, the fingers come in order across the palm, a phalanx follows its metacarpal. This net answers it
from the bone probability alone, never from image intensities, so the soft-tissue envelope and the contrast
that differ between scanners, protocols and patients cannot mislead it.

Because its input is a bone map, its training data need no tissue rendering: PIANO hands are rasterised at
random poses, shapes, orientations and placements, with the distal radius and ulna, and corrupted like a real
bone net's output (:func:`synthesize`): bones missed in part or whole, over- and under-segmentation, merged
neighbours, false positives (tendons, vessels, noise specks, a support pad), blur, noise, field-of-view cuts.
A sample costs a fraction of a second, so CPU training sees many more hands than tissue rendering allows.

Grid: :data:`SPACING_MM` (4 mm) voxels of the map's principal frame, on the box that may be bone
(:func:`piano.mri.geometry.view_box`); input ``bones [B, 5, X, Y, Z]``, the mean and the maximum of the 2 mm
bone probability over each voxel's 2x2x2 block (:func:`piano.mri.geometry.id_input`) and each voxel's position
in the view (:func:`piano.mri.geometry.with_coords`); output ``logits [B, 22, X, Y, Z]``: 0 not bone (or a
false positive), 1..20 the PIANO bones (bone id + 1, as the label volumes), 21 the forearm (radius and ulna).
Sizes divisible by 16.

Train: ``python -m model_export.mri.boneid --out DIR --steps S --export models/mri`` (samples from seeds
:data:`SEED_BASE` on, validation from :data:`VAL_SEED`; logs and checkpoints as the bone net's).
"""

from __future__ import annotations

import argparse
import datetime as dt
import hashlib
import json
import sys
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from scipy import ndimage
from torch import nn

from model_export.mri.bonenet import _conv, add_training_arguments, train_patches, validation_log, write_onnx
from model_export.synth import forearm, generator, poses
from model_export.synth.config import TRAINING
from model_export.synth.scanner import Grid, smooth_field
from piano.io.labels import rasterize_bones
from piano.model import N_BONES
from piano.mri.geometry import (
    FOREARM_CLASS,
    N_CLASSES,
    N_INPUTS,
    SPACING_MM,
    VIEW_VOXELS,
    canonical_view,
    crop_view,
    id_input,
    principal_frame,
    view_box,
    with_coords,
)

FINE_MM = SPACING_MM / 2
WORLD_VOXELS = 128  # 2 mm voxels per axis of the world grid a sample is made on (256 mm)
SEED_BASE = 30_000_000
VAL_SEED = 31_000_000
N_VAL = 16
ONNX_NAME = "boneid.onnx"
MANIFEST_NAME = "boneid.json"


class BoneIdNet(nn.Module):
    """A four-level 3D U-Net (widths ``w, 2w, 4w, 4w``; the deepest voxels are 32 mm, the receptive field
    spans a hand), :data:`N_CLASSES` output channels."""

    def __init__(self, width: int = 16) -> None:
        super().__init__()
        w = width
        self.enc0 = _conv(N_INPUTS, w)  # one convolution at full resolution: it is most of the cost
        self.enc1 = nn.Sequential(_conv(w, 2 * w, 2), _conv(2 * w, 2 * w))
        self.enc2 = nn.Sequential(_conv(2 * w, 4 * w, 2), _conv(4 * w, 4 * w))
        self.enc3 = nn.Sequential(_conv(4 * w, 4 * w, 2), _conv(4 * w, 4 * w), _conv(4 * w, 4 * w))
        self.up3 = nn.ConvTranspose3d(4 * w, 4 * w, 2, 2)
        self.dec2 = _conv(8 * w, 4 * w)
        self.up2 = nn.ConvTranspose3d(4 * w, 2 * w, 2, 2)
        self.dec1 = _conv(4 * w, 2 * w)
        self.up1 = nn.ConvTranspose3d(2 * w, w, 2, 2)
        self.dec0 = _conv(2 * w, w)
        self.head = nn.Conv3d(w, N_CLASSES, 1)

    def forward(self, bones: torch.Tensor) -> torch.Tensor:
        x0 = self.enc0(bones)
        x1 = self.enc1(x0)
        x2 = self.enc2(x1)
        x3 = self.enc3(x2)
        y2 = self.dec2(torch.cat([torch.relu(self.up3(x3)), x2], dim=1))
        y1 = self.dec1(torch.cat([torch.relu(self.up2(y2)), x1], dim=1))
        y0 = self.dec0(torch.cat([torch.relu(self.up1(y1)), x0], dim=1))
        return self.head(y0)


def _hand(rng: np.random.Generator, centre: np.ndarray) -> tuple[np.ndarray, np.ndarray, list[forearm.Capsule]]:
    """A random hand (training pose and shape ranges, any orientation, either side) centred near ``centre``:
    ``(world vertices [V, 3], world joints [25, 3], forearm capsules)``."""
    ctx = generator.load_context()
    beta = poses.sample_beta(rng, TRAINING, 10)
    rotation = poses.sample_rotation(rng, 0.5, 20.0)
    theta = poses.sample_theta(rng, ctx.model, ctx.frames, ctx.demo_angles, TRAINING, rotation)
    out = ctx.layer(theta[None], beta[None])
    mirror = np.diag([-1.0, 1.0, 1.0]) if rng.random() < 0.5 else np.eye(3)
    shift = centre - out.vertices[0].mean(axis=0) @ mirror.T
    verts, joints = out.vertices[0] @ mirror.T + shift, out.joints[0] @ mirror.T + shift
    capsules: list[forearm.Capsule] = []
    if rng.random() < 0.7:
        size = float(np.linalg.norm(joints[10] - joints[0])) / ctx.wrist_to_met3_mm
        capsules = forearm.forearm_capsules(rng, joints, verts[ctx.carpal_vertices], size)
    return verts, joints, capsules


def _blobs(rng: np.random.Generator, shape: tuple[int, ...], near: np.ndarray, count: int) -> np.ndarray:
    """``count`` ellipsoidal specks (1-4 voxels) around voxel positions ``near [N, 3]`` (up to 8 voxels away)."""
    out = np.zeros(shape, np.float32)
    if count == 0 or not len(near):
        return out
    centres = near[rng.integers(len(near), size=count)] + rng.normal(scale=4.0, size=(count, 3))
    for c in centres:
        r = rng.uniform(1.0, 4.0, size=3)
        lo = np.maximum(np.floor(c - r).astype(int), 0)
        hi = np.minimum(np.ceil(c + r).astype(int) + 1, shape)
        if np.any(hi <= lo):
            continue
        g = np.ogrid[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]]
        inside = sum(((g[d] - c[d]) / r[d]) ** 2 for d in range(3)) <= 1.0
        out[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]][inside] = rng.uniform(0.5, 1.0)
    return out


def _tendons(rng: np.random.Generator, labels: np.ndarray, count: int) -> np.ndarray:
    """Thin false-positive streaks (tendons, vessels) along random finger bones, offset to one side."""
    out = np.zeros(labels.shape, np.float32)
    for _ in range(count):
        bone = int(rng.integers(1, N_BONES)) + 1
        pts = np.argwhere(labels == bone)
        if len(pts) < 4:
            continue
        d = pts - pts.mean(axis=0)
        axis = np.linalg.svd(d, full_matrices=False)[2][0]
        side = np.cross(axis, rng.normal(size=3))
        side /= np.linalg.norm(side) + 1e-9
        reach = float(np.abs(d @ axis).max()) * rng.uniform(1.0, 2.5)
        t = np.linspace(-reach, reach, int(2 * reach) + 2)[:, None]
        line = pts.mean(axis=0) + side * rng.uniform(3.0, 6.0) + t * axis
        idx = np.rint(line).astype(int)
        idx = idx[np.all((idx >= 0) & (idx < labels.shape), axis=1)]
        out[tuple(idx.T)] = rng.uniform(0.5, 1.0)
    return ndimage.maximum_filter(out, size=int(rng.integers(1, 3)))


def synthesize(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """One training sample: ``(input [2, V, V, V] float32, target [V, V, V] int64)`` on the 4 mm grid of the
    identity net's view (``V = VIEW_VOXELS / 2``).

    The 2 mm bone probability is made from the rasterised bones (hand and forearm) by, in turn: whole bones
    and smooth patches dropped; a voxel of over- or under-segmentation; false positives (specks near the
    bones, tendon streaks, sometimes a slab like a support pad); blur; noise; a field-of-view cut. The target
    is each 4 mm voxel's most frequent bone class among its 2 mm voxels (0 where none is bone), inside the
    field of view only: what the map cannot show is not asked for. Both are then seen as the pipeline sees
    a map, in its principal frame (:func:`piano.mri.geometry.canonical_view`)."""
    rng = np.random.default_rng([seed, 7])
    n = WORLD_VOXELS
    affine = np.diag([FINE_MM, FINE_MM, FINE_MM, 1.0])
    centre = rng.uniform(-35.0, 35.0, size=3)
    affine[:3, 3] = centre + rng.uniform(-10.0, 10.0, size=3) - FINE_MM * (n - 1) / 2
    verts, _, capsules = _hand(rng, centre)
    shape = (n, n, n)
    labels = rasterize_bones(generator.load_context().model, verts, shape, affine)
    fore = np.zeros(shape, np.uint8)
    forearm.rasterize_capsules(fore, Grid(shape, affine), capsules)
    labels[(fore > 0) & (labels == 0)] = FOREARM_CLASS
    # Everything below happens on the bones' box plus a margin (a fraction of the grid).
    found = np.argwhere(labels[::2, ::2, ::2] > 0) * 2
    lo = np.maximum(found.min(axis=0) - 12, 0)
    hi = np.minimum(found.max(axis=0) + 14, n)
    labels = labels[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]].astype(np.int64)
    affine[:3, 3] += lo * FINE_MM
    shape = labels.shape
    bone = (labels > 0).astype(np.float32)

    # Missed bones: whole bones, and smooth patches of the rest.
    keep = np.ones(N_CLASSES, np.float32)
    keep[1:] = rng.random(N_CLASSES - 1) >= rng.uniform(0.0, 0.15)
    prob = bone * keep[labels]
    if rng.random() < 0.5:
        field = smooth_field(rng, shape, int(rng.integers(4, 10)))
        prob *= field > rng.uniform(-1.5, 0.2)
    morph = rng.random()
    if morph < 0.35:
        prob = ndimage.grey_dilation(prob, size=3)
    elif morph < 0.5:
        prob = ndimage.grey_erosion(prob, size=(2, 2, 2))
    # False positives.
    near = np.argwhere(labels[::4, ::4, ::4] > 0) * 4
    fp = _blobs(rng, shape, near, int(rng.poisson(rng.uniform(0, 40))))
    fp = np.maximum(fp, _tendons(rng, labels, int(rng.poisson(rng.uniform(0, 4)))))
    if rng.random() < 0.1:
        normal = rng.normal(size=3)
        normal /= np.linalg.norm(normal)
        dist = _plane(normal, shape) - np.float32(normal @ (np.array(shape) / 2) + rng.uniform(10, 40))
        fp = np.maximum(fp, (np.abs(dist) < rng.uniform(0.5, 2.0)).astype(np.float32) * rng.uniform(0.5, 1.0))
    if rng.random() < 0.25:
        # Soft tissue read as bone in patches (a contrast the bone net misreads): near the bones, smooth blobs.
        reach = ndimage.distance_transform_edt(labels[::2, ::2, ::2] == 0) * 2 * FINE_MM
        envelope = np.repeat(np.repeat(np.repeat(reach, 2, 0), 2, 1), 2, 2) < rng.uniform(3.0, 10.0)
        leak = envelope & (smooth_field(rng, shape, int(rng.integers(6, 14))) > rng.uniform(0.0, 1.0))
        fp = np.maximum(fp, leak.astype(np.float32) * rng.uniform(0.5, 1.0))
    prob = np.maximum(prob, fp * (rng.random() < 0.8))
    prob = ndimage.gaussian_filter(prob, rng.uniform(0.3, 1.2))
    prob = np.clip(prob * rng.uniform(0.8, 1.3) + rng.normal(scale=rng.uniform(0.0, 0.15), size=shape), 0.0, 1.0)
    prob = prob.astype(np.float32)
    fov = np.ones(shape, bool)
    if rng.random() < 0.3:
        normal = rng.normal(size=3)
        normal /= np.linalg.norm(normal)
        pts = np.argwhere(labels[::4, ::4, ::4] > 0) * 4
        cut = np.quantile(pts @ normal, rng.uniform(0.6, 0.95)) if len(pts) else np.inf
        fov = _plane(normal, shape) <= cut
        prob[~fov] = 0.0
    labels[~fov] = 0
    q, middle = principal_frame(prob, affine)
    view = canonical_view(prob, affine, q, middle)
    return id_input(view), block_labels(canonical_view(labels.astype(np.uint8), affine, q, middle, order=0))


def _plane(normal: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """``normal . (i, j, k)`` at every voxel (float32), from broadcast ramps."""
    i, j, k = (np.arange(m, dtype=np.float32) for m in shape)
    n = normal.astype(np.float32)
    return n[0] * i[:, None, None] + n[1] * j[None, :, None] + n[2] * k[None, None, :]


def block_labels(labels: np.ndarray) -> np.ndarray:
    """``labels`` on the 2 mm grid -> the 4 mm grid: per 2x2x2 block the most frequent nonzero class, 0 if none."""
    x, y, z = (s // 2 for s in labels.shape)
    blocks = labels[: 2 * x, : 2 * y, : 2 * z].reshape(x, 2, y, 2, z, 2).transpose(0, 2, 4, 1, 3, 5).reshape(-1, 8)
    keys = np.arange(len(blocks))[:, None] * N_CLASSES + blocks.astype(np.int64)
    counts = np.bincount(keys.ravel(), minlength=len(blocks) * N_CLASSES).reshape(len(blocks), N_CLASSES)
    counts[:, 0] = 0
    out = np.argmax(counts, axis=1)
    out[counts.max(axis=1) == 0] = 0
    return out.reshape(x, y, z)


IGNORE = -100  # targets not asked for: voxels the map calls plainly not bone, and the crop's padding
ASKED_MIN = 0.2  # a voxel's target is asked for where it is bone or its block's maximum reaches this


def sample_tensors(seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`synthesize` on the identity net's box (:func:`piano.mri.geometry.view_box`), the target
    :data:`IGNORE` where the map plainly says "not bone" (the pipeline asks the net nothing there)."""
    x, y = synthesize(seed)
    y = np.where((y > 0) | (x[1] >= ASKED_MIN), y, IGNORE)
    lo, size = view_box(x)
    target = crop_view(y - IGNORE, lo, size) + IGNORE  # the padding is not asked for either
    return torch.from_numpy(with_coords(crop_view(x, lo, size), lo)), torch.from_numpy(target)


def collate(samples: list[tuple[torch.Tensor, torch.Tensor]]) -> tuple[torch.Tensor, torch.Tensor]:
    """A batch of boxes of different sizes, each padded at its far end to the largest: bone channels 0, the
    position channels carried on (:func:`piano.mri.geometry.with_coords`), target :data:`IGNORE`."""
    size = np.max([x.shape[1:] for x, _ in samples], axis=0)
    xs = torch.zeros((len(samples), N_INPUTS, *size))
    ys = torch.full((len(samples), *size), IGNORE, dtype=torch.int64)
    step = 4.0 / VIEW_VOXELS  # the position channels' step per voxel (units of half the view)
    for i, (x, y) in enumerate(samples):
        xs[i, :2, : x.shape[1], : x.shape[2], : x.shape[3]] = x[:2]
        for d in range(3):
            start = x[2 + d].reshape(-1)[0]  # the box's first voxel
            ramp = start + step * torch.arange(int(size[d]), dtype=torch.float32)
            xs[i, 2 + d] = ramp.reshape([-1 if k == d else 1 for k in range(3)])
        ys[i, : y.shape[0], : y.shape[1], : y.shape[2]] = y
    return xs, ys


def loss_fn(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Cross-entropy over the voxels asked for, plus a soft Dice over the bone classes present there (the
    small distal phalanges weigh as much as the carpus). A map's false positives weigh together at most as
    much as its bones: a map with a leak of soft tissue read as bone has ten times more of them, and the net
    would learn to call everything "not bone"."""
    ce = F.cross_entropy(logits, target.clamp(min=0), reduction="none")
    asked = target != IGNORE
    bone = (target > 0).float()
    false_pos = (asked & (target == 0)).float()
    share = (bone.sum(dim=(1, 2, 3)).clamp(min=1.0) / false_pos.sum(dim=(1, 2, 3)).clamp(min=1.0)).clamp(max=1.0)
    weight = bone + false_pos * share[:, None, None, None]
    ce = (ce * weight).sum() / weight.sum().clamp(min=1.0)
    p = torch.softmax(logits, dim=1)[:, 1:] * asked.unsqueeze(1)
    onehot = F.one_hot(target.clamp(min=0), N_CLASSES).permute(0, 4, 1, 2, 3)[:, 1:].float() * asked.unsqueeze(1)
    inter = (p * onehot).sum(dim=(0, 2, 3, 4))
    denom = p.sum(dim=(0, 2, 3, 4)) + onehot.sum(dim=(0, 2, 3, 4))
    present = onehot.sum(dim=(0, 2, 3, 4)) > 0
    dice = (2 * inter + 1.0) / (denom + 1.0)
    return ce + (1.0 - dice[present].mean())


def validate(net: nn.Module, val: list[tuple[np.ndarray, np.ndarray]]) -> dict[str, float]:
    """Share of hand-bone voxels given their own bone, and their own finger (carpus, thumb .. little)."""
    from piano.mri.geometry import PART_OF_CLASS

    net.eval()
    right = fingers = total = 0
    with torch.no_grad():
        for x, y in val:
            lo, size = view_box(x)
            x, y = with_coords(crop_view(x, lo, size), lo), crop_view(y, lo, size)
            pred = net(torch.from_numpy(x[None]))[0, 1:].argmax(dim=0).numpy() + 1
            hand = (y > 0) & (y < FOREARM_CLASS)
            right += int((pred[hand] == y[hand]).sum())
            fingers += int((PART_OF_CLASS[pred[hand]] == PART_OF_CLASS[y[hand]]).sum())
            total += int(hand.sum())
    net.train()
    return {"bone_accuracy": right / max(total, 1), "finger_accuracy": fingers / max(total, 1)}


def export(checkpoint: Path, out_dir: Path, command: str = "") -> Path:
    """Write ``boneid.onnx`` (dynamic batch and spatial axes) and ``boneid.json`` (sha256, command, accuracy)."""
    state = torch.load(checkpoint, weights_only=False)
    net = BoneIdNet(state["width"])
    net.load_state_dict(state["net"])
    path = write_onnx(net, {"bones": N_INPUTS}, out_dir / ONNX_NAME)
    vals = validation_log(checkpoint)
    manifest = {
        "file": ONNX_NAME,
        "sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
        "spacing_mm": SPACING_MM,
        "inputs": {"bones": ["batch", N_INPUTS, "x", "y", "z"]},
        "outputs": {"logits": ["batch", N_CLASSES, "x", "y", "z"]},
        "classes": "0 not bone, 1..20 PIANO bone id + 1, 21 forearm",
        "steps": state["step"],
        "width": state["width"],
        "training_command": command,
        "validation": vals[-1] if vals else None,
        "date": dt.date.today().isoformat(),
    }
    (out_dir / MANIFEST_NAME).write_text(json.dumps(manifest, indent=2) + "\n")
    return path


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m model_export.mri.boneid", description=__doc__.split("\n")[0])
    add_training_arguments(p, out="artifacts/mri/boneid", steps=4000, lr=2e-3, val_samples=N_VAL)
    p.add_argument("--export", default=None, help="folder to write boneid.onnx and boneid.json into")
    return p


def main(argv: list[str] | None = None) -> None:
    args = parser().parse_args(argv)
    net = BoneIdNet(args.width)
    val = [synthesize(VAL_SEED + i) for i in range(args.val_samples)]
    checkpoint = train_patches(net, args, sample_tensors, loss_fn, validate, val, SEED_BASE, "boneid", collate=collate)
    if args.export:
        command = "python -m model_export.mri.boneid " + " ".join(sys.argv[1:] if argv is None else argv)
        print(export(checkpoint, Path(args.export), command))


if __name__ == "__main__":
    main()
