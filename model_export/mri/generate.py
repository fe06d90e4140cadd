"""Fill an item cache (see :mod:`model_export.mri.data`): ``python -m model_export.mri.generate --cache DIR ...``.

Shards already on disk are skipped, so an interrupted run resumes; every item depends only on
(base seed, index), so the cache is the same whoever fills it and in which order.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

from tqdm import tqdm

from model_export.mri import data


def synth_config(shifted: bool = False) -> object:
    """The generator configuration of the encoder's training grid."""
    from model_export.synth import SynthConfig
    from piano.mri import pipeline as mri

    g = mri.GRID
    return SynthConfig(
        shifted=shifted,
        grid="training",
        train_shape=(g, g, g),
        train_spacing_mm=mri.SPACING_MM,
        train_center_jitter_mm=8.0,
    )


def fill(
    cache: Path,
    base_seed: int,
    n_items: int,
    *,
    shifted: bool = False,
    progress: bool = True,
    worker: int = 0,
    workers: int = 1,
) -> None:
    """Generate the missing shards ``0 .. ceil(n_items / SHARD) - 1`` (those ``== worker`` modulo ``workers``)."""
    config = synth_config(shifted)
    meta = {"base_seed": base_seed, "n_items": n_items, "shard": data.SHARD, "synth": config.to_dict()}  # type: ignore[attr-defined]
    data.write_meta(cache, meta)
    n_shards = -(-n_items // data.SHARD)
    todo = [s for s in range(worker, n_shards, workers) if not data.shard_path(cache, s).exists()]
    bar = tqdm(total=len(todo) * data.SHARD, desc=f"generate {cache.name}", disable=not progress, mininterval=10)
    for shard in todo:
        items = []
        for i in range(shard * data.SHARD, (shard + 1) * data.SHARD):
            items.append(data.make_item(i, base_seed, config))
            bar.update(1)
        data.write_shard(data.shard_path(cache, shard), items)
    bar.close()


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--cache", type=Path, required=True)
    parser.add_argument("--seed", type=int, default=0, help="base seed (training 0; evaluation uses others)")
    parser.add_argument("--items", type=int, default=8192)
    parser.add_argument("--shifted", action="store_true")
    parser.add_argument("--worker", type=int, default=0, help="this process makes shards == worker mod workers")
    parser.add_argument("--workers", type=int, default=1)
    args = parser.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    t0 = time.time()
    fill(args.cache, args.seed, args.items, shifted=args.shifted, worker=args.worker, workers=args.workers)
    print(f"done in {time.time() - t0:.0f} s")


if __name__ == "__main__":
    main()
