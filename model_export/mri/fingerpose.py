"""The finger pose net: where each finger's joints are, read from the bone map in its metacarpal's frame.

Why (docs/mri.md, "Where the bone fit's start must come from"): started from the true pose the bone fit
reaches 2.4 mm, from the encoder's estimate 7.2 mm, and with the true palm but the encoder's finger angles
6.6 mm: the fingers' bending is what the fit cannot recover, and the palm is already close. This net answers
only that question, with the palm given: in the box of :mod:`piano.mri.fingerpose` around each estimated
metacarpal it sees the bone net's probability (never intensities) and places the finger's next three joints.

Training examples come from the tissue generator's scans at the bone net's 2 mm (every contrast family,
:data:`model_export.synth.config.FULL_CONTRASTS`), through the committed bone net, so the net learns from the
bone net's real misses and false positives; the "estimate" is the true hand with its palm perturbed as the
encoder errs (:func:`perturbed_joints`: global rotation, root, shape, metacarpals; the fingers' own angles do
not enter a frame). The map is cut to the estimate's box plus the pipeline's margin, as
:func:`piano.mri.pipeline.bone_map` sees it.

Build the examples, train, export: ``python -m model_export.mri.fingerpose --cache DIR --scans N --export
models/mri`` (``--resume`` goes on from ``DIR/last.pt``; examples are cached in ``DIR/shard_*.npz``; ``--init``
starts from a checkpoint or from the exported net, ``--first-seed`` takes other scans).
"""

from __future__ import annotations

import argparse
import datetime as dt
import hashlib
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from model_export.mri.bonenet import FoldedStart
from piano.anatomy import angles_to_theta, theta_to_angles
from piano.mri import fingerpose as fp
from piano.mri.bones import MARGIN_MM, SPACING_MM, BoneMap
from piano.rotations import axis_angle_to_matrix, matrix_to_axis_angle

SEED_BASE = 40_000_000
VAL_SEED = 41_000_000
N_VAL_SCANS = 40
WORLD_SHAPE = (112, 112, 112)  # 2 mm voxels: 224 mm around the hand
ESTIMATES_PER_SCAN = 3
ONNX_NAME = "fingerpose.onnx"
MANIFEST_NAME = "fingerpose.json"
# How far an estimate's palm is off (standard deviations at scale 1; each estimate draws a scale in [0.3, 2]):
# the encoder's palm is within 10 deg for 30 of 32 tuning scans, median 3.5 deg, and within 4 mm for 30.
GLOBAL_DEG, TRANS_MM, METACARPAL_DEG, THUMB_DEG, BETA_SD = 3.0, 2.0, 4.0, 8.0, 0.4
METACARPALS = (1, 4, 8, 12, 16)  # bone ids
COORD_SCALE_MM = 50.0  # the net's coordinate channels: the crop's frame in units of this
HEATMAP_SIGMA_MM, HEATMAP_WEIGHT = 6.0, 2.0  # the training loss's heatmap term (:func:`loss_mm`)


def scan_map(seed: int, bonenet) -> tuple[BoneMap, np.ndarray, np.ndarray, object]:
    """Scan ``seed`` of the tissue generator (2 mm grid, every contrast) through ``bonenet``:
    ``(bone map, true joints [25, 3] in the layer frame, layer -> world sign [3], the sample)``."""
    from model_export.synth import SynthConfig, generate_sample
    from model_export.synth.config import FULL_CONTRASTS
    from piano.mri.pipeline import _sigmoid, normalise

    cfg = SynthConfig(grid="training", train_spacing_mm=SPACING_MM, train_shape=WORLD_SHAPE,
                      train_center_jitter_mm=5.0, ranges_override=FULL_CONTRASTS)  # fmt: skip
    s = generate_sample(seed, cfg)
    affine = s.volume.affine
    if not np.allclose(affine[:3, :3], np.eye(3) * SPACING_MM):
        raise ValueError(f"scan {seed}: the training grid is not world-aligned at {SPACING_MM} mm")
    x = normalise(np.asarray(s.volume.data, np.float32))[None, None]
    prob = _sigmoid(np.asarray(bonenet({"volume": x})["logits"], np.float64)[0, 0]).astype(np.float32)
    fov = s.fov_mask if s.fov_mask is not None else np.ones(prob.shape, bool)
    m = s.world_from_layer
    sign = np.diag(m[:3, :3]).copy()
    joints = (s.joints_world - m[:3, 3]) * sign
    return BoneMap(prob, affine, fov), joints, sign, s


def perturbed_joints(sample, joints: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``sample``'s hand (true ``joints [25, 3]`` in the layer frame) as the encoder might estimate its palm:
    ``(joints [25, 3], vertices [V, 3])`` in the layer frame."""
    from model_export.synth.generator import load_context

    ctx = load_context()
    scale = rng.uniform(0.3, 2.0)
    angles = theta_to_angles(ctx.frames, sample.theta)
    for bone in METACARPALS:  # angles [19, 3] are bones 1..19's
        deg = THUMB_DEG if bone == 1 else METACARPAL_DEG
        angles[bone - 1] += rng.normal(0.0, np.radians(deg) * scale, 3)
    theta = angles_to_theta(ctx.frames, angles, sample.theta[0])
    turn = axis_angle_to_matrix(rng.normal(0.0, np.radians(GLOBAL_DEG) * scale, 3))
    theta[0] = matrix_to_axis_angle(turn @ axis_angle_to_matrix(theta[0]))
    beta = sample.beta + rng.normal(0.0, BETA_SD * scale, sample.beta.shape)
    out = ctx.layer(theta[None], beta[None])
    shift = joints[0] - out.joints[0, 0] + rng.normal(0.0, TRANS_MM * scale, 3)
    return out.joints[0] + shift, out.vertices[0] + shift


def _cut_to(bones: BoneMap, world_vertices: np.ndarray) -> BoneMap:
    """``bones`` zero outside the box of ``world_vertices`` plus the pipeline's margin (what its map covers)."""
    lo = np.floor((world_vertices.min(axis=0) - MARGIN_MM - bones.origin) / SPACING_MM).astype(int)
    hi = np.ceil((world_vertices.max(axis=0) + MARGIN_MM - bones.origin) / SPACING_MM).astype(int) + 1
    keep = np.zeros(bones.prob.shape, bool)
    lo, hi = np.maximum(lo, 0), np.minimum(hi, bones.prob.shape)
    keep[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]] = True
    return BoneMap(np.where(keep, bones.prob, 0.0).astype(np.float32), bones.affine, bones.fov)


def make_examples(seed: int, bonenet, estimates: int = ESTIMATES_PER_SCAN) -> dict[str, np.ndarray]:
    """``estimates`` x 5 examples of scan ``seed``: ``volume`` uint8 ``[N, X, Y, Z]`` (probability x 255),
    ``target [N, 3, 3]`` (mm, finger frame), ``finger [N]``, ``seed [N]``."""
    bones, joints, sign, sample = scan_map(seed, bonenet)
    rng = np.random.default_rng([seed, 11])
    vols, targets = [], []
    for _ in range(estimates):
        est, verts = perturbed_joints(sample, joints, rng)
        inputs = fp.finger_crops(_cut_to(bones, verts * sign), est, sign)
        vols.append(np.rint(inputs["volume"][:, 0] * 255).astype(np.uint8))
        targets.append(fp.to_local(joints, est).astype(np.float32))
    n = estimates * fp.N_FINGERS
    return {"volume": np.concatenate(vols), "target": np.concatenate(targets),
            "finger": np.tile(np.arange(fp.N_FINGERS), estimates), "seed": np.full(n, seed)}  # fmt: skip


_BONENET = None


def _worker_examples(seed: int) -> dict[str, np.ndarray]:
    global _BONENET  # one bone net per worker process, loaded on its first scan
    if _BONENET is None:
        from piano.mri.pipeline import load_bonenet

        _BONENET = load_bonenet(intra_threads=1)
    return make_examples(seed, _BONENET)


def build_cache(cache: Path, seeds: list[int], workers: int, per_shard: int = 100, prefix: str = "shard") -> None:
    """Examples of ``seeds`` in ``cache/{prefix}_*.npz`` (``per_shard`` scans each; existing shards are kept)."""
    cache.mkdir(parents=True, exist_ok=True)
    chunks = [seeds[i : i + per_shard] for i in range(0, len(seeds), per_shard)]
    with ProcessPoolExecutor(workers) as pool:
        for k, chunk in enumerate(chunks):
            path = cache / f"{prefix}_{chunk[0]}.npz"
            if path.exists():
                continue
            t0 = time.time()
            parts = list(pool.map(_worker_examples, chunk))
            np.savez(path, **{key: np.concatenate([p[key] for p in parts]) for key in parts[0]})
            print(f"{path.name}: {len(chunk)} scans in {time.time() - t0:.0f} s ({k + 1}/{len(chunks)})", flush=True)


def _conv(c_in: int, c_out: int, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv3d(c_in, c_out, 3, stride=stride, padding=dilation, dilation=dilation, bias=False),
        nn.BatchNorm3d(c_out), nn.ReLU(inplace=True),
    )  # fmt: skip


class FingerPoseNet(FoldedStart, nn.Module):
    """``volume [B, 1, X, Y, Z]`` (the finger's crop) and ``finger [B, 5]`` (one-hot) -> ``joints [B, 3, 3]``
    (mm, finger frame): three heatmaps on a grid of twice the crop's voxels, each joint their expectation
    (integral regression: sub-voxel and differentiable). The crop's own coordinates are input channels too
    (convolutions alone do not know where the frame's origin is, and the finger to follow is the bone that
    leaves it, not its neighbours in the same crop)."""

    PLAIN = ("finger_bias", "head")  # the layers without a batch norm (FoldedStart: a warm start from ONNX)

    def __init__(self, width: int = 16) -> None:
        super().__init__()
        w = width
        axes = [fp.CROP_LO_MM[d] + fp.CROP_MM * np.arange(fp.CROP_SHAPE[d]) for d in range(3)]
        coords = np.stack(np.meshgrid(*axes, indexing="ij")) / COORD_SCALE_MM
        self.register_buffer("coords", torch.tensor(coords[None], dtype=torch.float32))
        self.at_half = nn.Sequential(_conv(4, w // 2, stride=2), _conv(w // 2, w), _conv(w, w))
        self.quarter = nn.Sequential(_conv(w, 2 * w, stride=2), _conv(2 * w, 2 * w), _conv(2 * w, 2 * w, dilation=2),
                                     _conv(2 * w, 2 * w, dilation=4))  # fmt: skip
        self.finger_bias = nn.Linear(fp.N_FINGERS, 2 * w)
        self.merge = nn.Sequential(nn.Conv3d(3 * w, w, 1, bias=False), nn.BatchNorm3d(w), nn.ReLU(inplace=True),
                                   _conv(w, w))  # fmt: skip
        self.head = nn.Conv3d(w, 3, 1)
        grid = [fp.CROP_LO_MM[d] + fp.CROP_MM * (2 * np.arange(fp.CROP_SHAPE[d] // 2) + 0.5) for d in range(3)]
        centres = np.stack(np.meshgrid(*grid, indexing="ij"), axis=-1).reshape(-1, 3)
        self.register_buffer("centres", torch.tensor(centres, dtype=torch.float32))

    def heatmaps(self, volume: torch.Tensor, finger: torch.Tensor) -> torch.Tensor:
        """The three joints' heatmap logits ``[B, 3, N]`` over :attr:`centres` ``[N, 3]`` (mm)."""
        coords = self.coords.expand(volume.shape[0], -1, -1, -1, -1)
        half = self.at_half(torch.cat([volume, coords], dim=1))
        q = self.quarter(half) + self.finger_bias(finger)[:, :, None, None, None]
        up = F.interpolate(q, size=half.shape[2:], mode="trilinear", align_corners=False)
        return self.head(self.merge(torch.cat([half, up], dim=1))).flatten(2)

    def forward(self, volume: torch.Tensor, finger: torch.Tensor) -> torch.Tensor:
        return torch.softmax(self.heatmaps(volume, finger), dim=2) @ self.centres


def loss_mm(net: FingerPoseNet, volume: torch.Tensor, finger: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean joint error (mm) plus :data:`HEATMAP_WEIGHT` x the heatmaps' cross-entropy against a Gaussian of
    :data:`HEATMAP_SIGMA_MM` at each true joint: the expectation alone learns slowly from a flat start (its
    gradient is small while the heatmap is spread over the whole crop)."""
    logits = net.heatmaps(volume, finger)
    log_p = torch.log_softmax(logits, dim=2)
    joints = log_p.exp() @ net.centres
    d2 = ((net.centres[None, None] - target[:, :, None]) ** 2).sum(dim=3)  # [B, 3, N]
    want = torch.softmax(-d2 / (2 * HEATMAP_SIGMA_MM**2), dim=2)
    cross_entropy = -(want * log_p).sum(dim=2).mean()
    return torch.linalg.norm(joints - target, dim=2).mean() + HEATMAP_WEIGHT * cross_entropy


def _load_shards(paths: list[Path]) -> dict[str, np.ndarray]:
    parts = [dict(np.load(p)) for p in paths]
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def _batch(data: dict[str, np.ndarray], idx: np.ndarray) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    vol = torch.from_numpy(data["volume"][idx].astype(np.float32) / 255.0)[:, None]
    finger = torch.from_numpy(np.eye(fp.N_FINGERS, dtype=np.float32)[data["finger"][idx]])
    return vol, finger, torch.from_numpy(data["target"][idx])


def validate(net: FingerPoseNet, val: dict[str, np.ndarray]) -> dict[str, float]:
    """Mean joint error (mm) of the validation examples, all fingers and the thumb apart."""
    net.eval()
    errors = []
    with torch.no_grad():
        for i in range(0, len(val["finger"]), 64):
            vol, finger, target = _batch(val, np.arange(i, min(i + 64, len(val["finger"]))))
            errors.append(torch.linalg.norm(net(vol, finger) - target, dim=2).mean(dim=1).numpy())
    net.train()
    err = np.concatenate(errors)
    thumb = val["finger"] == 0
    return {"mean_mm": float(err.mean()), "median_mm": float(np.median(err)),
            "thumb_mm": float(err[thumb].mean()), "fingers_mm": float(err[~thumb].mean())}  # fmt: skip


def train(cache: Path, epochs: float, lr: float, batch: int, resume: bool, threads: int,
          out: Path | None = None, init: Path | None = None, clip_grad: float | None = None) -> Path:  # fmt: skip
    """Train on ``cache``'s examples; checkpoints and logs in ``out`` (default ``cache``). ``init``: start from
    that checkpoint's weights, or from an exported net (``fingerpose.onnx``, its manifest beside it; the batch
    norms folded, see :class:`model_export.mri.bonenet.FoldedStart`), with a fresh optimiser and schedule (a warm
    restart: more steps or new examples for a net that still underfits, without building its first run again).
    ``clip_grad``: clip the gradient's norm to this (a net without working batch norms damps nothing)."""
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    out = out or cache
    out.mkdir(parents=True, exist_ok=True)
    data = _load_shards(sorted(cache.glob("shard_*.npz")))
    val = _load_shards(sorted(cache.glob("val_*.npz")))
    net = FingerPoseNet()
    earlier = 0  # steps of the runs this one starts from
    started_from = None  # the exported net's recipe, when it starts from one
    if init is not None and init.suffix == ".onnx":  # an exported net (its manifest beside it counts its steps)
        net.init_from_onnx(init)
        first_manifest = json.loads(init.with_name(MANIFEST_NAME).read_text())
        recipe = first_manifest["training"]
        earlier = recipe["steps"] + recipe.get("steps_before_this_run", 0)
        started_from = {k: first_manifest.get(k) for k in ("command", "sha256", "training", "validation")}
    elif init is not None:
        first = torch.load(init, weights_only=False)
        net.load_state_dict(first["net"])
        net.frozen_norm = first.get("frozen_norm", False)
        earlier = first["step"] + first.get("earlier_steps", 0)
    net.train()
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
    n = len(data["finger"])
    steps = int(epochs * n / batch)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps, pct_start=0.05)
    step, ckpt = 0, out / "last.pt"
    if resume and ckpt.exists():
        state = torch.load(ckpt, weights_only=False)
        net.load_state_dict(state["net"])
        opt.load_state_dict(state["opt"])
        sched.load_state_dict(state["sched"])
        step, earlier = state["step"], state.get("earlier_steps", earlier)
        started_from = state.get("started_from", started_from)
        net.frozen_norm = state.get("frozen_norm", net.frozen_norm)
        net.train()
    rng = np.random.default_rng(earlier + step)  # a warm restart draws other batches than its first run
    if init is not None and step == 0:  # where the warm restart starts
        (out / "val.jsonl").open("a").write(json.dumps({"step": 0, **validate(net, val)}) + "\n")
    log = (out / "log.jsonl").open("a")
    t0 = time.time()
    while step < steps:
        idx = rng.integers(n, size=batch)
        vol, finger, target = _batch(data, idx)
        vol = vol * torch.empty(batch, 1, 1, 1, 1).uniform_(0.7, 1.2)  # a bone net sure or unsure of itself
        loss = loss_mm(net, vol, finger, target)
        opt.zero_grad()
        loss.backward()
        if clip_grad:
            nn.utils.clip_grad_norm_(net.parameters(), clip_grad)
        opt.step()
        sched.step()
        step += 1
        if step % 50 == 0:
            log.write(json.dumps({"step": step, "loss_mm": loss.item(), "s": round(time.time() - t0)}) + "\n")
            log.flush()
        if step % 500 == 0 or step == steps:
            record = {"step": step, **validate(net, val)}
            (out / "val.jsonl").open("a").write(json.dumps(record) + "\n")
            print(record, flush=True)
            torch.save({"net": net.state_dict(), "opt": opt.state_dict(), "sched": sched.state_dict(),
                        "step": step, "earlier_steps": earlier, "frozen_norm": net.frozen_norm,
                        "started_from": started_from}, ckpt)  # fmt: skip
    return ckpt


def export(checkpoint: Path, out_dir: Path, command: str = "", first_seed: int = SEED_BASE) -> Path:
    """``checkpoint``'s net as ``out_dir/fingerpose.onnx`` (inputs ``volume``, ``finger``; output ``joints``) with
    its manifest (recipe, validation, sha256)."""
    net = FingerPoseNet()
    state = torch.load(checkpoint, weights_only=False)
    net.load_state_dict(state["net"])
    net.eval()
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / ONNX_NAME
    example = (torch.zeros(1, 1, *fp.CROP_SHAPE), torch.zeros(1, fp.N_FINGERS))
    torch.onnx.export(net, example, path, input_names=["volume", "finger"], output_names=["joints"],
                      dynamic_axes={"volume": {0: "batch"}, "finger": {0: "batch"}, "joints": {0: "batch"}},
                      opset_version=17, dynamo=False)  # fmt: skip
    vals = [json.loads(line) for line in (checkpoint.parent / "val.jsonl").read_text().splitlines()]
    palm_noise = {"global_deg": GLOBAL_DEG, "trans_mm": TRANS_MM, "metacarpal_deg": METACARPAL_DEG,
                  "thumb_metacarpal_deg": THUMB_DEG, "beta_sd": BETA_SD, "scale": [0.3, 2.0]}  # fmt: skip
    manifest = {
        "model": "fingerpose",
        "created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "command": command,
        "inputs": {"volume": [None, 1, *fp.CROP_SHAPE], "finger": [None, fp.N_FINGERS]},
        "outputs": {"joints": [None, 3, 3]},
        "crop_mm": fp.CROP_MM,
        "crop_lo_mm": fp.CROP_LO_MM.tolist(),
        "training": {
            "scans_from_seed": first_seed,
            "validation_scans_from_seed": VAL_SEED,
            "estimates_per_scan": ESTIMATES_PER_SCAN,
            "steps": state["step"],
            "steps_before_this_run": state.get("earlier_steps", 0),
            "started_from": state.get("started_from"),
            "palm_noise": palm_noise,
        },
        "validation": vals[-1],
        "sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
    }
    (out_dir / MANIFEST_NAME).write_text(json.dumps(manifest, indent=2) + "\n")
    return path


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m model_export.mri.fingerpose", description=__doc__.split("\n")[0])
    p.add_argument("--cache", type=Path, required=True, help="examples, logs and checkpoints")
    p.add_argument("--scans", type=int, default=1500, help="training scans")
    p.add_argument("--first-seed", type=int, default=SEED_BASE, help="the training scans' first seed")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--epochs", type=float, default=4.0)
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--resume", action="store_true", help="go on from OUT/last.pt")
    p.add_argument("--out", type=Path, help="checkpoints and logs (default: the cache)")
    p.add_argument("--init", type=Path, help="start from this checkpoint's or exported net's weights, fresh schedule")
    p.add_argument("--clip-grad", type=float, help="clip the gradient's norm to this")
    p.add_argument("--data-only", action="store_true", help="build the examples and stop")
    p.add_argument("--export", type=Path, help="export the trained net to this folder (models/mri)")
    return p


def main(argv: list[str] | None = None) -> None:
    args = parser().parse_args(argv)
    build_cache(args.cache, list(range(VAL_SEED, VAL_SEED + N_VAL_SCANS)), args.workers, prefix="val")
    build_cache(args.cache, list(range(args.first_seed, args.first_seed + args.scans)), args.workers)
    if args.data_only:
        return
    ckpt = train(
        args.cache, args.epochs, args.lr, args.batch, args.resume, args.threads, args.out, args.init, args.clip_grad
    )
    if args.export:
        command = "python -m model_export.mri.fingerpose " + " ".join(argv if argv is not None else sys.argv[1:])
        print(export(ckpt, args.export, command, args.first_seed))


if __name__ == "__main__":
    main()
