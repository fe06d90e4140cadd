"""The finger net: which voxels of a hand MRI are bone, and of which finger, on the bone net's 2 mm grid.

The bone net (:mod:`model_export.mri.bonenet`) says "bone" but not "which bone", so a fit to its mask is
content with any pose that lays some bone on some boundary: a finger on its neighbour's bones scores well.
This net is the paper's SegNet idea on our grid: it sees the image *and* the encoder's estimate, voxelised
by part, and answers per voxel one of :data:`CLASSES` (background, carpus, thumb .. little finger, forearm),
so :mod:`piano.mri.bones` can fit each finger to its own bones. The estimate tells which tube is which
finger; the image tells where the tube is.

Input ``volume [B, 1, X, Y, Z]`` (:func:`piano.mri.pipeline.normalise`-d) and ``prior [B, 6, X, Y, Z]`` (the estimated
bones rasterised per part, :func:`piano.mri.bones.prior_channels`), any size divisible by 4; output
``logits [B, 8, X, Y, Z]``.

Training samples are the bone net's (same generator, grids and seeds) with an estimate made by perturbing the
true hand as the encoder errs (:func:`perturbed_vertices`: global pose, per-joint angles, shape, each by a
random amount up to about the encoder's centimetre), so the net learns to trust the image over the prior.
The net starts from the bone net's weights and the estimate's nearest part (``--init``, see
:class:`FingerNet`), which makes the fine-tuning short.

Status (2026-12-22): not yet better than its start. The estimate's likeliest part is right for 74% of the
hand voxels of the validation patches; with ``--freeze-trunk`` (the bone net's filters kept, the heads and the
4 mm :class:`PartContext` learnt) 600 steps took that to 75%, where it stayed through 1800; its fits on tuning
scans were worse than the bone net's (docs/mri.md), so no finger net is committed. With the true parts
the fit reaches 3.0 mm on the held-out scans: a labeller that beats the estimate (seeing the whole hand at
once, say, or the encoder's features) is worth the work.

Train: ``python -m model_export.mri.fingernet --init models/mri/bonenet.onnx --freeze-trunk --export DIR``. Logs
``DIR/log.jsonl`` (loss) and ``DIR/val.jsonl`` (mean Dice of the six hand classes, of hand bone vs the rest,
and the share of hand voxels given their own part, on :data:`N_VAL` fixed samples); checkpoints
``DIR/last.pt`` (``--resume``).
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
from torch import nn

from model_export.mri import bonenet
from piano.anatomy import angles_to_theta, theta_to_angles
from piano.io.labels import rasterize_bones
from piano.model import N_BONES, PianoModel
from piano.mri.bones import N_PARTS, part_of_bone, prior_channels
from piano.rotations import axis_angle_to_matrix, matrix_to_axis_angle

CLASSES = ("background", "carpus", "thumb", "index", "middle", "ring", "little", "forearm")
FOREARM = 7
SEED_BASE = 22_000_000
VAL_SEED = 23_000_000
N_VAL = 16
ONNX_NAME = "fingernet.onnx"
MANIFEST_NAME = "fingernet.json"
# Largest perturbation of an estimate (standard deviations at noise scale 1; each sample draws a scale in
# [0.2, 1.5]): the encoder's joint fit is off by about 10 mm per joint (bonenet.json's calibration).
GLOBAL_DEG, TRANS_MM, FLEX_DEG, ABD_DEG, TWIST_DEG, BETA_SD = 6.0, 4.0, 12.0, 6.0, 4.0, 0.5
# The prior's gain in the part logits at the start.
PRIOR_GAIN = 20.0
CONTEXT_WIDTH = 12
FOREARM_START = 3.0


def part_of_label(model: PianoModel) -> np.ndarray:
    """``[256]`` lookup: label value (bone id + 1, 0 background, forearm labels 21+) -> class index."""
    lut = np.full(256, FOREARM, dtype=np.uint8)
    lut[0] = 0
    lut[1 : 1 + N_BONES] = 1 + part_of_bone(model)
    return lut


def _conv(c_in: int, c_out: int, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv3d(c_in, c_out, 3, stride, dilation, dilation), nn.ReLU(inplace=True))


class PartContext(nn.Module):
    """Which part, from the whole hand: a small U-Net on the input pooled to 4 mm, its 8 mm level dilated, so
    that a voxel's answer sees about 13 cm around it (the trunk sees 7): enough to count fingers from the
    thumb or the little finger. Its part logits (at 4 mm, upsampled) start at zero."""

    def __init__(self, c_in: int, width: int = CONTEXT_WIDTH) -> None:
        super().__init__()
        w = width
        self.enc0 = nn.Sequential(_conv(c_in, w), _conv(w, w))
        self.enc1 = nn.Sequential(_conv(w, 2 * w, 2), *[_conv(2 * w, 2 * w, dilation=2) for _ in range(3)])
        self.up1 = nn.ConvTranspose3d(2 * w, w, 2, 2)
        self.dec0 = _conv(2 * w, w)
        self.out = nn.Conv3d(w, N_PARTS, 1)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x0 = self.enc0(F.avg_pool3d(x, 2))
        y0 = self.dec0(torch.cat([torch.relu(self.up1(self.enc1(x0))), x0], dim=1))
        return F.interpolate(self.out(y0), scale_factor=2.0, mode="trilinear", align_corners=False)


class FingerNet(nn.Module):
    """The bone net's three-level U-Net (batch norm folded into the convolutions, as its ONNX file has it),
    with the prior as extra input channels, and two heads whose product is the answer.

    The first head says background / hand bone / forearm (the bone net's question); the second which part a
    hand bone voxel is, as the prior's part (blurred over about a centimetre, the estimate's error: see
    :func:`piano.mri.bones.prior_channels`) scaled by a learned gain, plus what the features add.
    ``P(part c) = P(hand) P(c | hand)``, returned as the logits of the eight :data:`CLASSES`. So the net starts
    from "the estimate's nearest part" and learns where the image says otherwise, instead of learning from
    nothing that the prior means parts."""

    def __init__(self, width: int = 8) -> None:
        super().__init__()
        w = width
        bonenet.add_trunk(self, 1 + N_PARTS, w, _conv)
        self.head = nn.Conv3d(w, 3, 1)  # background, hand bone, forearm
        self.part_head = nn.Conv3d(w, N_PARTS, 1)
        self.context = PartContext(1 + N_PARTS)
        self.prior_gain = nn.Parameter(torch.tensor(PRIOR_GAIN))

    def forward(self, volume: torch.Tensor, prior: torch.Tensor) -> torch.Tensor:
        x = torch.cat([volume, prior], dim=1)
        x0 = self.enc0(x)
        x1 = self.enc1(x0)
        x2 = self.enc2(x1)
        y1 = self.dec1(torch.cat([torch.relu(self.up2(x2)), x1], dim=1))
        y0 = self.dec0(torch.cat([torch.relu(self.up1(y1)), x0], dim=1))
        kind = self.head(y0)
        part = torch.log_softmax(self.prior_gain * prior + self.part_head(y0) + self.context(x), dim=1)
        return torch.cat([kind[:, :1], kind[:, 1:2] + part, kind[:, 2:]], dim=1)

    def trunk(self) -> list[nn.Module]:
        """The bone net's layers (what ``--freeze-trunk`` keeps as the bone net has them)."""
        return [self.enc0, self.enc1, self.enc2, self.up2, self.dec1, self.up1, self.dec0]

    def convs(self) -> list[nn.Conv3d]:
        """The trunk's 3x3x3 convolutions in the order the bone net's ONNX graph holds them."""
        return [m for t in self.trunk() for m in t.modules() if isinstance(m, nn.Conv3d)]

    def init_from_bonenet(self, path: str | Path) -> None:
        """Start from the bone net's weights (its ONNX file): same image filters, the prior's input weights
        zero, hand bone at the bone net's logit and forearm :data:`FOREARM_START` below it (the forearm is the
        rarer class, and the pipeline reads the hand alone), the parts from the blurred prior alone."""
        weights, fused = bonenet.exported_weights(path)
        with torch.no_grad():
            for conv, (w, b) in zip(self.convs(), fused, strict=True):
                conv.weight.zero_()
                conv.weight[:, : w.shape[1]] = torch.from_numpy(w)
                conv.bias.copy_(torch.from_numpy(b))
            for name in ("up2", "up1"):
                getattr(self, name).weight.copy_(torch.from_numpy(weights[f"{name}.weight"]))
                getattr(self, name).bias.copy_(torch.from_numpy(weights[f"{name}.bias"]))
            self.head.weight.zero_()
            self.head.bias.zero_()
            self.head.weight[1:] = torch.from_numpy(weights["head.weight"][0])
            self.head.bias[1] = float(weights["head.bias"][0])
            self.head.bias[2] = float(weights["head.bias"][0]) - FOREARM_START
            self.part_head.weight.zero_()
            self.part_head.bias.zero_()


def perturbed_vertices(sample, rng: np.random.Generator) -> np.ndarray:
    """World vertices ``[3345, 3]`` of ``sample``'s hand as an encoder might estimate it (see the module doc)."""
    from model_export.synth.generator import load_context

    ctx = load_context()
    scale = rng.uniform(0.2, 1.5)
    angles = theta_to_angles(ctx.frames, sample.theta)
    sd = np.radians([FLEX_DEG, ABD_DEG, TWIST_DEG]) * scale
    angles = angles + rng.normal(0.0, 1.0, angles.shape) * sd
    turn = axis_angle_to_matrix(rng.normal(0.0, np.radians(GLOBAL_DEG) * scale, 3))
    glob = matrix_to_axis_angle(turn @ axis_angle_to_matrix(sample.theta[0]))
    theta = angles_to_theta(ctx.frames, angles, glob)
    beta = sample.beta + rng.normal(0.0, BETA_SD * scale, sample.beta.shape)
    trans = sample.trans + rng.normal(0.0, TRANS_MM * scale, 3)
    verts = ctx.layer(theta[None], beta[None], trans[None]).vertices[0]
    m = sample.world_from_layer
    return verts @ m[:3, :3].T + m[:3, 3]


def make_sample(seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(normalised image ``[P]^3``, prior ``[6, P, P, P]``, classes ``[P]^3`` int64) of synthetic scan ``seed``."""
    from model_export.synth import SynthConfig, generate_sample
    from model_export.synth.forearm import rasterize_capsules
    from model_export.synth.generator import load_context
    from model_export.synth.scanner import Grid
    from piano.mri import pipeline as mri

    cfg = SynthConfig(
        grid="training", train_spacing_mm=bonenet.SPACING_MM, train_shape=(bonenet.PATCH,) * 3,
        train_center_jitter_mm=20.0,
    )  # fmt: skip
    s = generate_sample(seed, cfg)
    model = load_context().model
    lut = part_of_label(model)
    labels = s.labels.copy()
    rasterize_capsules(labels, Grid(labels.shape, s.volume.affine), list(s.forearm_bones))
    if s.fov_mask is not None:
        labels[~s.fov_mask] = 0
    estimate = rasterize_bones(model, perturbed_vertices(s, np.random.default_rng(seed)), labels.shape,
                               s.volume.affine)  # fmt: skip
    image = mri.normalise(np.asarray(s.volume.data, dtype=np.float32))
    return image, prior_channels(model, estimate), lut[labels].astype(np.int64)


def sample_tensors(seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`make_sample` as training tensors: (image ``[1, P, P, P]``, prior, classes)."""
    image, prior, classes = make_sample(seed)
    return torch.from_numpy(image[None]), torch.from_numpy(prior), torch.from_numpy(classes)


# Hand bone weighs 3x background and forearm in the cross-entropy: it is a few % of a patch (as in the bone net).
_KIND_WEIGHT = torch.tensor([1.0, 3.0, 1.0])


def loss_fn(logits: torch.Tensor, classes: torch.Tensor) -> torch.Tensor:
    """The two questions apart, as :class:`FingerNet` answers them: background / hand bone / forearm (weighted
    cross-entropy plus the hand's soft Dice loss), and which part, on the true hand voxels only (cross-entropy
    of ``P(c | hand)``), so the part head learns from exactly the voxels it is asked about."""
    hand_logit = torch.logsumexp(logits[:, 1 : 1 + N_PARTS], dim=1)
    kind = torch.stack([logits[:, 0], hand_logit, logits[:, 1 + N_PARTS]], dim=1)
    hand = (classes >= 1) & (classes <= N_PARTS)
    kind_target = torch.where(hand, 1, torch.where(classes == FOREARM, 2, 0))
    ce = F.cross_entropy(kind, kind_target, weight=_KIND_WEIGHT)
    p = torch.softmax(kind, dim=1)[:, 1]
    t = hand.float()
    dice = (2 * (p * t).sum() + 1.0) / (p.sum() + t.sum() + 1.0)
    loss = ce + (1.0 - dice)
    if hand.any():
        part = (logits[:, 1 : 1 + N_PARTS] - hand_logit[:, None]).permute(0, 2, 3, 4, 1)[hand]
        loss = loss + F.nll_loss(part, classes[hand] - 1)
    return loss


def scores(logits: torch.Tensor, classes: torch.Tensor) -> tuple[float, float, float]:
    """(mean Dice of the hand parts present, Dice of hand bone vs the rest, share of the true hand voxels
    given their own part), read as the pipeline reads the net (:func:`piano.mri.pipeline.bone_map`): hand bone where the
    parts' probabilities sum past 0.5, each such voxel the likeliest part's."""
    p = torch.softmax(logits, dim=1)
    hand = p[:, 1 : 1 + N_PARTS].sum(dim=1) > 0.5
    best = 1 + p[:, 1 : 1 + N_PARTS].argmax(dim=1)
    pred = torch.where(hand, best, 0)
    dices = []
    for c in range(1, 1 + N_PARTS):
        t, q = classes == c, pred == c
        if t.any():
            dices.append(float(2 * (t & q).sum() / (t.sum() + q.sum())))
    t = (classes >= 1) & (classes <= N_PARTS)
    right = float((best[t] == classes[t]).float().mean()) if t.any() else 1.0
    return (float(np.mean(dices)) if dices else 1.0, float(2 * (t & hand).sum() / max(int(t.sum() + hand.sum()), 1)),
            right)  # fmt: skip


def validate(net: FingerNet, val: list) -> dict:
    net.eval()
    with torch.no_grad():
        s = [scores(net(torch.from_numpy(x[None, None]), torch.from_numpy(p[None])), torch.from_numpy(c[None]))
             for x, p, c in val]  # fmt: skip
    net.train()
    return {
        name: float(np.mean(values))
        for name, values in zip(("dice_parts", "dice_bone", "part_accuracy"), zip(*s, strict=True), strict=True)
    }


def train(args: argparse.Namespace) -> Path:
    net = FingerNet(args.width)
    if args.init:
        net.init_from_bonenet(args.init)
    if args.freeze_trunk:  # the parts are what is learnt; the bone net's filters stay as they are
        for layer in net.trunk():
            layer.requires_grad_(False)
    val = [make_sample(VAL_SEED + i) for i in range(args.val_samples)]
    return bonenet.train_patches(net, args, sample_tensors, loss_fn, validate, val, SEED_BASE, "fingernet",
                                 validate_at_start=True)  # fmt: skip


def export(checkpoint: Path, out_dir: Path, command: str = "", init: str | None = None) -> Path:
    """Write ``fingernet.onnx`` (dynamic batch and spatial axes) and ``fingernet.json`` (sha256, command, Dice)."""
    state = torch.load(checkpoint, weights_only=False)
    net = FingerNet(state["width"])
    net.load_state_dict(state["net"])
    path = bonenet.write_onnx(net, {"volume": 1, "prior": N_PARTS}, out_dir / ONNX_NAME)
    vals = bonenet.validation_log(checkpoint)
    from model_export.synth import GENERATOR_VERSION

    manifest = {
        "file": ONNX_NAME,
        "sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
        "spacing_mm": bonenet.SPACING_MM,
        "classes": list(CLASSES),
        "inputs": {"volume": ["batch", 1, "x", "y", "z"], "prior": ["batch", N_PARTS, "x", "y", "z"]},
        "outputs": {"logits": ["batch", len(CLASSES), "x", "y", "z"]},
        "steps": state["step"],
        "width": state["width"],
        "init": None if init is None else {"file": Path(init).name,
                                           "sha256": hashlib.sha256(Path(init).read_bytes()).hexdigest()},
        "generator_version": GENERATOR_VERSION,
        "training_command": command,
        "validation": vals[-1] if vals else None,
        "validation_at_init": vals[0] if vals else None,
        "date": dt.date.today().isoformat(),
    }  # fmt: skip
    (out_dir / MANIFEST_NAME).write_text(json.dumps(manifest, indent=2) + "\n")
    return path


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m model_export.mri.fingernet", description=__doc__.split("\n")[0])
    bonenet.add_training_arguments(p, out="artifacts/mri/fingernet", steps=1500, lr=1e-3, val_samples=N_VAL)
    p.add_argument("--init", default=None, help="the bone net's ONNX file to start from (models/mri/bonenet.onnx)")
    p.add_argument("--freeze-trunk", action="store_true", help="train the heads and the part context only")
    p.add_argument("--export", default=None, help="folder to write fingernet.onnx and fingernet.json into")
    return p


def main(argv: list[str] | None = None) -> None:
    args = parser().parse_args(argv)
    checkpoint = train(args)
    if args.export:
        command = "python -m model_export.mri.fingernet " + " ".join(sys.argv[1:] if argv is None else argv)
        print(export(checkpoint, Path(args.export), command, args.init))


if __name__ == "__main__":
    main()
