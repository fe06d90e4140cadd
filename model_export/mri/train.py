"""Train the MRI encoder, then export it: ``python -m model_export.mri.train --out artifacts/mri/run``.

From a fresh clone this one command generates the synthetic training data (a generator subprocess fills the
item cache while training runs), trains, writes ``encoder.onnx`` and its manifest to ``--export``.

Reproducible: item ``i`` depends only on (data seed, i); the batch of step ``t`` only on (seed, t) and the
items *allowed* at step ``t`` — a fixed schedule (``--ramp``) that grows the usable part of the cache as the
generator fills it. The trainer waits for a shard rather than using whatever happens to be ready, so the
result does not depend on how fast the generator ran (bit-identical given the same torch build and threads).

Logs: ``OUT/log.jsonl`` (one line per ``--log-every`` steps: losses, joint error in mm, lr, time) and
``OUT/val.jsonl``; checkpoints ``OUT/ckpt.pt`` (``--resume`` continues from it).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from model_export.mri import augment, data
from model_export.mri.losses import encoder_losses, pose_from_matrices
from model_export.mri.net import MriEncoder
from piano.layer import PianoLayer
from piano.model import PianoModel
from piano.mri import pipeline as mri
from piano.rotations import rot6d_to_matrix


class Store:
    """The loaded part of an item cache (crops kept as uint8, in arrays preallocated for ``capacity`` items)."""

    def __init__(self, cache: Path, capacity: int) -> None:
        self.cache = cache
        self.capacity = -(-capacity // data.SHARD) * data.SHARD
        self.arrays: dict[str, np.ndarray] = {}
        self.n = 0

    def ensure(self, n_items: int, generator: subprocess.Popen | None, timeout_s: float = 3600) -> None:
        """Load shards until at least ``n_items`` items are in memory, waiting for the generator if needed."""
        t0 = time.time()
        while self.n < n_items:
            path = data.shard_path(self.cache, self.n // data.SHARD)
            if path.exists():
                shard = data.read_shard(path)
                k = len(shard["present"])
                for key, value in shard.items():
                    if key not in self.arrays:
                        self.arrays[key] = np.zeros((self.capacity, *value.shape[1:]), value.dtype)
                    self.arrays[key][self.n : self.n + k] = value
                self.n += k
                continue
            if generator is not None and generator.poll() not in (None, 0):
                raise RuntimeError(f"the generator exited with code {generator.returncode}")
            if time.time() - t0 > timeout_s:
                raise TimeoutError(f"waited {timeout_s:.0f} s for {path}")
            time.sleep(2.0)

    def get(self, key: str) -> np.ndarray:
        return self.arrays[key][: self.n]

    def principal(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Item ``i``'s crop in its principal-axes frame and ``Q`` (:func:`piano.mri.pipeline.canonical_crop`), computed
        once (18 ms) and kept quantised like the crops."""
        if "pa_crop" not in self.arrays:
            self.arrays["pa_crop"] = np.zeros_like(self.arrays["crop"])
            self.arrays["pa_q"] = np.zeros((self.capacity, 3, 3), np.float32)
            self.arrays["pa_done"] = np.zeros(self.capacity, bool)
        if not self.arrays["pa_done"][i]:
            crop, q = mri.canonical_crop(data.dequantise(self.arrays["crop"][i]))
            self.arrays["pa_crop"][i] = data.quantise(crop)
            self.arrays["pa_q"][i] = q
            self.arrays["pa_done"][i] = True
        return data.dequantise(self.arrays["pa_crop"][i]), self.arrays["pa_q"][i].astype(np.float64)


def make_batch(
    store: Store, idx: np.ndarray, rng: np.random.Generator, wrong_prob: float, augment_data: bool = True
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Crops and targets for items ``idx``, every crop in its principal-axes frame as the pipeline feeds the
    encoder (:func:`piano.mri.pipeline.canonical_crop`), with augmentation (see :mod:`model_export.mri.augment`)."""
    crops, rots, betas, transs, present, right = [], [], [], [], [], []
    rot_all, beta_all, trans_all, pres_all = (store.get(k) for k in ("rot", "beta", "trans", "present"))
    for i in idx:
        crop, p = store.principal(int(i))
        rot = rot_all[i].astype(np.float64).copy()
        rot[0] = p @ rot[0]
        trans = p @ trans_all[i].astype(np.float64)
        if augment_data:
            crop = augment.intensity_jitter(crop, rng)
        is_right = 1.0
        if pres_all[i] > 0 and rng.random() < wrong_prob:
            crop, is_right = mri.mirror_view(crop, p)[0], 0.0
        crops.append(crop)
        rots.append(rot)
        betas.append(beta_all[i])
        transs.append(trans)
        present.append(pres_all[i])
        right.append(is_right * pres_all[i])
    f32 = torch.float32
    target = {
        "rot": torch.tensor(np.stack(rots), dtype=f32),
        "beta": torch.tensor(np.stack(betas), dtype=f32),
        "trans": torch.tensor(np.stack(transs), dtype=f32),
        "present": torch.tensor(present, dtype=f32),
        "right": torch.tensor(right, dtype=f32),
    }
    target["pose_mask"] = target["present"] * target["right"]
    return torch.from_numpy(np.stack(crops)[:, None]), target


def add_geometry(layer: PianoLayer, target: dict[str, torch.Tensor]) -> None:
    """Target joints and vertices (crop frame, mm) from the target parameters."""
    with torch.no_grad():
        joints, vertices = pose_from_matrices(
            layer, target["rot"], target["beta"] * mri.BETA_SCALE, target["trans"] * mri.TRANS_SCALE_MM
        )
    target["joints"], target["vertices"] = joints, vertices  # type: ignore[assignment]


def evaluate_store(net: MriEncoder, layer: PianoLayer, store: Store, batch: int = 16) -> dict[str, float]:
    """Mean joint error (mm) and side/presence accuracy on a validation store (no augmentation)."""
    net.eval()
    errors, direct_errors, side_ok, pres_ok, n_pos, n = [], [], 0, 0, 0, store.n
    rng = np.random.default_rng(0)
    with torch.no_grad():
        for start in range(0, n, batch):
            idx = np.arange(start, min(n, start + batch))
            x, target = make_batch(store, idx, rng, 0.0, augment_data=False)
            add_geometry(layer, target)
            outputs = net(x)
            rot6d, beta, trans, logits = outputs[:4]
            xm = torch.flip(x, dims=[3])  # the mirror image (see make_batch)
            logits_m = net(xm)[3]
            joints, _ = pose_from_matrices(
                layer, rot6d_to_matrix(rot6d), beta * mri.BETA_SCALE, trans * mri.TRANS_SCALE_MM, with_vertices=False
            )
            pos = target["present"] > 0
            err = (joints - target["joints"]).norm(dim=-1).mean(dim=1)
            errors.extend(err[pos].tolist())
            if len(outputs) > 4:
                direct = (outputs[4] * mri.TRANS_SCALE_MM - target["joints"]).norm(dim=-1).mean(dim=1)
                direct_errors.extend(direct[pos].tolist())
            side_ok += int(((logits[:, 1] > logits_m[:, 1]) & pos).sum())
            pres_ok += int(((logits[:, 0] > 0) == pos).sum())
            n_pos += int(pos.sum())
    net.train()
    return {
        "joint_mm": float(np.mean(errors)) if errors else float("nan"),
        "direct_joint_mm": float(np.mean(direct_errors)) if direct_errors else float("nan"),
        "side_acc": side_ok / max(n_pos, 1),
        "presence_acc": pres_ok / max(n, 1),
    }


def _spawn_generator(cache: Path, seed: int, items: int) -> subprocess.Popen:
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "model_export.mri.generate", "--cache", str(cache), "--seed", str(seed)]
    cmd += ["--items", str(items)]
    log = open(cache.parent / f"{cache.name}.generate.log", "a")  # noqa: SIM115 (lives as long as the process)
    return subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT)


def lr_at(step: int, steps: int, lr: float, warmup: int = 200) -> float:
    if step < warmup:
        return lr * (step + 1) / warmup
    progress = (step - warmup) / max(1, steps - warmup)
    return lr * (0.02 + 0.98 * 0.5 * (1 + np.cos(np.pi * progress)))


def resume_checkpoint(out: Path, net: torch.nn.Module, opt: torch.optim.Optimizer) -> int:
    """Load ``out/ckpt.pt`` (weights and optimiser state) if it exists; returns the step to continue from."""
    path = out / "ckpt.pt"
    if not path.exists():
        return 0
    ckpt = torch.load(path, weights_only=False)
    net.load_state_dict(ckpt["net"])
    opt.load_state_dict(ckpt["opt"])
    return int(ckpt["step"])


def save_checkpoint(
    out: Path, net: torch.nn.Module, opt: torch.optim.Optimizer, step: int, args: argparse.Namespace, metrics: dict
) -> None:
    """Append the validation ``metrics`` to ``out/val.jsonl`` and write ``out/ckpt.pt`` for ``--resume``."""
    with open(out / "val.jsonl", "a") as f:
        f.write(json.dumps(metrics) + "\n")
    torch.save({"net": net.state_dict(), "opt": opt.state_dict(), "step": step, "args": vars(args)}, out / "ckpt.pt")
    tqdm.write(f"step {step}: val {metrics}")


def train(args: argparse.Namespace) -> Path:
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cache, val_cache = Path(args.cache), Path(args.val_cache)
    cache.parent.mkdir(parents=True, exist_ok=True)
    generator = _spawn_generator(cache, args.data_seed, args.items) if args.generate else None
    val_gen = _spawn_generator(val_cache, args.val_seed, args.val_items) if args.generate else None
    model = PianoModel.load()
    layer = PianoLayer(model, 10)
    net = MriEncoder(mri.GRID, args.width, args.hidden, args.joints_head)
    if args.joints_head == "heatmap":
        net.set_lattice(mri.SPACING_MM, mri.TRANS_SCALE_MM)
    opt = torch.optim.AdamW(net.parameters(), lr=args.lr, weight_decay=1e-4)
    start = resume_checkpoint(out, net, opt) if args.resume else 0
    (out / "config.json").write_text(json.dumps(vars(args), indent=2, default=str))
    store = Store(cache, args.items)
    val_store = Store(val_cache, args.val_items)
    t0 = time.time()
    log = open(out / "log.jsonl", "a")  # noqa: SIM115
    try:
        first = min(args.items, data.SHARD * 2)
        running: dict[str, float] = {}
        bar = tqdm(range(start, args.steps), desc="train", mininterval=10, initial=start, total=args.steps)
        for step in bar:
            allowed = min(args.items, first + int(step * args.items / max(1.0, args.ramp * args.steps)))
            store.ensure(allowed, generator)
            rng = np.random.default_rng([args.seed, step])
            idx = rng.integers(0, allowed, args.batch)
            x, target = make_batch(store, idx, rng, args.wrong_prob)
            add_geometry(layer, target)
            for group in opt.param_groups:
                group["lr"] = lr_at(step, args.steps, args.lr)
            terms = encoder_losses(layer, net(x), target)
            opt.zero_grad(set_to_none=True)
            terms["total"].backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), 5.0)
            opt.step()
            for k, v in terms.items():
                running[k] = running.get(k, 0.0) + float(v.detach())
            if (step + 1) % args.log_every == 0:
                row = {k: v / args.log_every for k, v in running.items()}
                row.update(step=step + 1, lr=lr_at(step, args.steps, args.lr), items=allowed, time_s=time.time() - t0)
                log.write(json.dumps(row) + "\n")
                log.flush()
                bar.set_postfix(joint_mm=f"{row['joint']:.1f}", loss=f"{row['total']:.3f}")
                running = {}
            if (step + 1) % args.val_every == 0 or step + 1 == args.steps:
                val_store.ensure(args.val_items, val_gen)
                metrics = evaluate_store(net, layer, val_store)
                metrics.update(step=step + 1, time_s=time.time() - t0)
                save_checkpoint(out, net, opt, step + 1, args, metrics)
        bar.close()
    finally:
        for proc in (generator, val_gen):
            if proc is not None and proc.poll() is None:
                proc.terminate()
    torch.save({"net": net.state_dict(), "step": args.steps, "args": vars(args)}, out / "final.pt")
    return out / "final.pt"


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="artifacts/mri/run")
    p.add_argument("--cache", default="artifacts/mri/cache_train")
    p.add_argument("--val-cache", default="artifacts/mri/cache_val")
    p.add_argument("--items", type=int, default=3072, help="training items (every 10th a negative)")
    p.add_argument("--val-items", type=int, default=128)
    p.add_argument("--data-seed", type=int, default=0)
    p.add_argument("--val-seed", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=2600)
    p.add_argument("--batch", type=int, default=6)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--width", type=int, default=16)
    p.add_argument("--hidden", type=int, default=256)
    p.add_argument("--joints-head", choices=["fc", "heatmap"], default="heatmap")
    p.add_argument("--wrong-prob", type=float, default=0.2, help="share of mirrored (left) crops for the side logit")
    p.add_argument("--ramp", type=float, default=0.5, help="all items usable after this fraction of the steps")
    # One thread: on a shared, oversubscribed 2-core machine two OpenMP threads measured 7x slower per step
    # (1.3-2.1 CPU-s instead of 0.18 CPU-s for a batch of 4: the threads wait for each other's time slices).
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--log-every", type=int, default=25)
    p.add_argument("--val-every", type=int, default=400)
    p.add_argument("--no-generate", dest="generate", action="store_false", help="the caches are filled elsewhere")
    p.add_argument("--resume", action="store_true")
    p.add_argument("--export", default="models/mri", help="where encoder.onnx + manifest go ('' to skip)")
    return p


def run_cli(
    argv: list[str] | None,
    make_parser: Callable[[], argparse.ArgumentParser],
    train_fn: Callable[[argparse.Namespace], Path],
    export_fn: Callable[..., Path],
    module: str,
) -> None:
    """Parse, train, then export to ``--export`` (unless empty) recording the command that was run."""
    # SIGTERM -> SystemExit, so subprocesses (the encoder's data generators) are stopped by train's finally.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    args = make_parser().parse_args(argv)
    final = train_fn(args)
    if args.export:
        command = (f"python -m {module} " + " ".join(argv if argv is not None else sys.argv[1:])).strip()
        manifest = Path(args.export) / "manifest.json"
        if args.resume and manifest.exists():  # a resumed run: record the whole chain of commands
            before = json.loads(manifest.read_text()).get("training_command", "")
            command = " && ".join(c for c in (before, command) if c)
        export_fn(final, Path(args.export), command=command)


def main(argv: list[str] | None = None) -> None:
    from model_export.mri.export import export

    run_cli(argv, parser, train, export, "model_export.mri.train")


if __name__ == "__main__":
    main()
