"""Refit the encoder's "hand present" and "right hand" logits on frozen features, then export.

``python -m model_export.mri.presence --checkpoint artifacts/mri/run/final.pt`` (after
:mod:`model_export.mri.train`).

Why: the trainer's negatives are blobs, rods and noise (:func:`model_export.mri.data.negative_crop`); small
brain images (nibabel's test data) then looked enough like a hand to the presence logit, and the encoder
regressed skeletons for them that a PIANO hand fits as well as a hard hand's. Here the rest of the network
stays as it is (so the pose, shape and side outputs do not change) and only the presence logit, a linear
read-out of the last hidden layer, is refitted by logistic regression: hand crops from the training cache
and the crops the pipeline makes from whole synthetic scans (in their principal-axes views, also mirrored)
against blobs and head phantoms
(:func:`model_export.mri.data.head_crop`), the features computed once. Deterministic per seed.
Validation: hands of the validation cache against negatives drawn with another seed.

The side read-out is refitted for the decision the pipeline makes (:func:`piano.mri.pipeline._run`): it compares a
crop with its mirror image, so the evidence is the difference of the two views' logits, ``w . (f_mirror -
f_plain)``. That difference is fitted directly, by logistic regression on the feature differences of cached
hands and their mirror images (both orders), with no bias (it would cancel); the bias is set to 0. Why: the
trainer sees one view at a time and only a fifth of them mirrored, and its read-out told a validation hand
from its mirror image 84% of the time; fitted on the pairs, 89% (``--side-pairs 800``, frozen features of the
committed encoder at 26000 steps).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from model_export.mri import data
from model_export.mri.export import export, load_checkpoint
from model_export.mri.net import MriEncoder
from model_export.mri.train import Store
from piano.mri import pipeline as mri

SCAN_SEED = 8_000_000  # synthetic scans of the refit (evaluation uses 5e6 and 6e6, the benchmark 7e6)


def features(net: MriEncoder, views: list[np.ndarray], batch: int = 16) -> np.ndarray:
    """The last hidden layer ``[n, hidden]`` for principal-axes views ``[G, G, G]``."""
    out = []
    with torch.no_grad():
        for start in range(0, len(views), batch):
            x = torch.from_numpy(np.stack(views[start : start + batch])[:, None])
            out.append(net.fc(net.stages(net.stem(x))).numpy())
    return np.concatenate(out)


def hand_views(store: Store, n: int, rng: np.random.Generator) -> list[np.ndarray]:
    """``n`` principal-axes views of cached hands, half of them of the mirror image (a left hand)."""
    idx = rng.choice(np.flatnonzero(store.get("present") > 0), size=n, replace=n > store.n)
    views = [store.principal(int(i)) for i in idx]
    return [(mri.mirror_view(*v) if k % 2 else v)[0] for k, v in enumerate(views)]


def scan_views(n: int, seed: int) -> list[np.ndarray]:
    """Principal-axes views of the crops the pipeline makes from ``n`` whole synthetic scans (scanner grids,
    :func:`piano.mri.find_hand` + :func:`piano.mri.pipeline.encoder_input`), and of their mirror images. The cached
    items are rendered on the crop grid directly; a read-out fitted to those alone rejected some scans."""
    from model_export.synth import SynthConfig, generate_sample
    from piano.io.volume import Volume

    views = []
    for k in tqdm(range(n), desc="scans", mininterval=10):
        sample = generate_sample(seed + k, SynthConfig())
        crop, _ = mri.encoder_input(Volume(sample.volume.data, sample.volume.affine))
        views += [v for v, _ in mri.side_views(crop, (False, True))]
    return views


def other_views(n: int, seed: int) -> list[np.ndarray]:
    """``n`` principal-axes views of crops without a hand: blobs and rods, and heads, in turn."""
    views = []
    for k in tqdm(range(n), desc="negatives", mininterval=10):
        rng = np.random.default_rng([seed, k])
        crop = data.head_crop(rng) if k % 2 else data.negative_crop(rng)
        views.append(mri.canonical_crop(crop)[0])
    return views


def fit_logistic(
    x: np.ndarray, y: np.ndarray, w0: np.ndarray, b0: float, l2: float = 1e-3, weight: np.ndarray | None = None
) -> tuple[np.ndarray, float]:
    """Weights and bias of a logistic regression (L-BFGS, L2 on the weights, per-sample ``weight``), started
    from ``w0, b0``."""
    xt, yt = torch.tensor(x, dtype=torch.float64), torch.tensor(y, dtype=torch.float64)
    wt = None if weight is None else torch.tensor(weight / np.mean(weight), dtype=torch.float64)
    w = torch.tensor(w0, dtype=torch.float64, requires_grad=True)
    b = torch.tensor([b0], dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([w, b], max_iter=500, line_search_fn="strong_wolfe")

    def closure() -> torch.Tensor:
        opt.zero_grad()
        loss = torch.nn.functional.binary_cross_entropy_with_logits(xt @ w + b, yt, weight=wt) + l2 * (w @ w)
        loss.backward()
        return loss

    opt.step(closure)
    return w.detach().numpy(), float(b.detach())


def accuracy(x: np.ndarray, y: np.ndarray, w: np.ndarray, b: float) -> float:
    return float(np.mean(((x @ w + b) > 0) == (y > 0.5)))


def view_pairs(net: MriEncoder, store: Store, idx: np.ndarray, chunk: int = 64) -> np.ndarray:
    """``f(mirror image) - f(crop)`` ``[n, hidden]`` of cached hands (crops of right hands, as cached); in
    chunks, so thousands of pairs do not hold thousands of float32 crops."""
    out = []
    for start in range(0, len(idx), chunk):
        views = [store.principal(int(i)) for i in idx[start : start + chunk]]
        f = features(net, [mri.mirror_view(v, q)[0] for v, q in views] + [v for v, _ in views])
        out.append(f[: len(views)] - f[len(views) :])
    return np.concatenate(out)


def pair_accuracy(d: np.ndarray, w: np.ndarray) -> float:
    """Share of pairs ``d = f(mirror) - f(right hand)`` the side evidence ``w . d`` gets right (negative)."""
    return accuracy(d, np.zeros(len(d)), w, 0.0)


def refit_side(
    net: MriEncoder, store: Store, val_store: Store, n: int, rng: np.random.Generator
) -> tuple[np.ndarray, dict]:
    """Side read-out weights fitted on ``n`` cached hands' view pairs (see the module docstring) and a report."""
    hands = np.flatnonzero(store.get("present") > 0)
    d = view_pairs(net, store, rng.choice(hands, size=min(n, len(hands)), replace=False))
    d_val = view_pairs(net, val_store, np.flatnonzero(val_store.get("present") > 0))
    w0 = net.head_logits.weight[1].detach().double().numpy()
    x = np.concatenate([d, -d])
    y = np.r_[np.zeros(len(d)), np.ones(len(d))]
    w, _ = fit_logistic(x, y, w0, 0.0, l2=1e-3)
    report = {
        "train_pairs": {"before": pair_accuracy(d, w0), "after": pair_accuracy(d, w), "n": len(d)},
        "validation_pairs": {"before": pair_accuracy(d_val, w0), "after": pair_accuracy(d_val, w), "n": len(d_val)},
    }
    return w, report


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", type=Path, default=Path("artifacts/mri/run/final.pt"))
    p.add_argument("--out", type=Path, help="refitted checkpoint (default: CHECKPOINT with _presence)")
    p.add_argument("--cache", type=Path, default=Path("artifacts/mri/cache_train"))
    p.add_argument("--items", type=int, default=5248, help="cached training items to draw hands from")
    p.add_argument("--val-cache", type=Path, default=Path("artifacts/mri/cache_val"))
    p.add_argument("--hands", type=int, default=1500)
    p.add_argument("--negatives", type=int, default=1500)
    p.add_argument("--scans", type=int, default=120, help="whole synthetic scans through the pipeline's cropping")
    p.add_argument("--val-scans", type=int, default=30)
    p.add_argument("--side-pairs", type=int, default=4000, help="cached hands for the side read-out (0: keep it)")
    p.add_argument("--seed", type=int, default=11)
    p.add_argument("--export", default="models/mri", help="where encoder.onnx + manifest go ('' to skip)")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    net, ckpt = load_checkpoint(args.checkpoint)
    rng = np.random.default_rng(args.seed)
    store, val_store = Store(args.cache, args.items), Store(args.val_cache, 128)
    store.ensure(args.items, None)
    val_store.ensure(128, None)
    x_pos = features(net, hand_views(store, args.hands, rng))
    x_scan = features(net, scan_views(args.scans, SCAN_SEED))
    x_neg = features(net, other_views(args.negatives, args.seed))
    x = np.concatenate([x_pos, x_scan, x_neg])
    y = np.r_[np.ones(len(x_pos) + len(x_scan)), np.zeros(len(x_neg))]
    # The scans count as much as the cached hands together: they are what the pipeline will see.
    weight = np.r_[np.ones(len(x_pos)), np.full(len(x_scan), len(x_pos) / len(x_scan)), np.ones(len(x_neg))]
    head = net.head_logits
    w0, b0 = head.weight[0].detach().double().numpy(), float(head.bias[0].detach())
    w, b = fit_logistic(x, y, w0, b0, weight=weight)
    x_val_scan = features(net, scan_views(args.val_scans, SCAN_SEED + 100_000))
    n_val = int(np.sum(val_store.get("present") > 0))
    xv = np.concatenate(
        [features(net, hand_views(val_store, n_val, rng)), features(net, other_views(n_val, args.seed + 1))]
    )
    yv = np.r_[np.ones(n_val), np.zeros(n_val)]
    report = {
        "train": {"before": accuracy(x, y, w0, b0), "after": accuracy(x, y, w, b)},
        "validation": {"before": accuracy(xv, yv, w0, b0), "after": accuracy(xv, yv, w, b), "n": len(yv)},
        "validation_scans_found": {
            "before": accuracy(x_val_scan, np.ones(len(x_val_scan)), w0, b0),
            "after": accuracy(x_val_scan, np.ones(len(x_val_scan)), w, b),
            "n": len(x_val_scan),
        },
    }
    with torch.no_grad():
        head.weight[0] = torch.tensor(w, dtype=head.weight.dtype)
        head.bias[0] = b
    if args.side_pairs > 0:
        w_side, report["side"] = refit_side(net, store, val_store, args.side_pairs, rng)
        with torch.no_grad():
            head.weight[1] = torch.tensor(w_side, dtype=head.weight.dtype)
            head.bias[1] = 0.0
    print(json.dumps(report, indent=1))
    out = args.out or args.checkpoint.with_name(args.checkpoint.stem + "_presence.pt")
    torch.save(ckpt | {"net": net.state_dict(), "presence_refit": report | {"args": vars(args)}}, out)
    if args.export:
        manifest_path = Path(args.export) / "manifest.json"
        before = json.loads(manifest_path.read_text()).get("training_command", "") if manifest_path.exists() else ""
        command = "python -m model_export.mri.presence " + " ".join(argv if argv is not None else sys.argv[1:])
        export(out, Path(args.export), command=" && ".join(c for c in (before, command.strip()) if c))


if __name__ == "__main__":
    main()
