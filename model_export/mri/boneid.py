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

Input: the map in its principal frame (:func:`piano.mri.geometry.canonical_view`) on :data:`SPACING_MM` (4 mm)
voxels, each voxel that may be bone a point (:func:`piano.mri.geometry.id_points`: position, the mean and the
maximum of the 2 mm bone probability over its 2x2x2 block), ``points [B, N, 5]``; output ``logits [B, N, 22]``:
0 not bone (or a false positive), 1..20 the PIANO bones (bone id + 1, as the label volumes), 21 the forearm
(radius and ulna). A point set, not a grid: the bones are 2-5% of a view, so a dense 3D U-Net spends most of
its time on empty voxels (it learned too slowly on a CPU, see docs/mri.md), and attention spans the whole hand
in every layer.

Train: ``python -m model_export.mri.boneid --out DIR --steps S --export models/mri`` (maps from seeds
:data:`SEED_BASE` on, validation from :data:`VAL_SEED`; ``--resume`` goes on from ``DIR/last.pt``).
"""

from __future__ import annotations

import argparse
import datetime as dt
import hashlib
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from scipy import ndimage
from torch import nn

from model_export.mri.bonenet import SeedStream, validation_log
from model_export.synth import forearm, generator, poses
from model_export.synth.config import TRAINING
from model_export.synth.scanner import Grid, smooth_field
from piano.io.labels import rasterize_bones
from piano.model import N_BONES
from piano.mri.geometry import (
    FOREARM_CLASS,
    N_CLASSES,
    N_FEATURES,
    PART_OF_CLASS,
    POINT_GROUP,
    SPACING_MM,
    canonical_view,
    id_input,
    id_points,
    point_logits,
    principal_frame,
)

FINE_MM = SPACING_MM / 2
WORLD_VOXELS = 128  # 2 mm voxels per axis of the world grid a sample is made on (256 mm)
SEED_BASE = 30_000_000
VAL_SEED = 31_000_000
N_VAL = 16
ONNX_NAME = "boneid.onnx"
MANIFEST_NAME = "boneid.json"


class _Block(nn.Module):
    """Pre-norm self-attention over all points, then a two-layer MLP, each with a residual."""

    def __init__(self, width: int, heads: int) -> None:
        super().__init__()
        self.heads, self.scale = heads, 1.0 / math.sqrt(width // heads)
        self.n1, self.n2 = nn.LayerNorm(width), nn.LayerNorm(width)
        self.qkv, self.out = nn.Linear(width, 3 * width), nn.Linear(width, width)
        self.ff = nn.Sequential(nn.Linear(width, 2 * width), nn.GELU(), nn.Linear(2 * width, width))

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        b, n, _ = h.shape
        q, k, v = self.qkv(self.n1(h)).reshape(b, n, 3, self.heads, -1).permute(2, 0, 3, 1, 4).unbind(0)
        attention = torch.softmax(q @ k.transpose(-1, -2) * self.scale, dim=-1)
        h = h + self.out((attention @ v).transpose(1, 2).reshape(b, n, -1))
        return h + self.ff(self.n2(h))


class BoneIdNet(nn.Module):
    """A point transformer: each point's features (:func:`piano.mri.geometry.id_points`; its position also as
    sines and cosines of a few frequencies) embedded, ``depth`` blocks of self-attention over all the map's
    points (which bone a voxel is depends on where the rest of the hand lies), :data:`N_CLASSES` logits per
    point. Input ``points [B, N, 5]``, output ``logits [B, N, 22]``."""

    def __init__(self, width: int = 96, depth: int = 4, heads: int = 4, freqs: int = 4) -> None:
        super().__init__()
        self.register_buffer("freq", (2.0 ** torch.arange(freqs)) * math.pi)
        self.embed = nn.Sequential(nn.Linear(N_FEATURES + 6 * freqs, width), nn.GELU(), nn.Linear(width, width))
        self.blocks = nn.ModuleList([_Block(width, heads) for _ in range(depth)])
        self.head = nn.Sequential(nn.LayerNorm(width), nn.Linear(width, N_CLASSES))

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        angles = (points[..., :3, None] * self.freq).flatten(-2)
        h = self.embed(torch.cat([points, torch.sin(angles), torch.cos(angles)], dim=-1))
        for block in self.blocks:
            h = block(h)
        return self.head(h)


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


def sample(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`synthesize` as the net sees it: ``(points [N, 5], classes [N])``
    (:func:`piano.mri.geometry.id_points`)."""
    x, y = synthesize(seed)
    points, voxels = id_points(x)
    return points, y[tuple(voxels.T)].astype(np.int64)


def loss_fn(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Cross-entropy per point; a map's false positives weigh together at most as much as its bones (a map
    with a leak of soft tissue read as bone has ten times more of them, and the net would learn to call
    everything "not bone")."""
    ce = F.cross_entropy(logits.reshape(-1, N_CLASSES), target.reshape(-1), reduction="none").reshape(target.shape)
    bone = (target > 0).float()
    false_pos = 1.0 - bone
    share = (bone.sum(dim=1).clamp(min=1.0) / false_pos.sum(dim=1).clamp(min=1.0)).clamp(max=1.0)
    weight = bone + false_pos * share[:, None]
    return (ce * weight).sum() / weight.sum()


def validate(net: nn.Module, val: list[tuple[np.ndarray, np.ndarray]]) -> dict[str, float]:
    """Share of hand-bone points given their own bone, and their own finger (carpus, thumb .. little), run as
    the pipeline runs the net (:func:`piano.mri.geometry.point_logits`)."""
    net.eval()
    right = fingers = total = 0

    def infer(inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        with torch.no_grad():
            return {"logits": net(torch.from_numpy(inputs["points"])).numpy()}

    for points, y in val:
        pred = point_logits(infer, points)[:, 1:].argmax(axis=1) + 1
        hand = (y > 0) & (y < FOREARM_CLASS)
        right += int((pred[hand] == y[hand]).sum())
        fingers += int((PART_OF_CLASS[pred[hand]] == PART_OF_CLASS[y[hand]]).sum())
        total += int(hand.sum())
    net.train()
    return {"bone_accuracy": right / max(total, 1), "finger_accuracy": fingers / max(total, 1)}


def train(args: argparse.Namespace) -> Path:
    """AdamW with a one-cycle schedule over ``args.steps``. Each step draws ``args.fresh`` new maps (made in
    a worker process) into a replay buffer of the last ``args.buffer`` and trains on ``args.batch`` maps from
    it, each a random ``args.points`` of its points (a map costs a fifth of a second, a step of 8 maps about
    one on one thread). Logs ``log.jsonl`` (loss and validation), checkpoints ``last.pt``."""
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(args.seed)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    net = BoneIdNet(args.width, args.depth)
    opt = torch.optim.AdamW(net.parameters(), lr=args.lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=args.lr, total_steps=args.steps, pct_start=0.05)
    step = 0
    if args.resume and (out / "last.pt").exists():
        state = torch.load(out / "last.pt", weights_only=False)
        net.load_state_dict(state["net"])
        opt.load_state_dict(state["opt"])
        sched.load_state_dict(state["sched"])
        step = state["step"]
    val = [sample(VAL_SEED + i) for i in range(args.val_samples)]
    stream = SeedStream(SEED_BASE + step * args.fresh, sample)  # a resumed run goes on with new maps
    maps = iter(torch.utils.data.DataLoader(stream, batch_size=None, num_workers=1, prefetch_factor=8))
    buffer: list[tuple[np.ndarray, np.ndarray]] = []
    running: list[float] = []
    t0 = time.time()
    with open(out / "log.jsonl", "a") as log:
        while step < args.steps:
            buffer = (buffer + [tuple(t.numpy() for t in next(maps)) for _ in range(args.fresh)])[-args.buffer :]
            picks = [buffer[i] for i in rng.integers(len(buffer), size=args.batch)]
            chosen = [rng.choice(len(p), args.points, replace=len(p) < args.points) for p, _ in picks]
            points = torch.from_numpy(np.stack([p[c] for (p, _), c in zip(picks, chosen, strict=True)]))
            target = torch.from_numpy(np.stack([y[c] for (_, y), c in zip(picks, chosen, strict=True)]))
            value = loss_fn(net(points), target)
            opt.zero_grad()
            value.backward()
            opt.step()
            sched.step()
            step += 1
            running.append(value.item())
            if step % args.val_every == 0 or step == args.steps:
                record = {"step": step, "loss": float(np.mean(running)), **validate(net, val), "s": time.time() - t0}
                log.write(json.dumps(record) + "\n")
                log.flush()
                print(json.dumps(record), flush=True)
                running = []
                state = {"net": net.state_dict(), "opt": opt.state_dict(), "sched": sched.state_dict(),
                         "step": step, "width": args.width, "depth": args.depth}  # fmt: skip
                torch.save(state, out / "last.pt")
    return out / "last.pt"


def export(checkpoint: Path, out_dir: Path, command: str = "") -> Path:
    """Write ``boneid.onnx`` (dynamic batch and point axes) and ``boneid.json`` (sha256, command, accuracy)."""
    state = torch.load(checkpoint, weights_only=False)
    net = BoneIdNet(state.get("width", 96), state.get("depth", 4))
    net.load_state_dict(state["net"])
    net.eval()
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / ONNX_NAME
    torch.onnx.export(
        net, (torch.zeros(2, POINT_GROUP, N_FEATURES),), str(path), input_names=["points"], output_names=["logits"],
        dynamic_axes={"points": {0: "batch", 1: "points"}, "logits": {0: "batch", 1: "points"}}, opset_version=17,
        dynamo=False,
    )  # fmt: skip
    records = validation_log(checkpoint, "log.jsonl")
    manifest = {
        "file": ONNX_NAME,
        "sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
        "spacing_mm": SPACING_MM,
        "inputs": {"points": ["batch", "points", N_FEATURES]},
        "outputs": {"logits": ["batch", "points", N_CLASSES]},
        "classes": "0 not bone, 1..20 PIANO bone id + 1, 21 forearm",
        "steps": state["step"],
        "width": state.get("width", 96),
        "depth": state.get("depth", 4),
        "training_command": command,
        "validation": records[-1] if records else None,
        "date": dt.date.today().isoformat(),
    }
    (out_dir / MANIFEST_NAME).write_text(json.dumps(manifest, indent=2) + "\n")
    return path


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m model_export.mri.boneid", description=__doc__.split("\n")[0])
    p.add_argument("--out", default="artifacts/mri/boneid")
    p.add_argument("--steps", type=int, default=2400)
    p.add_argument("--batch", type=int, default=8, help="maps per step")
    p.add_argument("--points", type=int, default=POINT_GROUP, help="points per map and step")
    p.add_argument("--fresh", type=int, default=2, help="new maps per step")
    p.add_argument("--buffer", type=int, default=3000, help="maps kept for replay")
    p.add_argument("--width", type=int, default=96)
    p.add_argument("--depth", type=int, default=4)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--val-every", type=int, default=100)
    p.add_argument("--val-samples", type=int, default=N_VAL)
    p.add_argument("--resume", action="store_true")
    p.add_argument("--export", default=None, help="folder to write boneid.onnx and boneid.json into")
    return p


def main(argv: list[str] | None = None) -> None:
    args = parser().parse_args(argv)
    checkpoint = train(args)
    if args.export:
        command = "python -m model_export.mri.boneid " + " ".join(sys.argv[1:] if argv is None else argv)
        print(export(checkpoint, Path(args.export), command))


if __name__ == "__main__":
    main()
