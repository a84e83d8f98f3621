"""Scaling curves: compile time, run time and peak device memory against the number of runs and of
BO steps, for GP-EI alone (Hartmann-6 over region A, as ``bench_bo.py``) and for the closed loop
(pose → MJX settle → image → estimator → GP/EI, ``jaxus.study.loop``; the quick preset by default).

Every point (kind, runs, steps) runs in its own fresh process, so its compile is cold (no
persistent cache) and ``memory_stats()["peak_bytes_in_use"]`` is its own peak; each also records
``compiled.memory_analysis()`` (XLA's static estimate: arguments, outputs, temporaries). Up to
``--jobs`` points compile at once on ``--compile-cpus``; the runs take turns (a file lock, shared
with other drivers through ``$JAXUS_BENCH_LOCK``), each moved onto ``--run-cpus`` while it holds
the GPU, so timed runs never overlap. Points with runs × steps ≥ 150 000 are timed once.

    python experiments/bench_scaling.py --gpei-runs 1 60 1000 10000 --gpei-steps 50 100 200 \\
        --loop-runs 6 60 1002 --loop-steps 50 100 --jobs 3 --out scaling.json
    python experiments/plot_scaling.py scaling.json --out docs/   # the PNGs

The JSON is rewritten after every point, so a cut-off run keeps what finished. GP-EI points also
record the quality reached (final best-so-far, HQR evaluations per run, simple regret), which
``bench_botorch.py`` reports beside BoTorch's.
"""

from __future__ import annotations

import argparse
import fcntl
import json
import os
import platform
import signal
import subprocess
import sys
import time
from pathlib import Path

MARK = "POINT_JSON "
HQR = 0.8  # a "high-quality" evaluation: q > 0.8 (the study's HQR threshold)


def _cpus(spec: str | None) -> set[int] | None:
    """'0-3,8' -> {0, 1, 2, 3, 8}; None/'' -> None (leave the affinity alone)."""
    if not spec:
        return None
    out: set[int] = set()
    for part in spec.split(","):
        a, _, b = part.partition("-")
        out |= set(range(int(a), int(b or a) + 1))
    return out & os.sched_getaffinity(0) or None


def _pin(cpus: set[int] | None) -> None:
    """Move every thread of this process (XLA's pools included) onto ``cpus``."""
    if cpus is None:
        return
    for tid in os.listdir("/proc/self/task"):
        try:
            os.sched_setaffinity(int(tid), cpus)
        except OSError:
            pass


def memory_analysis(compiled) -> dict:
    """XLA's static memory estimate of a compiled program (bytes), where the backend gives one."""
    try:
        m = compiled.memory_analysis()
    except Exception as e:  # noqa: BLE001 - not every backend/version implements it
        return {"error": repr(e)}
    if m is None:
        return {}
    names = ("argument_size_in_bytes", "output_size_in_bytes", "temp_size_in_bytes",
             "alias_size_in_bytes", "generated_code_size_in_bytes")
    return {n: int(getattr(m, n)) for n in names if hasattr(m, n)}


def peak_bytes() -> int | None:
    import jax

    stats = jax.devices()[0].memory_stats()
    return None if not stats else int(stats.get("peak_bytes_in_use", 0))


def quality(qualities) -> dict:
    """Per-run quality of GP-EI traces, qualities (runs, n_total) on Hartmann-6 / max."""
    import numpy as np

    from jaxus import objectives

    q = np.asarray(qualities, np.float64)
    best = np.nanmax(q, axis=1)
    regret = objectives.HARTMANN6_MAX * (1.0 - best)
    hqr = np.sum(q > HQR, axis=1)

    def s(a):
        a = np.asarray(a, np.float64)
        return {"mean": float(a.mean()), "median": float(np.median(a)),
                "se": float(a.std(ddof=1) / np.sqrt(a.size)) if a.size > 1 else None}

    return {"final_best": s(best), "hqr_per_run": s(hqr), "simple_regret": s(regret),
            "per_run_final_best": best[:100].tolist(), "per_run_hqr": hqr[:100].tolist(),
            "per_run_regret": regret[:100].tolist()}


def config_overrides(name: str) -> dict:
    """BOConfig overrides of a named GP-EI config: "default" (BOConfig's defaults, the committed
    study's) or "fast" (a cheaper online propose: 5 L-BFGS iterations instead of 10, EI maximised
    by 4 × 20 Adam steps instead of 8 × 30; same model and acquisition)."""
    from jaxus import gp

    configs = {"default": {}, "fast": {"fit": gp.FitConfig(num_iters=5), "n_starts": 4, "ascent_steps": 20}}
    if name not in configs:
        raise ValueError(f"config must be one of {sorted(configs)}, got {name!r}")
    return configs[name]


def _gpei(runs: int, steps: int, seed: int, config: str = "default"):
    import dataclasses

    import jax

    from jaxus import bo, objectives

    over = config_overrides(config)
    cfg = dataclasses.replace(bo.BOConfig(n_steps=steps), **over)
    keys = jax.random.split(jax.random.PRNGKey(seed), runs)
    study = jax.vmap(lambda k: bo.run(k, objectives.hartmann6_quality, cfg))
    return study, (keys,), {"bo_config": f"BOConfig(n_steps={steps}) + {over}: isotropic RBF, EI xi=0.1, "
                                         "float32"}


def _closed_loop(runs: int, steps: int, seed: int, preset: str, kernel: str):
    from bench_closed_loop import build

    cells = 6  # 2 feedbacks × 3 phantoms
    if runs % cells:
        raise ValueError(f"closed-loop runs must be a multiple of {cells} (2 feedbacks × 3 phantoms)")
    study, args, info = build(preset, runs // cells, kernel, steps, seed=seed)
    return study, args, info


def point(spec: dict) -> dict:
    """Compile and time one point in this process; ``spec`` has kind, runs, steps, repeats, seed
    (closed loop: preset, kernel) and the lock/cpus of the driver."""
    import jax
    from coldwarm import timed_compile

    _pin(_cpus(spec.get("compile_cpus")))
    t_start = time.perf_counter()
    if spec["kind"] == "gpei":
        fn, args, info = _gpei(spec["runs"], spec["steps"], spec.get("seed", 0),
                               spec.get("config", "default"))
    else:
        fn, args, info = _closed_loop(spec["runs"], spec["steps"], spec.get("seed", 0),
                                      spec.get("preset", "quick"), spec.get("kernel", "rbf"))
    compiled, ct = timed_compile(fn, *args)
    res = {**spec, **info, "device": jax.devices()[0].device_kind, "backend": jax.default_backend(),
           "jax": jax.__version__, "compile": ct, "compile_s": ct["total_s"],
           "memory_analysis": memory_analysis(compiled), "peak_bytes_after_compile": peak_bytes()}
    lock = open(spec["lock"], "w") if spec.get("lock") else None
    t_wait = time.perf_counter()
    if lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # one timed run on the device at a time
    res["waited_for_device_s"] = round(time.perf_counter() - t_wait, 2)
    _pin(_cpus(spec.get("run_cpus")))
    times, out = [], None
    for _ in range(max(1, spec.get("repeats", 1))):
        t0 = time.perf_counter()
        out = jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t0)
    res["peak_bytes_in_use"] = peak_bytes()
    if lock:
        fcntl.flock(lock, fcntl.LOCK_UN)
    res |= {"run_s": [round(t, 4) for t in times], "run_s_min": round(min(times), 4),
            "runs_per_s": round(spec["runs"] / min(times), 2),
            "first_run_includes_transfer": True, "process_s": round(time.perf_counter() - t_start, 2)}
    import numpy as np

    q = np.asarray(out.qualities).reshape(spec["runs"], -1)
    res["finite_fraction"] = float(np.mean(np.isfinite(q)))
    if spec["kind"] == "gpei":
        res["quality"] = quality(q)
    return res


def _child_env() -> dict:
    env = os.environ.copy()
    env.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")  # children share the GPU; own peaks
    env["JAX_ENABLE_COMPILATION_CACHE"] = "false"  # cold compiles
    here = str(Path(__file__).resolve().parent)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (here, env.get("PYTHONPATH", "")) if p)
    return env


def run_points(specs: list[dict], jobs: int = 1, max_seconds: float | None = None,
               on_result=None, log=print) -> list[dict]:
    """Run every point in its own process, up to ``jobs`` at once; a point not started before
    ``max_seconds`` is recorded as skipped, one still running then is killed and recorded as cut off.
    ``on_result(results)`` is called after every point (write the JSON there)."""
    t0 = time.perf_counter()
    shared = os.environ.get("JAXUS_BENCH_LOCK")  # drivers running side by side share one lock
    lock = Path(shared or Path(os.environ.get("TMPDIR", "/tmp")) / f"jaxus-bench-{os.getpid()}.lock")
    pending, running, results = list(specs), [], []

    def stop(signum, frame):  # `timeout` stops the driver: stop its children too
        for p, _ in running:
            p.kill()
        raise SystemExit(f"stopped by signal {signum}")

    signal.signal(signal.SIGTERM, stop)
    while pending or running:
        elapsed = time.perf_counter() - t0
        while pending and len(running) < jobs:
            spec = {**pending.pop(0), "lock": str(lock) if jobs > 1 or shared else None}
            if max_seconds is not None and elapsed > max_seconds:
                results.append({**spec, "skipped": f"not started: the {max_seconds} s budget was used"})
                continue
            p = subprocess.Popen([sys.executable, __file__, "--point", json.dumps(spec)],
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                 env=_child_env())
            running.append((p, spec))
        for p, spec in list(running):
            if p.poll() is None:
                if max_seconds is not None and time.perf_counter() - t0 > max_seconds + 30:
                    p.kill()
                else:
                    continue
            out, err = p.communicate()
            running.remove((p, spec))
            lines = [ln[len(MARK):] for ln in out.splitlines() if ln.startswith(MARK)]
            if p.returncode == 0 and lines:
                r = json.loads(lines[-1])
            else:
                r = {**spec, "failed": f"rc {p.returncode}", "stderr_tail": err[-3000:]}
            results.append(r)
            log(_line(r))
            if on_result:
                on_result(results)
        time.sleep(0.2)
    return results


def _line(r: dict) -> str:
    head = f"{r['kind']:6s} {r.get('config', '')} {r['runs']:6d} runs x {r['steps']:3d} steps"
    if "run_s_min" not in r:
        return f"{head}: {r.get('skipped') or r.get('failed')} {r.get('stderr_tail', '')[-500:]}"
    peak = r.get("peak_bytes_in_use")
    mem = f", peak {peak / 2**20:.0f} MiB" if peak else ""
    tmp = r["memory_analysis"].get("temp_size_in_bytes")
    tmp = f", XLA temp {tmp / 2**20:.0f} MiB" if tmp is not None else ""
    qual = ""
    if "quality" in r:
        qual = (f"; final best {r['quality']['final_best']['mean']:.3f}, "
                f"regret {r['quality']['simple_regret']['mean']:.3f}")
    return (f"{head}: compile {r['compile_s']:.1f} s, run {r['run_s_min']:.3f} s "
            f"({r['runs_per_s']:.1f} runs/s){mem}{tmp}{qual}")


def machine() -> dict:
    import jax

    return {"platform": platform.platform(), "python": platform.python_version(),
            "jax": jax.__version__, "devices": [str(d) for d in jax.devices()],
            "cpus": os.cpu_count(), "load_avg": os.getloadavg()}


def repeats_for(runs: int, steps: int, repeats: int) -> int:
    """One timed run for the big points (runs × steps ≥ 150 000): their run time dominates."""
    return 1 if runs * steps >= 150_000 else repeats


def specs_for(args) -> list[dict]:
    s = []
    base = args.gpei_steps[0] if args.gpei_steps else 50
    for r in args.gpei_runs:
        s.append({"kind": "gpei", "runs": r, "steps": base, "repeats": args.repeats,
                  "config": args.gpei_config})
    for st in args.gpei_steps[1:]:
        s.append({"kind": "gpei", "runs": args.gpei_steps_runs, "steps": st, "repeats": args.repeats,
                  "config": args.gpei_config})
    lbase = args.loop_steps[0] if args.loop_steps else 50
    for r in args.loop_runs:
        s.append({"kind": "loop", "runs": r, "steps": lbase, "repeats": args.repeats,
                  "preset": args.loop_preset, "kernel": args.loop_kernel})
    for st in args.loop_steps[1:]:
        s.append({"kind": "loop", "runs": args.loop_steps_runs, "steps": st, "repeats": args.repeats,
                  "preset": args.loop_preset, "kernel": args.loop_kernel})
    for x in s:
        x["repeats"] = repeats_for(x["runs"], x["steps"], x["repeats"])
        x |= {"compile_cpus": args.compile_cpus, "run_cpus": args.run_cpus}
    return s


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--point", help=argparse.SUPPRESS)
    ap.add_argument("--gpei-runs", type=int, nargs="*", default=[1, 60, 1000, 10000])
    ap.add_argument("--gpei-steps", type=int, nargs="*", default=[50, 100, 200],
                    help="first: the steps of the runs axis; the others at --gpei-steps-runs runs")
    ap.add_argument("--gpei-steps-runs", type=int, default=1000)
    ap.add_argument("--gpei-config", default="default", choices=["default", "fast"],
                    help="BOConfig overrides (config_overrides): default, or the faster online one")
    ap.add_argument("--loop-runs", type=int, nargs="*", default=[6, 60, 1002],
                    help="closed-loop runs (multiples of 6: 2 feedbacks × 3 phantoms)")
    ap.add_argument("--loop-steps", type=int, nargs="*", default=[50, 100])
    ap.add_argument("--loop-steps-runs", type=int, default=60)
    ap.add_argument("--loop-preset", choices=["quick", "paper"], default="quick")
    ap.add_argument("--loop-kernel", choices=["rbf", "deep"], default="rbf")
    ap.add_argument("--repeats", type=int, default=2, help="timed runs per point (min is reported)")
    ap.add_argument("--jobs", type=int, default=1, help="points compiling at once")
    ap.add_argument("--compile-cpus", default=None, help="e.g. 4-9: where the points compile")
    ap.add_argument("--run-cpus", default=None, help="e.g. 0-3: where the point holding the device runs")
    ap.add_argument("--max-seconds", type=float, default=None, help="start no point after this")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)
    if args.point:
        print(MARK + json.dumps(point(json.loads(args.point))), flush=True)
        return
    res = {"machine": machine(), "args": {k: str(v) for k, v in vars(args).items()}, "points": []}
    print(f"# {res['machine']['devices']}, jax {res['machine']['jax']}, load {res['machine']['load_avg']}",
          flush=True)

    def save(results):
        res["points"] = results
        if args.out:
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(json.dumps(res, indent=1))

    run_points(specs_for(args), args.jobs, args.max_seconds, save)
    res["machine"]["load_avg_at_end"] = os.getloadavg()
    save(res["points"])


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    main()
