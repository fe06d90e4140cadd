"""The bone net: which voxels of a hand MRI are bone, on a fine (2 mm) grid around the encoder's estimate.

The encoder places the hand to about a centimetre; the bones are narrower than that. This small fully
convolutional network answers a local question the image can answer well (is this voxel inside a bone:
dark cortex around marrow, within muscle and fat), on a grid fine enough for finger bones, and
:mod:`piano.mri.bones` then fits PIANO to the answer. Which bone a voxel belongs to is left to that fit: it
needs the whole hand's context, which the encoder and the skeleton already carry.

Input ``volume [B, 1, X, Y, Z]`` (:func:`piano.mri.pipeline.normalise`-d, any size divisible by 4); output
``logits [B, 1, X, Y, Z]`` (bone where > 0).

The *fine bone net* the labels come from (:mod:`piano.mri.labels`) is the same network fine-tuned at 1 mm
(``--spacing 1.0 --centre bone --name bonenet_fine``: patches of 64 mm centred near a random bone vertex, so
fingertips are seen as often as the palm; ``--clip-grad``: the exported net's folded batch norms do not damp
a bad step, and without clipping a run at lr 1e-3 diverged).

Train (``python -m model_export.mri.bonenet --export models/mri``; ``--out DIR``, ``--steps S``): samples are
generated on the fly (:mod:`model_export.synth`, training ranges, 2 mm world-aligned grids, seeds from
:data:`SEED_BASE`, never used by the encoder, its validation or the evaluation), in a worker process while
the main process trains on one thread. Logs ``DIR/log.jsonl`` (loss) and ``DIR/val.jsonl`` (Dice at 0.5 on
:data:`N_VAL` fixed validation samples, seeds from :data:`VAL_SEED`); checkpoints ``DIR/last.pt`` (``--resume``).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as dt
import functools
import hashlib
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Self

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from tqdm import tqdm

from piano.mri import pipeline as mri

SPACING_MM = 2.0
PATCH = 64
SEED_BASE = 20_000_000
VAL_SEED = 21_000_000
N_VAL = 24


def _conv(c_in: int, c_out: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv3d(c_in, c_out, 3, stride, 1, bias=False), nn.BatchNorm3d(c_out), nn.ReLU(inplace=True))


def add_trunk(net: nn.Module, c_in: int, w: int, conv: Callable[..., nn.Sequential] = _conv) -> None:
    """The U-Net's layers on ``net`` (``enc0`` .. ``dec0``, widths ``w, 2w, 4w``, ``c_in`` input channels), each
    3x3x3 convolution a ``conv(c_in, c_out, stride)`` block: the bone net's, shared by the nets that start from it
    (:mod:`model_export.mri.fingernet`, with its own blocks)."""
    net.enc0 = nn.Sequential(conv(c_in, w), conv(w, w))
    net.enc1 = nn.Sequential(conv(w, 2 * w, 2), conv(2 * w, 2 * w))
    net.enc2 = nn.Sequential(conv(2 * w, 4 * w, 2), conv(4 * w, 4 * w), conv(4 * w, 4 * w))
    net.up2 = nn.ConvTranspose3d(4 * w, 2 * w, 2, 2)
    net.dec1 = conv(4 * w, 2 * w)
    net.up1 = nn.ConvTranspose3d(2 * w, w, 2, 2)
    net.dec0 = conv(2 * w, w)


class FoldedStart:
    """Mixin for a net whose convolutions are each followed by a batch norm: start it from its own exported
    ONNX file, where the norms are folded into the convolutions (:meth:`init_from_onnx`). Each convolution takes
    the folded weights, its norm becomes the identity plus the folded bias and stays in eval mode (:meth:`train`):
    the statistics cannot be recovered from the folded weights, nor re-estimated from small batches. The net
    then starts as exactly the exported function. :attr:`PLAIN` names the layers without a norm."""

    PLAIN: tuple[str, ...] = ()
    frozen_norm = False

    def train(self, mode: bool = True) -> Self:
        """As :meth:`nn.Module.train`, but with the batch norms kept in eval mode after :meth:`init_from_onnx`."""
        super().train(mode)  # type: ignore[misc]
        if self.frozen_norm:
            for m in self.modules():  # type: ignore[attr-defined]
                if isinstance(m, nn.BatchNorm3d):
                    m.eval()
        return self

    def init_from_onnx(self, path: str | Path) -> None:
        """Take the weights of the exported net at ``path`` (see the class)."""
        weights, fused = exported_weights(path)
        modules = list(self.modules())  # type: ignore[attr-defined]
        pairs = [(m[0], m[1]) for m in modules if isinstance(m, nn.Sequential) and isinstance(m[0], nn.Conv3d)]
        with torch.no_grad():
            for (conv, norm), (w, b) in zip(pairs, fused, strict=True):
                conv.weight.copy_(torch.from_numpy(np.array(w)))
                norm.running_mean.zero_()
                norm.running_var.fill_(1.0 - norm.eps)
                norm.weight.fill_(1.0)
                norm.bias.copy_(torch.from_numpy(np.array(b)))
            for name in self.PLAIN:
                getattr(self, name).weight.copy_(torch.from_numpy(np.array(weights[f"{name}.weight"])))
                getattr(self, name).bias.copy_(torch.from_numpy(np.array(weights[f"{name}.bias"])))
        self.frozen_norm = True
        self.train(self.training)  # type: ignore[attr-defined]


class BoneNet(FoldedStart, nn.Module):
    """A three-level 3D U-Net (widths ``w, 2w, 4w``), one output channel; :meth:`init_from_onnx` fine-tunes an
    exported one."""

    PLAIN = ("up2", "up1", "head")

    def __init__(self, width: int = 8) -> None:
        super().__init__()
        add_trunk(self, 1, width)
        self.head = nn.Conv3d(width, 1, 1)

    def forward(self, volume: torch.Tensor) -> torch.Tensor:
        x0 = self.enc0(volume)
        x1 = self.enc1(x0)
        x2 = self.enc2(x1)
        y1 = self.dec1(torch.cat([torch.relu(self.up2(x2)), x1], dim=1))
        y0 = self.dec0(torch.cat([torch.relu(self.up1(y1)), x0], dim=1))
        return self.head(y0)


def exported_weights(path: str | Path) -> tuple[dict[str, np.ndarray], list[tuple[np.ndarray, np.ndarray]]]:
    """The initializers of an exported net (ONNX) by name, and its convolutions' (weight, bias) with their
    batch norms folded in, in graph order (the order of the net's convolutions)."""
    import onnx
    from onnx import numpy_helper

    weights = {t.name: numpy_helper.to_array(t) for t in onnx.load(str(path)).graph.initializer}
    fused = [v for k, v in weights.items() if k.startswith("onnx::Conv")]
    return weights, list(zip(fused[0::2], fused[1::2], strict=True))


def make_sample(
    seed: int, random_contrast_prob: float | None = None, ranges: str = "training",
    spacing_mm: float = SPACING_MM, jitter_mm: float = 20.0, on_bone: bool = False,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """(normalised image, bone mask) ``[PATCH]^3`` of synthetic scan ``seed``: a grid of ``spacing_mm`` whose
    centre lies about ``jitter_mm`` (standard deviation per axis) from the hand's (so patches show every part
    of the hand, and its edges), or with ``on_bone`` from a random bone vertex (for grids smaller than the
    hand). Finer than 2 mm, the bones are rendered at 0.75 times the grid's spacing.

    ``ranges``: ``"training"`` (the generator's training ranges) or ``"full"``
    (:data:`model_export.synth.config.FULL_CONTRASTS`: every contrast family, free intensities in most
    samples, thin to very thick envelopes); ``random_contrast_prob`` overrides their share of SynthSeg-style
    free tissue intensities (:attr:`model_export.synth.config.Ranges.random_contrast_prob`; ``None``: theirs).

    The mask holds the distal radius and ulna too: they look like bone, and telling them from the carpus is
    the fit's job (it only looks near the estimated hand), not a voxel classifier's."""
    from model_export.synth import SynthConfig, generate_sample
    from model_export.synth.config import FULL_CONTRASTS, TRAINING
    from model_export.synth.forearm import rasterize_capsules
    from model_export.synth.scanner import Grid

    family = {"training": TRAINING, "full": FULL_CONTRASTS}[ranges]
    chosen = None if family is TRAINING else family
    if random_contrast_prob is not None:
        chosen = dataclasses.replace(family, random_contrast_prob=random_contrast_prob)
    cfg = SynthConfig(
        grid="training", train_spacing_mm=spacing_mm, train_shape=(PATCH,) * 3, train_center_jitter_mm=jitter_mm,
        ranges_override=chosen, work_spacing_mm=0.75 * spacing_mm if spacing_mm < SPACING_MM else None,
        train_center_on_bone=on_bone,
    )  # fmt: skip
    s = generate_sample(seed, cfg)
    labels = s.labels.copy()
    rasterize_capsules(labels, Grid(labels.shape, s.volume.affine), list(s.forearm_bones))
    if s.fov_mask is not None:
        labels[~s.fov_mask] = 0
    return mri.normalise(np.asarray(s.volume.data, dtype=np.float32)), (labels > 0).astype(np.float32)


class SeedStream(torch.utils.data.IterableDataset):
    """Training tensors of consecutive seeds from ``start``: ``tensors(seed)`` is one sample's (inputs...,
    target), without the batch axis."""

    def __init__(self, start: int, tensors: Callable[[int], tuple[torch.Tensor, ...]]) -> None:
        self.start, self.tensors = start, tensors

    def __iter__(self):
        seed = self.start
        while True:
            yield self.tensors(seed)
            seed += 1


def sample_tensors(seed: int, **options: object) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`make_sample` (its keyword ``options``) as training tensors: (image ``[1, P, P, P]``, mask
    ``[1, P, P, P]``)."""
    image, mask = make_sample(seed, **options)  # type: ignore[arg-type]
    return torch.from_numpy(image[None]), torch.from_numpy(mask[None])


def loss_fn(logits: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Binary cross-entropy (bone weighted x3: it is a few % of a patch) plus soft Dice."""
    bce = F.binary_cross_entropy_with_logits(logits, mask, pos_weight=torch.tensor(3.0))
    p = torch.sigmoid(logits)
    dice = (2 * (p * mask).sum() + 1.0) / (p.sum() + mask.sum() + 1.0)
    return bce + (1.0 - dice)


def dice(logits: torch.Tensor, mask: torch.Tensor) -> float:
    pred = (logits > 0).float()
    return float((2 * (pred * mask).sum() + 1e-6) / (pred.sum() + mask.sum() + 1e-6))


def validate(net: BoneNet, val: list[tuple[np.ndarray, np.ndarray]]) -> dict[str, float]:
    net.eval()
    with torch.no_grad():
        scores = [dice(net(torch.from_numpy(x[None, None])), torch.from_numpy(m[None, None])) for x, m in val]
    net.train()
    return {"dice": float(np.mean(scores))}


def train(args: argparse.Namespace) -> Path:
    """Train from scratch, or fine-tune an exported net (``args.init``); validation is always on the
    generator's own training ranges, so runs with other contrast mixes compare on one footing."""
    net = BoneNet(args.width)
    if args.init:
        net.init_from_onnx(args.init)
    grid = {"spacing_mm": args.spacing, "jitter_mm": args.jitter, "on_bone": args.centre == "bone"}
    tensors = functools.partial(sample_tensors, random_contrast_prob=args.random_contrast_prob, ranges=args.ranges,
                                **grid)  # fmt: skip
    val = [make_sample(VAL_SEED + i, **grid) for i in range(args.val_samples)]
    return train_patches(net, args, tensors, loss_fn, validate, val, SEED_BASE, "bonenet",
                         validate_at_start=bool(args.init))  # fmt: skip


def train_patches(
    net: nn.Module, args: argparse.Namespace, tensors: Callable[[int], tuple[torch.Tensor, ...]],
    loss: Callable[..., torch.Tensor], validate: Callable[[nn.Module, list], dict[str, float]], val: list,
    seed_base: int, desc: str, validate_at_start: bool = False,
) -> Path:  # fmt: skip
    """The patch nets' training loop (this net's and :mod:`model_export.mri.fingernet`'s): AdamW with a cosine
    schedule over ``args.steps``, samples ``tensors(seed)`` from ``seed_base`` made in ``args.workers`` worker
    processes, ``loss(net(*inputs), target)``; logs ``log.jsonl`` (loss) and ``val.jsonl`` (``validate(net,
    val)``), checkpoints ``last.pt`` (``args.resume`` goes on from it, with new samples)."""
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    opt = torch.optim.AdamW(net.parameters(), lr=args.lr, weight_decay=1e-4)
    step = 0
    if args.resume and (out / "last.pt").exists():
        state = torch.load(out / "last.pt", weights_only=False)
        net.load_state_dict(state["net"])
        opt.load_state_dict(state["opt"])
        step = state["step"]
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 0.5 * (1 + np.cos(np.pi * min(s / args.steps, 1.0))))
    for _ in range(step):
        sched.step()
    stream = SeedStream(seed_base + step * args.batch, tensors)  # a resumed run goes on with new samples
    batches = iter(torch.utils.data.DataLoader(stream, batch_size=args.batch, num_workers=args.workers))
    with open(out / "log.jsonl", "a") as log, open(out / "val.jsonl", "a") as vlog:
        if validate_at_start and step == 0:
            vlog.write(json.dumps({"step": 0, **validate(net, val)}) + "\n")
            vlog.flush()
        bar = tqdm(range(step, args.steps), desc=desc, mininterval=10, initial=step, total=args.steps)
        running = []
        for step in bar:
            *inputs, target = next(batches)
            value = loss(net(*inputs), target)
            opt.zero_grad()
            value.backward()
            if args.clip_grad > 0:  # a fine-tuned net's folded batch norms leave no damping of a bad step
                torch.nn.utils.clip_grad_norm_(net.parameters(), args.clip_grad)
            opt.step()
            sched.step()
            running.append(value.item())
            if (step + 1) % args.log_every == 0:
                log.write(json.dumps({"step": step + 1, "loss": float(np.mean(running)), "time": time.time()}) + "\n")
                log.flush()
                bar.set_postfix(loss=f"{np.mean(running):.3f}")
                running = []
            if (step + 1) % args.val_every == 0 or step + 1 == args.steps:
                vlog.write(json.dumps({"step": step + 1, **validate(net, val)}) + "\n")
                vlog.flush()
                torch.save({"net": net.state_dict(), "opt": opt.state_dict(), "step": step + 1, "width": args.width},
                           out / "last.pt")  # fmt: skip
    return out / "last.pt"


def add_training_arguments(p: argparse.ArgumentParser, *, out: str, steps: int, lr: float, val_samples: int) -> None:
    """The patch nets' common options (:func:`train_patches`)."""
    p.add_argument("--out", default=out)
    p.add_argument("--steps", type=int, default=steps)
    p.add_argument("--batch", type=int, default=2)
    p.add_argument("--width", type=int, default=8)
    p.add_argument("--lr", type=float, default=lr)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--log-every", type=int, default=25)
    p.add_argument("--val-every", type=int, default=250)
    p.add_argument("--val-samples", type=int, default=val_samples)
    p.add_argument("--resume", action="store_true")
    p.add_argument("--clip-grad", type=float, default=0.0, help="clip the gradient's norm to this (0: off)")


def export(checkpoint: Path, out_dir: Path, command: str = "", spacing_mm: float = SPACING_MM,
           name: str = "bonenet") -> Path:  # fmt: skip
    """Write ``NAME.onnx`` (dynamic batch and spatial axes) and ``NAME.json`` (sha256, grid spacing, command,
    Dice): ``bonenet`` for the 2 mm net the fit uses, ``bonenet_fine`` for the finer one the labels use."""
    state = torch.load(checkpoint, weights_only=False)
    net = BoneNet(state["width"])
    net.load_state_dict(state["net"])
    path = write_onnx(net, {"volume": 1}, out_dir / f"{name}.onnx")
    vals = validation_log(checkpoint)
    from model_export.synth import GENERATOR_VERSION

    manifest = {
        "file": path.name,
        "sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
        "spacing_mm": spacing_mm,
        "inputs": {"volume": ["batch", 1, "x", "y", "z"]},
        "outputs": {"logits": ["batch", 1, "x", "y", "z"]},
        "steps": state["step"],
        "width": state["width"],
        "generator_version": GENERATOR_VERSION,
        "training_command": command,
        "validation_dice": vals[-1]["dice"] if vals else None,
        "date": dt.date.today().isoformat(),
    }
    path.with_suffix(".json").write_text(json.dumps(manifest, indent=2) + "\n")
    return path


def write_onnx(net: nn.Module, channels: dict[str, int], path: Path) -> Path:
    """Export a patch net with inputs ``channels`` (name -> channel count) and output ``logits``, batch and
    spatial axes dynamic."""
    net.eval()
    path.parent.mkdir(parents=True, exist_ok=True)
    dummy = tuple(torch.zeros(1, c, 32, 32, 32) for c in channels.values())
    axes = {0: "batch", 2: "x", 3: "y", 4: "z"}
    torch.onnx.export(
        net, dummy, str(path), input_names=list(channels), output_names=["logits"],
        dynamic_axes={name: axes for name in [*channels, "logits"]}, opset_version=17, dynamo=False,
    )  # fmt: skip
    return path


def validation_log(checkpoint: Path, name: str = "val.jsonl") -> list[dict]:
    """The records of the log ``name`` beside ``checkpoint``, oldest first."""
    log = checkpoint.parent / name
    return [json.loads(line) for line in log.read_text().splitlines()] if log.exists() else []


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m model_export.mri.bonenet", description=__doc__.split("\n")[0])
    add_training_arguments(p, out="artifacts/mri/bonenet", steps=3000, lr=2e-3, val_samples=N_VAL)
    p.add_argument("--init", default=None, help="an exported bone net (ONNX) to fine-tune instead of starting afresh")
    p.add_argument(
        "--random-contrast-prob",
        type=float,
        default=None,
        help="share of samples with free (SynthSeg-style) tissue intensities; default: the generator's",
    )
    p.add_argument(
        "--ranges", choices=("training", "full"), default="training",
        help="the generator's training ranges, or every contrast family and envelope (FULL_CONTRASTS)",
    )  # fmt: skip
    p.add_argument("--spacing", type=float, default=SPACING_MM, help="the patches' grid spacing (mm)")
    p.add_argument("--jitter", type=float, default=20.0,
                   help="how far (mm, sd per axis) a patch centre strays from the hand's")  # fmt: skip
    p.add_argument("--centre", choices=("hand", "bone"), default="hand",
                   help="patch centres around the hand's centre, or around a random bone vertex")  # fmt: skip
    p.add_argument("--name", default="bonenet", help="exported file names: NAME.onnx, NAME.json")
    p.add_argument("--export", default=None, help="folder to write NAME.onnx and NAME.json into")
    return p


def main(argv: list[str] | None = None) -> None:
    args = parser().parse_args(argv)
    checkpoint = train(args)
    if args.export:
        command = "python -m model_export.mri.bonenet " + " ".join(sys.argv[1:] if argv is None else argv)
        print(export(checkpoint, Path(args.export), command, args.spacing, args.name))


if __name__ == "__main__":
    main()
