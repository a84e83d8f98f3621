"""Benchmark: R vmapped BO runs × 50 steps on the analytic Hartmann-6 objective over region A.

Prints (and with --out writes as JSON) compile time and run time separately, runs per second, the
final best-so-far against random search with the same budget, and the latency of one `propose`
(refit + EI maximisation) with 55 observations in the buffer.

    python experiments/bench_bo.py --runs 60 1000 --steps 50
    python experiments/bench_bo.py --runs 60 --cold-warm    # cold compile, then warm start
    python experiments/bench_bo.py --runs 10000 --devices 0  # runs sharded over all devices

The persistent compilation cache is on (``--no-compile-cache`` to compile from scratch); every
compile line says whether it was a cache hit. ``--cold-warm`` runs the benchmark twice in fresh
processes on one new cache directory and prints cold compile, warm start and run side by side.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import sys
import time

import jax
import numpy as np
from coldwarm import add_cache_args, cold_warm, emit, setup_cache, timed_compile

from jaxus import bo, objectives, sharding, space


def _time(fn, *args, repeats=3):
    """(compile timing dict, median run seconds, output) of a jitted fn."""
    compiled, compile_s = timed_compile(fn, *args)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t0)
    return compile_s, float(np.median(times)), compiled(*args)


def bench_runs(runs: int, cfg: bo.BOConfig, repeats: int, devices: int | None = None) -> dict:
    """``devices``: shard the runs over the first N devices (``jaxus.sharding``; runs padded to a
    multiple of N, the padding cut off); None: one device, unsharded."""
    keys = jax.random.split(jax.random.PRNGKey(0), runs)
    study = jax.vmap(lambda k: bo.run(k, objectives.hartmann6_quality, cfg))
    padded = runs
    if devices is not None:
        mesh = sharding.run_mesh(devices)
        study = sharding.shard_runs(study, mesh, in_axes=(0,), out_axis=0)
        (keys,), _ = sharding.prepare((keys,), (0,), mesh)
        padded = keys.shape[0]
    compile_s, run_s, trace = _time(study, keys, repeats=repeats)
    trace = sharding.cut_runs(sharding.to_host(trace), 0, runs)
    rand = jax.vmap(lambda k: jax.vmap(objectives.hartmann6_quality)(space.uniform(k, cfg.n_total)))(
        jax.random.split(jax.random.PRNGKey(1), runs)
    )
    return {
        "runs": runs,
        "devices": 1 if devices is None else devices,
        "padded_runs": padded,
        "steps": cfg.n_steps,
        "compile_s": compile_s["total_s"],
        "compile": compile_s,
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
    return {"n_obs": n_obs, "compile_s": compile_s["total_s"], "compile": compile_s,
            "propose_ms": round(1e3 * run_s, 2)}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, nargs="+", default=[60])
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--propose-obs", type=int, default=55, help="0 to skip the latency benchmark")
    ap.add_argument("--devices", type=int, default=None,
                    help="shard the runs over the first N devices (0: all); default unsharded")
    ap.add_argument("--out", help="write the results as JSON here")
    add_cache_args(ap)
    args = ap.parse_args(argv)
    if args.cold_warm:
        res = cold_warm(__file__, sys.argv[1:] if argv is None else list(argv))
        for c, w in zip(res["cold"]["results"], res["warm"]["results"], strict=True):
            print(f"{c['runs']:5d} runs: cold compile {c['compile_s']:.1f} s | warm start "
                  f"{w['compile_s']:.1f} s ({w['compile']['cache_hits']} cache hits) | run "
                  f"{c['run_s']:.3f} s / {w['run_s']:.3f} s", flush=True)
        if args.out:
            with open(args.out, "w") as f:
                json.dump(res, f, indent=2)
        return
    cache_dir = setup_cache(args)

    cfg = bo.BOConfig(n_steps=args.steps)
    info = {
        "device": str(jax.devices()[0].device_kind),
        "backend": jax.default_backend(),
        "jax": jax.__version__,
        "python": platform.python_version(),
        "config": {k: str(v) for k, v in dataclasses.asdict(cfg).items()},
        "results": [],
        "compile_cache": cache_dir,
    }
    print(f"# {info['device']} ({info['backend']}), jax {info['jax']}", flush=True)
    if args.propose_obs:
        r = bench_propose(cfg, args.propose_obs, args.repeats)
        info["propose"] = r
        print(f"propose with {r['n_obs']} observations: {r['propose_ms']} ms "
              f"(compile {r['compile_s']} s, cache hits {r['compile']['cache_hits']})", flush=True)
    for runs in args.runs:
        r = bench_runs(runs, cfg, args.repeats,
                       len(jax.devices()) if args.devices == 0 else args.devices)
        info["results"].append(r)
        print(
            f"{runs:5d} runs x {r['steps']} steps on {r['devices']} device(s): run {r['run_s']:.3f} s "
            f"({r['runs_per_s']:.1f} runs/s), compile {r['compile_s']:.1f} s (cache hits "
            f"{r['compile']['cache_hits']}); final best "
            f"BO {r['bo_final_best_mean']:.3f} vs random {r['random_final_best_mean']:.3f}",
            flush=True,
        )
    emit(info)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(info, f, indent=2)


if __name__ == "__main__":
    main()
