"""Benchmark the paper-size closed loop: pose → MJX settle → 224² image → ResNet50+SSoP
and U-Net (width 64) → GP/EI, 5 + 50 steps per run, vmapped over feedbacks × phantoms × runs, as
`jaxus study --preset paper` runs it — with randomly initialised estimators and φ_D (the time does
not depend on the weights). Prints compile and run time separately.

    python experiments/bench_closed_loop.py --runs 10 --kernel deep     # 2 × 3 × 10 = 60 runs
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp

from jaxus import bo, deep_kernel
from jaxus.iqe_flax import estimator
from jaxus.phantom import PHANTOMS, ScanConfig, stack_phantoms
from jaxus.study.loop import make_closed_loop


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=10, help="runs per (feedback, phantom) cell")
    ap.add_argument("--kernel", choices=["rbf", "deep"], default="deep")
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--dtype", default="bfloat16", choices=["float32", "bfloat16"],
                    help="IQE compute dtype (the paper preset's: bfloat16)")
    ap.add_argument("--settle", default="equilibrium", choices=["equilibrium", "dynamic"],
                    help="MJX settle: the root search (default) or 100 time steps of 4 ms")
    ap.add_argument("--repeats", type=int, default=2, help="timed runs after the compile")
    ap.add_argument("--out")
    args = ap.parse_args(argv)
    mc = estimator.build_model("classifier-ssop",
                               estimator.default_config("classifier-ssop", dtype=args.dtype))
    ms = estimator.build_model("unet", estimator.default_config("unet", dtype=args.dtype))
    variables = {"qc": estimator.init_variables(mc, 0), "qs": estimator.init_variables(ms, 1)}
    dk = deep_kernel.init(jax.random.PRNGKey(2))
    dk_params = jax.tree.map(lambda a: jnp.stack([a, a]), dk)
    phantoms = stack_phantoms([PHANTOMS[p] for p in ("P0", "P1", "P2")])
    F, P, R = 2, 3, args.runs
    keys = jax.random.split(jax.random.PRNGKey(0), F * P * R).reshape(F, P, R, -1)
    sc = ScanConfig(settle=args.settle)
    study = make_closed_loop(sc, bo.BOConfig(n_steps=args.steps), args.kernel, mc, ms)
    t0 = time.perf_counter()
    compiled = jax.jit(study).lower(keys, phantoms, variables, dk_params).compile()
    t1 = time.perf_counter()
    print(f"compile {t1 - t0:.1f} s", flush=True)
    times = []
    for _ in range(args.repeats):
        t2 = time.perf_counter()
        tr = jax.block_until_ready(compiled(keys, phantoms, variables, dk_params))
        times.append(time.perf_counter() - t2)
    res = {"device": jax.devices()[0].device_kind, "jax": jax.__version__, "kernel": args.kernel,
           "runs": F * P * R, "steps": args.steps, "dtype": args.dtype, "settle": args.settle,
           "compile_s": t1 - t0, "run_s": times,
           "finite": bool(jnp.all(jnp.isfinite(tr.qualities)))}
    print(json.dumps(res), flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(res, f, indent=2)


if __name__ == "__main__":
    main()
