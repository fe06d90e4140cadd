"""Train the MRI SegNet, then export it: ``python -m model_export.mri.train_seg --out artifacts/mri/seg``.

It reads the encoder's item cache (:mod:`model_export.mri.data`; ``python -m model_export.mri.train`` fills
it, or ``python -m model_export.mri.generate``) and derives each item's target label volume from its PIANO
parameters: the posed bones rasterised on the crop grid (:func:`piano.labels.rasterize_bones`), so the
labels are exactly the generator's bones. Like the encoder, the SegNet sees each crop in its principal-axes
frame (:func:`piano.mri.canonical_crop`; the labels are rasterised in that frame), with intensity jitter.
(Before, it saw world-axes crops under the 24 cube rotations: after 7000 steps its validation Dice was
0.199, and which finger is which was what it had not learnt.) It sees right hands only (the cache holds left hands
mirrored): the pipeline segments the crop and its mirror image and keeps the side PIANO fits better. (With
mirrored crops in training too, which finger is which took far longer to learn: mean validation Dice
0.008 after 400 steps.)

Loss: cross-entropy plus the soft Dice of the 20 bone classes (bones are under 1% of the voxels).
Reproducible per seed like the encoder's trainer. Logs ``OUT/log.jsonl`` and ``OUT/val.jsonl`` (mean Dice
on the validation cache), checkpoint ``OUT/ckpt.pt`` (``--resume``), export ``segnet.onnx`` + manifest.
"""

from __future__ import annotations

import argparse
import datetime as dt
import functools
import hashlib
import json
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from model_export.mri import augment
from model_export.mri.segnet import N_CLASSES, SegNet
from model_export.mri.train import Store, lr_at, resume_checkpoint, run_cli, save_checkpoint
from piano import mri
from piano.labels import rasterize_bones
from piano.lbs import NumpyPiano
from piano.model import PianoModel
from piano.rotations import matrix_to_axis_angle

ONNX_NAME = "segnet.onnx"
MANIFEST_NAME = "segnet.json"


def item_labels(layer: NumpyPiano, model: PianoModel, store: Store, frame: str = "principal") -> np.ndarray:
    """``uint8 [n, G, G, G]`` target labels of every item in ``store`` (zeros for negatives), on the grid of
    its crop in ``frame``: ``"principal"`` the view the SegNet sees (:meth:`Store.principal`), ``"world"``
    the cached crop."""
    g = mri.GRID
    affine = mri.crop_affine(np.zeros(3))
    rot, beta, trans, present = (store.get(k) for k in ("rot", "beta", "trans", "present"))
    out = np.zeros((store.n, g, g, g), np.uint8)
    for i in tqdm(range(store.n), desc="labels", mininterval=10):
        if present[i] <= 0:
            continue
        r = rot[i].astype(np.float64)
        q = store.principal(i)[1] if frame == "principal" else np.eye(3)
        r[0] = q @ r[0]
        theta = matrix_to_axis_angle(r)
        verts = layer(
            theta[None], beta[i][None] * mri.BETA_SCALE, (q @ trans[i])[None] * mri.TRANS_SCALE_MM, with_vertices=True
        ).vertices[0]
        out[i] = rasterize_bones(model, verts, (g, g, g), affine)
    return out


@functools.cache
def _block_index(n: int, factor: int) -> np.ndarray:
    """For each voxel of an ``n^3`` grid (C order), ``N_CLASSES`` times the index of its ``factor^3`` block."""
    g = n // factor
    i, j, k = np.unravel_index(np.arange(n**3), (n, n, n))
    return (((i // factor) * g + j // factor) * g + k // factor) * N_CLASSES


def soft_labels(labels: np.ndarray, factor: int) -> np.ndarray:
    """``float32 [21, g, g, g]``: the share of each class in every ``factor^3`` block of ``labels [G, G, G]``.

    Mass-preserving: a phalanx thinner than a coarse voxel keeps its volume, and its centroid to half a fine
    voxel; labels taken at coarse voxel centres would lose it altogether.
    """
    g = labels.shape[0] // factor
    counts = np.bincount(_block_index(labels.shape[0], factor) + labels.ravel(), minlength=g**3 * N_CLASSES)
    return (counts.reshape(g, g, g, N_CLASSES).transpose(3, 0, 1, 2) / factor**3).astype(np.float32)


def make_batch(
    store: Store,
    labels: np.ndarray,
    idx: np.ndarray,
    rng: np.random.Generator,
    augment_data: bool = True,
    mirror_prob: float = 0.0,
    downsample: int = 1,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Crops ``[B,1,g,g,g]`` and class shares ``[B,21,g,g,g]`` of items ``idx``, augmented alike, on the
    principal-axes view of each crop (the pipeline's, :func:`piano.mri.canonical_crop`; ``labels`` from
    :func:`item_labels` in that frame) box-downsampled by ``downsample`` (``g = G / downsample``; see
    :func:`soft_labels`)."""
    crops, targets = [], []
    for i in idx:
        (crop, q), lab = store.principal(int(i)), labels[i]
        if augment_data:
            if rng.random() < mirror_prob:  # the view of the mirror image
                crop, lab = mri.mirror_view(crop, q)[0], mri.mirror_view(lab, q)[0]
            crop = augment.intensity_jitter(crop, rng)
        crops.append(mri.box_downsample(crop, (downsample,) * 3))
        targets.append(soft_labels(lab, downsample))
    return torch.from_numpy(np.stack(crops)[:, None]), torch.from_numpy(np.stack(targets))


def seg_loss(logits: torch.Tensor, target: torch.Tensor, bone_weight: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
    """(cross-entropy + soft Dice loss, soft Dice of the bone classes present in the batch); ``target``
    holds class shares ``[B, 21, g, g, g]``.

    ``bone_weight`` weighs the bone classes' cross-entropy against the background's: bones are ~0.3% of
    the voxels, and unweighted the net first settles on "all background" (seen: Dice 0.000 after 200 steps).
    """
    weight = torch.full((N_CLASSES,), float(bone_weight))
    weight[0] = 1.0
    ce = F.cross_entropy(logits, target, weight=weight)
    prob = torch.softmax(logits, dim=1)[:, 1:]
    onehot = target[:, 1:]
    dims = (0, 2, 3, 4)
    inter = (prob * onehot).sum(dims)
    size = prob.sum(dims) + onehot.sum(dims)
    present = onehot.sum(dims) > 0
    dice = (2 * inter + 1.0) / (size + 1.0)
    mean_dice = dice[present].mean() if bool(present.any()) else torch.ones(())
    return ce + (1.0 - mean_dice), mean_dice


def bone_weight_at(step: int, steps: int, start: float) -> float:
    """Bone-class weight: ``start`` at first, falling linearly to 1 at 70% of the steps (calibrated
    probabilities at the end: the refinement takes moments of them)."""
    return 1.0 + (start - 1.0) * max(0.0, 1.0 - step / (0.7 * steps))


def hard_dice(logits: torch.Tensor, target: torch.Tensor) -> list[float]:
    """Per-item mean Dice over the bones present in the target (argmax labels of both)."""
    pred, target = logits.argmax(dim=1), target.argmax(dim=1)
    out = []
    for p, t in zip(pred, target, strict=True):
        scores = []
        for k in range(1, N_CLASSES):
            n_t = int((t == k).sum())
            if n_t == 0:
                continue
            scores.append(2.0 * int(((p == k) & (t == k)).sum()) / (n_t + int((p == k).sum())))
        if scores:
            out.append(float(np.mean(scores)))
    return out


def train(args: argparse.Namespace) -> Path:
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    model = PianoModel.load()
    layer = NumpyPiano(model, 10)
    store, val_store = Store(Path(args.cache), args.items), Store(Path(args.val_cache), args.val_items)
    store.ensure(args.items, None)
    val_store.ensure(args.val_items, None)
    labels, val_labels = item_labels(layer, model, store), item_labels(layer, model, val_store)
    net = SegNet(args.width)
    opt = torch.optim.AdamW(net.parameters(), lr=args.lr, weight_decay=1e-4)
    start = resume_checkpoint(out, net, opt) if args.resume else 0
    (out / "config.json").write_text(json.dumps(vars(args), indent=2, default=str))
    t0 = time.time()
    with open(out / "log.jsonl", "a") as log:
        running: dict[str, float] = {}
        bar = tqdm(range(start, args.steps), desc="train_seg", mininterval=10, initial=start, total=args.steps)
        for step in bar:
            rng = np.random.default_rng([args.seed, step])
            idx = rng.integers(0, store.n, args.batch)
            x, target = make_batch(store, labels, idx, rng, True, args.mirror_prob, args.downsample)
            for group in opt.param_groups:
                group["lr"] = lr_at(step, args.steps, args.lr, warmup=100)
            loss, dice = seg_loss(net(x), target, bone_weight_at(step, args.steps, args.bone_weight))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), 5.0)
            opt.step()
            running["loss"] = running.get("loss", 0.0) + float(loss.detach())
            running["soft_dice"] = running.get("soft_dice", 0.0) + float(dice.detach())
            if (step + 1) % args.log_every == 0:
                row = {k: v / args.log_every for k, v in running.items()}
                row.update(step=step + 1, lr=lr_at(step, args.steps, args.lr, warmup=100), time_s=time.time() - t0)
                log.write(json.dumps(row) + "\n")
                log.flush()
                bar.set_postfix(dice=f"{row['soft_dice']:.3f}", loss=f"{row['loss']:.3f}")
                running = {}
            if (step + 1) % args.val_every == 0 or step + 1 == args.steps:
                dice = validate(net, val_store, val_labels, args.downsample)
                metrics = {"dice": dice, "step": step + 1, "time_s": time.time() - t0}
                save_checkpoint(out, net, opt, step + 1, args, metrics)
        bar.close()
    torch.save({"net": net.state_dict(), "step": args.steps, "args": vars(args)}, out / "final.pt")
    return out / "final.pt"


def validate(net: SegNet, store: Store, labels: np.ndarray, downsample: int = 1, batch: int = 4) -> float:
    """Mean per-item Dice (argmax labels) on the validation items, unaugmented."""
    net.eval()
    scores: list[float] = []
    rng = np.random.default_rng(0)
    with torch.no_grad():
        for start in range(0, store.n, batch):
            idx = np.arange(start, min(store.n, start + batch))
            x, target = make_batch(store, labels, idx, rng, False, downsample=downsample)
            scores.extend(hard_dice(net(x), target))
    net.train()
    return float(np.mean(scores)) if scores else float("nan")


def export(checkpoint: Path, out_dir: Path, command: str = "") -> Path:
    """Write ``segnet.onnx`` (``volume [B,1,g,g,g]`` -> ``logits [B,21,g,g,g]``, ``g`` the downsampled
    crop grid) and ``segnet.json``."""
    import onnxruntime as ort

    ckpt = torch.load(checkpoint, map_location="cpu", weights_only=False)
    net = SegNet(int(ckpt["args"].get("width", 8)))
    net.load_state_dict(ckpt["net"])
    net.eval()
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / ONNX_NAME
    downsample = int(ckpt["args"].get("downsample", 1))
    g = mri.GRID // downsample
    dummy = torch.randn(1, 1, g, g, g)
    torch.onnx.export(
        net, (dummy,), str(path), input_names=["volume"], output_names=["logits"],
        dynamic_axes={"volume": {0: "batch"}, "logits": {0: "batch"}}, opset_version=17, dynamo=False,
    )  # fmt: skip
    got = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(None, {"volume": dummy.numpy()})[0]
    with torch.no_grad():
        worst = float(np.abs(got - net(dummy).numpy()).max())
    if worst > 1e-3:
        raise RuntimeError(f"ONNX and torch outputs differ by {worst}")
    from model_export.synth.config import GENERATOR_VERSION

    val = [json.loads(line) for line in (checkpoint.parent / "val.jsonl").read_text().splitlines() if line.strip()]
    manifest = {
        "name": "piano-mri-segnet",
        "file": ONNX_NAME,
        "sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
        "bytes": path.stat().st_size,
        "inputs": {"volume": ["batch", 1, g, g, g]},
        "outputs": {"logits": ["batch", N_CLASSES, g, g, g]},
        "classes": "0 background, k = bone k-1 (piano.labels)",
        "grid": {"shape": g, "spacing_mm": mri.SPACING_MM * downsample, "downsample": downsample},
        "view": mri.VIEW,
        "training_command": command,
        "training_args": ckpt["args"],
        "training_steps": ckpt["step"],
        "generator_version": GENERATOR_VERSION,
        "date": dt.datetime.now(dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "onnx_vs_torch_max_abs": worst,
        "validation_dice_crop_grid": val[-1]["dice"] if val else None,
    }
    (out_dir / MANIFEST_NAME).write_text(json.dumps(manifest, indent=2) + "\n")
    return path


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="artifacts/mri/seg2")
    p.add_argument("--cache", default="artifacts/mri/cache_train")
    p.add_argument("--val-cache", default="artifacts/mri/cache_val")
    p.add_argument("--items", type=int, default=3072)
    p.add_argument("--val-items", type=int, default=128)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=7000)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument("--width", type=int, default=12)
    p.add_argument(
        "--downsample", type=int, default=mri.SEG_DOWNSAMPLE, help="segment the crop box-downsampled by this factor"
    )
    p.add_argument("--mirror-prob", type=float, default=0.0, help="share of mirrored (left-hand) crops")
    p.add_argument("--bone-weight", type=float, default=20.0, help="initial cross-entropy weight of bone classes")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--log-every", type=int, default=25)
    p.add_argument("--val-every", type=int, default=500)
    p.add_argument("--resume", action="store_true")
    p.add_argument("--export", default="models/mri", help="where segnet.onnx + segnet.json go ('' to skip)")
    return p


def main(argv: list[str] | None = None) -> None:
    run_cli(argv, parser, train, export, "model_export.mri.train_seg")


if __name__ == "__main__":
    main()
