"""Benchmark: R vmapped BO runs × 50 steps on the analytic Hartmann-6 objective over region A.

Prints (and with --out writes as JSON) compile time and run time separately, runs per second, the
final best-so-far against random search with the same budget, and the latency of one `propose`
(refit + EI maximisation) with 55 observations in the buffer.

    python experiments/bench_bo.py --runs 60 1000 --steps 50
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import time

import jax
import numpy as np

from jaxus import bo, objectives, space


def _time(fn, *args, repeats=3):
    """(compile seconds, median run seconds) of a jitted fn."""
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t0)
    return compile_s, float(np.median(times)), compiled(*args)


def bench_runs(runs: int, cfg: bo.BOConfig, repeats: int) -> dict:
    keys = jax.random.split(jax.random.PRNGKey(0), runs)
    study = jax.vmap(lambda k: bo.run(k, objectives.hartmann6_quality, cfg))
    compile_s, run_s, trace = _time(study, keys, repeats=repeats)
    rand = jax.vmap(lambda k: jax.vmap(objectives.hartmann6_quality)(space.uniform(k, cfg.n_total)))(
        jax.random.split(jax.random.PRNGKey(1), runs)
    )
    return {
        "runs": runs,
        "steps": cfg.n_steps,
        "compile_s": round(compile_s, 3),
        "run_s": round(run_s, 4),
        "runs_per_s": round(runs / run_s, 2),
        "bo_final_best_mean": float(np.mean(trace.best_so_far[:, -1])),
        "random_final_best_mean": float(np.mean(rand.max(axis=1))),
        "nonfinite": int(np.sum(trace.n_nonfinite)),
    }


def bench_propose(cfg: bo.BOConfig, n_obs: int, repeats: int) -> dict:
    """Latency of one propose() (refit + EI) with n_obs observations, as the robot loop calls it."""
    cfg = dataclasses.replace(cfg, n_steps=n_obs - cfg.n_init + 1)
    state = bo.init(jax.random.PRNGKey(0), cfg)
    poses = space.latin_hypercube(jax.random.PRNGKey(1), n_obs)
    q = jax.vmap(objectives.hartmann6_quality)(poses)
    for i in range(n_obs):
        state = bo.update(state, poses[i], q[i], cfg)
    compile_s, run_s, _ = _time(lambda s: bo.propose(s, cfg), state, repeats=max(repeats, 10))
    return {"n_obs": n_obs, "compile_s": round(compile_s, 3), "propose_ms": round(1e3 * run_s, 2)}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, nargs="+", default=[60])
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--propose-obs", type=int, default=55, help="0 to skip the latency benchmark")
    ap.add_argument("--out", help="write the results as JSON here")
    args = ap.parse_args(argv)

    cfg = bo.BOConfig(n_steps=args.steps)
    info = {
        "device": str(jax.devices()[0].device_kind),
        "backend": jax.default_backend(),
        "jax": jax.__version__,
        "python": platform.python_version(),
        "config": {k: str(v) for k, v in dataclasses.asdict(cfg).items()},
        "results": [],
    }
    print(f"# {info['device']} ({info['backend']}), jax {info['jax']}", flush=True)
    if args.propose_obs:
        r = bench_propose(cfg, args.propose_obs, args.repeats)
        info["propose"] = r
        print(f"propose with {r['n_obs']} observations: {r['propose_ms']} ms "
              f"(compile {r['compile_s']} s)", flush=True)
    for runs in args.runs:
        r = bench_runs(runs, cfg, args.repeats)
        info["results"].append(r)
        print(
            f"{runs:5d} runs x {r['steps']} steps: run {r['run_s']:.3f} s "
            f"({r['runs_per_s']:.1f} runs/s), compile {r['compile_s']:.1f} s; final best "
            f"BO {r['bo_final_best_mean']:.3f} vs random {r['random_final_best_mean']:.3f}",
            flush=True,
        )
    if args.out:
        with open(args.out, "w") as f:
            json.dump(info, f, indent=2)


if __name__ == "__main__":
    main()
