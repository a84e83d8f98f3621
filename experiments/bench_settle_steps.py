"""How many MJX steps (4 ms) the settle needs from its surface start: the settled force's largest
relative error against the commanded f_z, and the largest slide / contact-fraction differences
from the 100-step result, over LHS poses of P0 and P2.

    PYTHONPATH=. python experiments/bench_settle_steps.py --n 256 --out settle_steps.json
"""

from __future__ import annotations

import argparse
import json

import jax
import jax.numpy as jnp

from jaxus import space
from jaxus.phantom import PHANTOMS, contact


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=256)
    ap.add_argument("--timestep", type=float, default=0.004)
    ap.add_argument("--out")
    args = ap.parse_args(argv)
    poses = space.latin_hypercube(jax.random.PRNGKey(1), args.n)
    rows = []
    for name in ("P0", "P2"):
        ph = PHANTOMS[name]

        def settled(n, ph=ph):
            f = jax.vmap(lambda q: contact.settle(ph, q, steps=n, timestep=args.timestep))
            return jax.jit(f)(poses)

        ref = settled(100)
        for n in (20, 30, 40, 50, 60, 80, 100):
            s = settled(n)
            row = {"phantom": name, "steps": n, "timestep": args.timestep, "poses": args.n,
                   "max_rel_force_error": float(jnp.max(jnp.abs(s.force - poses[:, 2]) / poses[:, 2])),
                   "max_abs_diff_slide_m": float(jnp.max(jnp.abs(s.slide - ref.slide))),
                   "max_abs_diff_contact_fraction": float(jnp.max(jnp.abs(s.contact_fraction
                                                                          - ref.contact_fraction)))}
            rows.append(row)
            print(json.dumps(row), flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"device": jax.devices()[0].device_kind, "jax": jax.__version__, "rows": rows},
                      f, indent=1)


if __name__ == "__main__":
    main()
