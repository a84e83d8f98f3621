"""Simulate the balanced phantom data set in memory and write it as the `.npz` that `jaxus eval-iqe`
reads (the layout of `jaxus pack-iqe-data`), without OpenCV — for GPU machines that lack it.

    python experiments/simulate_npz.py --n 2290 --size 224 --out ds.npz
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np

from jaxus.phantom import ScanConfig
from jaxus.phantom.dataset import sample_balanced


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=2290)
    ap.add_argument("--size", type=int, default=224)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--phantoms", default="P0,P1,P2")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    records = sample_balanced(
        jax.random.PRNGKey(args.seed), args.n, tuple(args.phantoms.split(",")),
        ScanConfig(image_size=(args.size, args.size)),
    )
    images = np.stack([r.image for r in records]).astype(np.uint8)
    masks = (np.stack([r.mask for r in records]) > 0).astype(np.uint8)
    grades = np.asarray([r.grade for r in records], np.int32)
    ids = np.asarray([f"{i:06d}" for i in range(len(records))])
    split = np.asarray(["train"] * len(records))
    np.savez_compressed(args.out, images=images, grades=grades, masks=masks, ids=ids, split=split)
    print(f"{len(records)} images {images.shape[1:]} in {time.perf_counter() - t0:.1f} s; "
          f"grades {np.bincount(grades, minlength=6)[1:].tolist()} -> {args.out}", flush=True)


if __name__ == "__main__":
    main()
