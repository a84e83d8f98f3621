"""MJX settle accuracy and speed over LHS poses of the phantoms, in three sweeps.

``--sweep method``: the equilibrium root search (6–16 iterations) against the dynamic settle
(100 × 4 ms, the former paper default, and 60 × 6 ms, the former quick default): run time per
batch, the settled force's largest relative error against f_z, and the largest slide difference
from a long (400 × 4 ms) dynamic settle.
``--sweep solver``: MuJoCo's default Newton-solver limits (100 iterations, 50 line-search
steps) vs the caps `jaxus.phantom.contact` uses, at both presets' step counts: run time per batch
and the largest differences from the defaults in the settled force, slide and contact fraction.
``--sweep steps``: how many 4-ms steps the dynamic settle needs from its surface start: the settled
force's largest relative error against the commanded f_z, and the largest slide /
contact-fraction differences from the 100-step result.

    PYTHONPATH=. python experiments/bench_settle_solver.py --sweep method --out settle_method.json
    PYTHONPATH=. python experiments/bench_settle_solver.py --sweep solver --out settle_solver.json
    PYTHONPATH=. python experiments/bench_settle_solver.py --sweep steps --out settle_steps.json
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
from coldwarm import add_cache_args, setup_cache

from jaxus import space
from jaxus.phantom import PHANTOMS, contact

SETTINGS = {"default_100_50": (100, 50), "capped_2_8": (2, 8), "capped_1_4": (1, 4)}


def settle_timed(phantom, poses, steps: int = 100, timestep: float = 0.004, solver=None,
                 method: str = "dynamic", iterations: int = contact.EQUILIBRIUM_ITERATIONS):
    """``(ContactState of every pose, seconds of the second, compiled call)``; ``solver`` =
    ``(iterations, ls_iterations)`` or None for the project's caps."""
    original = contact.mjx_model
    if solver is not None:
        contact.mjx_model = lambda: original(*solver)
    try:
        f = jax.jit(jax.vmap(lambda q: contact.settle(phantom, q, method=method,
                                                      iterations=iterations, steps=steps,
                                                      timestep=timestep)))
        jax.block_until_ready(f(poses))
        t0 = time.perf_counter()
        out = jax.block_until_ready(f(poses))
        return out, time.perf_counter() - t0
    finally:
        contact.mjx_model = original


def max_abs_diff(a, b, field: str) -> float:
    return float(jnp.max(jnp.abs(getattr(a, field) - getattr(b, field))))


def sweep_solver(poses, n: int) -> list[dict]:
    rows = []
    for steps, dt in ((100, 0.004), (60, 0.006)):  # the paper and quick presets
        res = {(name, p): settle_timed(PHANTOMS[p], poses, steps, dt, solver)
               for name, solver in SETTINGS.items() for p in ("P0", "P1", "P2")}
        for (name, p), (d, sec) in res.items():
            r = res["default_100_50", p][0]
            rows.append({"steps": steps, "timestep": dt, "solver": name, "phantom": p, "poses": n,
                         "run_s": sec,
                         **{f"max_abs_diff_{f}": max_abs_diff(d, r, f)
                            for f in ("force", "slide", "contact_fraction")}})
    return rows


def sweep_steps(poses, n: int, timestep: float = 0.004) -> list[dict]:
    rows = []
    for p in ("P0", "P2"):
        ref = settle_timed(PHANTOMS[p], poses, 100, timestep)[0]
        for steps in (20, 30, 40, 50, 60, 80, 100):
            s = settle_timed(PHANTOMS[p], poses, steps, timestep)[0]
            rows.append({"phantom": p, "steps": steps, "timestep": timestep, "poses": n,
                         "max_rel_force_error": rel_force_error(s, poses),
                         "max_abs_diff_slide_m": max_abs_diff(s, ref, "slide"),
                         "max_abs_diff_contact_fraction": max_abs_diff(s, ref, "contact_fraction")})
    return rows


def rel_force_error(state, poses) -> float:
    return float(jnp.max(jnp.abs(state.force - poses[:, 2]) / poses[:, 2]))


def sweep_method(poses, n: int) -> list[dict]:
    rows = []
    for p in ("P0", "P1", "P2"):
        ref = settle_timed(PHANTOMS[p], poses, 400, 0.004)[0]
        runs = [("equilibrium", {"method": "equilibrium", "iterations": i}, i + 1)
                for i in (6, 8, 10, 12, 16)]
        runs += [("dynamic", {"steps": s, "timestep": dt}, s) for s, dt in ((100, 0.004), (60, 0.006))]
        for method, kw, calls in runs:
            s, sec = settle_timed(PHANTOMS[p], poses, **kw)
            rows.append({"phantom": p, "method": method, **kw, "mjx_calls": calls, "poses": n,
                         "run_s": sec, "max_rel_force_error": rel_force_error(s, poses),
                         "max_abs_diff_slide_m_vs_dynamic_400": max_abs_diff(s, ref, "slide")})
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sweep", choices=["method", "solver", "steps"], default="method")
    ap.add_argument("--n", type=int, default=256, help="poses per phantom")
    ap.add_argument("--out")
    add_cache_args(ap, cold_warm=False)
    args = ap.parse_args(argv)
    setup_cache(args)
    poses = space.latin_hypercube(jax.random.PRNGKey(1), args.n)
    sweep = {"method": sweep_method, "solver": sweep_solver, "steps": sweep_steps}[args.sweep]
    rows = sweep(poses, args.n)
    for row in rows:
        print(json.dumps(row))
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"device": jax.devices()[0].device_kind, "jax": jax.__version__, "rows": rows},
                      f, indent=1)


if __name__ == "__main__":
    main()
