"""Share of high-quality poses (ground-truth q > 0.8, the paper's HQR) under a Latin hypercube over
region A, per phantom, with the grade counts and the rubric's measurements' medians.

    python experiments/hqr_share.py --n 1200 --size 64 --out experiments/results/cpu2dev_hqr_64.json
    python experiments/hqr_share.py --n 200 --size 224 --out experiments/results/cpu2dev_hqr_224.json

Paper (Sec. III-B): 110 of 1200 LHS poses on P0 + P1 had q > 0.8, i.e. 9.2 %.
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxus import space
from jaxus.phantom import PHANTOMS, ScanConfig, scan_batch


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=1200, help="LHS poses per phantom")
    p.add_argument("--size", type=int, default=64, help="image side (px)")
    p.add_argument("--seed", type=int, default=2023)
    p.add_argument("--chunk", type=int, default=200)
    p.add_argument("--phantoms", default="P0,P1,P2")
    p.add_argument("--out", default=None)
    a = p.parse_args()
    cfg = ScanConfig(image_size=(a.size, a.size))
    poses = jnp.asarray(space.latin_hypercube(jax.random.key(a.seed), a.n))
    res = {"command": "python experiments/hqr_share.py " + " ".join(
        f"--{k} {v}" for k, v in vars(a).items() if v is not None),
           "machine": {"platform": platform.platform(), "jax": jax.__version__,
                       "devices": [str(d) for d in jax.devices()]},
           "n": a.n, "size": a.size, "seed": a.seed, "phantoms": {}}
    for name in a.phantoms.split(","):
        t0 = time.perf_counter()
        s = jax.tree_util.tree_map(np.asarray, scan_batch(PHANTOMS[name], poses, cfg,
                                                          chunk=min(a.chunk, a.n)))
        ap = s.appears
        r = {"hqr_share": float(np.mean(s.quality > 0.8)),
             "grade_counts": np.bincount(s.grade, minlength=6)[1:].tolist(),
             "median_when_shown": {f: float(np.median(getattr(s, f)[ap])) for f in (
                 "completeness", "visible", "cnr_anterior", "cnr_posterior", "sharpness",
                 "centring", "dropout")},
             "seconds": round(time.perf_counter() - t0, 1)}
        res["phantoms"][name] = r
        print(name, json.dumps(r))
    p0p1 = [res["phantoms"][k]["hqr_share"] for k in ("P0", "P1") if k in res["phantoms"]]
    if len(p0p1) == 2:
        res["hqr_share_P0_P1"] = float(np.mean(p0p1))
        print(f"P0+P1: {100 * res['hqr_share_P0_P1']:.1f} % (paper: 9.2 %)")
    if a.out:
        with open(a.out, "w") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()
