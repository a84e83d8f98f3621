"""Benchmark the paper-size closed loop: pose → MJX settle → 224² image → ResNet50+SSoP
and U-Net (width 64) → GP/EI, 5 + 50 steps per run, vmapped over feedbacks × phantoms × runs, as
`jaxus study --preset paper` runs it — with randomly initialised estimators and φ_D (the time does
not depend on the weights). Prints the compile (trace, lower, XLA compile) and the run time
separately, and persistent-cache hits/misses (the cache is on unless ``--no-compile-cache``).

    python experiments/bench_closed_loop.py --runs 10 --kernel deep     # 2 × 3 × 10 = 60 runs
    python experiments/bench_closed_loop.py --runs 10 --cold-warm       # cold, then warm start

``--cold-warm`` runs the benchmark twice, each in a fresh process, on one new empty cache
directory: the first compiles from scratch, the second is a user's second run.

``--preset quick`` times the quick preset's loop instead (32-px images, tiny estimators, its EI
maximiser), e.g. on a CPU: ``--preset quick --runs 5 --settle dynamic`` against the default
settle.

``--devices N`` shards the run axis over the first N devices (``jaxus.sharding``; 0 = all), e.g.
on a CPU with simulated devices:
``XLA_FLAGS=--xla_force_host_platform_device_count=4 python experiments/bench_closed_loop.py
--preset quick --simulator analytic --runs 6 --devices 4``. Scaling curves over 1, 2, 4, 8
devices: ``experiments/bench_sharding.py``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from coldwarm import add_cache_args, cold_warm, emit, setup_cache, timed_compile

from jaxus import bo, deep_kernel, sharding
from jaxus.iqe_flax import estimator
from jaxus.phantom import PHANTOMS, stack_phantoms
from jaxus.study import config as study_config
from jaxus.study import pipeline
from jaxus.study.loop import make_closed_loop

IN_AXES = (2, None, None, None)  # keys (F, P, R, 2) split on R; the rest replicated


def random_estimators(cfg, dtype: str | None = None):
    """``(qc model, qs model, variables)``: RN50+SSoP and the U-Net at the sizes ``cfg`` (a
    StudyConfig) trains, randomly initialised (the time and memory do not depend on the weights);
    ``dtype`` overrides their compute dtype."""
    models = {}
    for name, kind in (("qc", "classifier-ssop"), ("qs", "unet")):
        over = pipeline._iqe_overrides(cfg, kind)
        if dtype:
            over["dtype"] = dtype
        models[name] = estimator.build_model(kind, estimator.default_config(kind, **over))
    mc, ms = models["qc"], models["qs"]
    return mc, ms, {"qc": estimator.init_variables(mc, 0), "qs": estimator.init_variables(ms, 1)}


def blocks_key(score_batch: int, scan_batch: int) -> str:
    """The export-cache key's suffix for nonzero blocks ("" for none: the keys of before)."""
    return "".join(f":{k}={v}" for k, v in (("score_batch", score_batch),
                                            ("scan_batch", scan_batch)) if v)


def build(preset: str, runs: int, kernel: str, steps: int = 50, settle: str = "equilibrium",
          dtype: str | None = None, seed: int = 0, simulator: str = "mjx", score_batch: int = 0,
          scan_batch: int = 0):
    """The closed-loop study program (not jitted) and its arguments for 2 feedbacks × 3 phantoms
    × ``runs`` runs, randomly initialised estimators and φ_D: ``(study, (keys, phantoms,
    variables, dk_params), info)``. ``simulator="analytic"``: the tests' analytic stand-in for
    MJX (tests/helpers.fake_scan; a cheap compile for CPU checks of the plumbing)."""
    cfg = study_config.preset(preset, n_steps=steps, settle=settle, score_batch=score_batch,
                              scan_batch=scan_batch)
    mc, ms, variables = random_estimators(cfg, dtype)
    dk = deep_kernel.init(jax.random.PRNGKey(2), hidden=cfg.dk_hidden)
    dk_params = jax.tree.map(lambda a: jnp.stack([a, a]), dk)
    phantoms = stack_phantoms([PHANTOMS[p] for p in ("P0", "P1", "P2")])
    F, P, R = 2, 3, runs
    keys = jax.random.split(jax.random.PRNGKey(seed), F * P * R).reshape(F, P, R, -1)
    extra = {}
    if simulator == "analytic":
        sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
        from helpers import fake_scan

        extra["scan_fn"] = fake_scan
    study = make_closed_loop(pipeline.scan_config(cfg), pipeline.bo_config(cfg), kernel, mc, ms,
                             score_batch=score_batch, scan_batch=scan_batch, **extra)
    info = {"preset": preset, "kernel": kernel, "settle": settle, "iqe_dtype": mc.config.dtype,
            "score_batch": score_batch, "scan_batch": scan_batch,
            "image_size": cfg.image_size, "cells": "2 feedbacks x 3 phantoms x runs",
            "simulator": simulator, "_ctx": (cfg, mc, ms, extra)}  # _ctx: for --parts, not JSON
    return study, (keys, phantoms, variables, dk_params), info


def bench_parts(args, ctx, study_args, cache_dir):
    """``jaxus study``'s way (jaxus.study.pipeline): the shared evaluate program (MJX, both
    estimators) and the method's four small programs, traced in turn and compiled (on
    ``--compile-threads`` threads beside each other, as the study does on a CPU), then driven from
    Python (``jaxus.study.loop.run_parts``). Returns (compile timings, run times, trace)."""
    from coldwarm import _cache_counts

    from jaxus.study.loop import LoopParts, run_parts

    cfg, mc, ms, extra = ctx
    if extra:
        raise SystemExit("--parts times the MJX simulator only (no --simulator analytic)")
    keys, phantoms, variables, dk = study_args
    # one device unless --devices (0: all), as the one-scan path
    n_dev = 1 if args.devices is None else (None if args.devices == 0 else args.devices)
    mesh, placed = pipeline._place_inputs(variables, dk, phantoms, keys, devices=n_dev)
    key = ""
    if cache_dir is not None and not args.no_exported:
        key = (f"bench-parts:{args.preset}:{args.kernel}:{args.steps}:{args.settle}:"
               f"{mc.config.dtype}" + blocks_key(args.score_batch, args.scan_batch))
    shared = {}

    def lower(name):
        if name == "evaluate":
            shared.update(pipeline._lower_evaluate(cfg, (mc, ms), mesh, placed, cache_key=key))
            return shared
        return pipeline._lower_method(cfg, name, (mc, ms), mesh, placed, shared["out"],
                                      cache_key=key)

    before = _cache_counts()
    t0 = time.perf_counter()
    names = ["evaluate", args.kernel]
    if args.compile_threads > 1:
        done = {n: f.result() for n, f in pipeline.compile_ahead(
            lower, names, args.compile_threads).items()}
    else:
        done = {n: pipeline._compile_lowered(lower(n)) for n in names}
    wall = time.perf_counter() - t0
    after = _cache_counts()
    ev, me = done["evaluate"], done[args.kernel]
    # trace_s holds the lowering too (lower_s 0); compile_s is the XLA seconds summed over the
    # programs (on threads they overlap: total_s is the wall time)
    ct = {"total_s": round(wall, 2),
          "trace_s": round(ev["trace_lower_s"] + me["trace_lower_s"], 2), "lower_s": 0.0,
          "compile_s": round(ev["xla_compile_s"] + me["xla_compile_s"], 2),
          "devices": int(mesh.devices.size), "padded_runs": int(np.prod(placed[0].shape[:3])),
          "evaluate": {"trace_lower_s": round(ev["trace_lower_s"], 2),
                       "xla_s": round(ev["xla_compile_s"], 2), "exported": ev["how"]},
          "method": {"trace_lower_s": round(me["trace_lower_s"], 2),
                     "xla_s": round(me["xla_compile_s"], 2), "exported": me["how"]},
          "threads": args.compile_threads,
          "cache_hits": after["hits"] - before["hits"],
          "cache_misses": after["misses"] - before["misses"]}
    c = me["compiled"]
    parts = LoopParts(init=c["init"], acquire=c["acquire"], evaluate=ev["compiled"],
                      update=c["update"], finish=c["finish"])
    _, ph, var, dkp = placed
    dkp = pipeline._method_dk(args.kernel, dkp)
    times, tr = [], None
    for _ in range(args.repeats):
        t2 = time.perf_counter()
        tr, _truth = jax.block_until_ready(run_parts(parts, cfg.n_init + cfg.n_steps,
                                                     placed[0], ph, var, dkp))
        times.append(time.perf_counter() - t2)
    if tr is not None:
        tr = sharding.cut_runs(sharding.to_host(tr), 2, keys.shape[2])
    return ct, times, tr


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", choices=["paper", "quick"], default="paper")
    ap.add_argument("--runs", type=int, default=10, help="runs per (feedback, phantom) cell")
    ap.add_argument("--kernel", "--method", dest="kernel", choices=list(bo.METHOD_NAMES),
                    default="deep", help="a jaxus.bo.METHOD_NAMES method (the paper's rbf, deep)")
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--dtype", default=None, choices=["float32", "bfloat16"],
                    help="IQE compute dtype (default: the preset's; paper: bfloat16)")
    ap.add_argument("--settle", default="equilibrium", choices=["equilibrium", "dynamic"],
                    help="MJX settle: the root search (default) or the preset's time steps")
    ap.add_argument("--repeats", type=int, default=2,
                    help="timed runs after the compile (0: time the compile only)")
    ap.add_argument("--devices", type=int, default=None,
                    help="shard the run axis over the first N devices (0: all; default: no "
                         "sharding, one device as before); runs are padded to a multiple of N")
    ap.add_argument("--score-batch", type=int, default=0,
                    help="the estimators score at most this many images at once (0: all runs' "
                         "images in one batch; StudyConfig.score_batch)")
    ap.add_argument("--scan-batch", type=int, default=0,
                    help="the simulator settles and images at most this many poses per phantom "
                         "at once (0: all; StudyConfig.scan_batch)")
    ap.add_argument("--simulator", choices=["mjx", "analytic"], default="mjx",
                    help="analytic: the tests' stand-in for MJX (plumbing checks on a CPU)")
    ap.add_argument("--no-exported", action="store_true",
                    help="with the cache on, still trace the program (no jax.export artifact: "
                         "the XLA cache alone)")
    ap.add_argument("--parts", action="store_true",
                    help="jaxus study's programs: the shared evaluate program + the method's four "
                         "parts driven from Python (default: make_closed_loop's one scan program)")
    ap.add_argument("--compile-threads", type=int, default=1,
                    help="with --parts: compile the evaluate program and the method's parts on "
                         "this many threads beside each other")
    ap.add_argument("--out")
    add_cache_args(ap)
    args = ap.parse_args(argv)
    if args.cold_warm:
        res = cold_warm(__file__, sys.argv[1:] if argv is None else list(argv))
        c, w = res["cold"], res["warm"]
        print(f"cold compile {c['compile']['total_s']:.1f} s | warm start "
              f"{w['compile']['total_s']:.1f} s (trace {w['compile']['trace_s']:.1f} + lower "
              f"{w['compile']['lower_s']:.1f} + cached XLA {w['compile']['compile_s']:.1f}) | run "
              f"{min(c['run_s'] + w['run_s'], default=float('nan')):.2f} s", flush=True)
        if args.out:
            with open(args.out, "w") as f:
                json.dump(res, f, indent=2)
        return
    cache_dir = setup_cache(args)
    study, study_args, info = build(args.preset, args.runs, args.kernel, args.steps, args.settle,
                                    args.dtype, simulator=args.simulator,
                                    score_batch=args.score_batch, scan_batch=args.scan_batch)
    ctx = info.pop("_ctx")
    keys, phantoms, variables, dk_params = study_args
    if args.parts:
        ct, times, tr = bench_parts(args, ctx, study_args, cache_dir)
        print(f"compile {ct['total_s']:.1f} s wall on {ct['threads']} thread(s) (trace+lower "
              f"{ct['trace_s']:.1f}, XLA {ct['compile_s']:.1f}: evaluate {ct['evaluate']}, "
              f"{args.kernel} {ct['method']}; persistent cache {cache_dir}: {ct['cache_hits']} "
              f"hits, {ct['cache_misses']} misses)", flush=True)
        _finish(args, info, keys, ct, times, tr, cache_dir, program="parts",
                devices=ct["devices"], padded_runs=ct["padded_runs"])
        return
    n_dev = len(jax.devices()) if args.devices == 0 else args.devices
    if args.devices is not None:  # sharded: the run axis split over n_dev devices
        mesh = sharding.run_mesh(n_dev)
        study = sharding.shard_runs(study, mesh, IN_AXES, out_axis=2)
        (keys, phantoms, variables, dk_params), _ = sharding.prepare(study_args, IN_AXES, mesh)
    how = "off"
    if cache_dir is not None and not args.no_exported:
        # as `jaxus study` does: a warm start loads the exported program instead of tracing it
        # (the key names every static setting of `build`; the weights are arguments)
        from jaxus import compile_cache

        key = (f"bench-closed-loop:{args.preset}:{args.kernel}:{args.steps}:{args.settle}:"
               f"{info['iqe_dtype']}:{args.simulator}:{args.devices}"
               + blocks_key(args.score_batch, args.scan_batch))
        t_exp = time.perf_counter()
        study, how = compile_cache.exported(study, (keys, phantoms, variables, dk_params), key)
        t_exp = time.perf_counter() - t_exp
    compiled, ct = timed_compile(study, keys, phantoms, variables, dk_params)
    if how != "off":  # a miss traces inside jax.export; a hit deserialises: both count as tracing
        ct["trace_s"] = round(ct["trace_s"] + t_exp, 2)
        ct["total_s"] = round(ct["total_s"] + t_exp, 2)
    ct["exported_program"] = how
    print(f"compile {ct['total_s']:.1f} s (trace {ct['trace_s']:.1f}, lower {ct['lower_s']:.1f}, "
          f"XLA {ct['compile_s']:.1f}; StableHLO {ct['stablehlo_chars'] / 1e6:.2f} M chars; "
          f"persistent cache {cache_dir}: {ct['cache_hits']} hits, {ct['cache_misses']} misses; "
          f"exported program: {how})", flush=True)
    times, tr = [], None
    for _ in range(args.repeats):
        t2 = time.perf_counter()
        tr = jax.block_until_ready(compiled(keys, phantoms, variables, dk_params))
        times.append(time.perf_counter() - t2)
    F, P = keys.shape[:2]
    _finish(args, info, keys, ct, times, tr, cache_dir,
            devices=1 if args.devices is None else n_dev, padded_runs=F * P * keys.shape[2],
            simulator=args.simulator)


def _finish(args, info, keys, ct, times, tr, cache_dir, **fields):
    """The result line (and ``--out`` JSON) of one benchmark run: ``fields`` say how it ran."""
    F, P = keys.shape[:2]
    res = {"device": jax.devices()[0].device_kind, "jax": jax.__version__, "kernel": args.kernel,
           "preset": args.preset, "runs": F * P * args.runs, "steps": args.steps, **fields,
           "dtype": info["iqe_dtype"], "settle": args.settle, "score_batch": args.score_batch,
           "scan_batch": args.scan_batch,
           "compile_s": ct["total_s"], "compile": ct, "cache_dir": cache_dir, "run_s": times,
           "finite": None if tr is None else bool(jnp.all(jnp.isfinite(tr.qualities))),
           "peak_bytes": (jax.devices()[0].memory_stats() or {}).get("peak_bytes_in_use")}
    emit(res)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(res, f, indent=2)

if __name__ == "__main__":
    main()
