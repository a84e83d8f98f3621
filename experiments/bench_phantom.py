"""Benchmark: settle + render N poses with ``jaxus.phantom.scan`` (vmapped), compile vs run time.

    python experiments/bench_phantom.py --n 64 --repeats 5            # 2-core CPU target: <= 2 s
    python experiments/bench_phantom.py --n 8192 --chunk 2048 --out bench.json   # H100: <= 1 s

Compile time is the first call (trace + XLA compile + one run) minus nothing else; run time is the
median of ``--repeats`` further calls on fresh poses of the same shape, each ended by
``block_until_ready``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np
from coldwarm import add_cache_args, setup_cache

from jaxus import space
from jaxus.phantom import PHANTOMS, ScanConfig, scan_batch

__all__ = ["main"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--n", type=int, default=64, help="poses per call")
    ap.add_argument("--size", type=int, default=224, help="image side (px)")
    ap.add_argument("--settle", default="equilibrium", choices=["equilibrium", "dynamic"],
                    help="MJX settle method (default: the equilibrium root search)")
    ap.add_argument("--steps", type=int, default=ScanConfig().physics_steps,
                    help="physics steps of the dynamic settle")
    ap.add_argument("--phantom", default="P0", choices=sorted(PHANTOMS))
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--chunk", type=int, default=0, help="lax.map block size (0: all at once)")
    ap.add_argument("--out", help="write results as JSON here")
    add_cache_args(ap, cold_warm=False)
    args = ap.parse_args(argv)
    setup_cache(args)

    cfg = ScanConfig(image_size=(args.size, args.size), settle=args.settle,
                     physics_steps=args.steps)
    ph = PHANTOMS[args.phantom]
    keys = jax.random.split(jax.random.key(args.seed), args.repeats + 1)
    poses = [space.latin_hypercube(k, args.n) for k in keys]

    t0 = time.perf_counter()
    chunk = args.chunk or None
    out = scan_batch(ph, poses[0], cfg, chunk)
    jax.block_until_ready(out)
    compile_s = time.perf_counter() - t0

    runs = []
    for p in poses[1:]:
        t0 = time.perf_counter()
        out = scan_batch(ph, p, cfg, chunk)
        jax.block_until_ready(out)
        runs.append(time.perf_counter() - t0)
    force_err = float(jnp.max(jnp.abs(out.force - poses[-1][:, 2]) / poses[-1][:, 2]))
    res = {
        "n": args.n,
        "image_size": args.size,
        "settle": cfg.settle,
        "settle_iterations": cfg.settle_iterations,
        "physics_steps": args.steps,
        "timestep": cfg.timestep,
        "phantom": args.phantom,
        "chunk": chunk,
        "compile_plus_first_run_s": compile_s,
        "run_s_median": float(np.median(runs)),
        "run_s_all": runs,
        "poses_per_s": args.n / float(np.median(runs)),
        "max_rel_force_error": force_err,
        "hqr_share": float(jnp.mean(out.quality > 0.8)),
        "device": str(jax.devices()[0]),
        "device_kind": jax.devices()[0].device_kind,
        "jax": jax.__version__,
        "host": platform.node(),
        "config": dataclasses.asdict(cfg),
    }
    print(
        f"n={args.n} size={args.size} steps={args.steps} "
        f"on {res['device_kind']} (jax {jax.__version__})"
    )
    print(f"compile (+first run): {compile_s:.2f} s")
    print(
        f"run: median {res['run_s_median']:.3f} s over {args.repeats} "
        f"({res['poses_per_s']:.0f} poses/s); max rel force error {force_err:.2e}"
    )
    if args.out:
        with open(args.out, "w") as fh:
            json.dump(res, fh, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
