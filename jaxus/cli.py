"""The ``jaxus`` command: a thin shell over the pure core (argument parsing, files, printing)."""

from __future__ import annotations

import argparse
import os
import sys

__all__ = ["main", "build_parser"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="jaxus", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    _add_demo(sub)
    _add_simulate_dataset(sub)
    _add_iqe(sub)
    _add_study(sub)
    _add_scan(sub)
    for command in sub.choices.values():  # every command compiles: all share these flags
        _add_compile_cache_args(command)
        command.add_argument("--deterministic", action="store_true",
                             help="bit-reproducible GPU runs: XLA's deterministic GPU kernels "
                                  "(--xla_gpu_deterministic_ops; slower). Without it the same "
                                  "seed can give other numbers on a GPU; CPU runs are unaffected")
    return parser


DETERMINISTIC_FLAG = "--xla_gpu_deterministic_ops=true"


def _set_deterministic(args) -> None:
    """Add XLA's deterministic-GPU flag to ``XLA_FLAGS``: read when the backend starts (the first
    computation), so this works although importing the subcommands has imported jax."""
    if getattr(args, "deterministic", False):
        from jax._src import xla_bridge  # no public "has the backend started?"

        started = getattr(xla_bridge, "backends_are_initialized", None)
        if started is None:
            print("jaxus: --deterministic: this JAX cannot tell whether its backend has started; "
                  "if it has, the flag has no effect", file=sys.stderr)
        elif started():
            raise SystemExit("jaxus: --deterministic must be set before JAX starts its backend")
        flags = os.environ.get("XLA_FLAGS", "")
        if DETERMINISTIC_FLAG not in flags:
            os.environ["XLA_FLAGS"] = f"{flags} {DETERMINISTIC_FLAG}".strip()


def _add_compile_cache_args(p) -> None:
    p.add_argument("--compile-cache", metavar="DIR", default=None,
                   help="persistent XLA compilation cache (default: $JAXUS_COMPILE_CACHE, else "
                        "$XDG_CACHE_HOME/jaxus/xla or ~/.cache/jaxus/xla): a rerun with the same "
                        "shapes and settings skips the XLA compile")
    p.add_argument("--no-compile-cache", action="store_true",
                   help="compile everything from scratch (neither read nor write the cache)")


def _enable_compile_cache(args) -> None:
    if getattr(args, "no_compile_cache", False):
        return
    from jaxus import compile_cache

    compile_cache.enable(getattr(args, "compile_cache", None))


def _add_demo(sub) -> None:
    p = sub.add_parser(
        "demo",
        help="BO (RBF and Deep Kernel) vs random search on the analytic Hartmann-6 function over region A",
    )
    p.add_argument("--runs", type=int, default=8, help="vmapped BO runs per kernel")
    p.add_argument("--steps", type=int, default=50, help="BO steps per run (paper: 50)")
    p.add_argument("--kernels", default="rbf,deep", help="comma-separated: rbf, deep")
    p.add_argument("--dk-samples", type=int, default=600, help="LHS samples to train the Deep Kernel on")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="directory for summary.json (optional)")
    p.set_defaults(func=_run_demo)


def _add_iqe(sub) -> None:
    """train-iqe, eval-iqe, score, pack-iqe-data (image-quality estimators; issue 5)."""
    from jaxus.iqe_flax.commands import add_subcommands

    add_subcommands(sub)


def _add_scan(sub) -> None:
    """scan: BO online on a robot (jaxus.robot; issue 10)."""
    from jaxus.robot.commands import add_subcommands

    add_subcommands(sub)


def _run_demo(args) -> int:
    import json
    import time
    from pathlib import Path

    import jax
    import numpy as np

    from jaxus import bo, compile_cache, deep_kernel, objectives, space

    kernels = [k.strip() for k in args.kernels.split(",") if k.strip()]
    bad = sorted(set(kernels) - {"rbf", "deep"})
    if bad:
        raise SystemExit(f"jaxus demo: unknown kernel(s) {bad}; allowed: rbf, deep")
    key = jax.random.PRNGKey(args.seed)
    k_dk, k_runs, k_rand = jax.random.split(key, 3)
    cfg = bo.BOConfig(n_steps=args.steps)
    summary = {"runs": args.runs, "steps": args.steps, "seed": args.seed, "kernels": {}}
    keys = jax.random.split(k_runs, args.runs)
    for kernel in kernels:
        if kernel == "deep":
            poses = space.latin_hypercube(k_dk, args.dk_samples)
            q = jax.vmap(objectives.hartmann6_quality)(poses)
            t0 = time.perf_counter()
            res = deep_kernel.train(k_dk, poses, q)
            print(f"deep kernel: trained on {args.dk_samples} LHS samples in "
                  f"{time.perf_counter() - t0:.1f} s, best val MSE {res.val_loss[res.best_epoch]:.4f}")
            kcfg = bo.BOConfig(n_steps=args.steps, kernel="deep", deep_kernel_params=res.params)
        else:
            kcfg = cfg
        study = jax.jit(jax.vmap(lambda k, c=kcfg: bo.run(k, objectives.hartmann6_quality, c)))
        hits = compile_cache.stats()["hits"]
        t0 = time.perf_counter()
        compiled = study.lower(keys).compile()
        t1 = time.perf_counter()
        warm = compile_cache.stats()["hits"] > hits
        trace = jax.block_until_ready(compiled(keys))
        t2 = time.perf_counter()
        best = np.asarray(trace.best_so_far[:, -1])
        hqr = np.asarray((trace.qualities > 0.8).sum(axis=1))
        summary["kernels"][kernel] = {
            "final_best_mean": float(best.mean()),
            "final_best_sd": float(best.std()),
            "samples_above_0.8_mean": float(hqr.mean()),
            "compile_s": round(t1 - t0, 2),
            "compile_warm": warm,
            "run_s": round(t2 - t1, 2),
        }
        start = "warm start (cached XLA executable)" if warm else "cold compile"
        print(f"{kernel:>5}: final best {best.mean():.3f} ± {best.std():.3f}, q>0.8 samples/run "
              f"{hqr.mean():.1f}  ({start} {t1 - t0:.1f} s, {args.runs} runs in {t2 - t1:.1f} s)")
    rand = jax.vmap(lambda k: jax.vmap(objectives.hartmann6_quality)(space.uniform(k, cfg.n_total)))(
        jax.random.split(k_rand, max(args.runs, 100))
    )
    rbest = np.asarray(rand.max(axis=1))
    summary["random"] = {"final_best_mean": float(rbest.mean()), "final_best_sd": float(rbest.std())}
    print(f"random: final best {rbest.mean():.3f} ± {rbest.std():.3f} with the same budget "
          f"({cfg.n_total} evaluations)")
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "summary.json").write_text(json.dumps(summary, indent=2))
        print(f"wrote {out / 'summary.json'}")
    return 0


def _add_simulate_dataset(sub) -> None:
    p = sub.add_parser(
        "simulate-dataset",
        help="write the simulated image-quality dataset (PNG classes 1..5, masks, polygons)",
    )
    p.add_argument("--out", required=True, help="dataset root directory")
    p.add_argument("--n", type=int, default=2290, help="number of images (paper: 2290)")
    p.add_argument(
        "--val-fraction", type=float, default=0.1, help="share in the val split (2290 -> 229)"
    )
    p.add_argument("--size", type=int, default=224, help="image side in pixels")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--phantoms", default="P0,P1,P2", help="comma-separated phantom names")
    p.add_argument("--preview", action="store_true", help="also write ROOT/contact_sheet.png")
    p.set_defaults(func=_run_simulate_dataset)


def _run_simulate_dataset(args) -> int:
    import os

    import jax

    from jaxus.phantom import ScanConfig
    from jaxus.phantom.dataset import contact_sheet, sample_balanced, write_dataset

    phantoms = tuple(p.strip() for p in args.phantoms.split(",") if p.strip())
    if args.size < 8 or args.n < 5 or not 0 <= args.val_fraction < 1:
        raise SystemExit("need --size >= 8, --n >= 5 and 0 <= --val-fraction < 1")
    config = ScanConfig(image_size=(args.size, args.size))
    os.makedirs(args.out, exist_ok=True)

    def progress(b, counts, quota):
        print(f"batch {b}: per-grade {counts.tolist()} of {quota.tolist()}", flush=True)

    key = jax.random.key(args.seed)
    records = sample_balanced(key, args.n, phantoms, config, progress=progress)
    n_val = round(args.n * args.val_fraction)
    manifest = write_dataset(args.out, records, n_val=n_val, seed=args.seed)
    print(f"wrote {len(records)} images ({len(records) - n_val} train, {n_val} val): {manifest}")
    if args.preview:
        print("contact sheet:", contact_sheet(os.path.join(args.out, "contact_sheet.png"), phantoms,
                                              config))
    return 0


def _add_study(sub) -> None:
    p = sub.add_parser(
        "study",
        help="the paper's study end to end (dataset, IQEs, DK, BO runs, report), cached by stage",
    )
    p.add_argument("--out", required=True, help="study directory (stages are cached inside)")
    p.add_argument("--preset", choices=["quick", "paper", "baselines"], default="quick",
                   help="quick: CPU, small images and nets (default); paper: GPU, paper sizes; "
                        "baselines: the paper preset with every method, 100 runs per cell")
    p.add_argument("--methods", default=None, metavar="M1,M2,...",
                   help="BO methods, comma-separated (default: the preset's; paper: rbf,deep): "
                        "random, lhs, rbf, ard_rbf, ard_matern52, turbo, deep, dkl")
    p.add_argument("--runs", type=int, default=None, help="BO runs per cell (default: preset's)")
    p.add_argument("--seed", type=int, default=None, help="root seed (default 0)")
    p.add_argument("--steps", type=int, default=None, help="BO steps per run (paper: 50)")
    p.add_argument("--no-png", action="store_true", help="do not write the PNG dataset")
    p.add_argument("--fast-compile", choices=["on", "off"], default="off",
                   help="XLA backend optimisation level 0: compiles faster on CPU but runs ~3x "
                        "slower (the quick study takes longer in all: 3.6 vs 2.5 min of stages)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a StudyConfig field (JSON value), e.g. --set iqe_epochs=20 "
                        "--set 'unet={\"width\": 16}'; repeatable; changes the stage hashes")
    p.add_argument("--devices", type=int, default=None, metavar="N",
                   help="shard the BO runs over the first N devices (default: all devices JAX "
                        "sees; a count > 1 joins the BO stage's hash: float32 rounding differs)")
    p.add_argument("--compile-threads", type=int, default=None, metavar="N",
                   help="compile the BO stage's programs ahead on N threads (default: the CPU's "
                        "cores on a CPU, where XLA compiles each on one thread; 1 on a GPU); "
                        "same executables, same numbers")
    p.add_argument("--distributed", action="store_true",
                   help="one process per host: call jax.distributed.initialize() first (on SLURM, "
                        "Open MPI, Kubernetes the cluster is detected; else give the three "
                        "options below); --out must be on a file system every host sees")
    p.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                   help="with --distributed: process 0's address (or $JAX_COORDINATOR_ADDRESS)")
    p.add_argument("--num-processes", type=int, default=None, help="with --distributed")
    p.add_argument("--process-id", type=int, default=None, help="with --distributed")
    p.set_defaults(func=_run_study)


def _run_study(args) -> int:
    import json
    import os

    import jax

    if args.distributed:  # before anything can start the backend (the config check imports phantom)
        jax.distributed.initialize(coordinator_address=args.coordinator,
                                   num_processes=args.num_processes, process_id=args.process_id)
    elif (args.coordinator, args.num_processes, args.process_id) != (None, None, None):
        raise SystemExit("jaxus study: --coordinator, --num-processes and --process-id need "
                         "--distributed")

    if args.fast_compile == "on":
        # read when the XLA backend starts (the first computation), so setting it here works even
        # though importing the IQE subcommands has already imported jax
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0"
                                   " --xla_llvm_disable_expensive_passes=true").strip()
    from jaxus.study import preset, run_study
    from jaxus.study.config import parse_overrides

    try:
        over = parse_overrides(args.set, preset(args.preset))
        if args.seed is not None:
            over["seed"] = args.seed
        if args.runs is not None:
            over["runs"] = args.runs
        if args.steps is not None:
            over["n_steps"] = args.steps
        if args.methods is not None:
            over["methods"] = tuple(m.strip() for m in args.methods.split(",") if m.strip())
        if args.no_png:
            over["write_png"] = False
        config = preset(args.preset, **over)
    except ValueError as e:
        raise SystemExit(f"jaxus study: {e}") from None
    if args.devices is not None:
        if not 1 <= args.devices <= len(jax.devices()):
            raise SystemExit(f"jaxus study: --devices {args.devices}: JAX sees "
                             f"{len(jax.devices())} device(s); use 1..{len(jax.devices())}")
    if args.compile_threads is not None and args.compile_threads < 1:
        raise SystemExit(f"jaxus study: --compile-threads {args.compile_threads}: use 1 or more")
    result = run_study(args.out, config, devices=args.devices,
                       compile_threads=args.compile_threads)
    if jax.process_index() != 0:  # process 0 prints the summary
        return 0
    print("\nwall time per stage (s):")
    for s, r in result.items():
        print(f"  {s:>8}: {r['seconds']:7.1f}{'  (cached)' if r['cached'] else ''}")
    summary = json.loads(open(f"{args.out}/summary.json").read())
    from jaxus.study.report import timing_lines

    for line in timing_lines(summary.get("bo_timing", {})):
        print(f"  {line}")
    for fb, e in summary["feedbacks"].items():
        from jaxus.study.report import more_or_fewer

        print(f"{fb}: DK has {more_or_fewer(e['pct_more_hqr_dk_vs_rbf'])} HQR samples than RBF "
              f"({e['hqr_samples_dk_mean']:.1f} vs "
              f"{e['hqr_samples_rbf_mean']:.1f} per run)")
    if len(summary.get("methods", [])) > 2:
        from jaxus.study.report import winners

        print(winners(summary))
    print(f"report: {args.out}/report.md")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Run one command. Bad input (an unreadable or inconsistent data file, an invalid value, a
    missing file) prints one line ``jaxus <command>: <message>`` on stderr and returns 2; the
    messages name the file and what is allowed (set ``JAXUS_TRACEBACK=1`` for the traceback)."""
    args = build_parser().parse_args(argv)
    _set_deterministic(args)
    _enable_compile_cache(args)
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError) as e:  # DatasetError, CheckpointMismatch are ValueErrors
        if os.environ.get("JAXUS_TRACEBACK"):
            raise
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        if isinstance(e, FileNotFoundError) and e.filename and str(e.filename) not in msg:
            msg = f"{e.filename}: {msg}"
        print(f"jaxus {args.command}: {msg}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
