"""Scaling of the closed-loop study with its run axis sharded over 1, 2, 4, 8 devices of one host.

Strong scaling: a fixed number of runs per (feedback, phantom) cell split over n devices.
Weak scaling: a fixed number of runs per device and cell (n times as many runs on n devices).
For each device count n (``jax.devices()[:n]``, the counts that exist): compile time, run time
(the fastest of ``--repeats`` warm runs), runs per second, parallel efficiency

    strong: E(n) = t(1) / (n · t(n))        weak: E(n) = t(1) / t(n)

and the agreement with the one-device run of the same runs (run r of a cell has the same key at
every size): the design's poses bit for bit and its q, the largest difference at the first BO step,
and the mean final best-so-far. JSON with ``--out``; a table on stdout.

    # a GPU host (issue 13: 10 000 runs fixed, 10 000 runs per GPU; 6 cells -> 1667 per cell)
    python experiments/bench_sharding.py --strong-runs 1667 --weak-runs 1667 --out scaling.json
    # a CPU with 8 simulated devices (checks the plumbing; they share the host's cores, so the
    # "speed-up" measures nothing): tiny loop with the tests' analytic stand-in for MJX
    python experiments/bench_sharding.py --cpu-devices 8 --preset quick --simulator analytic \\
        --steps 2 --strong-runs 8 --weak-runs 2 --repeats 1

The closed loop is ``experiments/bench_closed_loop.py``'s (``jaxus study``'s program with random
estimator weights and φ_D: its time does not depend on the weights).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time


def _args(argv):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", choices=["paper", "quick"], default="paper")
    ap.add_argument("--kernel", "--method", dest="kernel", default="deep",
                    help="a jaxus.bo.METHOD_NAMES method (the paper's rbf, deep)")
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--settle", default="equilibrium", choices=["equilibrium", "dynamic"])
    ap.add_argument("--simulator", choices=["mjx", "analytic"], default="mjx")
    ap.add_argument("--counts", type=int, nargs="+", default=[1, 2, 4, 8],
                    help="device counts to try (those above the number of devices are skipped)")
    ap.add_argument("--strong-runs", type=int, default=1667,
                    help="runs per cell for strong scaling, split over n devices (0: skip)")
    ap.add_argument("--weak-runs", type=int, default=1667,
                    help="runs per cell per device for weak scaling (0: skip)")
    ap.add_argument("--repeats", type=int, default=2, help="warm runs per size (the fastest counts)")
    ap.add_argument("--cpu-devices", type=int, default=0,
                    help="simulate N CPU devices (sets XLA_FLAGS before JAX starts; CPU only)")
    ap.add_argument("--out", help="write the results as JSON here")
    ap.add_argument("--compile-cache", metavar="DIR", default=None)
    ap.add_argument("--no-compile-cache", action="store_true")
    return ap.parse_args(argv)


def _peak_bytes(devices) -> list[int] | None:
    stats = [d.memory_stats() for d in devices]
    if any(s is None or "peak_bytes_in_use" not in s for s in stats):
        return None  # the CPU backend keeps none
    return [int(s["peak_bytes_in_use"]) for s in stats]


def _measure(study, inputs, n, runs, repeats):
    """Compile and time ``study`` sharded over ``jax.devices()[:n]`` on the first ``runs`` runs
    of each cell of ``inputs``; returns (row, host trace)."""
    import jax
    from bench_closed_loop import IN_AXES
    from coldwarm import timed_compile

    from jaxus import sharding

    mesh = sharding.run_mesh(n)
    args = (inputs[0][:, :, :runs],) + tuple(inputs[1:])
    placed, _ = sharding.prepare(args, IN_AXES, mesh)
    fn = sharding.shard_runs(study, mesh, IN_AXES, out_axis=2)
    compiled, ct = timed_compile(fn, *placed)
    times, tr = [], None
    for _ in range(max(repeats, 1)):
        t0 = time.perf_counter()
        tr = jax.block_until_ready(compiled(*placed))
        times.append(time.perf_counter() - t0)
    F, P = args[0].shape[:2]
    t = min(times)
    shards = {s.device.id for s in tr.qualities.addressable_shards}
    row = {"devices": n, "runs_per_cell": runs, "runs": F * P * runs,
           "padded_runs": F * P * placed[0].shape[2], "compile_s": ct["total_s"], "compile": ct,
           "run_s": [round(x, 4) for x in times], "best_run_s": round(t, 4),
           "runs_per_s": round(F * P * runs / t, 2), "shard_devices": len(shards),
           "peak_bytes_per_device": _peak_bytes(jax.devices()[:n])}
    return row, sharding.cut_runs(sharding.to_host(tr), 2, runs)


def _agreement(tr, ref, n_init: int) -> dict:
    """``tr`` against the one-device ``ref`` on the runs both have (the first of each cell)."""
    import numpy as np

    r = min(tr.qualities.shape[2], ref.qualities.shape[2])
    a = [np.asarray(x)[:, :, :r] for x in (tr.poses, tr.qualities, tr.best_so_far)]
    b = [np.asarray(x)[:, :, :r] for x in (ref.poses, ref.qualities, ref.best_so_far)]
    head = n_init + 1
    return {"compared_runs_per_cell": r,
            # the design poses come from the keys alone; their q through the estimators
            "design_poses_bit_identical": bool(np.array_equal(a[0][..., :n_init, :],
                                                              b[0][..., :n_init, :])),
            "design_q_max_abs_diff": float(np.max(np.abs(a[1][..., :n_init]
                                                         - b[1][..., :n_init]))),
            "all_bit_identical": all(np.array_equal(x, y) for x, y in zip(a, b, strict=True)),
            "first_bo_step_max_abs_diff_pose": float(np.max(np.abs(a[0][..., :head, :]
                                                                   - b[0][..., :head, :]))),
            "first_bo_step_max_abs_diff_q": float(np.max(np.abs(a[1][..., :head]
                                                                - b[1][..., :head]))),
            "final_best_mean": float(np.mean(a[2][..., -1])),
            "final_best_mean_one_device": float(np.mean(b[2][..., -1]))}


def main(argv=None):
    args = _args(sys.argv[1:] if argv is None else argv)
    if args.cpu_devices:
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_"
                                   f"device_count={args.cpu_devices}").strip()
        os.environ.setdefault("JAX_PLATFORMS", "cpu")
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    import jax
    from bench_closed_loop import build
    from coldwarm import setup_cache

    if args.cpu_devices and len(jax.devices()) != args.cpu_devices:
        raise SystemExit(f"--cpu-devices {args.cpu_devices}: JAX sees {jax.devices()} (was the "
                         "backend started before the flag was set?)")
    cache_dir = setup_cache(args)
    devices = jax.devices()
    counts = [n for n in args.counts if n <= len(devices)]
    skipped = [n for n in args.counts if n > len(devices)]
    top = max(counts)
    r_max = max(args.strong_runs, args.weak_runs * top)
    study, inputs, _ = build(args.preset, r_max, args.kernel, args.steps, args.settle,
                             simulator=args.simulator)
    from jaxus.study import config as study_config
    from jaxus.study import pipeline

    n_init = pipeline.bo_config(study_config.preset(args.preset)).n_init
    res = {"machine": {"devices": [str(d) for d in devices], "device_kind": devices[0].device_kind,
                       "platform": platform.platform(), "jax": jax.__version__,
                       "cpu_count": os.cpu_count(), "loadavg_start": os.getloadavg(),
                       "simulated_cpu_devices": args.cpu_devices},
           "config": {k: v for k, v in vars(args).items() if k != "out"},
           "compile_cache": cache_dir, "skipped_counts": skipped, "strong": [], "weak": []}
    print(f"# {len(devices)} x {devices[0].device_kind}, jax {jax.__version__}; counts {counts}"
          + (f" (skipped {skipped}: not enough devices)" if skipped else ""), flush=True)
    for mode, runs_of in (("strong", lambda n: args.strong_runs),
                          ("weak", lambda n: args.weak_runs * n)):
        if not runs_of(1):
            continue
        ref = None
        for n in counts:
            row, tr = _measure(study, inputs, n, runs_of(n), args.repeats)
            if ref is None:
                ref, t1 = tr, row["best_run_s"]
            scale = n if mode == "strong" else 1
            row["efficiency"] = round(t1 / (scale * row["best_run_s"]), 3)
            row["agreement_with_1_device"] = _agreement(tr, ref, n_init)
            res[mode].append(row)
            g = row["agreement_with_1_device"]
            print(f"{mode:6s} {n} dev: {row['runs']:6d} runs ({row['padded_runs']} padded) "
                  f"compile {row['compile_s']:7.1f} s, run {row['best_run_s']:8.3f} s, "
                  f"{row['runs_per_s']:9.1f} runs/s, efficiency {row['efficiency']:.2f}; vs 1 dev: "
                  f"design poses {'=' if g['design_poses_bit_identical'] else '!='}, |Δq| "
                  f"{g['design_q_max_abs_diff']:.1e}, first BO step "
                  f"|Δpose| {g['first_bo_step_max_abs_diff_pose']:.1e}, final best "
                  f"{g['final_best_mean']:.3f} vs {g['final_best_mean_one_device']:.3f}",
                  flush=True)
    res["machine"]["loadavg_end"] = os.getloadavg()
    if args.out:
        with open(args.out, "w") as f:
            json.dump(res, f, indent=2)
    return res


if __name__ == "__main__":
    main()
