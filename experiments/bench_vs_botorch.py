"""jaxus's BO methods beside BoTorch on 6-D analytic functions: final simple regret, same budget.

jaxus: ``bo.method_config(name)`` on the unit cube, every (function, run) of a method in ONE
compiled call (the function is a ``lax.switch`` branch, vmapped with the runs).
BoTorch: ``SingleTaskGP`` with its defaults (ARD RBF with the dimension-scaled prior,
Standardize outcome transform), ``fit_gpytorch_mll``, ``LogExpectedImprovement(best_f = max y)``,
``optimize_acqf(q=1, num_restarts=10, raw_samples=512)``, float64.
Both start from the same initial designs (jaxus's LHS of ``n_init`` points for that run key) and
take ``n_init + n_steps`` evaluations (default 5 + 50). Simple regret = min f found − f*.

    pip install -e ".[bench]"   # botorch (CPU torch)
    python experiments/bench_vs_botorch.py --runs 20 --botorch-runs 5 \\
        --out experiments/results/cpu2_vs_botorch.json

The jaxus runs are cheap (one vmapped program); BoTorch runs one Python loop per run, so
``--botorch-runs`` (the first runs of the same keys) is usually smaller. Writes JSON with every
run's regret and the timings, and prints a Markdown table.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import json
import platform
import time
from pathlib import Path

import botorch_loop
import jax
import jax.numpy as jnp
import numpy as np

from jaxus import bo, objectives

D = 6


def _unit_objective(name):
    f = objectives.ANALYTIC[name]

    def quality(u):  # maximised by jaxus
        return -f.fn(f.low + u * (f.high - f.low))

    return quality


def _overrides(items: list[str]) -> dict:
    """``["mean='constant'", "num_iters=40"]`` -> {"mean": "constant", "num_iters": 40}."""
    out = {}
    for item in items:
        k, v = item.split("=", 1)
        try:
            out[k] = ast.literal_eval(v)
        except (ValueError, SyntaxError):
            out[k] = v  # a bare string
    return out


def jaxus_runs(method: str, names: list[str], keys: jax.Array, base: bo.BOConfig,
               fit_over: dict | None = None, cfg_over: dict | None = None) -> dict:
    cfg = bo.method_config(method, base)
    if fit_over or cfg_over:  # variants of a method: FitConfig fields, then BOConfig fields
        cfg = dataclasses.replace(cfg, fit=cfg.fit._replace(**(fit_over or {})), **(cfg_over or {}))
    branches = [_unit_objective(n) for n in names]

    def one(fn_id, key):
        return bo.run(key, lambda u: jax.lax.switch(fn_id, branches, u), cfg)

    ids = jnp.repeat(jnp.arange(len(names)), keys.shape[0])
    ks = jnp.tile(keys, (len(names), 1))
    prog = jax.jit(jax.vmap(one))
    t0 = time.perf_counter()
    compiled = prog.lower(ids, ks).compile()
    t1 = time.perf_counter()
    tr = jax.block_until_ready(compiled(ids, ks))
    t2 = time.perf_counter()
    best = -np.asarray(tr.best_so_far[:, -1], np.float64).reshape(len(names), -1)
    out = {"compile_s": t1 - t0, "run_s": t2 - t1, "n_programs": 1, "config": repr(cfg)}
    for i, n in enumerate(names):
        out[n] = {"regret": (best[i] - objectives.ANALYTIC[n].minimum).tolist(),
                  "n_degenerate_fits": np.asarray(tr.n_degenerate_fits).reshape(len(names), -1)[i].tolist(),
                  "n_ei_fallbacks": np.asarray(tr.n_ei_fallbacks).reshape(len(names), -1)[i].tolist()}
    return out


def check_against_botorch(names: list[str]) -> dict:
    """Our JAX test functions equal BoTorch's on random points (float64)."""
    import torch
    from botorch.test_functions import synthetic as syn

    refs = {"hartmann6": syn.Hartmann(dim=D), "ackley6": syn.Ackley(dim=D), "levy6": syn.Levy(dim=D),
            "styblinski_tang6": syn.StyblinskiTang(dim=D), "rosenbrock6": syn.Rosenbrock(dim=D)}
    err = {}
    with jax.enable_x64(True):
        for n in names:
            f = objectives.ANALYTIC[n]
            x = np.random.default_rng(0).uniform(f.low, f.high, size=(64, D))
            ours = np.asarray(jax.vmap(f.fn)(jnp.asarray(x)))
            theirs = refs[n](torch.tensor(x)).numpy()
            err[n] = float(np.max(np.abs(ours - theirs) / (1.0 + np.abs(theirs))))
            assert err[n] < 1e-6, (n, err[n])
            assert abs(refs[n].optimal_value - f.minimum) < 1e-4 * (1 + abs(f.minimum)), n
    return err


def botorch_run(name: str, design: np.ndarray, n_steps: int, seed: int,
                kernel: str = "rbf") -> tuple[float, float]:
    import torch

    f = objectives.ANALYTIC[name]
    quality = jax.jit(jax.vmap(_unit_objective(name)))

    def evaluate(u: torch.Tensor) -> torch.Tensor:
        with jax.enable_x64(True):
            return torch.tensor(np.asarray(quality(jnp.asarray(u.numpy()))), dtype=torch.float64)[:, None]

    t0 = time.perf_counter()
    model = botorch_loop.default_model if kernel == "rbf" else botorch_loop.matern_model
    _, y, _ = botorch_loop.run(evaluate, design, n_steps, model, botorch_loop.log_ei, seed=seed)
    return float(-y.max()) - f.minimum, time.perf_counter() - t0


def _summary(regrets) -> dict:
    r = np.asarray(regrets, np.float64)
    return {"n": int(r.size), "mean": float(r.mean()), "se": float(r.std(ddof=1) / np.sqrt(r.size))
            if r.size > 1 else float("nan"), "median": float(np.median(r))}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--functions", nargs="+", default=["hartmann6", "levy6", "styblinski_tang6", "ackley6"],
                    choices=sorted(objectives.ANALYTIC))
    ap.add_argument("--methods", nargs="*", default=["ard_matern52", "ard_rbf", "rbf", "turbo", "random"])
    ap.add_argument("--runs", type=int, default=20, help="jaxus runs per function and method")
    ap.add_argument("--botorch-runs", type=int, default=5, help="BoTorch runs per function (0: none)")
    ap.add_argument("--botorch-start", type=int, default=0,
                    help="first run key index of the BoTorch runs (to add runs to an earlier file)")
    ap.add_argument("--n-init", type=int, default=5)
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    ap.add_argument("--botorch-kernel", default="rbf", choices=["rbf", "matern"],
                    help="BoTorch's default RBF, or its Matérn-5/2 variant (jaxus's ard_matern52)")
    ap.add_argument("--fit", nargs="*", default=[], metavar="FIELD=VALUE",
                    help="override FitConfig fields of every jaxus method, e.g. mean=constant")
    ap.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE",
                    help="override BOConfig fields of every jaxus method, e.g. n_starts=16")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    fit_over, cfg_over = _overrides(args.fit), _overrides(args.set)

    base = bo.BOConfig(n_steps=args.steps, n_init=args.n_init, low=(0.0,) * D, high=(1.0,) * D)
    keys = jax.random.split(jax.random.PRNGKey(args.seed), args.runs)
    result = {"args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
              "machine": {"platform": platform.platform(), "device": str(jax.devices()[0]),
                          "jax": jax.__version__}, "jaxus": {}, "botorch": {}}
    for m in args.methods:
        r = jaxus_runs(m, args.functions, keys, base, fit_over, cfg_over)
        result["jaxus"][m] = r
        print(f"jaxus {m}: compile {r['compile_s']:.1f} s, run {r['run_s']:.1f} s "
              f"({len(args.functions) * args.runs} runs)", flush=True)
    if args.botorch_runs:
        import botorch
        import torch

        torch.set_num_threads(args.threads)
        result["machine"] |= {"torch": torch.__version__, "botorch": botorch.__version__}
        result["function_check_max_rel_err"] = check_against_botorch(args.functions)
        b0, b1 = args.botorch_start, args.botorch_start + args.botorch_runs
        designs = np.asarray(jax.vmap(lambda k: bo.init(k, base).design)(keys[b0:b1]))
        for n in args.functions:
            regrets, times = [], []
            for i in range(b0, b1):
                reg, t = botorch_run(n, designs[i - b0], args.steps, args.seed * 1000 + i,
                                     args.botorch_kernel)
                regrets.append(reg)
                times.append(t)
                print(f"botorch {n} run {i}: regret {reg:.4g} ({t:.0f} s)", flush=True)
            result["botorch"][n] = {"regret": regrets, "seconds_per_run": times,
                                    "run_keys": list(range(b0, b1))}
            if args.out:  # keep what is done
                args.out.parent.mkdir(parents=True, exist_ok=True)
                args.out.write_text(json.dumps(result, indent=1))

    rows = ["| function | method | runs | mean regret ± SE | median | same runs as BoTorch: mean |",
            "|---|---|---|---|---|---|"]
    nb = args.botorch_runs
    for n in args.functions:
        for m in args.methods:
            reg = result["jaxus"][m][n]["regret"]
            s = _summary(reg)
            head = f"{np.mean(reg[args.botorch_start:args.botorch_start + nb]):.3g}" if nb else "–"
            rows.append(f"| {n} | jaxus {m} | {s['n']} | {s['mean']:.3g} ± {s['se']:.2g} | "
                        f"{s['median']:.3g} | {head} |")
        if nb:
            s = _summary(result["botorch"][n]["regret"])
            rows.append(f"| {n} | BoTorch STGP + LogEI | {s['n']} | {s['mean']:.3g} ± {s['se']:.2g} | "
                        f"{s['median']:.3g} | {s['mean']:.3g} |")
    table = "\n".join(rows)
    result["table"] = table
    print(table)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
