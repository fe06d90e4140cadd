"""Train the keypoint -> PIANO regressor on synthetic hands and export it to ONNX.

    python -m model_export.rgb.train_lift --out models/rgb/keypoint_lift.onnx

Input: the detector's 21 metric keypoints of a right hand and their ray-fused version, both in the canonical
palm frame, plus the viewing direction (:func:`piano.rgb.lift.lift_features`, ``[N, 129]``). Outputs:
``rot6d [N, 6]`` (global rotation in the palm frame), ``angles [N, 57]`` (anatomical angles of bones 1..19,
radians), ``beta [N, 10]``.

An MLP (129 -> 3 x 1024 -> 73 by default), trained on one CPU thread (48000 steps: about 100 minutes) on
freshly drawn synthetic hands in front of a camera (:mod:`model_export.rgb.synth_keypoints`) with losses on
the angles, the 6D rotation, beta (in units of the prior's 300) and the root-relative joint positions through
the PIANO layer. Each batch draws its own detector noise levels (:func:`train_noise`), around the benchmark's
noise model on both sides, so the regressor is not tuned to one noise level and learns to weigh the metric and
the 2D keypoints from how well they agree. The manifest ``manifest.json`` next to it records the sha256,
training command, date, settings and held-out metrics.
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

from model_export.rgb.synth_keypoints import HandSampler
from piano.anatomy import bone_frames
from piano.lbs import build_lbs_arrays, float_tables, piano_forward
from piano.model import PianoModel
from piano.rgb.fit import DetectorNoise
from piano.rgb.keypoint_map import KeypointMap
from piano.rgb.lift import LIFT_ANGLES, LIFT_BETA, LIFT_INPUT, LIFT_ROT6D, N_FEATURES, lift_features
from piano.rotations import axis_angle_to_matrix, matrix_to_rot6d, rot6d_to_matrix

MANIFEST_NAME = "manifest.json"
VERSION = "2.0"
BETA_SCALE = 300.0
INPUT_SCALE = 100.0  # mm
# Ranges of the per-batch detector noise (the benchmark's model, DetectorNoise(), is 1.2% / 4 mm / 4 mm / 4%).
NOISE_RANGES = {"sigma_2d": (0.006, 0.02), "sigma_xy": (2.5, 7.0), "sigma_z": (2.5, 8.0), "sigma_scale": (0.02, 0.06)}
# Hands in photos are seen from any side; the benchmark's scenes tilt up to 60 degrees, training up to 80.
TRAIN_TILT_DEG = 80.0


def train_noise(rng: np.random.Generator) -> DetectorNoise:
    """A noise model drawn uniformly from :data:`NOISE_RANGES`."""
    return DetectorNoise(**{k: float(rng.uniform(lo, hi)) for k, (lo, hi) in NOISE_RANGES.items()})


class LiftNet(torch.nn.Module):
    """MLP from the lift features (:func:`piano.rgb.lift.lift_features`) to (rot6d, angles, beta)."""

    def __init__(self, hidden: int = 512, depth: int = 3) -> None:
        super().__init__()
        scale = torch.ones(N_FEATURES)
        scale[:-3] = 1.0 / INPUT_SCALE  # keypoints in mm; the view direction (last 3) is a unit vector
        self.register_buffer("scale", scale)
        layers: list[torch.nn.Module] = []
        width = N_FEATURES
        for _ in range(depth):
            layers += [torch.nn.Linear(width, hidden), torch.nn.SiLU()]
            width = hidden
        self.body = torch.nn.Sequential(*layers)
        self.head = torch.nn.Linear(width, 6 + 57 + 10)
        with torch.no_grad():  # start at the identity rotation, zero angles, mean shape
            self.head.weight.mul_(0.01)
            self.head.bias.zero_()
            self.head.bias[:6] = torch.tensor([1.0, 0.0, 0.0, 0.0, 1.0, 0.0])

    def forward(self, keypoints: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        out = self.head(self.body(keypoints * self.scale))
        return out[:, :6], out[:, 6:63], out[:, 63:] * BETA_SCALE


class Batches:
    """Synthetic training batches: (input [B, 129], rot6d target, angles target, beta target) as tensors.

    ``noise=None`` draws a noise model per batch (:func:`train_noise`); else every batch uses ``noise``.
    """

    def __init__(self, sampler: HandSampler, seed: int, noise: DetectorNoise | None = None,
                 max_tilt_deg: float = TRAIN_TILT_DEG) -> None:  # fmt: skip
        self.sampler = sampler
        self.rng = np.random.default_rng(seed)
        self.noise = noise
        self.max_tilt_deg = max_tilt_deg

    def draw(self, n: int) -> tuple[torch.Tensor, ...]:
        noise = self.noise or train_noise(self.rng)
        hands = self.sampler.sample(self.rng, n, scene=True, max_tilt_deg=self.max_tilt_deg, noise=noise)
        features, frame = lift_features(hands.world_noisy, hands.keypoints_px, hands.camera)
        r_global = axis_angle_to_matrix(hands.theta[:, 0])
        r_local = np.einsum("nji,njk->nik", frame, r_global)
        return (
            torch.from_numpy(features),
            torch.from_numpy(matrix_to_rot6d(r_local).astype(np.float32)),
            torch.from_numpy(hands.angles.reshape(n, 57).astype(np.float32)),
            torch.from_numpy(hands.beta.astype(np.float32)),
        )


class JointsLayer:
    """Root-relative PIANO joints in torch from (local rotation, anatomical angles, beta)."""

    def __init__(self, model: PianoModel) -> None:
        self.arrays = build_lbs_arrays(model, 10)
        self.consts = {k: torch.from_numpy(v) for k, v in float_tables(self.arrays, np.float32).items()}
        self.frames = torch.from_numpy(bone_frames(model)[1:].astype(np.float32))

    def __call__(self, rot6d: torch.Tensor, angles: torch.Tensor, beta: torch.Tensor) -> torch.Tensor:
        n = rot6d.shape[0]
        bones = torch.einsum("bij,nbj->nbi", self.frames, angles.reshape(n, 19, 3))
        r = rot6d_to_matrix(rot6d)
        # global rotation as axis-angle is not needed: rotate the joints of the unrotated hand instead
        pose = torch.cat([torch.zeros(n, 1, 3), bones], dim=1)
        joints = piano_forward(self.arrays, self.consts, pose, beta, None, None, False).joints
        joints = joints - joints[:, :1]
        return joints @ r.transpose(1, 2)


def evaluate(net: LiftNet, batches: Batches, layer: JointsLayer, n: int = 4000) -> dict[str, float]:
    """Held-out metrics of the regressor alone."""
    net.eval()
    with torch.no_grad():
        x, r6, ang, beta = batches.draw(n)
        p6, pang, pbeta = net(x)
        rel = rot6d_to_matrix(p6).transpose(1, 2) @ rot6d_to_matrix(r6)
        cos = ((rel.diagonal(dim1=1, dim2=2).sum(-1) - 1) / 2).clamp(-1, 1)
        joint_err = (layer(p6, pang, pbeta) - layer(r6, ang, beta)).norm(dim=-1)
    net.train()
    return {
        "rotation_err_deg_mean": float(torch.rad2deg(torch.arccos(cos)).mean()),
        "angle_mae_deg": float(torch.rad2deg((pang - ang).abs()).mean()),
        "beta_err_over_300_mean": float(((pbeta - beta).abs() / BETA_SCALE).mean()),
        "joint_err_mm_mean": float(joint_err.mean()),
    }


def train(
    model: PianoModel,
    kmap: KeypointMap,
    *,
    steps: int,
    batch: int,
    seed: int,
    hidden: int = 512,
    depth: int = 3,
    log_every: int = 500,
    eval_n: int = 4000,
    lr: float = 1e-3,
    init: Path | None = None,
) -> tuple:
    torch.manual_seed(seed)
    sampler = HandSampler(model, kmap)
    batches = Batches(sampler, seed)
    held_out = Batches(sampler, seed + 1000, noise=DetectorNoise(), max_tilt_deg=60.0)
    layer = JointsLayer(model)
    net = LiftNet(hidden, depth)
    if init is not None:
        load_onnx_weights(net, init)
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps, pct_start=max(0.05, 2.0 / steps))
    start = time.perf_counter()
    for step in range(1, steps + 1):
        x, r6, ang, beta = batches.draw(batch)
        p6, pang, pbeta = net(x)
        loss_rot = (rot6d_to_matrix(p6) - rot6d_to_matrix(r6)).square().mean()
        loss_ang = (pang - ang).square().mean()
        loss_beta = ((pbeta - beta) / BETA_SCALE).square().mean()
        loss_joint = (layer(p6, pang, pbeta) - layer(r6, ang, beta)).norm(dim=-1).mean() / 10.0
        loss = loss_rot + loss_ang + 0.1 * loss_beta + loss_joint
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if step % log_every == 0 or step == steps:
            print(f"step {step}/{steps} loss {loss.item():.4f} (joint {10 * loss_joint.item():.2f} mm) "
                  f"{time.perf_counter() - start:.0f}s", flush=True)  # fmt: skip
    metrics = evaluate(net, held_out, layer, eval_n)
    return net, metrics, time.perf_counter() - start


def load_onnx_weights(net: LiftNet, path: Path) -> None:
    """Load the weights of an exported regressor (same ``hidden``/``depth``) into ``net``, to train on from it."""
    import onnx
    from onnx import numpy_helper

    weights = {i.name.removeprefix("inner."): numpy_helper.to_array(i) for i in onnx.load(str(path)).graph.initializer}
    state = net.state_dict()
    missing = sorted(set(state) - set(weights))
    if missing or any(tuple(weights[k].shape) != tuple(v.shape) for k, v in state.items()):
        raise SystemExit(f"{path} does not match a LiftNet of this size (missing {missing})")
    net.load_state_dict({k: torch.from_numpy(weights[k].copy()) for k in state})


def export(net: LiftNet, out: Path) -> None:
    class Wrapped(torch.nn.Module):
        def __init__(self, inner: LiftNet) -> None:
            super().__init__()
            self.inner = inner

        def forward(self, keypoints: torch.Tensor):
            return self.inner(keypoints)

    net.eval()
    dummy = torch.zeros(2, N_FEATURES)
    torch.onnx.export(
        Wrapped(net), (dummy,), str(out), input_names=[LIFT_INPUT], output_names=[LIFT_ROT6D, LIFT_ANGLES, LIFT_BETA],
        dynamic_axes={LIFT_INPUT: {0: "N"}, LIFT_ROT6D: {0: "N"}, LIFT_ANGLES: {0: "N"}, LIFT_BETA: {0: "N"}},
        opset_version=17, dynamo=False,
    )  # fmt: skip


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("models/rgb/keypoint_lift.onnx"))
    parser.add_argument("--keypoint-map", type=Path, default=Path("models/rgb/keypoint_map.json"))
    parser.add_argument("--model", type=Path, default=None, help="PIANO model file (default: $PIANO_MODEL)")
    parser.add_argument("--steps", type=int, default=48000)
    parser.add_argument("--batch", type=int, default=512)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--hidden", type=int, default=1024)
    parser.add_argument("--depth", type=int, default=3)
    parser.add_argument("--lr", type=float, default=1e-3, help="peak learning rate of the one-cycle schedule")
    parser.add_argument("--init", type=Path, default=None, help="start from this exported regressor's weights")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    model = PianoModel.load(args.model)
    kmap = KeypointMap.load(args.keypoint_map)
    net, metrics, seconds = train(
        model,
        kmap,
        steps=args.steps,
        batch=args.batch,
        seed=args.seed,
        hidden=args.hidden,
        depth=args.depth,
        lr=args.lr,
        init=args.init,
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    export(net, args.out)
    data = args.out.read_bytes()
    manifest = {
        "model": "keypoint -> PIANO regressor of the RGB path",
        "version": VERSION,
        "file": args.out.name,
        "sha256": hashlib.sha256(data).hexdigest(),
        "size_bytes": len(data),
        "training_command": "python -m model_export.rgb.train_lift " + " ".join(sys.argv[1:] if argv is None else argv),
        "date": dt.date.today().isoformat(),
        "torch": torch.__version__,
        "train_seconds_1_thread": round(seconds, 1),
        "steps": args.steps,
        "batch": args.batch,
        "seed": args.seed,
        "keypoint_map": args.keypoint_map.name,
        "keypoint_map_sha256": hashlib.sha256(args.keypoint_map.read_bytes()).hexdigest(),
        "hidden": args.hidden,
        "depth": args.depth,
        "noise_ranges": NOISE_RANGES,
        "max_tilt_deg": TRAIN_TILT_DEG,
        "inputs": {
            LIFT_INPUT: f"[N, {N_FEATURES}] piano.rgb.lift.lift_features: palm-frame metric keypoints (63, mm), "
            "ray-fused keypoints (63, mm), viewing direction (3)"
        },
        "outputs": {
            LIFT_ROT6D: "[N, 6] global rotation in the palm frame (6D)",
            LIFT_ANGLES: "[N, 57] anatomical angles of bones 1..19, radians",
            LIFT_BETA: "[N, 10] PIANO shape",
        },
        "metrics": {"heldout_synthetic_regressor_alone_benchmark_noise": {k: round(v, 4) for k, v in metrics.items()}},
        "contains": "learned MLP weights only (no PIANO model data)",
    }
    args.out.with_name(MANIFEST_NAME).write_text(json.dumps(manifest, indent=2) + "\n")
    print(json.dumps(metrics), f"{len(data) / 1e6:.2f} MB", f"{seconds:.0f} s")
    if not all(math.isfinite(v) for v in metrics.values()):
        raise SystemExit("training diverged")


if __name__ == "__main__":
    main()
