"""MJX settle with MuJoCo's default Newton-solver limits (100 iterations, 50 line-search steps) vs
the caps `jaxus.phantom.contact` uses: run time per batch and the largest differences in the
settled force, slide and contact fraction over LHS poses of P0/P1/P2.

    PYTHONPATH=. python experiments/bench_settle_solver.py --n 256 --out settle_solver.json
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp

from jaxus import space
from jaxus.phantom import PHANTOMS, contact

SETTINGS = {"default_100_50": (100, 50), "capped_2_8": (2, 8), "capped_1_4": (1, 4)}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=256, help="poses per phantom")
    ap.add_argument("--out")
    args = ap.parse_args(argv)
    poses = space.latin_hypercube(jax.random.PRNGKey(1), args.n)
    original = contact.mjx_model
    rows = []
    for steps, dt in ((100, 0.004), (60, 0.006)):  # the paper and quick presets
        res = {}
        for name, (it, ls) in SETTINGS.items():
            contact.mjx_model = lambda it=it, ls=ls: original(it, ls)
            for p in ("P0", "P1", "P2"):
                ph = PHANTOMS[p]
                def one(q, ph=ph, n=steps, h=dt):
                    return contact.settle(ph, q, steps=n, timestep=h)

                f = jax.jit(jax.vmap(one))
                jax.block_until_ready(f(poses))
                t0 = time.perf_counter()
                res[name, p] = jax.block_until_ready(f(poses))
                res[name, p, "s"] = time.perf_counter() - t0
        for name in SETTINGS:
            for p in ("P0", "P1", "P2"):
                d, r = res[name, p], res["default_100_50", p]
                row = {"steps": steps, "timestep": dt, "solver": name, "phantom": p, "poses": args.n,
                       "run_s": res[name, p, "s"]}
                for field in ("force", "slide", "contact_fraction"):
                    row[f"max_abs_diff_{field}"] = float(jnp.max(jnp.abs(getattr(d, field)
                                                                         - getattr(r, field))))
                rows.append(row)
                print(json.dumps(row), flush=True)
    contact.mjx_model = original
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"device": jax.devices()[0].device_kind, "jax": jax.__version__, "rows": rows},
                      f, indent=1)


if __name__ == "__main__":
    main()
