"""jaxus beside BoTorch on the same BO problem, machine and objective: speed and quality.

The problem (both libraries): Hartmann-6 mapped onto the 6-D region A (``hartmann6_quality``,
divided by its maximum so q ∈ [0, 1]); the GP on unit-cube poses with an isotropic RBF + white
noise; EI with ξ = 0.1; the same 5-point initial design (jaxus's LHS for each run key);
50 steps; hyperparameters refit every step.

* jaxus: ``bo.BOConfig(n_steps=50)`` (its defaults: float32, L-BFGS refit from the last fit and
  2 restarts, EI maximised by 512 candidates + 8 × 30 Adam steps), R runs vmapped into one
  program, each size in a fresh process (cold compile reported apart from the run).
* BoTorch, as a user writes it (``botorch_loop.py``): float64, ``SingleTaskGP(x, y,
  covar_module=ScaleKernel(RBFKernel()))`` (its default likelihood and ``Standardize``),
  ``fit_gpytorch_mll``, ``ExpectedImprovement(best_f = max y + ξ)``, ``optimize_acqf(q=1,
  num_restarts=10, raw_samples=512)``. BoTorch's EI has no ξ: raising the incumbent by ξ on the
  raw scale is EI with margin ξ, the same criterion as jaxus's (ξ / SD(y) against standardised
  targets). One run at a time (a Python loop); ``--botorch-runs`` runs of the same keys, their
  seconds per run extrapolated to every size (labelled ``extrapolated``).
* Quality per run: the final best-so-far q, the number of evaluations with q > 0.8 (HQR, design
  included) and the simple regret max H − best H on Hartmann-6.
* Online: the time of one propose (refit + EI maximisation) with n = 5, 15, 30, 55 observations,
  median of ``--online-repeats`` after a warm-up; jaxus's fit alone is timed too (the profile:
  fit vs EI maximiser).

Parts (``--parts``) write their JSON to ``--out`` as soon as each finishes; ``--report A.json
B.json ...`` merges part files into one JSON and prints the Markdown table.

    python experiments/bench_botorch.py --parts jaxus botorch online --sizes 1 60 \\
        --botorch-runs 1 --botorch-devices cpu --out bb.json
    python experiments/bench_botorch.py --report bb_*.json --out merged.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_scaling  # noqa: E402

XI = 0.1
N_INIT = 5


def _designs(seed: int, quality_runs: int, n: int) -> np.ndarray:
    """The unit-cube initial designs (n, N_INIT, 6) of the first n of ``quality_runs`` run keys,
    exactly as ``bo.run`` draws them."""
    import jax

    from jaxus import bo

    keys = jax.random.split(jax.random.PRNGKey(seed), quality_runs)[:n]
    return np.asarray(jax.vmap(lambda k: bo.init(k, bo.BOConfig()).design)(keys), np.float64)


def _hartmann_torch(u):
    """q(u) = H(u) / max H, u (m, 6) torch on the unit cube -> (m, 1) (jaxus's formula, float64)."""
    import jax
    import jax.numpy as jnp
    import torch

    from jaxus import objectives

    with jax.enable_x64(True):
        q = jax.vmap(objectives.hartmann6)(jnp.asarray(u.numpy(), jnp.float64)) / objectives.HARTMANN6_MAX
        return torch.tensor(np.asarray(q), dtype=torch.float64)[:, None]


def part_jaxus(args, save) -> dict:
    specs = [{"kind": "gpei", "runs": r, "steps": args.steps, "seed": args.seed, "config": "default",
              "repeats": bench_scaling.repeats_for(r, args.steps, args.repeats),
              "compile_cpus": args.compile_cpus or args.cpus, "run_cpus": args.cpus}
             for r in args.sizes]
    out = {"points": []}

    def on(results):
        out["points"] = results
        save(out)

    bench_scaling.run_points(specs, jobs=1, max_seconds=args.max_seconds, on_result=on)
    return out


def part_botorch(args, save) -> dict:
    import botorch
    import botorch_loop
    import torch

    if args.botorch_threads:
        torch.set_num_threads(args.botorch_threads)
    out = {"torch": torch.__version__, "botorch": botorch.__version__,
           "threads": torch.get_num_threads(), "cuda_available": torch.cuda.is_available(),
           "quality_runs_keys": args.quality_runs, "devices": {}}
    first = args.botorch_first
    designs = _designs(args.seed, args.quality_runs, first + args.botorch_runs)
    t_part = time.perf_counter()
    for dev in args.botorch_devices:
        if dev == "cuda" and not torch.cuda.is_available():
            out["devices"][dev] = {"skipped": "torch.cuda.is_available() is False"}
            continue
        runs = []
        out["devices"][dev] = {"device_name": torch.cuda.get_device_name() if dev == "cuda" else
                               "cpu", "runs": runs}
        for i in range(first, first + args.botorch_runs):
            left = None if args.max_seconds is None else args.max_seconds - (time.perf_counter() - t_part)
            if left is not None and left <= 0:
                break
            t0 = time.perf_counter()
            x, y, step_s = botorch_loop.run(
                _hartmann_torch, designs[i], args.steps, botorch_loop.isotropic_rbf_model,
                botorch_loop.ei_with_margin(XI), device=dev, seed=args.seed * 1000 + i, max_seconds=left)
            wall = time.perf_counter() - t0
            q = y[:, 0].numpy()
            done = len(step_s)
            if done == args.steps:
                spr, how = sum(step_s), "measured"
            elif done >= 3:  # the first step holds torch's/CUDA's warm-up; later steps cost more
                spr = float(np.mean(step_s[1:])) * args.steps
                how = (f"extrapolated from {done} of {args.steps} steps (mean of steps 2..{done} x "
                       f"{args.steps}; steps get dearer as n grows, so this favours BoTorch)")
            else:
                spr, how = None, f"only {done} steps done"
            r = {"run": i, "steps_done": done, "wall_s": wall, "step_s": step_s,
                 "seconds_per_run": spr, "seconds_per_run_is": how}
            if done == args.steps:
                r["quality"] = bench_scaling.quality(q[None, :])
            runs.append(r)
            print(f"botorch {dev} run {i}: {done} steps in {sum(step_s):.1f} s"
                  + (f", final best {q.max():.3f}" if done == args.steps else " (cut off)"), flush=True)
            save(out)
    return out


def _jaxus_online(ns, repeats, overrides: dict) -> dict:
    import jax

    from jaxus import bo, gp, objectives, space

    cfg = dataclasses.replace(bo.BOConfig(n_steps=max(ns) - N_INIT + 1), **overrides)
    poses = space.latin_hypercube(jax.random.PRNGKey(1), max(ns))
    q = jax.vmap(objectives.hartmann6_quality)(poses)
    propose = jax.jit(lambda s: bo.propose(s, cfg))
    kernel = bo._kernel(cfg)
    fit = jax.jit(lambda s: gp.fit(s.params, bo._standardise(s.data)[0], None, cfg.fit, kernel=kernel))

    def timed(fn, s):
        jax.block_until_ready(fn(s))  # compile + warm-up
        t = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(fn(s))
            t.append(time.perf_counter() - t0)
        return 1e3 * float(np.median(t)), 1e3 * float(np.percentile(t, 90))

    res = {}
    t0 = time.perf_counter()
    for n in ns:
        state = bo.init(jax.random.PRNGKey(0), cfg)
        for i in range(n):
            state = bo.update(state, poses[i], q[i], cfg)
        med, p90 = timed(propose, state)
        fit_med, _ = timed(fit, state)
        res[n] = {"propose_ms": med, "propose_p90_ms": p90, "fit_ms": fit_med,
                  "ei_maximiser_ms_derived": med - fit_med}
    return {"config_overrides": {k: str(v) for k, v in overrides.items()}, "at": res,
            "wall_s": time.perf_counter() - t0, "buffer": cfg.n_total, "dtype": cfg.dtype}


def _botorch_online(ns, repeats, device: str) -> dict:
    import botorch_loop
    import jax
    import torch

    from jaxus import space

    torch_, dev = botorch_loop.torch_setup(device)
    u = np.asarray(space.to_unit(space.latin_hypercube(jax.random.PRNGKey(1), max(ns))), np.float64)
    x_all = torch.tensor(u)
    y_all = _hartmann_torch(x_all)
    bounds = torch.stack([torch.zeros(6), torch.ones(6)]).to(dev)
    res = {}
    for n in ns:
        x, y = x_all[:n].to(dev), y_all[:n].to(dev)
        t = []
        for k in range(repeats + 1):  # the first is the warm-up
            torch.manual_seed(k)
            t0 = time.perf_counter()
            botorch_loop.propose(x, y, botorch_loop.isotropic_rbf_model, botorch_loop.ei_with_margin(XI),
                                 bounds).cpu()
            t.append(time.perf_counter() - t0)
        res[n] = {"propose_ms": 1e3 * float(np.median(t[1:])), "propose_p90_ms":
                  1e3 * float(np.percentile(t[1:], 90)), "warmup_ms": 1e3 * t[0]}
    return {"device": device, "threads": torch_.get_num_threads(), "at": res}


def part_online(args, save) -> dict:
    import jax

    out = {"n": args.online_n, "repeats": args.online_repeats, "jax_backend": jax.default_backend(),
           "load_avg_at_start": os.getloadavg(), "jaxus": {}, "botorch": {}}
    if "jaxus" in args.online_libs:
        for name in args.online_configs:
            out["jaxus"][name] = _jaxus_online(args.online_n, args.online_repeats,
                                               bench_scaling.config_overrides(name))
            for n, v in out["jaxus"][name]["at"].items():
                print(f"jaxus ({jax.default_backend()}, {name}) propose with {n:2d} obs: "
                      f"{v['propose_ms']:.1f} ms (fit {v['fit_ms']:.1f} ms)", flush=True)
            save(out)
    if "botorch" in args.online_libs:
        import torch

        if args.botorch_threads:
            torch.set_num_threads(args.botorch_threads)
        for dev in args.botorch_devices:
            if dev == "cuda" and not torch.cuda.is_available():
                out["botorch"][dev] = {"skipped": "torch.cuda.is_available() is False"}
                continue
            out["botorch"][dev] = _botorch_online(args.online_n, max(1, args.online_repeats // 10 or 1)
                                                  if args.botorch_online_repeats is None
                                                  else args.botorch_online_repeats, dev)
            for n, v in out["botorch"][dev]["at"].items():
                print(f"botorch ({dev}) propose with {n:2d} obs: {v['propose_ms']:.0f} ms", flush=True)
            save(out)
    out["load_avg_at_end"] = os.getloadavg()
    return out


# ---------------------------------------------------------------- report


def _fmt(x, nd=3):
    return "–" if x is None else f"{x:.{nd}g}"


def report(parts: list[dict], steps: int = 50) -> tuple[dict, str]:
    """Merge part JSONs; the Markdown table of speed and quality (and online latency)."""
    merged: dict = {"parts": parts}
    points = [p for part in parts for p in part.get("jaxus", {}).get("points", []) if "run_s_min" in p]
    bot: dict = {}  # device -> {"runs": [...]}, pooled over the part files (one per process)
    for part in parts:
        for dev, d in part.get("botorch", {}).get("devices", {}).items():
            if d.get("runs"):
                bot.setdefault(dev, {"runs": [], "threads": []})
                bot[dev]["runs"] += d["runs"]
                bot[dev]["threads"].append(part["botorch"].get("threads"))
    rows = ["| library | runs | seconds (compile + run) | s per run | runs per s | jaxus speed-up | "
            "final best q | HQR per run | simple regret |", "|---|---|---|---|---|---|---|---|---|"]
    bot_rate = {}
    for dev, d in bot.items():
        spr = [r["seconds_per_run"] for r in d["runs"] if r["seconds_per_run"]]
        bot_rate[dev] = 1.0 / float(np.mean(spr)) if spr else None
    for p in sorted(points, key=lambda p: p["runs"]):
        q = p["quality"]
        rows.append(f"| jaxus ({p['device']}) | {p['runs']} | {p['compile_s']:.1f} + {p['run_s_min']:.2f} "
                    f"| {p['run_s_min'] / p['runs']:.3g} | {p['runs_per_s']:.4g} | – | "
                    f"{q['final_best']['mean']:.3f} | {q['hqr_per_run']['mean']:.1f} | "
                    f"{q['simple_regret']['mean']:.3f} |")
        for dev, rate in bot_rate.items():
            if rate:
                rows.append(f"| BoTorch {dev} {bot[dev]['threads'][0]} thread(s) (extrapolated from "
                            f"{len(bot[dev]['runs'])} run(s)) | "
                            f"{p['runs']} | {p['runs'] / rate:.4g} | {1 / rate:.3g} | {rate:.3g} | "
                            f"{p['runs_per_s'] / rate:.3g}× | | | |")
    for dev, d in bot.items():
        done = [r for r in d["runs"] if "quality" in r]
        if done:
            b = np.array([r["quality"]["final_best"]["mean"] for r in done])
            h = np.array([r["quality"]["hqr_per_run"]["mean"] for r in done])
            g = np.array([r["quality"]["simple_regret"]["mean"] for r in done])
            idx = [r["run"] for r in done]
            # run keys are prefix-consistent (split(key, R)[i] does not depend on R), so run i of
            # any jaxus size > i started from the design BoTorch's run i started from
            ref = [p for p in points if p["runs"] > max(idx)]
            same = ""
            if ref:
                p = min(ref, key=lambda p: p["runs"])
                jb = np.asarray(p["quality"]["per_run_final_best"])[idx]
                same = f" (jaxus on the same run keys {idx}: final best {np.mean(jb):.3f})"
            rows.append(f"| BoTorch {dev}, measured{same} | {len(done)} | | | | | {b.mean():.3f} | "
                        f"{h.mean():.1f} | {g.mean():.3f} |")
    table = "\n".join(rows)
    online = [part["online"] for part in parts if "online" in part]
    if online:
        orows = ["| propose latency (median ms) | " + " | ".join(f"n = {n}" for n in online[0]["n"]) + " |",
                 "|---|" + "---|" * len(online[0]["n"])]
        for o in online:
            for name, r in o["jaxus"].items():
                orows.append(f"| jaxus {o['jax_backend']} {name} (fit alone) | " + " | ".join(
                    f"{v['propose_ms']:.1f} ({v['fit_ms']:.1f})" for v in r["at"].values()) + " |")
            for dev, r in o["botorch"].items():
                if "at" in r:
                    orows.append(f"| BoTorch {dev} ({r['threads']} threads) | " + " | ".join(
                        f"{v['propose_ms']:.0f}" for v in r["at"].values()) + " |")
        table += "\n\n" + "\n".join(orows)
    merged["table"] = table
    return merged, table


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--parts", nargs="*", default=["jaxus", "botorch", "online"],
                    choices=["jaxus", "botorch", "online"])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1, 60, 1000, 10000], help="jaxus runs")
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--repeats", type=int, default=2, help="timed jaxus runs per size (min reported)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quality-runs", type=int, default=60,
                    help="BoTorch run i uses the key of run i of a jaxus study of this many runs")
    ap.add_argument("--botorch-runs", type=int, default=2)
    ap.add_argument("--botorch-first", type=int, default=0, help="index of the first BoTorch run key")
    ap.add_argument("--botorch-devices", nargs="*", default=["cpu", "cuda"], choices=["cpu", "cuda"])
    ap.add_argument("--botorch-threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--online-n", type=int, nargs="*", default=[5, 15, 30, 55])
    ap.add_argument("--online-repeats", type=int, default=30, help="jaxus proposes per n")
    ap.add_argument("--botorch-online-repeats", type=int, default=3)
    ap.add_argument("--online-libs", nargs="*", default=["jaxus", "botorch"])
    ap.add_argument("--online-configs", nargs="*", default=["default"], choices=["default", "fast"],
                    help="jaxus configs (bench_scaling.config_overrides)")
    ap.add_argument("--cpus", default=None, help="pin the jaxus runs to these CPUs (e.g. 0-3)")
    ap.add_argument("--compile-cpus", default=None, help="where the jaxus sizes compile (default: --cpus)")
    ap.add_argument("--max-seconds", type=float, default=None,
                    help="per part: start no new jaxus size / cut the BoTorch runs after this")
    ap.add_argument("--report", nargs="*", type=Path, help="merge these part JSONs, print the table")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)

    if args.report:
        parts = [json.loads(p.read_text()) for p in args.report if p.exists()]
        merged, table = report(parts, args.steps)
        print(table)
        if args.out:
            args.out.write_text(json.dumps(merged, indent=1))
        return

    res = {"machine": bench_scaling.machine(), "args": {k: str(v) for k, v in vars(args).items()}}

    def save_part(name):
        def save(d):
            res[name] = d
            if args.out:
                args.out.parent.mkdir(parents=True, exist_ok=True)
                args.out.write_text(json.dumps(res, indent=1))
        return save

    for name, fn in (("jaxus", part_jaxus), ("botorch", part_botorch), ("online", part_online)):
        if name in args.parts:
            save_part(name)(fn(args, save_part(name)))
    res["machine"]["load_avg_at_end"] = os.getloadavg()
    save_part("args")(res["args"])
    print(report([res], args.steps)[1])


if __name__ == "__main__":
    main()
